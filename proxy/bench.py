"""Latency benchmark: the proxy's added round-trip time over a direct connection.

Starts the reference upstream (the real `openpi_server`) and a proxy in processes of their own,
then alternates requests with the real `openpi_client.WebsocketClientPolicy` straight to the
server and through the proxy, on the same observation, and reports percentiles of both round
trips and of their paired difference (proxied minus the direct request next to it), all from
one run, so that the machine's noise falls on both alike. Two calibration passes of the same
shape follow (see `run`), so that the figures can be read against what the machine does with
no proxy at all and with the cheapest possible one.
"""

from __future__ import annotations

import gc
import json
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import wire
from .errors import ConfigError
from .payloads import make_observation
from .procs import start_byte_relay, start_proxy, start_reference_upstream
from .side_channel import PREFIX

CHUNKS = {"libero": (10, 7), "droid": (10, 8), "aloha": (50, 14)}
"""Chunk shapes the reference upstream returns per payload (pi05_libero, pi0_droid-like, pi0_aloha)."""

PERCENTILES = (50, 90, 99)


@dataclass(frozen=True, kw_only=True)
class BenchConfig:
    payload: str = "libero"
    requests: int = 1000
    warmup: int = 50
    calibrate: bool = True
    json_out: Path | None = None
    observation: Path | None = None      # one observation (msgpack) sent instead of the payload's
    proxy_args: tuple[str, ...] = ()     # options of the proxy measured (a plain proxy is measured beside it)


def load_observation(path: Path) -> dict:
    """An observation as the wire carries it (openpi's msgpack; `reguide-sim observation` writes
    one)."""
    try:
        obs = wire.unpackb(path.read_bytes())
    except (OSError, wire.WireError) as exc:
        raise ConfigError(f"--observation {path}: not an observation as the wire carries it ({exc})") from None
    if not isinstance(obs, dict):
        raise ConfigError(f"--observation {path}: an observation is a map, not {type(obs).__name__}")
    return obs


def _percentiles(ms: np.ndarray) -> dict[str, float]:
    return {f"p{p}": round(float(np.percentile(ms, p)), 4) for p in PERCENTILES} | {"mean": round(float(ms.mean()), 4)}


def _comparison(times: np.ndarray, mismatches: int) -> dict:
    """Figures of one pass: column 0 direct, column 1 the other way."""
    direct, other = _percentiles(times[:, 0]), _percentiles(times[:, 1])
    return {"direct_ms": direct, "other_ms": other, "added_ms": _percentiles(times[:, 1] - times[:, 0]),
            "percentile_gap_ms": {k: round(other[k] - direct[k], 4) for k in other}, "action_mismatches": mismatches}


