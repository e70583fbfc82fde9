"""Stand-in backbones: policies trained only on the training demonstrations, seeing only what a
VLA sees (two camera images, proprioception, the prompt), served by the unmodified
`openpi_server` in processes of their own."""

from __future__ import annotations

import sys
from pathlib import Path

from proxy.procs import ManagedProcess, free_port


def serve(backbone: str, chunk: int, checkpoint: str | Path | None = None, host: str = "127.0.0.1",
          port: int | None = None) -> ManagedProcess:
    """``reguide-sim serve-backbone`` in its own process (call `wait_healthy` on it)."""
    port = port or free_port(host)
    argv = [sys.executable, "-m", "sim_clients.cli", "serve-backbone", "--backbone", backbone, "--chunk", str(chunk),
            "--port", str(port), "--host", host]
    if checkpoint is not None:
        argv += ["--checkpoint", str(checkpoint)]
    return ManagedProcess(backbone, argv, host, port)
