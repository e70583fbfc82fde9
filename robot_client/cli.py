"""reguide-robot: the xArm6 client (or its MuJoCo twin) against an openpi server or the proxy.

    reguide-robot check --robot xarm6 --ip 192.168.1.222 --base-camera SERIAL --wrist-camera SERIAL
    reguide-robot check --robot twin [--move]
    reguide-robot home  --robot twin
    reguide-robot run   --robot twin --server ws://127.0.0.1:8100 --cell R1 --layout 0
    reguide-robot run   --robot xarm6 --ip IP --base-camera S1 --wrist-camera S2 --server ws://GPU:8100 --prompt "..."
    reguide-robot record --robot twin --demos 50 --out twin/demos.csv   (then reguide-stats mine ... --actions pose)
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

from .errors import RobotError, UsageError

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
    r.add_argument("--prompt", default=None, help="the instruction (default: the --cell's)")
    r.add_argument("--cell", default=None, help="twin: a cell of the robot protocol (T1..T5, R1..R8, U1, U2)")
    r.add_argument("--layout", type=int, default=0, help="twin: which of the cell's 10 layouts")
    r.add_argument("--grounding", default=None, metavar="oracle|perception[:SPEC]|none",
                   help="where reguide/entities and reguide/task come from: the twin's state (oracle, the twin's "
                        "default), perception with detector SPEC (geometric, grounding-dino:DIR, owlv2:DIR; the "
                        "real arm's default), or nothing (bare runs)")
    r.add_argument("--scene", type=Path, default=None, help="xarm6 with perception: the scene file (docs/robot.md)")
    r.add_argument("--calibration", type=Path, default=None,
                   help="xarm6 with perception: base camera pose and hand-eye transform (docs/robot.md)")
    r.add_argument("--episode", default=None, help="episode id sent as reguide/episode (default: a timestamp)")
    r.add_argument("--ticks", type=int, default=300, help="longest episode [ticks of 0.1 s]")
    r.add_argument("--replan-steps", type=int, default=5, help="rows executed per chunk")
    r.add_argument("--api-key", default=None)
    r.add_argument("--log", type=Path, default=None, help="write the episode's timing and replies here (JSON)")
    d = sub.add_parser("record", help="demonstrations of the training tasks in the CSV table reguide-stats mines")
    _robot_args(d, cameras=False)
    d.add_argument("--demos", type=int, default=50, help="successful demonstrations per task")
    d.add_argument("--tasks", default="all", help="comma list of training tasks (default: all five)")
    d.add_argument("--out", type=Path, required=True, help="the table (.csv; its sidecar .meta.json beside it)")
    v = sub.add_parser("recover", help="clear a controller error and make the arm ready (an operator's decision)")
    _robot_args(v, cameras=False)
    m = sub.add_parser("model", help="write the arm's MJCF for reguide-proxy --profile joint --robot-model")
    m.add_argument("-o", "--out", type=Path, required=True)
    t = sub.add_parser("train-backbone", help="the visuomotor backbone on the twin's demonstrations (joint actions)")
    t.add_argument("--demos", type=int, default=50, help="demonstrations per training task (the seeds of record)")
    t.add_argument("--tasks", default="all")
    t.add_argument("--epochs", type=int, default=20)
    t.add_argument("--image-size", type=int, default=96)
    t.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    t.add_argument("--workers", type=int, default=2, help="processes rendering the training set")
    t.add_argument("--resume", action="store_true")
    t.add_argument("--out", type=Path, required=True, help="checkpoint folder")
    b = sub.add_parser("serve-backbone", help="serve the twin's trained backbone with openpi's WebsocketPolicyServer")
    b.add_argument("--checkpoint", type=Path, required=True)
    b.add_argument("--chunk", type=int, default=10)
    b.add_argument("--threads", type=int, default=1)
    b.add_argument("--host", default="127.0.0.1")
    b.add_argument("--port", type=int, default=8000)
    n = sub.add_parser("bench", help="the robot protocol on the twin: cells x layouts, bare and ReGuide, a report")
    n.add_argument("--checkpoint", type=Path, default=None, help="the twin backbone (default: the scripted reach)")
    n.add_argument("--stats", type=Path, required=True, help="statistics mined from the twin's demonstrations")
    n.add_argument("--cells", default="all", help="all, train, recombined, unseen, or a comma list (T1,R3,...)")
    n.add_argument("--layouts", type=int, default=10)
    n.add_argument("--methods", default="bare,reguide")
    n.add_argument("--ticks", type=int, default=300)
    n.add_argument("--grounding", default="oracle", help="ReGuide's side channel: oracle or perception[:SPEC]")
    n.add_argument("--out", type=Path, required=True)
    s = sub.add_parser("serve-scripted", help="serve the scripted reach with openpi's WebsocketPolicyServer")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--chunk", type=int, default=10)
    return p


def _arm(args, objects=()):
    from .arm import Arm, open_arm

    return Arm(open_arm(args.robot, args.ip, objects))


def _cameras(args, arm) -> dict:
    from .camera import RealSenseCamera, TwinCamera

    if args.robot == "twin":
        return {"base": TwinCamera(arm.sdk, "base"), "wrist": TwinCamera(arm.sdk, "wrist")}
    if not args.base_camera or not args.wrist_camera:
        raise UsageError("--robot xarm6 needs --base-camera SERIAL and --wrist-camera SERIAL (rs-enumerate-devices "
                         "lists them)")
    return {"base": RealSenseCamera(serial=args.base_camera), "wrist": RealSenseCamera(serial=args.wrist_camera)}


def _task_names(spec: str) -> list[str]:
    from . import tasks

    chosen = list(tasks.TRAIN) if spec == "all" else spec.split(",")
    unknown = [t for t in chosen if t not in tasks.TRAIN]
    if unknown:
        raise UsageError(f"--tasks: unknown {', '.join(unknown)}; the tasks are {', '.join(tasks.TRAIN)}")
    return chosen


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

    cell = grounding = done = None
    if args.cell is not None:
        from . import tasks
        from .demonstrator import placed

        if args.robot != "twin":
            raise UsageError("--cell lays out the twin's table; on the real arm lay the table out and give --prompt")
        if args.cell not in tasks.CELLS:
            raise UsageError(f"--cell {args.cell!r}: the cells are {', '.join(tasks.CELLS)}")
        cell = tasks.CELLS[args.cell]
        objects = tasks.layout(cell, args.layout)
    else:
        objects = ()
    host, _, port = args.server.removeprefix("ws://").partition(":")
    client = WebsocketClientPolicy(host, int(port or 8000), api_key=args.api_key)
    arm = _arm(args, objects)
    from .grounding import make

    default = "perception" if args.robot == "xarm6" else "oracle" if cell else "none"
    grounding = make(args.grounding or default, arm, objects, cell.task if cell else None, args.scene,
                     args.calibration)
    if cell is not None:
        done = lambda: placed(arm.sdk, cell.task)   # noqa: E731
    cameras = _cameras(args, arm)
    episode = args.episode or (f"{cell.name}-{args.layout}" if cell else f"robot-{int(time.time())}")
    prompt = args.prompt or (cell.task.instruction if cell else getattr(getattr(grounding, "scene", None),
                                                                        "instruction", None))
    if prompt is None:
        raise UsageError("give --prompt (or a --scene file with its instruction, or on the twin a --cell)")
    observe = Observer(arm, cameras, prompt, episode, client.get_server_metadata(), grounding)
    arm.start()
    loop = ControlLoop(arm, client, observe, args.replan_steps, done=done)
    stopped = None
    try:
        loop.run(args.ticks)
    except LoopStopped as exc:
        stopped = str(exc)
        logging.getLogger("reguide.robot").error("%s", exc)
    finally:
        arm.stop()
    out = {"episode": episode, "prompt": prompt, "success": bool(done()) if done else None, "stopped": stopped,
           "timing": loop.log.summary(),
           "safety": dict(arm.safety.counts), "replies": loop.replies}
    if args.log:
        args.log.parent.mkdir(parents=True, exist_ok=True)
        args.log.write_text(json.dumps(out, indent=1, default=str))
    return {k: v for k, v in out.items() if k != "replies"}


def main(argv=None) -> int:
    """Exit status 0; 2 for a usage error (argparse's, or flags that do not go together); 1 for
    what the robot, a file or the server caused (a message). A bug is a traceback."""
    from perception.errors import GroundingError
    from proxy.errors import ProxyError
    from stats.errors import StatsError

    parser = _parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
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
        elif args.command == "record":
            if args.robot != "twin":
                raise UsageError("record drives the twin's scripted demonstrator; on the real arm record by "
                                 "teleoperation and export the same table (docs/robot.md)")
            from . import tasks
            from .demonstrator import record

            chosen = _task_names(args.tasks)
            from sim_clients.progress import bar

            with bar(len(chosen) * args.demos, "twin demonstrations") as shown:
                failed = []
                kept = record(args.out, [tasks.TRAIN[t] for t in chosen], args.demos,
                              on_demo=lambda d: shown.update() if d.success else failed.append(d.seed))
            print(f"{len(kept)} demonstrations ({len(failed)} failed and dropped) -> {args.out}; mine them with "
                  f"reguide-stats mine {args.out} --actions pose -o STATS", file=sys.stderr)
        elif args.command == "train-backbone":
            from .backbone import train

            history = train(args.out, _task_names(args.tasks), args.demos, args.epochs, args.image_size,
                            device=args.device, workers=args.workers, resume=args.resume)
            last = history[-1] if history else {}
            print(f"twin backbone -> {args.out} (validation L1 {last.get('val_loss')}; loss curve "
                  f"{args.out / 'loss.png'})", file=sys.stderr)
        elif args.command == "serve-backbone":
            import torch
            from openpi_server import WebsocketPolicyServer

            from sim_clients.backbones.visuomotor.model import load
            from sim_clients.backbones.visuomotor.policy import VisuomotorPolicy

            torch.set_num_threads(args.threads)
            policy = VisuomotorPolicy(load(args.checkpoint), args.chunk)
            print(f"serving the twin backbone (chunk {args.chunk}) on {args.host}:{args.port}", file=sys.stderr,
                  flush=True)
            WebsocketPolicyServer(policy, host=args.host, port=args.port,
                                  metadata={"image_size": policy.net.config.image_size}).serve_forever()
        elif args.command == "bench":
            from .bench import RobotBenchConfig, run

            results = run(RobotBenchConfig(stats=args.stats, out=args.out, checkpoint=args.checkpoint, cells=args.cells,
                                           layouts=args.layouts,
                                           methods=tuple(args.methods.split(",")), ticks=args.ticks,
                                           grounding=args.grounding))
            for m, cells in results["methods"].items():
                won = sum(c["successes"] for c in cells.values())
                print(f"{m}: {won}/{sum(c['trials'] for c in cells.values())}", file=sys.stderr)
            print(f"report: {args.out / 'report.md'}", file=sys.stderr)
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
    except UsageError as exc:
        parser.error(f"{args.command}: {exc}")
    except (RobotError, GroundingError, StatsError, ProxyError, OSError) as exc:
        print(f"reguide-robot {args.command}: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
