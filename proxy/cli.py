"""``reguide-proxy``: serve the proxy, or benchmark its latency.

    reguide-proxy serve --upstream ws://HOST:PORT [--upstream ...] [--host H] [--port P]
    reguide-proxy bench --payload libero|aloha|droid --requests N [--no-calibration] [--json OUT]
"""

from __future__ import annotations

import argparse
import asyncio
import ctypes
import ctypes.util
import signal
import sys
from pathlib import Path

from stats.errors import StatsError

from .config import DEFAULT_MAX_MESSAGE_BYTES, ProxyConfig
from .errors import ConfigError
from .logs import configure
from .recording import RecordingError, file_size_cap


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="reguide-proxy", description="ReGuide's openpi-compatible websocket proxy")
    sub = parser.add_subparsers(dest="command", required=True)

    s = sub.add_parser("serve", help="relay openpi clients to policy servers")
    s.add_argument("--upstream", action="append", default=[], metavar="URL",
                   help="policy server ws://HOST:PORT; repeat for more connections (one request in flight each)")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8001)
    s.add_argument("--max-message-bytes", type=int, default=DEFAULT_MAX_MESSAGE_BYTES)
    s.add_argument("--upstream-timeout", type=float, default=30.0, metavar="S",
                   help="longest wait for an upstream, reconnects included (0: forever)")
    s.add_argument("--api-key", default=None, help="require 'Authorization: Api-Key <key>' from clients")
    s.add_argument("--upstream-api-key", default=None, help="send this key to the upstreams")
    s.add_argument("--stats", default=None, help="statistics file from reguide-stats mine: turns guidance on")
    s.add_argument("--tolerance-floor", type=float, default=None, metavar="M",
                   help="raise every horizontal tolerance of the statistics below M [m] to it: the grounding's "
                        "measured horizontal error (p90), e.g. 0.026 for a detector with depth on a robot")
    s.add_argument("--profile", default="delta-eef", choices=("delta-eef", "abs-eef", "joint"),
                   help="action layout of the backbone (P1): LIBERO deltas, absolute TCP poses, or joint targets")
    s.add_argument("--robot-model", default=None, metavar="MJCF",
                   help="the arm's MJCF, for --profile joint (forward and inverse kinematics)")
    s.add_argument("--robot-site", default="tcp", help="the tool site of --robot-model (default: tcp)")
    s.add_argument("--robot-joints", default=None, metavar="J1,J2,..",
                   help="the arm's joints in action order (default: every hinge and slide joint of the model)")
    s.add_argument("--replan-steps", type=int, default=5, help="actions the client executes per chunk")
    s.add_argument("--trace-dir", default=None, help="write one JSON-lines trace per session here")
    s.add_argument("--ablation", default=None, help="comma list of ablations A1..A6 (see proxy/guidance/ablations.py)")
    s.add_argument("--acceptance", default="range_and_scatter", choices=("range_and_scatter", "scatter"),
                   help="acceptance region of a placement (V1 variant)")
    s.add_argument(
        "--replace",
        default="none",
        choices=("none", "default", "hold"),
        help="hand-back replacement study: scripted actions instead of the policy's after the first hand-back",
    )
    s.add_argument("--max-sessions", type=int, default=None, metavar="N",
                   help="most client sessions open at once; beyond it HTTP 503 with the reason")
    s.add_argument("--relay-tracebacks", action="store_true",
                   help="send an upstream's traceback on to the client (default: a one-line reason; the traceback "
                        "goes to the log)")
    s.add_argument("--tls-cert", default=None, metavar="PEM", help="serve wss:// with this certificate (chain)")
    s.add_argument("--tls-key", default=None, metavar="PEM", help="the private key of --tls-cert")
    s.add_argument("--upstream-ca", default=None, metavar="PEM",
                   help="CA certificates that wss:// upstreams are checked against (default: the system's)")
    s.add_argument("--record", default=None, metavar="DIR",
                   help="record every session (observations, replies, timings, decisions) in DIR")
    s.add_argument("--record-max-bytes", default="1G", metavar="SIZE",
                   help="cap on the --record folder (e.g. 500M, 2G); the oldest recordings are dropped")
    s.add_argument("--shadow", default=None, metavar="URL",
                   help="mirror each observation to this policy server too and record its chunk beside the "
                        "primary's (needs --record; never delays a reply)")
    s.add_argument("--client", default=None, metavar="FILE|PRESET",
                   help="client profile (libero-openpi, reguide-sim, or a file): derive the side channel of a client "
                        "that sends only openpi's keys (needs --stats; docs/client-profiles.md)")
    s.add_argument("--detector", default=None, metavar="fitted:DIR",
                   help="the fitted segmenter the derivation registers scenes with (default: the profile's own)")
    s.add_argument("--aliases", default=None, metavar="FILE",
                   help="extra phrases for the instruction parser: {\"objects\": {PHRASE: TYPE}, "
                        "\"destinations\": {PHRASE: CLASS}}")
    s.add_argument("--grounding-workers", type=int, default=1, metavar="N",
                   help="worker processes that register scenes for --client (default 1)")
    s.add_argument("--log-level", default="INFO")

    b = sub.add_parser("bench", help="added latency over a direct connection, real openpi client and server")
    b.add_argument("--payload", choices=("libero", "aloha", "droid"), default="libero")
    b.add_argument("--requests", type=int, default=1000)
    b.add_argument("--warmup", type=int, default=50)
    b.add_argument(
        "--no-calibration",
        dest="calibrate",
        action="store_false",
        help="skip the two calibration passes (direct against direct, and against a byte relay)",
    )
    b.add_argument("--json", type=Path, default=None, metavar="OUT")

    r = sub.add_parser("replay", help="send recorded sessions to an upstream; report where the actions differ")
    r.add_argument("recording", type=Path, help="a --record folder or one of its .rgrec files")
    r.add_argument("--upstream", required=True, metavar="URL", help="policy server ws://HOST:PORT")
    r.add_argument("--atol", type=float, default=1e-6, help="largest action difference counted as the same")
    r.add_argument("--api-key", default=None, help="sent to the upstream as 'Authorization: Api-Key <key>'")
    r.add_argument("--json", type=Path, default=None, metavar="OUT", help="also write the report as JSON")
    return parser


