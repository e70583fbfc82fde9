"""A tiny reference policy served by the real `openpi_server.WebsocketPolicyServer`.

It stands in for a VLA server in tests, the demo and the latency benchmark: the server code is
openpi's own (never re-implemented here); only the policy is ours. Its chunk is a deterministic
function of the observation's small numeric arrays and its prompt, so a client can check that
the proxy changed nothing. It refuses observations that carry ``reguide/*`` keys: grounding
must never reach a policy server.

Run it in its own process: ``python -m proxy.reference_upstream --port 8000 --chunk 10 --dim 7``.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
import zlib
from typing import Any

import numpy as np


class ReferencePolicy:
    """``infer(obs) -> {"actions": (H, D), "policy_timing": {...}}``, deterministic in `obs`.

    chunk, dim: the chunk's shape (H, D). dtype: its dtype string. delay_ms: time spent per
    inference, to imitate a model; with delay_key, only by observations that carry that key.
    raise_on: a key whose presence makes `infer` raise (for tests of error forwarding).
    scale: every action multiplied by it (a policy that moves as slowly as demonstrations do).
    """

    def __init__(self, chunk: int = 10, dim: int = 7, dtype: str = "<f8", delay_ms: float = 0.0,
                 raise_on: str | None = None, delay_key: str | None = None, scale: float = 1.0):
        if chunk < 1 or dim < 1:
            raise ValueError(f"chunk and dim must be positive, got chunk={chunk} dim={dim}")
        self.chunk, self.dim, self.dtype = chunk, dim, np.dtype(dtype)
        self.delay_ms = delay_ms
        self.raise_on = raise_on
        self.delay_key = delay_key
        self.scale = scale
        self._rows = np.arange(1, chunk + 1, dtype=np.float64)[:, None]
        self._cols = np.arange(dim, dtype=np.float64)[None, :]

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        start = time.monotonic()
        leaked = [k for k in obs if isinstance(k, str) and k.startswith("reguide/")]
        if leaked:
            raise ValueError(f"policy server received side-channel keys {leaked}: they must be stripped")
        if self.raise_on is not None and self.raise_on in obs:
            raise RuntimeError(f"reference policy asked to fail: observation has {self.raise_on!r}")
        actions = (self.scale * np.tanh(0.1 * self._rows * self._signature(obs) + 0.01 * self._cols)).astype(self.dtype)
        if self.delay_ms and (self.delay_key is None or self.delay_key in obs):
            time.sleep(self.delay_ms / 1e3)
        return {"actions": actions, "policy_timing": {"infer_ms": (time.monotonic() - start) * 1e3}}

    def _signature(self, obs: dict[str, Any]) -> np.ndarray:
        """(1, D) numbers that depend on the small numeric arrays and the prompt of `obs`."""
        parts = [
            np.asarray(v, dtype=np.float64).ravel()
            for k, v in sorted(_leaves(obs))
            if v.size <= 64 and v.dtype.kind in "fiub"
        ]
        prompt = obs.get("prompt")
        if isinstance(prompt, str):
            parts.append(np.array([zlib.crc32(prompt.encode()) / 2**32]))
        flat = np.concatenate(parts) if parts else np.zeros(1)
        return np.resize(flat, self.dim)[None, :]

    def reset(self) -> None:
        pass


def _leaves(obs: dict[str, Any], prefix: str = ""):
    for key, value in obs.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            yield from _leaves(value, name + "/")
        elif isinstance(value, np.ndarray):
            yield name, value


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--chunk", type=int, default=10, help="rows H of the action chunk")
    parser.add_argument("--dim", type=int, default=7, help="action dimension D")
    parser.add_argument("--dtype", default="<f8", help="numpy dtype string of the chunk")
    parser.add_argument("--delay-ms", type=float, default=0.0, help="time per inference")
    parser.add_argument("--delay-key", default=None, help="only observations with this key take --delay-ms")
    parser.add_argument("--raise-on", default=None, help="fail any observation that has this key")
    parser.add_argument("--metadata", default="{}", help="metadata dict sent first, as JSON")
    parser.add_argument("--scale", type=float, default=1.0, help="every action multiplied by this")
    args = parser.parse_args(argv)
    from openpi_server import WebsocketPolicyServer  # the real, unmodified openpi server

    logging.basicConfig(level=logging.WARNING)
    policy = ReferencePolicy(args.chunk, args.dim, args.dtype, args.delay_ms, args.raise_on, args.delay_key, args.scale)
    WebsocketPolicyServer(policy, host=args.host, port=args.port, metadata=json.loads(args.metadata)).serve_forever()


if __name__ == "__main__":
    main()
