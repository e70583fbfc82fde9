"""Latency benchmark: the proxy's added round-trip time over a direct connection.

Starts the reference upstream (the real `openpi_server`) and a proxy in processes of their own,
then alternates requests with the real `openpi_client.WebsocketClientPolicy` straight to the
server and through the proxy, on the same observation, and reports percentiles of both round
trips and of their paired difference (proxied minus the direct request next to it), all from
one run, so that the machine's noise falls on both alike.
"""

from __future__ import annotations

import gc
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import wire
from .payloads import make_observation
from .procs import start_proxy, start_reference_upstream

CHUNKS = {"libero": (10, 7), "droid": (10, 8), "aloha": (50, 14)}
"""Chunk shapes the reference upstream returns per payload (pi05_libero, pi0_droid-like, pi0_aloha)."""

PERCENTILES = (50, 90, 99)


@dataclass(frozen=True)
class BenchConfig:
    payload: str = "libero"
    requests: int = 1000
    warmup: int = 50
    json_out: Path | None = None


def _percentiles(ms: np.ndarray) -> dict[str, float]:
    return {f"p{p}": round(float(np.percentile(ms, p)), 4) for p in PERCENTILES} | {"mean": round(float(ms.mean()), 4)}


def run(config: BenchConfig) -> dict:
    """Run the benchmark and return its figures (also printed, and written to ``json_out``)."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    if config.requests < 10:
        raise ValueError(f"--requests {config.requests}: at least 10 are needed for percentiles")
    chunk, dim = CHUNKS[config.payload]
    obs = make_observation(config.payload, seed=0)
    with start_reference_upstream(chunk=chunk, dim=dim) as upstream, start_proxy([upstream.url]) as proxy:
        direct = WebsocketClientPolicy(upstream.host, upstream.port)
        proxied = WebsocketClientPolicy(proxy.host, proxy.port)
        for _ in range(config.warmup):
            direct.infer(obs), proxied.infer(obs)
        times = np.zeros((config.requests, 2))
        proxy_ms = np.zeros(config.requests)
        mismatches = 0
        gc.disable()
        try:
            for i in range(config.requests):
                order = (0, 1) if i % 2 == 0 else (1, 0)  # alternate who goes first
                results = [None, None]
                for which in order:
                    client = direct if which == 0 else proxied
                    t = time.perf_counter()
                    results[which] = client.infer(obs)
                    times[i, which] = (time.perf_counter() - t) * 1e3
                proxy_ms[i] = results[1]["reguide"]["proxy_ms"]
                mismatches += not np.array_equal(results[0]["actions"], results[1]["actions"])
                if (i + 1) % max(config.requests // 10, 1) == 0:
                    print(f"  {i + 1}/{config.requests} request pairs", file=sys.stderr, flush=True)
        finally:
            gc.enable()
    added = times[:, 1] - times[:, 0]
    report = {
        "payload": config.payload,
        "requests": config.requests,
        "request_bytes": len(wire.packb(obs)),
        "direct_ms": _percentiles(times[:, 0]),
        "proxied_ms": _percentiles(times[:, 1]),
        "added_ms": _percentiles(added),
        "percentile_gap_ms": {k: round(v - _percentiles(times[:, 0])[k], 4) for k, v in _percentiles(times[:, 1]).items()},
        "proxy_prepare_ms": _percentiles(proxy_ms),
        "action_mismatches": int(mismatches),
    }
    _print(report)
    if config.json_out is not None:
        config.json_out.parent.mkdir(parents=True, exist_ok=True)
        config.json_out.write_text(json.dumps(report, indent=2) + "\n")
    return report


def _print(report: dict) -> None:
    print(f"\npayload {report['payload']} ({report['request_bytes'] / 1e3:.0f} kB a request), "
          f"{report['requests']} request pairs, direct and proxied alternating")
    print(f"{'round trip [ms]':<26}" + "".join(f"{k:>10}" for k in ("p50", "p90", "p99", "mean")))
    for name, key in (("direct", "direct_ms"), ("through the proxy", "proxied_ms"),
                      ("added (paired)", "added_ms"), ("gap of percentiles", "percentile_gap_ms"),
                      ("proxy: split, in proxy", "proxy_prepare_ms")):
        row = report[key]
        print(f"{name:<26}" + "".join(f"{row[k]:>10.3f}" for k in ("p50", "p90", "p99", "mean")))
    print("added (paired): percentiles of (proxied - direct) over neighbouring request pairs; "
          "gap of percentiles: proxied percentile minus direct percentile")
    print(f"actions differing between direct and proxied: {report['action_mismatches']}")