def _pairs(direct, other, obs: dict, config: BenchConfig, label: str) -> tuple[np.ndarray, list[dict], int]:
    """`config.requests` request pairs, direct and `other` alternating who goes first; the direct
    request without the side channel's keys (a policy server is never sent them).

    Returns their round trips [ms] (direct, other), `other`'s results, and the number of pairs
    whose actions differ."""
    plain = {k: v for k, v in obs.items() if not k.startswith(PREFIX)}
    for _ in range(config.warmup):
        direct.infer(plain), other.infer(obs)
    times = np.zeros((config.requests, 2))
    results: list[dict] = []
    mismatches = 0
    gc.disable()
    try:
        for i in range(config.requests):
            pair: list[dict] = [{}, {}]
            for which in ((0, 1) if i % 2 == 0 else (1, 0)):
                t = time.perf_counter()
                pair[which] = other.infer(obs) if which else direct.infer(plain)
                times[i, which] = (time.perf_counter() - t) * 1e3
            results.append(pair[1])
            mismatches += not np.array_equal(pair[0]["actions"], pair[1]["actions"])
            if (i + 1) % max(config.requests // 10, 1) == 0:
                print(f"  {label}: {i + 1}/{config.requests} request pairs", file=sys.stderr, flush=True)
    finally:
        gc.enable()
    return times, results, mismatches


def run(config: BenchConfig) -> dict:
    """Run the benchmark and return its figures (also printed, and written to ``json_out``).

    The main pass alternates direct and proxied requests. With `calibrate`, two more passes of
    the same shape say how to read it on the machine at hand: direct against a second direct
    connection (the paired difference of two identical ways: the noise alone) and direct
    against `proxy.byte_relay` (the cost of an extra hop that looks at nothing).
    """
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    if config.requests < 10:
        raise ValueError(f"--requests {config.requests}: at least 10 are needed for percentiles")
    chunk, dim = CHUNKS[config.payload]
    obs = make_observation(config.payload, seed=0) if config.observation is None else load_observation(
        config.observation)
    with start_reference_upstream(chunk=chunk, dim=dim) as upstream:
        direct = WebsocketClientPolicy(upstream.host, upstream.port)
        with start_proxy([upstream.url], extra=list(config.proxy_args)) as proxy:
            times, results, mismatches = _pairs(direct, WebsocketClientPolicy(proxy.host, proxy.port), obs, config,
                                                "proxied")
        main = _comparison(times, mismatches)
        report = {
            "payload": config.payload if config.observation is None else str(config.observation),
            "proxy_args": list(config.proxy_args),
            "modes": dict(Counter(r["reguide"]["mode"] for r in results)),
            "derived": sum(bool(r["reguide"].get("derived")) for r in results),   # replies guided from a derivation
            "requests": config.requests,
            "request_bytes": len(wire.packb(obs)),
            "direct_ms": main["direct_ms"],
            "proxied_ms": main["other_ms"],
            "added_ms": main["added_ms"],
            "percentile_gap_ms": main["percentile_gap_ms"],
            "proxy_prepare_ms": _percentiles(np.array([r["reguide"]["proxy_ms"] for r in results])),
            "action_mismatches": main["action_mismatches"],
        }
        if config.proxy_args:   # the same observation through a proxy without those options, in the same run
            with start_proxy([upstream.url]) as plain:
                times, _, mismatches = _pairs(direct, WebsocketClientPolicy(plain.host, plain.port), obs, config,
                                              "plain proxy")
            report["plain_proxy"] = _comparison(times, mismatches)
        if config.calibrate:
            report["calibration"] = {}
            times, _, mismatches = _pairs(direct, WebsocketClientPolicy(upstream.host, upstream.port), obs, config,
                                          "direct again")
            report["calibration"]["direct_again"] = _comparison(times, mismatches)
            with start_byte_relay(upstream.host, upstream.port) as relay:
                times, _, mismatches = _pairs(direct, WebsocketClientPolicy(relay.host, relay.port), obs, config,
                                              "byte relay")
            report["calibration"]["byte_relay"] = _comparison(times, mismatches)
    _print(report)
    if config.json_out is not None:
        config.json_out.parent.mkdir(parents=True, exist_ok=True)
        config.json_out.write_text(json.dumps(report, indent=2) + "\n")
    return report


def _row(name: str, row: dict[str, float]) -> None:
    print(f"{name:<34}" + "".join(f"{row[k]:>10.3f}" for k in ("p50", "p90", "p99", "mean")))


def _print(report: dict) -> None:
    print(f"\nobservation {report['payload']} ({report['request_bytes'] / 1e3:.0f} kB a request), "
          f"{report['requests']} request pairs, direct and proxied alternating")
    print(f"{'round trip [ms]':<34}" + "".join(f"{k:>10}" for k in ("p50", "p90", "p99", "mean")))
    for name, key in (("direct", "direct_ms"), ("through the proxy", "proxied_ms"),
                      ("added (paired)", "added_ms"), ("gap of percentiles", "percentile_gap_ms"),
                      ("in the proxy, before sending", "proxy_prepare_ms")):
        _row(name, report[key])
    print("added (paired): percentiles of (proxied - direct) over neighbouring request pairs; "
          "gap of percentiles: proxied percentile minus direct percentile")
    print(f"actions differing between direct and proxied: {report['action_mismatches']}")
    if report["proxy_args"]:
        print(f"the proxy ran with {' '.join(report['proxy_args'])}; its replies' modes: {report['modes']}, "
              f"{report['derived']} of them guided from a derived side channel")
        _row("a plain proxy: added (paired)", report["plain_proxy"]["added_ms"])
        _row("a plain proxy: gap of percentiles", report["plain_proxy"]["percentile_gap_ms"])
    if "calibration" in report:
        print(f"\ncalibration: passes of {report['requests']} pairs of their own, each against direct")
        for name, key in (("direct again", "direct_again"), ("byte relay", "byte_relay")):
            figures = report["calibration"][key]
            _row(f"{name}: added (paired)", figures["added_ms"])
            _row(f"{name}: gap of percentiles", figures["percentile_gap_ms"])
        print("direct again: a second direct connection (the figures of no proxy at all: the noise); byte relay: "
              "proxy.byte_relay, which forwards bytes unread (the floor of an extra hop)")
