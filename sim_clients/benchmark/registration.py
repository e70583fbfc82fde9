"""``reguide-sim registration``: how well the proxy's derivation (``--client reguide-sim``)
grounds each cell's first states from the agent view alone, measured against the simulator.

For every cell and trial: the first observation as `reguide-sim run --no-grounding` sends it
(after the idle steps), its instruction parsed with the vocabulary of the statistics, the
scene registered by the fitted segmenter and the referents resolved, exactly as the proxy's
worker does (`proxy.derive.grounding._ground`); then the horizontal error of the instructed
object and destination entity (the region entity where the clause has one) against the
simulator's boxes, read for the report only. Then what the derivation adds to each later
replan on the event loop (`proxy.derive.stage.Derivation.observe` once the scene is registered:
the state decoded, the held object carried, the side channel built), over `REPLANS` replans of
the hand moving toward the instructed object and closing. Writes ``registration.json`` (every
episode) and ``report.md`` (per cell and overall: median and p90 error, failures and why, the
time of a registration on one core, the per-replan time).
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import numpy as np

from perception.camera import Camera
from perception.errors import GroundingError
from perception.language import parse
from perception.monocular import PART_OF, Around, Registration, register_image, resolve, touches
from perception.segment import Plane
from perception.segmenter import Segmenter
from perception.silhouette import tool_box_mask
from proxy.derive.profile import load_profile
from proxy.derive.vocabulary import vocabulary
from stats.schema import load

from ..cells import Cell, initial_state, select
from ..env import TabletopEnv
from ..episode import IDLE_ACTION
from ..loop import IDLE_STEPS
from ..progress import bar

REPLANS = 20
"""Replans timed after each registration."""


class _Done:
    """A worker stub for timing the event loop's share: its futures are made on one event loop
    (as the proxy's `Workers` wraps each on the running one: no loop is made per registration),
    the first registration's already resolved; a view is done by `work`, between replans, and
    gives back the first registration's instances, of a view near the hand those whose segments
    are there (`perception.monocular.touches`), as a worker would."""

    def __init__(self, result, registration: Registration) -> None:
        self.result, self.registration = result, registration
        self.loop = asyncio.new_event_loop()
        self.views: list[tuple[asyncio.Future, Camera, Around | None]] = []

    def _future(self, value):
        future = self.loop.create_future()
        future.set_result(value)
        return future

    def ground(self, *args):
        return self._future(self.result)

    def register(self, rgb, camera, plane, hand, around=None):
        future = self.loop.create_future()
        self.views.append((future, camera, around))
        return future

    def work(self) -> None:
        """Every view asked for, done (off the timed replans, as a worker process does it)."""
        segments = self.registration.segments
        for future, camera, around in self.views:
            future.set_result([f for f in self.result[0]
                               if around is None or touches(segments[f.name][0].mask, camera, around)])
        self.views = []


def _loop_ms(stats, vocab, profile, env: TabletopEnv, cell: Cell, result, target: np.ndarray,
             registration: Registration) -> list[float]:
    """[ms] `Derivation.observe` per replan after the registration (`REPLANS` of them)."""
    from proxy.derive.stage import Derivation, Waiting

    from ..episode import observation

    workers = _Done(result, registration)
    d = Derivation(profile, stats, vocab, workers, 0, 5)
    step = d.observe(observation(env, cell, "x", 0, False))
    if isinstance(step, Waiting):
        step.then(step.future.result())
    out = []
    for k in range(REPLANS):
        for _ in range(5):   # toward the object, closing at the end
            delta = np.clip((target + [0, 0, 0.05] - env.hand.pos(env.data)) / 0.05, -1, 1)
            env.step(np.r_[delta, 0.0, 0.0, 0.0, 1.0 if k > REPLANS // 2 else -1.0])
        workers.work()
        obs = observation(env, cell, "x", 0, False)
        start = time.perf_counter()
        d.observe(obs)
        out.append((time.perf_counter() - start) * 1e3)
    workers.loop.close()
    return out


def _truth(env: TabletopEnv, cell: Cell) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for c in cell.task.clauses:
        dest = env.region_box(c.destination, c.region)[0] if c.region else env.box(c.destination)[0]
        out.append((env.box(c.object)[0], dest))
    return out


def measure(stats_path: Path, segmenter: Path | None, cells: str, trials: int, out: Path) -> dict:
    """Register every cell's first `trials` states; write and return the results."""
    import torch

    torch.set_num_threads(1)   # what one worker process of the proxy has
    profile = load_profile("reguide-sim")
    from proxy.derive.profile import segmenter_folder

    model = Segmenter.load(segmenter or segmenter_folder(None, "reguide-sim"))
    stats = load(stats_path)
    vocab = vocabulary(stats)
    camera, plane = profile.camera("base"), Plane(0.0, 0.0, profile.support_height)
    rows = []
    chosen = select(cells)
    with bar(len(chosen) * trials, "registrations") as progress:
        for cell in chosen:
            env = TabletopEnv(cell.task.layout)
            for trial in range(trials):
                env.reset(initial_state(cell, trial))
                for _ in range(IDLE_STEPS):
                    env.step(IDLE_ACTION)
                rgb = env.render("agentview")
                pos, rot, _ = profile.tool_pose(env.proprio())
                tool = np.eye(4)
                tool[:3, :3], tool[:3, 3] = rot, pos
                row = {"cell": cell.name, "axis": cell.axis, "trial": trial}
                start = time.perf_counter()
                try:
                    clauses = parse(cell.instruction, vocab)
                    registration = register_image(rgb, camera, plane, model, tool_box_mask(camera, tool,
                                                                                           profile.hand_box,
                                                                                           rgb.shape[:2]))
                    before = [f.name for f in registration.found]
                    pairs = resolve(clauses, registration, cell.instruction)
                except GroundingError as exc:
                    row |= {"failure": str(exc), "seconds": round(time.perf_counter() - start, 4)}
                else:
                    row["seconds"] = round(time.perf_counter() - start, 4)
                    errors = []
                    for c, (obj, dest), (true_obj, true_dest) in zip(clauses, pairs, _truth(env, cell)):
                        geometry = stats.fixtures.get(dest.label)
                        centre = dest.pos
                        if geometry is not None and c.destination.region in geometry.regions:
                            yaw = dest.yaw
                            turn = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
                            centre = dest.pos[:2] + turn @ np.asarray(geometry.regions[c.destination.region].centre)[:2]
                        errors += [float(np.linalg.norm(obj.pos[:2] - true_obj[:2])),
                                   float(np.linalg.norm(np.asarray(centre)[:2] - true_dest[:2]))]
                    kept = {f.name for f in registration.found}
                    row |= {"object_error_m": round(errors[0], 4), "destination_error_m": round(errors[1], 4),
                            "errors_m": [round(e, 4) for e in errors], "object": pairs[0][0].name,
                            "destination": pairs[0][1].name, "parts": [n for n in before if n not in kept]}
                    result = (registration.found, [(o.name, d.name) for o, d in pairs])
                    row["loop_ms"] = [round(t, 4) for t in _loop_ms(stats, vocab, profile, env, cell, result,
                                                                     pairs[0][0].pos, registration)]
                rows.append(row)
                progress.update()
    out.mkdir(parents=True, exist_ok=True)
    summary = _summary(rows)
    from ..provenance import provenance

    folder = Path(segmenter or segmenter_folder(None, "reguide-sim"))
    result = {"config": {"stats": str(stats_path), "segmenter": str(segmenter or "the reguide-sim preset's"),
                         "cells": cells, "trials": trials},
              "provenance": provenance(stats=Path(stats_path), detector=folder),
              "summary": summary, "episodes": rows}
    (out / "registration.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / "report.md").write_text(_report(result))
    return result


def _stats(errors: list[float]) -> dict:
    if not errors:
        return {"n": 0}
    e = np.asarray(errors)
    return {"n": len(e), "median_m": round(float(np.median(e)), 4), "p90_m": round(float(np.quantile(e, 0.9)), 4)}


def _summary(rows: list[dict]) -> dict:
    cells = sorted({r["cell"] for r in rows}, key=[r["cell"] for r in rows].index)
    per = {}
    for c in cells:
        mine = [r for r in rows if r["cell"] == c]
        ok = [r for r in mine if "failure" not in r]
        per[c] = {"axis": mine[0]["axis"], "registered": len(ok), "trials": len(mine),
                  "object": _stats([r["object_error_m"] for r in ok]),
                  "destination": _stats([r["destination_error_m"] for r in ok])}
    ok = [r for r in rows if "failure" not in r]
    seconds = [r["seconds"] for r in rows]
    loop = [t for r in ok for t in r["loop_ms"]] or [0.0]
    return {"all": _stats([e for r in ok for e in r["errors_m"]]), "registered": len(ok), "episodes": len(rows),
            "loop_ms_p50": round(float(np.median(loop)), 4), "loop_ms_p99": round(float(np.quantile(loop, 0.99)), 4),
            "seconds_median": round(float(np.median(seconds)), 4), "seconds_p90": round(float(np.quantile(seconds,
                                                                                                      0.9)), 4),
            "cells": per}


def _cm(s: dict) -> str:
    return f"{100 * s['median_m']:.1f} / {100 * s['p90_m']:.1f}" if s.get("n") else "-"


def _report(result: dict) -> str:
    s = result["summary"]
    lines = ["# Registration from RGB alone (the proxy's derivation, `--client reguide-sim`)", "",
             f"Configuration: `{result['config']}`.", "",
             f"Over {s['episodes']} first states: {s['registered']} registered with both referents of every clause; "
             f"horizontal error of the instructed object and destination, median / p90: **{_cm(s['all'])} cm** "
             f"(targets 1.5 / 3.0). A registration on one core: median {1e3 * s['seconds_median']:.0f} ms, "
             f"p90 {1e3 * s['seconds_p90']:.0f} ms (target 300). Afterwards the derivation adds to each replan, "
             f"on the event loop: p50 {s['loop_ms_p50']:.3f} ms, p99 {s['loop_ms_p99']:.3f} ms (target: at most 1 ms "
             "at the p99).", "",
             "| cell | axis | registered | object median / p90 [cm] | destination median / p90 [cm] |",
             "|---|---|---|---|---|"]
    for c, r in s["cells"].items():
        lines.append(f"| {c} | {r['axis']} | {r['registered']}/{r['trials']} | {_cm(r['object'])} | "
                     f"{_cm(r['destination'])} |")
    failures = {}
    for r in result["episodes"]:
        if "failure" in r:
            failures.setdefault(r["failure"], []).append(f"{r['cell']}-{r['trial']}")
    parts = [f"{r['cell']}-{r['trial']} ({', '.join(r['parts'])})" for r in result["episodes"] if r.get("parts")]
    lines += ["", "## Instances taken for parts of an instructed object", "",
              f"Instances with at least {PART_OF} of their segment's pixels inside an instructed object's "
              "silhouette (`perception.monocular.PART_OF`), left out of the scene: "
              + ("; ".join(parts) if parts else "none") + "."]
    if failures:
        lines += ["", "## Not registered", "", "| why | episodes |", "|---|---|"]
        lines += [f"| {why} | {', '.join(eps)} |" for why, eps in failures.items()]
    return "\n".join(lines) + "\n"
