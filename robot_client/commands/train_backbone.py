"""``reguide-robot train-backbone``: the visuomotor backbone on the twin's demonstrations (joint actions)."""

from __future__ import annotations

import sys
from pathlib import Path

from . import task_names


def add(sub) -> None:
    t = sub.add_parser("train-backbone", help="the visuomotor backbone on the twin's demonstrations (joint actions)")
    t.add_argument("--demos", type=int, default=50, help="demonstrations per training task (the seeds of record)")
    t.add_argument("--tasks", default="all")
    t.add_argument("--epochs", type=int, default=20)
    t.add_argument("--image-size", type=int, default=96)
    t.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    t.add_argument("--workers", type=int, default=2, help="processes rendering the training set")
    t.add_argument("--resume", action="store_true")
    t.add_argument("--out", type=Path, required=True, help="checkpoint folder")


def run(args) -> int:
    from ..backbone import train

    history = train(args.out, task_names(args.tasks), args.demos, args.epochs, args.image_size,
                    device=args.device, workers=args.workers, resume=args.resume)
    last = history[-1] if history else {}
    print(f"twin backbone -> {args.out} (validation L1 {last.get('val_loss')}; loss curve "
          f"{args.out / 'loss.png'})", file=sys.stderr)
    return 0