def _replay(args) -> int:
    """Print per recording how many steps were sent and which differ; 0 when none differs."""
    import json

    from .recording import replay

    report = replay(args.recording, args.upstream, args.atol, args.api_key)
    for s in report.sessions:
        print(f"{s['file']}: {s['sent']} steps sent, {len(s['differing'])} differ")
        for d in s["differing"][:20]:
            print(f"  step {d['step']}: {d['why']}")
    if args.json:
        args.json.write_text(json.dumps(report.sessions, indent=2))
    print("identical" if report.identical else "actions differ")
    return 0 if report.identical else 1


def _keep_freed_memory() -> None:
    """Ask glibc to keep large freed blocks in the heap instead of returning them to the OS.

    Every request allocates a few buffers of a few hundred kB; by default glibc maps each one
    fresh and unmaps it when freed, so each request pays page faults on all of its bytes. With
    the thresholds raised, the same pages are reused: it saves about a tenth of a millisecond
    per LIBERO request on a 2-core machine. Other C libraries: nothing to do.
    """
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    m_trim_threshold, m_mmap_threshold = -1, -3
    mallopt(m_mmap_threshold, 32 * 2**20)  # glibc's largest allowed value on 64-bit
    mallopt(m_trim_threshold, 256 * 2**20)


async def _serve(config: ProxyConfig) -> None:
    from .server import ProxyServer

    server = ProxyServer(config)
    await server.start()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    await server.close()


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "serve":
            configure(args.log_level)
            config = ProxyConfig(
                upstreams=tuple(args.upstream),
                host=args.host,
                port=args.port,
                max_message_bytes=args.max_message_bytes,
                upstream_timeout=args.upstream_timeout,
                api_key=args.api_key,
                upstream_api_key=args.upstream_api_key,
                stats=args.stats,
                tolerance_floor=args.tolerance_floor,
                profile=args.profile,
                robot_model=args.robot_model,
                robot_site=args.robot_site,
                robot_joints=tuple(args.robot_joints.split(",")) if args.robot_joints else None,
                replan_steps=args.replan_steps,
                trace_dir=args.trace_dir,
                ablation=args.ablation,
                acceptance=args.acceptance,
                replace=args.replace,
                max_sessions=args.max_sessions,
                relay_tracebacks=args.relay_tracebacks,
                tls_cert=args.tls_cert,
                tls_key=args.tls_key,
                upstream_ca=args.upstream_ca,
                record_dir=args.record,
                record_max_bytes=file_size_cap(args.record_max_bytes),
                shadow=args.shadow,
                client=args.client,
                detector=args.detector,
                aliases=args.aliases,
                grounding_workers=args.grounding_workers,
            )
            _keep_freed_memory()
            asyncio.run(_serve(config))
        elif args.command == "replay":
            return _replay(args)
        elif args.command == "bench":
            from .bench import BenchConfig, run

            run(
                BenchConfig(
                    payload=args.payload,
                    requests=args.requests,
                    warmup=args.warmup,
                    calibrate=args.calibrate,
                    json_out=args.json,
                )
            )
    except (ConfigError, ValueError, StatsError, RecordingError) as exc:
        print(f"reguide-proxy: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"reguide-proxy: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
