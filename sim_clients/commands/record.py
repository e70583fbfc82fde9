"""``reguide-sim record``: record scripted demonstrations of training tasks."""

from __future__ import annotations

from pathlib import Path

from ..errors import UsageError
from . import tasks_of


def add(sub) -> None:
    r = sub.add_parser("record", help="record scripted demonstrations of training tasks")
    r.add_argument("--tasks", default="train", help="'train' or a comma list of task names")
    r.add_argument("--demos", type=int, default=50, help="demonstrations per task")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--images", action="store_true", help="store both camera images (large)")
    r.add_argument("--keep-failures", action="store_true", help="also store demonstrations that failed")


def run(args) -> None:
    from ..progress import bar
    from ..record import demonstrations, write

    tasks = tasks_of(args.tasks)
    if args.demos < 1:
        raise UsageError("--demos must be at least 1")
    counts = {"kept": 0, "failed": 0}
    with bar(len(tasks) * args.demos, "recording") as shown:

        def seen(demo, failed):
            counts["failed" if failed else "kept"] += 1
            if not failed:
                shown.update()

        demos = list(demonstrations(tasks, args.demos, args.images, args.keep_failures, seen))
    write(args.out, demos)
    print(
        f"wrote {len(demos)} demonstrations of {len(tasks)} tasks to {args.out} "
        f"({counts['failed']} failed and were dropped)"
    )
