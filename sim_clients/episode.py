"""The episode client: drives a cell's episodes against any openpi-protocol server.

It speaks the openpi wire with the project's codec (`proxy.wire`), sends openpi's LIBERO keys
(``observation/image``, ``observation/wrist_image``, ``observation/state``, ``prompt``) and,
unless grounding is off, the oracle ``reguide/*`` side channel read from the simulator
(docs/side-channel.md); for the diagnostic backbone, the simulator's state as
``diagnostic/state`` (`backbones.habitual`). As openpi's LIBERO client does: 10 idle steps, then a replan
every `replan_steps` actions, up to 520 steps; success is the cell's goal predicate.
Images are rendered only when an observation is sent.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from proxy.side_channel import Entity, SideChannel, shape_of
from stats.model import Clause

from .backbones.habitual import STATE_KEY, world_state
from .cells import Cell, initial_state
from .env import TabletopEnv
from .errors import SimInputError
from .link import open_link, query
from .predicates import goal_holds
from .record import entity_metadata
from .video import Video, caption_of

IDLE_STEPS = 10
MAX_STEPS = 520
IDLE_ACTION = np.r_[np.zeros(6), -1.0]


@dataclass(frozen=True, kw_only=True)
class EpisodeConfig:
    """`grounding`: the ``reguide/*`` side channel from the simulator (True, oracle), from
    perception (``"perception:SPEC"``, SPEC a detector of `perception.detect`, plain
    ``"perception"`` its default ``geometric``: `perception.PerceivedScene`), or none (False).
    `refine`: perception refines its estimates from the wrist camera and on arrival."""

    server: str
    replan_steps: int = 5
    grounding: bool | str = True
    max_steps: int = MAX_STEPS
    api_key: str | None = None
    diagnostic: bool = False  # also send the simulator's state, ``diagnostic/state`` (the habitual backbone reads it)
    refine: bool = True
    video: str | None = None   # write the episode's rollout video here (mp4, `video.Video`)


def grounding_source(grounding: bool | str) -> str:
    """The grounding an episode record names: ``oracle``, ``none`` or ``perception:SPEC``."""
    if grounding is True:
        return "oracle"
    if not grounding:
        return "none"
    kind, _, spec = str(grounding).partition(":")
    if kind != "perception":
        raise SimInputError(f"grounding {grounding!r}: choose oracle, none or perception:SPEC")
    return f"perception:{spec or 'geometric'}"


def side_channel(env: TabletopEnv, cell: Cell, episode: str, step: int) -> SideChannel:
    """The oracle grounding of the current state: what a perfect detector would report."""
    rot = env.hand.rotation(env.data).as_quat()
    entities = []
    for meta in entity_metadata(env):
        centre, half = env.box(meta["name"])
        quat = np.asarray(env.pose(meta["name"]).quat)
        entities.append(Entity(meta["name"], meta["kind"], centre, quat, half, meta["joint"], shape_of(meta["shape"]),
                               meta.get("class")))
        for region, (r_centre, r_half) in meta.get("regions", {}).items():
            entities.append(Entity(f"{meta['name']}/{region}", "region", np.asarray(r_centre), quat,
                                   np.asarray(r_half), "none", None, meta["class"]))
    return SideChannel.of(env.hand.pos(env.data), np.r_[rot[3], rot[:3]], env.hand.gripper(env.data), entities,
                          task_clauses(cell), episode, step)


def task_clauses(cell: Cell) -> list[Clause]:
    """``reguide/task`` of a cell: each destination is the region entity of its area."""
    return [Clause(c.object, f"{c.destination}/{c.region}", relation=c.relation) for c in cell.task.clauses]


def _lifted(env: TabletopEnv, cell: Cell, rest: dict[str, float]) -> bool:
    return any(env.box(o)[0][2] > z + 0.03 for o, z in rest.items())


def failure_stage(env: TabletopEnv, cell: Cell, lifted: bool) -> str:
    """Where a failed episode stopped, read from the simulator for the report only: ``grasp``
    (never lifted), ``carry`` (lifted, not over its destination), ``after arrival`` (over it,
    but the goal does not hold)."""
    if not lifted:
        return "grasp"
    for c in cell.task.clauses:
        centre, _ = env.box(c.object)
        r_centre, r_half = env.region_box(c.destination, c.region)
        if not np.all(np.abs(centre[:2] - r_centre[:2]) <= r_half[:2]):
            return "carry"
    return "after arrival"


def close_site(env: TabletopEnv, cell: Cell, step: int) -> list:
    """Where the hand closed, read from the simulator for the report only: ``[step, height of
    the TCP over the top of the instructed object nearest it, horizontal distance beyond its
    footprint]`` [m]; 0 beyond the footprint is over it. A grasp that fails with the hand closed
    over the object's top (an empty close in the air) is the policy's, not the approach's."""
    tcp = env.hand.pos(env.data)
    sites = []
    for c in cell.task.clauses:
        centre, half = env.box(c.object)
        beyond = float(np.linalg.norm(np.maximum(np.abs(tcp[:2] - centre[:2]) - half[:2], 0.0)))
        sites.append((beyond, float(tcp[2] - centre[2] - half[2])))
    beyond, over = min(sites)
    return [step, round(over, 4), round(beyond, 4)]


def observation(env: TabletopEnv, cell: Cell, episode: str, step: int, grounding: bool,
                diagnostic: bool = False, scene=None) -> dict[str, Any]:
    """The observation sent; with `scene` (a `perception.PerceivedScene`) its side channel is
    perception's rather than the simulator's."""
    obs = {
        "observation/image": env.render("agentview"),
        "observation/wrist_image": env.render("wrist"),
        "observation/state": env.proprio(),
        "prompt": cell.instruction,
    }
    if scene is not None:
        obs |= scene.side_channel(env, episode, step).to_wire()
    elif grounding:
        obs |= side_channel(env, cell, episode, step).to_wire()
    if diagnostic:
        obs[STATE_KEY] = world_state(env)
    return obs


def run_episode(config: EpisodeConfig, cell: Cell, trial: int, env: TabletopEnv | None = None) -> dict[str, Any]:
    """One episode of `cell` from its stored initial state `trial`; returns its JSON record."""
    env = env if env is not None and env.layout == cell.task.layout else TabletopEnv(cell.task.layout)
    env.reset(initial_state(cell, trial))
    episode = f"{cell.name}-{trial}"
    start = time.perf_counter()
    infos, query_s, sim_s, errors = [], [], 0.0, []
    success, steps, lifted = False, 0, False
    rest = {c.object: env.box(c.object)[0][2] for c in cell.task.clauses}
    with open_link(config.server, config.api_key) as (ws, _):
        for _ in range(IDLE_STEPS):
            env.step(IDLE_ACTION)
        scene = None
        source = grounding_source(config.grounding)
        if source.startswith("perception:"):
            from perception import GroundingError

            from .perception import PerceivedScene

            try:
                scene = PerceivedScene(env, cell, source.split(":", 1)[1], config.refine)
            except GroundingError as exc:  # not registered, or unusable input: the episode fails; no fallback
                return _record(cell, trial, False, 0, "registration", start, query_s, 0.0, infos) | {
                    "registration": str(exc), "grounding": source}
        pending: list[np.ndarray] = []
        closes, closed = [], False
        video = Video(f"{cell.name} trial {trial}") if config.video else None
        picks = all(c.relation != "push_toward" for c in cell.task.clauses)   # a push has no grasp to place
        while steps < config.max_steps:
            if not pending:
                obs = observation(env, cell, episode, IDLE_STEPS + steps, config.grounding, config.diagnostic,
                                  scene)
                if scene is not None:   # for the report only: the estimates against the simulator
                    errors.append(scene_error(env, cell, scene))
                pending, info, seconds = query(ws, obs, config.replan_steps)
                query_s.append(seconds)
                infos.append(info)
                if scene is not None:
                    scene.reply(env, info)
            action = pending.pop(0)
            if picks and action[6] > 0 and not closed:   # the gripper command turns to close (+1, as LIBERO's)
                closes.append(close_site(env, cell, steps))
            closed = bool(action[6] > 0)
            t = time.perf_counter()
            env.step(action)
            steps += 1
            lifted = lifted or _lifted(env, cell, rest)
            done = goal_holds(env, cell.task.clauses)
            sim_s += time.perf_counter() - t
            if video is not None:
                video.add(env.render("agentview"), env.render("wrist"), caption_of(infos[-1]))
            if done:
                success = True
                break
    record = _record(cell, trial, success, steps, None if success else failure_stage(env, cell, lifted), start,
                     query_s, sim_s, infos)
    if picks:
        record["closes"] = closes
    if video is not None:
        record["video"] = str(video.write(Path(config.video)))
    if scene is None:
        return record | {"grounding": source}
    return record | {"grounding": source, "registrations": scene.registrations,
                     "estimate_errors_m": [round(e, 4) for row in errors for e in row],
                     "updates": [[u.name, u.source, round(u.shift, 4), u.accepted] for u in scene.estimates.updates]}


def scene_error(env: TabletopEnv, cell: Cell, scene) -> list[float]:
    """The horizontal errors [m] of perception's estimates of the instructed objects (not while
    held) and destinations, against the simulator: measured for the report, never sent."""
    held = scene.tracker.held.name if scene.tracker.held is not None else None
    names = {n for c in cell.task.clauses for n in (c.object, c.destination)} - {held}
    return [float(np.linalg.norm(scene.poses[n][0][:2] - env.box(n)[0][:2])) for n in sorted(names)
            if n in scene.poses]


def _record(cell: Cell, trial: int, success: bool, steps: int, stage: str | None, start: float, query_s: list,
            sim_s: float, infos: list) -> dict[str, Any]:
    return {
        "cell": cell.name,
        "axis": cell.axis,
        "trial": trial,
        "success": success,
        "steps": steps,
        "failure_stage": stage,
        "wall_s": round(time.perf_counter() - start, 3),
        "queries": len(query_s),
        "query_ms_median": round(float(np.median(query_s)) * 1e3, 3) if query_s else None,
        "sim_ms_per_step": round(sim_s / max(steps, 1) * 1e3, 3),
        "reguide": infos,
    }
