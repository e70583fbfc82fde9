"""Start the reference upstream and the proxy in processes of their own, and wait until healthy.

Used by the benchmark, the demo and the integration tests, so that each talks to real peer
processes over loopback exactly as a robot would.
"""

from __future__ import annotations

import http.client
import os
import signal
import socket
import ssl
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from .errors import ProxyError


class ProcessFailed(ProxyError, RuntimeError):
    """A process started here exited, or never answered its health check; the message holds the
    tail of its log (where its own error is)."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (the OS picks it)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class ManagedProcess:
    """A child process whose stdout and stderr go to a log file; stopped on exit of the block."""

    def __init__(self, name: str, argv: Sequence[str], host: str, port: int, tls_ca: str | None = None,
                 cwd: str | Path | None = None) -> None:
        """`tls_ca`: the process serves TLS with a certificate this CA file vouches for; `cwd`:
        where it runs (default: here)."""
        self.name, self.argv, self.host, self.port, self.tls_ca = name, list(argv), host, port, tls_ca
        self.log_path = Path(tempfile.mkstemp(prefix=f"reguide-{name}-", suffix=".log")[1])
        self._log = open(self.log_path, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(self.argv, stdout=self._log, stderr=subprocess.STDOUT, env=env, cwd=cwd)

    @property
    def url(self) -> str:
        return f"{'wss' if self.tls_ca else 'ws'}://{self.host}:{self.port}"

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_healthy(self, timeout: float = 30.0) -> ManagedProcess:
        """Poll ``GET /healthz`` until it answers 200; raise with the log if it never does."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise ProcessFailed(f"{self.name} exited with code {self.proc.returncode}:\n{self.log_text()[-3000:]}")
            try:
                if self.tls_ca:
                    conn = http.client.HTTPSConnection(self.host, self.port, timeout=1.0,
                                                       context=ssl.create_default_context(cafile=self.tls_ca))
                else:
                    conn = http.client.HTTPConnection(self.host, self.port, timeout=1.0)
                conn.request("GET", "/healthz")
                if conn.getresponse().status == 200:
                    return self
            except OSError:
                pass
            time.sleep(0.05)
        raise ProcessFailed(
            f"{self.name} not healthy on port {self.port} after {timeout:g} s:\n{self.log_text()[-3000:]}"
        )

    def kill(self) -> None:
        """Stop at once (SIGKILL), as a crash would."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def stop(self, timeout: float = 5.0) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill()
        self._log.close()

    def __enter__(self) -> ManagedProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def start_reference_upstream(
    port: int | None = None,
    host: str = "127.0.0.1",
    *,
    chunk: int = 10,
    dim: int = 7,
    extra: Sequence[str] = (),
    wait: bool = True,
    python: str = sys.executable,
) -> ManagedProcess:
    """The reference policy behind the real `openpi_server`, in its own process (`python`: as
    for `start_proxy`)."""
    port = port or free_port(host)
    argv = [
        python,
        "-m",
        "proxy.reference_upstream",
        "--host",
        host,
        "--port",
        str(port),
        "--chunk",
        str(chunk),
        "--dim",
        str(dim),
        *extra,
    ]
    proc = ManagedProcess("upstream", argv, host, port)
    return proc.wait_healthy() if wait else proc


def start_proxy(
    upstreams: Sequence[str],
    port: int | None = None,
    host: str = "127.0.0.1",
    extra: Sequence[str] = (),
    wait: bool = True,
    tls: tuple[str, str] | None = None,
    python: str = sys.executable,
) -> ManagedProcess:
    """``reguide-proxy serve`` in its own process; `tls`: (certificate, key) PEM files, a
    self-signed certificate being its own CA; `python`: the interpreter of the project's
    environment (another one's client, LIBERO's, starts the proxy from ours)."""
    port = port or free_port(host)
    argv = [python, "-m", "proxy.cli", "serve", "--host", host, "--port", str(port)]
    for url in upstreams:
        argv += ["--upstream", url]
    if tls is not None:
        argv += ["--tls-cert", tls[0], "--tls-key", tls[1]]
    proc = ManagedProcess("proxy", [*argv, *extra], host, port, tls_ca=tls[0] if tls else None)
    return proc.wait_healthy() if wait else proc


def start_byte_relay(
    target_host: str, target_port: int, port: int | None = None, host: str = "127.0.0.1"
) -> ManagedProcess:
    """`proxy.byte_relay` in its own process (healthy once the target answers through it)."""
    port = port or free_port(host)
    argv = [
        sys.executable,
        "-m",
        "proxy.byte_relay",
        "--host",
        host,
        "--port",
        str(port),
        "--target-host",
        target_host,
        "--target-port",
        str(target_port),
    ]
    return ManagedProcess("byte-relay", argv, host, port).wait_healthy()
