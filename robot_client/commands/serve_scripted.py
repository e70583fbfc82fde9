"""``reguide-robot serve-scripted``: serve the scripted reach with openpi's WebsocketPolicyServer."""

from __future__ import annotations

import sys


def add(sub) -> None:
    s = sub.add_parser("serve-scripted", help="serve the scripted reach with openpi's WebsocketPolicyServer")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--chunk", type=int, default=10)


def run(args) -> int:
    from openpi_server import WebsocketPolicyServer

    from ..scripted import ReachPolicy

    print(f"serving the scripted reach on {args.host}:{args.port}", file=sys.stderr, flush=True)
    WebsocketPolicyServer(ReachPolicy(chunk=args.chunk), host=args.host, port=args.port).serve_forever()
    return 0
