"""``reguide-robot check``: connect, read the state, exercise the cameras (no motion unless --move)."""

from __future__ import annotations

import json
import time

import numpy as np

from . import arm_of, cameras_of, robot_args


def add(sub) -> None:
    c = sub.add_parser("check", help="connect, read the state, exercise the cameras (no motion unless --move)")
    robot_args(c)
    c.add_argument("--frames", type=int, default=30, help="frames read from each camera")
    c.add_argument("--move", action="store_true", help="also turn joint 6 by 0.1 rad and back")


def report(args) -> dict:
    arm = arm_of(args)
    report = {"robot": args.robot, "status": arm.status().describe(), "joints_rad": arm.joints().round(4).tolist(),
              "gripper_m": round(arm.gripper_opening(), 4), "joint_limits_rad": [list(r) for r in arm.safety.limits],
              "cameras": {}}
    for name, cam in cameras_of(args, arm).items():
        start = time.monotonic()
        frames = [cam.read() for _ in range(args.frames)]
        seconds = time.monotonic() - start
        f = frames[-1]
        valid = f.depth[f.depth > 0]
        report["cameras"][name] = {"frames": len(frames), "fps": round(len(frames) / seconds, 1),
                                   "intrinsics": [f.intrinsics.fx, f.intrinsics.fy, f.intrinsics.cx, f.intrinsics.cy],
                                   "shape": list(f.rgb.shape),
                                   "depth_valid_share": round(float((f.depth > 0).mean()), 3),
                                   "depth_median_m": round(float(np.median(valid)), 3) if valid.size else None}
        cam.close()
    if args.move:
        arm.start()
        q0 = arm.joints()
        report["moved"] = arm.move_to(q0 + [0, 0, 0, 0, 0, 0.1], 3.0) and arm.move_to(q0, 3.0)
        arm.stop()
    return report


def run(args) -> int:
    print(json.dumps(report(args), indent=1))
    return 0
