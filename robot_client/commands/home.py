"""``reguide-robot home``: go to the home pose through the safety layer."""

from __future__ import annotations

import sys

import numpy as np

from . import arm_of, robot_args


def add(sub) -> None:
    h = sub.add_parser("home", help="go to the home pose through the safety layer")
    robot_args(h, cameras=False)


def run(args) -> int:
    from .. import xarm6

    arm = arm_of(args)
    arm.start()
    ok = arm.move_to(np.asarray(xarm6.HOME))
    arm.stop()
    print("home" if ok else "did not reach home within the time", file=sys.stderr)
    return 0 if ok else 1
