"""The paper's robot protocol on the twin: the 15 cells x their layouts, each method on the same
layouts, through the proxy with the ``joint`` profile (bare: straight to the backbone), the
loop in lockstep with the twin (`ControlLoop(lockstep=...)`: each query answered before time
goes on, so that the figures do not depend on this machine's speed). It writes the same
``results.json``, ``episodes.jsonl`` and ``report.md`` as ``reguide-sim bench``, through the
same report code, with the protocol's axes.

    reguide-robot bench --checkpoint twin/visuomotor --stats twin/stats.json --layouts 10 --out docs/results/twin-...
"""

from __future__ import annotations

import json
import sys
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import tasks as T
from .errors import RobotInputError

AXES = {"train": "Orig", "recombined": "Recombined pairing", "unseen": "Unseen object"}
"""The protocol's axes as the report names them (the training pairings first)."""


@dataclass(kw_only=True)
class RobotBenchConfig:
    stats: Path
    out: Path
    checkpoint: Path | None = None      # the twin backbone; None: the scripted reach (a smoke check)
    cells: str = "all"                  # "all", an axis (train, recombined, unseen) or a comma list of cells
    layouts: int = T.LAYOUTS
    methods: tuple[str, ...] = ("bare", "reguide")
    chunk: int = 10
    replan_steps: int = 5
    ticks: int = 300
    grounding: str = "oracle"           # or "perception[:SPEC]"


def select(spec: str) -> list[T.RobotCell]:
    if spec == "all":
        return list(T.CELLS.values())
    if spec in AXES:
        return [c for c in T.CELLS.values() if c.axis == spec]
    names = spec.split(",")
    unknown = [n for n in names if n not in T.CELLS]
    if unknown:
        raise RobotInputError(f"--cells: unknown {', '.join(unknown)}; the cells are {', '.join(T.CELLS)} "
                         f"(or all, {', '.join(AXES)})")
    return [T.CELLS[n] for n in names]


