"""``reguide-robot record``: demonstrations of the training tasks in the CSV table reguide-stats mines."""

from __future__ import annotations

import sys
from pathlib import Path

from ..errors import UsageError
from . import robot_args, task_names


def add(sub) -> None:
    d = sub.add_parser("record", help="demonstrations of the training tasks in the CSV table reguide-stats mines")
    robot_args(d, cameras=False)
    d.add_argument("--demos", type=int, default=50, help="successful demonstrations per task")
    d.add_argument("--tasks", default="all", help="comma list of training tasks (default: all five)")
    d.add_argument("--out", type=Path, required=True, help="the table (.csv; its sidecar .meta.json beside it)")


def run(args) -> int:
    if args.robot != "twin":
        raise UsageError("record drives the twin's scripted demonstrator; on the real arm record by "
                         "teleoperation and export the same table (docs/robot.md)")
    from .. import tasks
    from ..demonstrator import record

    chosen = task_names(args.tasks)
    from sim_clients.progress import bar

    with bar(len(chosen) * args.demos, "twin demonstrations") as shown:
        failed = []
        kept = record(args.out, [tasks.TRAIN[t] for t in chosen], args.demos,
                      on_demo=lambda d: shown.update() if d.success else failed.append(d.seed))
    print(f"{len(kept)} demonstrations ({len(failed)} failed and dropped) -> {args.out}; mine them with "
          f"reguide-stats mine {args.out} --actions pose -o STATS", file=sys.stderr)
    return 0
