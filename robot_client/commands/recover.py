"""``reguide-robot recover``: clear a controller error and make the arm ready (an operator's decision)."""

from __future__ import annotations

import sys

from . import arm_of, robot_args


def add(sub) -> None:
    v = sub.add_parser("recover", help="clear a controller error and make the arm ready (an operator's decision)")
    robot_args(v, cameras=False)


def run(args) -> int:
    before = arm_of(args).recover()
    print(f"cleared: {before.describe()}; the arm is ready", file=sys.stderr)
    return 0
