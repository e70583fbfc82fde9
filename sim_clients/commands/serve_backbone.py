"""``reguide-sim serve-backbone``: serve a backbone with openpi's WebsocketPolicyServer."""

from __future__ import annotations

import sys
from pathlib import Path

from . import BACKBONES, need_checkpoint


def add(sub) -> None:
    v = sub.add_parser("serve-backbone", help="serve a backbone with openpi's WebsocketPolicyServer")
    v.add_argument("--backbone", choices=BACKBONES, default="vinn")
    v.add_argument("--checkpoint", type=Path, default=None, help="the trained backbone (not for habitual)")
    v.add_argument("--chunk", type=int, default=10)
    v.add_argument("--k", type=int, default=4, help="vinn: neighbours averaged")
    v.add_argument("--device", default="cpu", help="visuomotor: torch device (cpu, cuda)")
    v.add_argument("--threads", type=int, default=1, help="visuomotor: torch threads on the CPU")
    v.add_argument("--host", default="127.0.0.1")
    v.add_argument("--port", type=int, default=8000)


def run(args) -> None:
    from openpi_server import WebsocketPolicyServer

    need_checkpoint(args)
    if args.backbone == "habitual":
        from ..backbones.habitual import HabitualPolicy

        policy = HabitualPolicy(args.chunk)
    elif args.backbone == "bc":
        from ..backbones.bc import BcModel, BcPolicy

        policy = BcPolicy(BcModel.load(args.checkpoint), args.chunk)
    elif args.backbone == "visuomotor":
        import torch

        from ..backbones.visuomotor.model import load
        from ..backbones.visuomotor.policy import VisuomotorPolicy

        torch.set_num_threads(args.threads)
        policy = VisuomotorPolicy(load(args.checkpoint, args.device), args.chunk, args.device)
    else:
        from ..backbones.vinn import VinnIndex, VinnPolicy

        policy = VinnPolicy(VinnIndex.load(args.checkpoint), args.chunk, args.k)
    print(f"serving {args.backbone} (chunk {args.chunk}) on {args.host}:{args.port}", file=sys.stderr, flush=True)
    WebsocketPolicyServer(policy, host=args.host, port=args.port).serve_forever()
