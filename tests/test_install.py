"""A plain pip install: a fresh virtual environment with ``pip install '.[openpi]'`` (no
Makefile) runs the documented servers: the reference upstream, ``reguide-proxy serve`` and
``reguide-sim serve-backbone``, and a client of this environment talks through them."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from proxy.procs import ManagedProcess, free_port

ROOT = Path(__file__).resolve().parent.parent
LEFT_OUT = shutil.ignore_patterns(".git", ".venv", "out", "build", "dist", "*.egg-info", "__pycache__", ".*_cache",
                                  ".hypothesis")


@pytest.mark.timeout(1200)
def test_a_fresh_pip_install_runs_the_proxy_and_serves_backbones(tmp_path):
    source, venv = tmp_path / "reguide", tmp_path / "venv"
    shutil.copytree(ROOT, source, ignore=LEFT_OUT)  # pip builds in the tree: not in ours
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    # --no-compile: byte-compiling every installed module is a third of the install's time, and not what is tested
    pip = subprocess.run([str(venv / "bin" / "pip"), "install", "-q", "--no-compile", f"{source}[openpi]"],
                         capture_output=True, text=True)
    assert pip.returncode == 0, pip.stderr[-3000:]
    bin_ = venv / "bin"
    up, px, bb = free_port(), free_port(), free_port()
    with ManagedProcess("upstream", [str(bin_ / "python"), "-m", "proxy.reference_upstream", "--port", str(up)],
                        "127.0.0.1", up, cwd=tmp_path).wait_healthy(120), \
            ManagedProcess("proxy", [str(bin_ / "reguide-proxy"), "serve", "--upstream", f"ws://127.0.0.1:{up}",
                                     "--port", str(px)], "127.0.0.1", px, cwd=tmp_path).wait_healthy(120), \
            ManagedProcess("backbone", [str(bin_ / "reguide-sim"), "serve-backbone", "--backbone", "habitual",
                                        "--port", str(bb)], "127.0.0.1", bb, cwd=tmp_path).wait_healthy(120):
        through = WebsocketClientPolicy("127.0.0.1", px).infer({"observation/state": np.zeros(8), "prompt": "x"})
        assert through["actions"].shape == (10, 7) and through["reguide"]["mode"] == "passthrough"
        meta = WebsocketClientPolicy("127.0.0.1", bb).get_server_metadata()
        assert meta == {}
