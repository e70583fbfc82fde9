"""``reguide-sim fit-detector``: fit the proxy's segmenter on the demonstrations (for --client)."""

from __future__ import annotations

from pathlib import Path

from ..errors import UsageError


def add(sub) -> None:
    fd = sub.add_parser("fit-detector", help="fit the proxy's segmenter on the demonstrations (for --client)")
    fd.add_argument("demos", type=Path, help="the demonstrations the statistics are mined from (reguide-sim record)")
    fd.add_argument("--out", type=Path, required=True, help="the segmenter's folder")
    fd.add_argument("--client", default="reguide-sim", help="the client profile whose base camera sees the frames")
    fd.add_argument("--per-task", type=int, default=25, help="demonstrations of each task to fit on")
    fd.add_argument("--frames", type=int, default=4, help="frames of each demonstration, the first included")
    fd.add_argument("--epochs", type=int, default=20)


def run(args) -> None:
    import json

    from proxy.derive.profile import load_profile

    from ..appearance import fit_detector

    if args.per_task < 1 or args.frames < 1 or args.epochs < 1:
        raise UsageError("--per-task, --frames and --epochs must be at least 1")
    summary = fit_detector(args.demos, args.out, load_profile(args.client), args.per_task, args.frames, args.epochs)
    print(json.dumps(summary, indent=1))
