"""The LIBERO client: openpi's LIBERO example loop, plus the oracle side channel.

`CellEpisode` is a LIBERO cell to the episode loop (`loop.run`), as openpi's
``examples/libero/main.py`` runs it: reset, set the stored initial state, 10 idle steps
(``[0, 0, 0, 0, 0, 0, -1]``), then an observation every `replan_steps` actions with the two
256 px images rotated 180 degrees and resized with padding to 224, the 8-D state (TCP
position, its rotation vector, the two finger positions) and the prompt, up to 520 steps;
success is LIBERO's own goal check. With grounding on, the observation also carries the
``reguide/*`` keys read from the simulator (`world.LiberoWorld.side_channel`).

`bench` runs every method on the same (cell, trial) pairs, each trial replayed from its stored
state under the same seed, and writes ``episodes.jsonl`` (resumed from where it stopped),
``results.json`` and ``report.md`` with the report code of ``reguide-sim bench``.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import loop
from ..benchmark import report
from ..errors import SimInputError
from ..progress import bar
from ..provenance import provenance
from . import scripted
from .cells import LiberoCell, bddl_path, habitual_goal, initial_states
from .world import IDLE, LiberoWorld, Render

IMAGE_SIZE = 224


@dataclass(kw_only=True)
class BenchConfig:
    cells: list[LiberoCell]
    trials: int = 50
    replan_steps: int = 5
    max_steps: int = loop.MAX_STEPS
    api_key: str | None = None
    out: Path | None = None
    render: Render = field(default_factory=Render)
    diagnostic: str | None = None   # "habitual" or "instructed": send the scripted policy its boxes (scripted.py)


def policy_image(image: np.ndarray) -> np.ndarray:
    """A camera image as openpi's LIBERO example sends it: rotated 180 degrees, resized with
    padding to 224 x 224, uint8."""
    from openpi_client import image_tools

    upright = np.ascontiguousarray(image[::-1, ::-1])
    return image_tools.convert_to_uint8(image_tools.resize_with_pad(upright, IMAGE_SIZE, IMAGE_SIZE))


def observation(world: LiberoWorld, cell: LiberoCell, episode: str, step: int, grounding: bool,
                diagnostic: str | None = None) -> dict:
    images = world.images()
    obs = {"observation/image": policy_image(images["agentview"]),
           "observation/wrist_image": policy_image(images["robot0_eye_in_hand"]),
           "observation/state": world.proprio(), "prompt": cell.instruction}
    if grounding:
        obs |= world.side_channel(episode, step)
    if diagnostic is not None:
        obs[scripted.KEY] = scripted_view(world, cell, episode, diagnostic, step)
    return obs


def scripted_view(world: LiberoWorld, cell: LiberoCell, episode: str, which: str, step: int) -> dict:
    """What the scripted policy reads (``diagnostic/libero``): the episode and its step, the
    TCP and, for each placement of the habitual or the instructed goal in its order, the two
    boxes and whether it holds."""
    if which not in ("habitual", "instructed"):
        raise SimInputError(f"--diagnostic {which!r}: choose habitual or instructed")
    world.inner.sim.forward()
    placements = world.placements(habitual_goal(cell) if which == "habitual" else None)
    return {"episode": episode, "step": step, "tcp": world.tcp()[0].tolist(),
            "clauses": [{"relation": relation, "holds": world.holds((relation, obj, target)),
                         "object": [v.tolist() for v in world.box(obj)],
                         "destination": [v.tolist() for v in world.box(world.entity_name(target))]}
                        for relation, obj, target in placements]}


class CellEpisode(loop.World):
    """One episode of `cell` in `world`, from its stored state `trial` (under its seed). The
    episode's id names the method too: a stateful policy serving several methods (the scripted
    one) must not take one method's episode for another's."""

    def __init__(self, world: LiberoWorld, cell: LiberoCell, trial: int, cfg: BenchConfig, grounding: bool,
                 method: str) -> None:
        self.world, self.cell, self.cfg, self.send_side = world, cell, cfg, grounding
        stored, seeds = initial_states(cell)
        world.reset(stored[trial], seed=int(seeds[trial]))
        self.episode = f"{cell.name}-{trial}-{method}"
        self.axis, self.grounding = cell.axis, "oracle" if grounding else "none"
        self.rest = {o: world.box(o)[0][2] for o in (c["object"] for c in world.clauses())}
        self.referents: list = []

    def idle(self) -> None:
        self.world.step(IDLE)

    def ready(self) -> None:
        """The instructed referents where the first observation finds them (for the report: the
        registration error of a side channel derived at the proxy)."""
        self.referents = [[[n, *(round(float(v), 4) for v in self.world.box(n)[0][:2])]
                           for n in (c["object"], c["destination"])] for c in self.world.clauses()]

    def observation(self, step: int) -> dict:
        return observation(self.world, self.cell, self.episode, step, self.send_side, self.cfg.diagnostic)

    def step(self, action: np.ndarray) -> None:
        self.world.step(action)

    def success(self) -> bool:
        return self.world.success()

    def extras(self) -> dict:
        return {"referents": self.referents}

    def lifted(self) -> bool:
        return any(self.world.box(o)[0][2] > z + loop.LIFTED for o, z in self.rest.items())

    def failure_stage(self, lifted: bool) -> str:
        """``grasp`` (never lifted), ``carry`` (lifted, not over its destination), ``after arrival``."""
        if not lifted:
            return "grasp"
        for c in self.world.clauses():
            centre, _ = self.world.box(c["object"])
            d_centre, d_half = self.world.box(c["destination"])
            if not np.all(np.abs(centre[:2] - d_centre[:2]) <= d_half[:2]):
                return "carry"
        return "after arrival"


def run_episode(world: LiberoWorld, cell: LiberoCell, trial: int, server: str, cfg: BenchConfig,
                grounding: bool, method: str = "run") -> loop.EpisodeRecord:
    """One episode of `cell` from its stored state `trial`; its benchmark record."""
    episode = CellEpisode(world, cell, trial, cfg, grounding, method)
    return loop.summarised(loop.run(episode, cell.name, trial, server, cfg.replan_steps, cfg.max_steps,
                                    cfg.api_key), method)


def _episodes(cfg: BenchConfig, servers: dict[str, tuple[str, bool]], done: set) -> Iterator[loop.EpisodeRecord]:
    """Every (cell, trial, method) not in `done`, one world per cell; yields the records."""
    for cell in cfg.cells:
        todo = [(t, m) for t in range(cfg.trials) for m in servers if (m, cell.name, t) not in done]
        if not todo:
            continue
        world = LiberoWorld(bddl_path(cell), render=cfg.render)
        try:
            for trial, method in todo:
                url, grounding = servers[method]
                yield run_episode(world, cell, trial, url, cfg, grounding, method)
        finally:
            world.close()


def _check_trials(cfg: BenchConfig) -> None:
    for cell in cfg.cells:
        n = len(initial_states(cell)[0])
        if cfg.trials > n:
            raise SimInputError(f"--trials {cfg.trials}: cell {cell.name} stores {n} initial states")


def run(cfg: BenchConfig, server: str, grounding: bool = True) -> list[loop.EpisodeRecord]:
    """Episodes against one server, one line each; with an output folder, a one-method bench
    (method ``run``: resumed from its ``episodes.jsonl``, with the report)."""
    if cfg.out is not None:
        results = bench(cfg, {"run": (server, grounding)})
        return [e for c in results["methods"]["run"].values() for e in c["episodes"]]
    _check_trials(cfg)
    records = []
    for r in _episodes(cfg, {"run": (server, grounding)}, set()):
        records.append(r)
        print(f"{r['cell']} trial {r['trial']}: {'success' if r['success'] else 'failure'} in {r['steps']} steps"
              f" ({r['transports']} transports, {r['failure_stage'] or 'done'})", flush=True)
    return records


def bench(cfg: BenchConfig, routes: dict[str, tuple[str, bool]]) -> dict:
    """Each method's route (``{method: (server URL, send the side channel)}``) on the same
    stored states, resumed from ``cfg.out/episodes.jsonl``; the report in `cfg.out`."""
    _check_trials(cfg)
    cfg.out.mkdir(parents=True, exist_ok=True)
    origin = provenance()   # the commit the run began on (the proxies' inputs are theirs to name)
    methods = list(routes)
    log = cfg.out / "episodes.jsonl"
    wanted = {(m, c.name, t) for c in cfg.cells for t in range(cfg.trials) for m in methods}
    records = []
    if log.exists():
        records = [r for r in loop.read_log(log) if (r["method"], r["cell"], r["trial"]) in wanted]
        print(f"resuming: {len(records)} of {len(wanted)} episodes kept from {log}", file=sys.stderr)
    done = {(r["method"], r["cell"], r["trial"]) for r in records}
    start = time.time()
    with log.open("a") as out, bar(len(wanted), "LIBERO episodes", initial=len(records)) as shown:
        for r in _episodes(cfg, routes, done):
            out.write(json.dumps(r) + "\n")
            out.flush()
            records.append(r)
            shown.update()
    results = {"config": {"cells": [c.name for c in cfg.cells], "trials": cfg.trials, "replan_steps": cfg.replan_steps,
                          "max_steps": cfg.max_steps, "servers": {m: url for m, (url, _) in routes.items()},
                          "diagnostic": cfg.diagnostic, "world": "LIBERO"},
               "provenance": origin, "wall_s": round(time.time() - start, 1), "resumed": len(done),
               "methods": report.collect(records, methods, [(c.name, c.axis) for c in cfg.cells])}
    (cfg.out / "results.json").write_text(json.dumps(results))
    report.write(results, cfg.out)
    return results


def speed(cell: LiberoCell, steps: int = 50, out: Path | None = None) -> list[dict]:
    """What an episode's loop costs per control step under each render setting, with an
    observation rendered every 5 steps (the replan cadence) and, for reference, at every step
    as robosuite's camera observables do; and how far each setting's images are from LIBERO's
    default ones (mean absolute difference, 0-255)."""
    settings = {"default": Render(), "no reflections": Render(reflection=False),
                "no multisampling": Render(multisamples=0), "neither": Render(multisamples=0, reflection=False)}
    rows, reference = [], None
    state = initial_states(cell)[0][0]
    for label, render in settings.items():
        world = LiberoWorld(bddl_path(cell), render=render)
        try:
            world.reset(state, seed=0)
            images = world.images()
            if reference is None:
                reference = images
            diff = max(float(np.abs(images[k].astype(int) - reference[k].astype(int)).mean()) for k in images)
            for every in (1, 5):
                world.reset(state, seed=0)
                t = time.perf_counter()
                for k in range(steps):
                    if k % every == 0:
                        world.images()
                    world.step(IDLE)
                per_step = (time.perf_counter() - t) / steps
                rows.append({"setting": label, "render_every": every, "ms_per_step": round(per_step * 1e3, 1),
                             "steps_per_s": round(1 / per_step, 2), "image_diff": round(diff, 3)})
                print(json.dumps(rows[-1]), flush=True)
        finally:
            world.close()
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "speed.json").write_text(json.dumps({"cell": cell.name, "steps": steps, "rows": rows}, indent=1))
        lines = [f"# What a LIBERO step costs ({cell.name}, {steps} steps, 256 px, two cameras)\n",
                 "`reguide-libero speed`. Rendered every step: as robosuite's camera observables do (openpi's "
                 "example loop); every 5: only where an observation is sent (this client). Image difference: mean "
                 "absolute difference from LIBERO's default images, 0-255.\n",
                 "| setting | rendered every | ms a step | steps/s | image difference |", "|---|---|---|---|---|"]
        lines += [f"| {r['setting']} | {r['render_every']} | {r['ms_per_step']} | {r['steps_per_s']} | "
                  f"{r['image_diff']} |" for r in rows]
        (out / "report.md").write_text("\n".join(lines) + "\n")
    return rows
