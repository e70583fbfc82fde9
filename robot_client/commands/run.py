"""``reguide-robot run``: an episode: 10 Hz joint targets from the server's chunks."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from ..errors import UsageError
from . import arm_of, cameras_of, robot_args


def add(sub) -> None:
    r = sub.add_parser("run", help="an episode: 10 Hz joint targets from the server's chunks")
    robot_args(r)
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


def report(args) -> dict:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from ..loop import ControlLoop, LoopStopped, Observer

    cell = grounding = done = None
    if args.cell is not None:
        from .. import tasks
        from ..demonstrator import placed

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
    arm = arm_of(args, objects)
    from ..grounding import make

    default = "perception" if args.robot == "xarm6" else "oracle" if cell else "none"
    grounding = make(args.grounding or default, arm, objects, cell.task if cell else None, args.scene,
                     args.calibration)
    if cell is not None:
        done = lambda: placed(arm.sdk, cell.task)   # noqa: E731
    cameras = cameras_of(args, arm)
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


def run(args) -> int:
    result = report(args)
    print(json.dumps(result, indent=1))
    return 0 if result["stopped"] is None else 1
