"""``reguide-proxy``: serve the proxy, or benchmark its latency.

    reguide-proxy serve --upstream ws://HOST:PORT [--upstream ...] [--host H] [--port P]
    reguide-proxy bench --payload libero|aloha|droid --requests N [--no-calibration] [--json OUT]
                        [--observation FILE.msgpack] [--proxy-args 'OPTIONS']
    reguide-proxy fit-detector FRAMES.npz... --out DIR   (the --client segmenter, from reguide-libero frames)
"""

from __future__ import annotations

import argparse
import asyncio
import ctypes
import ctypes.util
import shlex
import signal
import sys
from pathlib import Path

from perception.errors import GroundingError
from stats.errors import StatsError

from .config import ProxyConfig
from .errors import ConfigError, ProxyError
from .logs import configure
from .options import add_arguments, from_args
from .recording import RecordingError


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="reguide-proxy", description="ReGuide's openpi-compatible websocket proxy")
    sub = parser.add_subparsers(dest="command", required=True)

    s = sub.add_parser("serve", help="relay openpi clients to policy servers (options: docs/proxy-options.md)")
    add_arguments(s, ProxyConfig)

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
    b.add_argument("--observation", type=Path, default=None, metavar="FILE.msgpack",
                   help="send this observation instead of the payload's (reguide-sim observation writes one)")
    b.add_argument("--proxy-args", default="", metavar="'OPTIONS'",
                   help="serve options of the proxy measured, as one string (--proxy-args='--stats S --client "
                        "reguide-sim'); a plain proxy is measured beside it in the same run")

    f = sub.add_parser("fit-detector", help="fit the --client derivation's segmenter on a frames file "
                       "(reguide-libero frames; reguide-sim fit-detector renders its own)")
    f.add_argument("frames", type=Path, nargs="+", help="the labelled demonstration frames (.npz files)")
    f.add_argument("--out", type=Path, required=True, help="the segmenter's folder (--detector fitted:DIR)")
    f.add_argument("--epochs", type=int, default=20)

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
            config = from_args(ProxyConfig, args)
            configure(config.log_level)
            _keep_freed_memory()
            asyncio.run(_serve(config))
        elif args.command == "replay":
            return _replay(args)
        elif args.command == "fit-detector":
            import json

            from .derive.fitting import fit, read_all

            if args.epochs < 1:
                raise ConfigError("--epochs must be at least 1")
            frames, labels, spread = read_all(args.frames)
            summary = fit(frames, labels, args.out, args.epochs, log=lambda line: print(line, flush=True))
            print(json.dumps(summary | {"solids_differ_m": spread}, indent=1))
        elif args.command == "bench":
            from .bench import BenchConfig, run

            run(
                BenchConfig(
                    payload=args.payload,
                    requests=args.requests,
                    warmup=args.warmup,
                    calibrate=args.calibrate,
                    json_out=args.json,
                    observation=args.observation,
                    proxy_args=tuple(shlex.split(args.proxy_args)),
                )
            )
    except (ConfigError, StatsError, RecordingError, GroundingError) as exc:
        # what it was started with cannot be used (the options, the statistics, a profile, a detector): usage
        print(f"reguide-proxy: error: {exc}", file=sys.stderr)
        return 2
    except (ProxyError, OSError) as exc:
        print(f"reguide-proxy: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