def episode(url: str, cell: T.RobotCell, layout: int, cfg: RobotBenchConfig, guided: bool) -> dict:
    """One lockstep episode; its record in the simulated benchmark's fields."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from sim_clients.loop import summarise

    from .arm import Arm
    from .camera import TwinCamera
    from .demonstrator import box, placed
    from .grounding import make
    from .loop import ControlLoop, LoopStopped, Observer
    from .twin import TwinArm

    objects = T.layout(cell, layout)
    sdk = TwinArm(objects, realtime=False)
    sdk.advance(0.3)   # the objects settle
    arm = Arm(sdk)
    cams = {"base": TwinCamera(sdk, "base"), "wrist": TwinCamera(sdk, "wrist")}
    grounding = make(cfg.grounding if guided else "none", arm, objects, cell.task)
    host, port = url.removeprefix("ws://").split(":")
    client = WebsocketClientPolicy(host, int(port))
    rest = box(sdk, cell.task.object)[0][2]
    lifted = [False]

    def done() -> bool:
        lifted[0] |= box(sdk, cell.task.object)[0][2] > rest + 0.03
        return placed(sdk, cell.task)

    observe = Observer(arm, cams, cell.task.instruction, f"{cell.name}-{layout}", client.get_server_metadata(),
                       grounding)
    arm.start()
    loop = ControlLoop(arm, client, observe, cfg.replan_steps, done=done, lockstep=sdk)
    start, stopped = time.perf_counter(), None
    try:
        loop.run(cfg.ticks)
    except LoopStopped as exc:
        stopped = str(exc)
    success = placed(sdk, cell.task)
    stage = None
    if not success:
        centre = box(sdk, cell.task.object)[0]
        dest, dhalf, _ = box(sdk, cell.task.destination)
        over = bool(np.all(np.abs(centre[:2] - dest[:2]) <= dhalf[:2]))
        stage = "after arrival" if over else "carry" if lifted[0] else "grasp"
    q = loop.log.query_ms
    record = {"cell": cell.name, "axis": AXES[cell.axis], "trial": layout, "success": bool(success),
              "steps": len(loop.log.start), "failure_stage": stage, "stopped": stopped,
              "wall_s": round(time.perf_counter() - start, 3), "queries": len(q),
              "query_ms_median": round(float(np.median(q)), 3) if q else None,
              "sim_ms_per_step": round(float(np.median(loop.log.busy_ms)), 3) if loop.log.busy_ms else 0.0,
              "safety": dict(arm.safety.counts)}
    return record | summarise(loop.replies)


def _proxy_flags(methods: tuple[str, ...]) -> dict[str, list[str]]:
    """The proxy options of each guided method: ``reguide``, or ``reguide:`` with ablation and
    beyond-paper ids (``reguide:X1+X2``, as in the simulated bench); the grounding is the
    protocol's own (`--grounding`), so the simulated bench's perception and zero methods are
    refused here, as is anything else."""
    from sim_clients.benchmark.run import perception, proxy_flags, zero

    out = {}
    for m in methods:
        if m == "bare":
            continue
        try:
            if zero(m) or perception(m):
                raise ValueError("its grounding is --grounding's here")
            out[m] = proxy_flags(m)
        except ValueError as exc:
            raise RobotInputError(f"--methods: {m}: {exc} (bare, reguide, reguide:A1..A6 or X1..X4 joined by +)") \
                from None
    return out


def run(cfg: RobotBenchConfig) -> dict:
    """Every (method, cell, layout) once; writes the run's files into `cfg.out`."""
    from proxy.procs import ManagedProcess, free_port, start_proxy
    from sim_clients.benchmark import report
    from sim_clients.progress import bar
    from sim_clients.provenance import provenance

    from .twin import arm_spec

    cells = select(cfg.cells)
    flags = _proxy_flags(cfg.methods)
    if not 1 <= cfg.layouts <= T.LAYOUTS:
        raise RobotInputError(f"--layouts must be 1..{T.LAYOUTS}")
    cfg.out.mkdir(parents=True, exist_ok=True)
    origin = provenance(stats=cfg.stats, checkpoint=cfg.checkpoint)   # as the run began
    model = cfg.out / "xarm6.xml"
    model.write_text(arm_spec(fingers=False).to_xml())
    port = free_port()
    if cfg.checkpoint is None:
        serve = ["serve-scripted", "--chunk", str(cfg.chunk)]
    else:
        serve = ["serve-backbone", "--checkpoint", str(cfg.checkpoint), "--chunk", str(cfg.chunk)]
    argv = [sys.executable, "-m", "robot_client.cli", *serve, "--port", str(port)]
    records = []
    started = time.time()
    with ExitStack() as stack:
        backbone = stack.enter_context(ManagedProcess("twin-backbone", argv, "127.0.0.1", port)).wait_healthy(120)
        urls = {"bare": backbone.url}
        for method, extra in flags.items():
            proxy = stack.enter_context(start_proxy([backbone.url], extra=[
                "--profile", "joint", "--robot-model", str(model), "--stats", str(cfg.stats),
                "--replan-steps", str(cfg.replan_steps), *extra]))
            urls[method] = proxy.url
        log = (cfg.out / "episodes.jsonl").open("w")
        jobs = [(m, c, k) for c in cells for k in range(cfg.layouts) for m in cfg.methods]
        with log, bar(len(jobs), "twin episodes") as shown:
            for method, cell, k in jobs:
                r = episode(urls[method], cell, k, cfg, method != "bare") | {"method": method}
                log.write(json.dumps(r) + "\n")
                log.flush()
                records.append(r)
                shown.update()
    results = {"config": {k: str(v) if isinstance(v, Path) else v for k, v in cfg.__dict__.items()},
               "wall_s": round(time.time() - started, 1), "axes": list(AXES.values()), "provenance": origin,
               "methods": report.collect(records, list(cfg.methods), [(c.name, AXES[c.axis]) for c in cells])}
    (cfg.out / "results.json").write_text(json.dumps(results))
    report.write(results, cfg.out)
    return results
