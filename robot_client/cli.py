"""reguide-robot: the xArm6 client (or its MuJoCo twin) against an openpi server or the proxy.

    reguide-robot check --robot xarm6 --ip 192.168.1.222 --base-camera SERIAL --wrist-camera SERIAL
    reguide-robot check --robot twin [--move]
    reguide-robot home  --robot twin
    reguide-robot run   --robot twin --server ws://127.0.0.1:8100 --prompt "pick up the red cube" --ticks 200
    reguide-robot recover --robot xarm6 --ip IP          (after a controller error: the operator's step)
    reguide-robot model -o xarm6.xml                     (the arm for reguide-proxy --profile joint --robot-model)
    reguide-robot serve-scripted --port 8000             (a scripted reach, to check the chain)
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

ROBOTS = ("xarm6", "twin")


def _robot_args(p: argparse.ArgumentParser, cameras: bool = True) -> None:
    p.add_argument("--robot", choices=ROBOTS, required=True, help="the real arm (xarm6) or the MuJoCo twin")
    p.add_argument("--ip", default=None, help="xarm6: the controller's address")
    if cameras:
        p.add_argument("--base-camera", default=None, metavar="SERIAL", help="xarm6: the base D435i's serial number")
        p.add_argument("--wrist-camera", default=None, metavar="SERIAL", help="xarm6: the wrist D435i's serial number")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="reguide-robot", description="ReGuide's xArm6 client and its MuJoCo twin")
    p.add_argument("--log-level", default="INFO")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", help="connect, read the state, exercise the cameras (no motion unless --move)")
    _robot_args(c)
    c.add_argument("--frames", type=int, default=30, help="frames read from each camera")
    c.add_argument("--move", action="store_true", help="also turn joint 6 by 0.1 rad and back")
    h = sub.add_parser("home", help="go to the home pose through the safety layer")
    _robot_args(h, cameras=False)
    r = sub.add_parser("run", help="an episode: 10 Hz joint targets from the server's chunks")
    _robot_args(r)
    r.add_argument("--server", required=True, help="ws://HOST:PORT of the proxy (or a policy server)")
    r.add_argument("--prompt", required=True)
    r.add_argument("--episode", default=None, help="episode id sent as reguide/episode (default: a timestamp)")
    r.add_argument("--ticks", type=int, default=300, help="longest episode [ticks of 0.1 s]")
    r.add_argument("--replan-steps", type=int, default=5, help="rows executed per chunk")
    r.add_argument("--api-key", default=None)
    r.add_argument("--log", type=Path, default=None, help="write the episode's timing and replies here (JSON)")
    v = sub.add_parser("recover", help="clear a controller error and make the arm ready (an operator's decision)")
    _robot_args(v, cameras=False)
    m = sub.add_parser("model", help="write the arm's MJCF for reguide-proxy --profile joint --robot-model")
    m.add_argument("-o", "--out", type=Path, required=True)
    s = sub.add_parser("serve-scripted", help="serve the scripted reach with openpi's WebsocketPolicyServer")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--chunk", type=int, default=10)
    return p


def _arm(args):
    from .arm import Arm, open_arm

    return Arm(open_arm(args.robot, args.ip))


def _cameras(args, arm) -> dict:
    from .camera import RealSenseCamera, TwinCamera

    if args.robot == "twin":
        return {"base": TwinCamera(arm.sdk, "base"), "wrist": TwinCamera(arm.sdk, "wrist")}
    if not args.base_camera or not args.wrist_camera:
        raise ValueError("--robot xarm6 needs --base-camera SERIAL and --wrist-camera SERIAL (rs-enumerate-devices "
                         "lists them)")
    return {"base": RealSenseCamera(serial=args.base_camera), "wrist": RealSenseCamera(serial=args.wrist_camera)}


def _check(args) -> dict:
    arm = _arm(args)
    report = {"robot": args.robot, "status": arm.status().describe(), "joints_rad": arm.joints().round(4).tolist(),
              "gripper_m": round(arm.gripper_opening(), 4), "joint_limits_rad": [list(r) for r in arm.safety.limits],
              "cameras": {}}
    for name, cam in _cameras(args, arm).items():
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


def _run(args) -> dict:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from .loop import ControlLoop, LoopStopped, Observer

    host, _, port = args.server.removeprefix("ws://").partition(":")
    client = WebsocketClientPolicy(host, int(port or 8000), api_key=args.api_key)
    arm = _arm(args)
    cameras = _cameras(args, arm)
    episode = args.episode or f"robot-{int(time.time())}"
    observe = Observer(arm, cameras, args.prompt, episode, client.get_server_metadata())
    arm.start()
    loop = ControlLoop(arm, client, observe, args.replan_steps)
    stopped = None
    try:
        loop.run(args.ticks)
    except LoopStopped as exc:
        stopped = str(exc)
        logging.getLogger("reguide.robot").error("%s", exc)
    finally:
        arm.stop()
    out = {"episode": episode, "stopped": stopped, "timing": loop.log.summary(),
           "safety": dict(arm.safety.counts), "replies": loop.replies}
    if args.log:
        args.log.parent.mkdir(parents=True, exist_ok=True)
        args.log.write_text(json.dumps(out, indent=1, default=str))
    return {k: v for k, v in out.items() if k != "replies"}


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from .arm import ArmError
    from .camera import CameraStalled

    try:
        if args.command == "check":
            print(json.dumps(_check(args), indent=1))
        elif args.command == "home":
            from . import xarm6

            arm = _arm(args)
            arm.start()
            ok = arm.move_to(np.asarray(xarm6.HOME))
            arm.stop()
            print("home" if ok else "did not reach home within the time", file=sys.stderr)
            return 0 if ok else 1
        elif args.command == "run":
            result = _run(args)
            print(json.dumps(result, indent=1))
            return 0 if result["stopped"] is None else 1
        elif args.command == "recover":
            before = _arm(args).recover()
            print(f"cleared: {before.describe()}; the arm is ready", file=sys.stderr)
        elif args.command == "model":
            from .twin import arm_spec

            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(arm_spec(fingers=False).to_xml())
            print(f"{args.out}: for reguide-proxy serve --profile joint --robot-model {args.out} --robot-site tcp",
                  file=sys.stderr)
        elif args.command == "serve-scripted":
            from openpi_server import WebsocketPolicyServer

            from .scripted import ReachPolicy

            print(f"serving the scripted reach on {args.host}:{args.port}", file=sys.stderr, flush=True)
            WebsocketPolicyServer(ReachPolicy(chunk=args.chunk), host=args.host, port=args.port).serve_forever()
    except (ArmError, CameraStalled, ValueError, FileNotFoundError) as exc:
        print(f"reguide-robot {args.command}: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
