"""The commands of ``reguide-robot``, one module each: `add(sub)` declares its flags on the
subparsers, `run(args)` runs it and returns the exit status. `robot_client.cli` builds the parser
from `MODULES` in order; the helpers below are what several commands share."""

from __future__ import annotations

import argparse

from ..errors import UsageError

MODULES = (
    "check",
    "home",
    "run",
    "record",
    "recover",
    "model",
    "train_backbone",
    "serve_backbone",
    "bench",
    "serve_scripted",
)
"""The commands' modules, in the order ``reguide-robot --help`` lists them."""

ROBOTS = ("xarm6", "twin")


def robot_args(p: argparse.ArgumentParser, cameras: bool = True) -> None:
    p.add_argument("--robot", choices=ROBOTS, required=True, help="the real arm (xarm6) or the MuJoCo twin")
    p.add_argument("--ip", default=None, help="xarm6: the controller's address")
    if cameras:
        p.add_argument("--base-camera", default=None, metavar="SERIAL", help="xarm6: the base D435i's serial number")
        p.add_argument("--wrist-camera", default=None, metavar="SERIAL", help="xarm6: the wrist D435i's serial number")


def arm_of(args, objects=()):
    from ..arm import Arm, open_arm

    return Arm(open_arm(args.robot, args.ip, objects))


def cameras_of(args, arm) -> dict:
    from ..camera import RealSenseCamera, TwinCamera

    if args.robot == "twin":
        return {"base": TwinCamera(arm.sdk, "base"), "wrist": TwinCamera(arm.sdk, "wrist")}
    if not args.base_camera or not args.wrist_camera:
        raise UsageError("--robot xarm6 needs --base-camera SERIAL and --wrist-camera SERIAL (rs-enumerate-devices "
                         "lists them)")
    return {"base": RealSenseCamera(serial=args.base_camera), "wrist": RealSenseCamera(serial=args.wrist_camera)}


def task_names(spec: str) -> list[str]:
    from .. import tasks

    chosen = list(tasks.TRAIN) if spec == "all" else spec.split(",")
    unknown = [t for t in chosen if t not in tasks.TRAIN]
    if unknown:
        raise UsageError(f"--tasks: unknown {', '.join(unknown)}; the tasks are {', '.join(tasks.TRAIN)}")
    return chosen
