"""``reguide-robot serve-backbone``: serve the twin's trained backbone with openpi's WebsocketPolicyServer."""

from __future__ import annotations

import sys
from pathlib import Path


def add(sub) -> None:
    b = sub.add_parser("serve-backbone", help="serve the twin's trained backbone with openpi's WebsocketPolicyServer")
    b.add_argument("--checkpoint", type=Path, required=True)
    b.add_argument("--chunk", type=int, default=10)
    b.add_argument("--threads", type=int, default=1)
    b.add_argument("--host", default="127.0.0.1")
    b.add_argument("--port", type=int, default=8000)


def run(args) -> int:
    import torch
    from openpi_server import WebsocketPolicyServer

    from sim_clients.backbones.visuomotor.model import load
    from sim_clients.backbones.visuomotor.policy import VisuomotorPolicy

    torch.set_num_threads(args.threads)
    policy = VisuomotorPolicy(load(args.checkpoint), args.chunk)
    print(f"serving the twin backbone (chunk {args.chunk}) on {args.host}:{args.port}", file=sys.stderr,
          flush=True)
    WebsocketPolicyServer(policy, host=args.host, port=args.port,
                          metadata={"image_size": policy.net.config.image_size}).serve_forever()
    return 0
