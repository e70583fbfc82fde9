"""The episode client: drives a cell's episodes against any openpi-protocol server.

`CellWorld` is this repository's world to the episode loop (`loop.run`: 10 idle steps, then a
replan every `replan_steps` actions, up to 520 steps, as openpi's LIBERO client does). It
sends openpi's LIBERO keys (``observation/image``, ``observation/wrist_image``,
``observation/state``, ``prompt``) and, unless grounding is off, the oracle ``reguide/*`` side
channel read from the simulator (docs/side-channel.md), or perception's; for the diagnostic
backbone, the simulator's state as ``diagnostic/state`` (`backbones.habitual`). Success is the
cell's goal predicate. Images are rendered only when an observation is sent.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from proxy.side_channel import Entity, SideChannel, shape_of
from stats.model import Clause

from . import loop
from .backbones.habitual import STATE_KEY, world_state
from .cells import Cell, initial_state
from .env import TabletopEnv
from .errors import SimInputError
from .predicates import goal_holds
from .record import entity_metadata
from .video import Video, caption_of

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
    max_steps: int = loop.MAX_STEPS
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


class CellWorld(loop.World):
    """One episode of a cell in `env`, reset to its stored initial state `trial`."""

    def __init__(self, config: EpisodeConfig, cell: Cell, trial: int, env: TabletopEnv) -> None:
        self.config, self.cell, self.env = config, cell, env
        env.reset(initial_state(cell, trial))
        self.episode = f"{cell.name}-{trial}"
        self.axis, self.grounding = cell.axis, grounding_source(config.grounding)
        self.rest = {c.object: env.box(c.object)[0][2] for c in cell.task.clauses}
        self.scene = None
        self.errors: list[list[float]] = []
        self.picks = all(c.relation != "push_toward" for c in cell.task.clauses)   # a push has no grasp to place
        self.closes: list = []
        self.closed = False
        self.video = Video(f"{cell.name} trial {trial}") if config.video else None

    def idle(self) -> None:
        self.env.step(IDLE_ACTION)

    def ready(self) -> None:
        if not self.grounding.startswith("perception:"):
            return
        from perception import GroundingError

        from .perception import PerceivedScene

        try:
            self.scene = PerceivedScene(self.env, self.cell, self.grounding.split(":", 1)[1], self.config.refine)
        except GroundingError as exc:  # not registered, or unusable input: the episode fails; no fallback
            raise loop.Aborted("registration", {"registration": str(exc)}) from None

    def observation(self, step: int) -> dict[str, Any]:
        obs = observation(self.env, self.cell, self.episode, step, self.config.grounding, self.config.diagnostic,
                          self.scene)
        if self.scene is not None:   # for the report only: the estimates against the simulator
            self.errors.append(scene_error(self.env, self.cell, self.scene))
        return obs

    def replied(self, info: dict | None) -> None:
        if self.scene is not None:
            self.scene.reply(self.env, info)

    def acting(self, action: np.ndarray, step: int) -> None:
        if self.picks and action[6] > 0 and not self.closed:   # the gripper command turns to close (+1, as LIBERO's)
            self.closes.append(close_site(self.env, self.cell, step))
        self.closed = bool(action[6] > 0)

    def step(self, action: np.ndarray) -> None:
        self.env.step(action)

    def stepped(self, info: dict | None) -> None:
        if self.video is not None:
            self.video.add(self.env.render("agentview"), self.env.render("wrist"), caption_of(info))

    def success(self) -> bool:
        return goal_holds(self.env, self.cell.task.clauses)

    def lifted(self) -> bool:
        return any(self.env.box(o)[0][2] > z + loop.LIFTED for o, z in self.rest.items())

    def failure_stage(self, lifted: bool) -> str:
        return failure_stage(self.env, self.cell, lifted)

    def extras(self) -> dict[str, Any]:
        out: dict[str, Any] = {"closes": self.closes} if self.picks else {}
        if self.video is not None:
            out["video"] = str(self.video.write(Path(self.config.video)))
        if self.scene is not None:
            s = self.scene
            out |= {"registrations": s.registrations,
                    "estimate_errors_m": [round(e, 4) for row in self.errors for e in row],
                    "updates": [[u.name, u.source, round(u.shift, 4), u.accepted] for u in s.estimates.updates]}
        return out


def run_episode(config: EpisodeConfig, cell: Cell, trial: int, env: TabletopEnv | None = None) -> loop.EpisodeRecord:
    """One episode of `cell` from its stored initial state `trial`; its run record."""
    env = env if env is not None and env.layout == cell.task.layout else TabletopEnv(cell.task.layout)
    world = CellWorld(config, cell, trial, env)
    return loop.run(world, cell.name, trial, config.server, config.replan_steps, config.max_steps, config.api_key)


def scene_error(env: TabletopEnv, cell: Cell, scene) -> list[float]:
    """The horizontal errors [m] of perception's estimates of the instructed objects (not while
    held) and destinations, against the simulator: measured for the report, never sent."""
    held = scene.tracker.held.name if scene.tracker.held is not None else None
    names = {n for c in cell.task.clauses for n in (c.object, c.destination)} - {held}
    return [float(np.linalg.norm(scene.poses[n][0][:2] - env.box(n)[0][:2])) for n in sorted(names)
            if n in scene.poses]
