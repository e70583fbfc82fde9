"""One episode loop for every simulated world the clients drive (this repository's MuJoCo world,
`episode`, and LIBERO, `libero.client`), and the typed record of an episode that the
benchmark's report reads.

The loop does what openpi's LIBERO example client does: `IDLE_STEPS` idle steps, then an
observation every `replan_steps` actions, up to `max_steps` actions; success is the world's goal
check, tested after every action. A world is a `World`: it says what to send, steps, checks its
goal and says where a failed episode stopped; its hooks add what only it measures (where the
hand closed, perception's estimates, a video) to the record.
"""

from __future__ import annotations

import json
import re
import time
from collections import Counter
from pathlib import Path
from typing import Any, TypedDict

import numpy as np

from .errors import SimInputError
from .link import open_link, query

IDLE_STEPS = 10
MAX_STEPS = 520
LIFTED = 0.03
"""How far over its rest an instructed object must rise to count as lifted, for the failure stage [m]."""


class _Episode(TypedDict):
    """What every episode record holds."""

    cell: str
    axis: str
    trial: int
    success: bool
    steps: int                      # actions executed after the idle steps
    failure_stage: str | None       # None on success; else ``grasp``, ``carry``, ``after arrival``, ...
    wall_s: float
    queries: int                    # observations sent
    query_ms_median: float | None   # the median round trip of a query [ms]
    sim_ms_per_step: float          # the world's own time per action [ms]
    grounding: str                  # ``oracle``, ``none`` or ``perception:SPEC``


class EpisodeRecord(_Episode, total=False):
    """One episode, as a line of ``episodes.jsonl`` and an entry of ``results.json``: the keys
    of `_Episode`, and these where they apply.

    A run record (`run`) holds the replies' ``reguide`` maps; a benchmark's (`summarised`)
    holds what the report reads of them instead (`summarise`)."""

    method: str        # in a benchmark: the method that ran it
    reguide: list      # a run record: every reply's ``reguide`` map (None from a bare server)
    # a benchmark record: what the report reads of those maps
    transports: int
    causes: dict
    guidance_ms: list
    timeline: list
    triggers: list
    first_hand_back: str | None
    replaced_replans: int
    derived: str | None     # a derived side channel's referents as first registered (`Derivation.describe`)
    derived_cause: str | None   # the commonest reason a reply of a derived episode was not guided
    # what a world adds
    closes: list            # our world: where the hand closed (`episode.close_site`)
    video: str              # the rollout video's path
    registration: str       # perception: why the scene could not be registered
    registrations: list
    estimate_errors_m: list
    updates: list
    referents: list         # LIBERO: per clause [[object, x, y], [destination, x, y]] at the first observation


REQUIRED = EpisodeRecord.__required_keys__


class Aborted(Exception):
    """A world could not start its episode (perception registered nothing): the episode fails
    at `stage`, with `extra` in its record."""

    def __init__(self, stage: str, extra: dict) -> None:
        super().__init__(stage)
        self.stage, self.extra = stage, extra


class World:
    """What the loop drives. A world is reset to its episode's initial state before `run`; the
    hooks do nothing unless a world overrides them."""

    axis: str
    grounding: str

    def idle(self) -> None:
        raise NotImplementedError

    def ready(self) -> None:
        """After the idle steps, before the first observation; may raise `Aborted`."""

    def observation(self, step: int) -> dict[str, Any]:
        """What is sent at control step `step` (the idle steps counted)."""
        raise NotImplementedError

    def replied(self, info: dict | None) -> None:
        """The proxy's ``reguide`` map of the reply to that observation."""

    def acting(self, action: np.ndarray, step: int) -> None:
        """Action `step` is about to be executed."""

    def step(self, action: np.ndarray) -> None:
        raise NotImplementedError

    def stepped(self, info: dict | None) -> None:
        """An action was executed under the reply whose map is `info`."""

    def success(self) -> bool:
        raise NotImplementedError

    def lifted(self) -> bool:
        """An instructed object is `LIFTED` over where it rested at the reset."""
        raise NotImplementedError

    def failure_stage(self, lifted: bool) -> str:
        raise NotImplementedError

    def extras(self) -> dict[str, Any]:
        """What this world adds to the record."""
        return {}


def run(world: World, cell: str, trial: int, server: str, replan_steps: int = 5, max_steps: int = MAX_STEPS,
        api_key: str | None = None) -> EpisodeRecord:
    """One episode of `world` against an openpi-protocol server; its run record."""
    start = time.perf_counter()
    infos: list[dict | None] = []
    query_s: list[float] = []
    sim_s, steps, success, lifted = 0.0, 0, False, False
    with open_link(server, api_key) as (ws, _):
        for _ in range(IDLE_STEPS):
            world.idle()
        try:
            world.ready()
        except Aborted as exc:
            return _record(world, cell, trial, False, 0, exc.stage, start, query_s, 0.0, infos) | exc.extra
        pending: list[np.ndarray] = []
        while steps < max_steps:
            if not pending:
                pending, info, seconds = query(ws, world.observation(IDLE_STEPS + steps), replan_steps)
                query_s.append(seconds)
                infos.append(info)
                world.replied(info)
            action = pending.pop(0)
            world.acting(action, steps)
            t = time.perf_counter()
            world.step(action)
            steps += 1
            lifted = lifted or world.lifted()
            done = world.success()
            sim_s += time.perf_counter() - t
            world.stepped(infos[-1])
            if done:
                success = True
                break
    stage = None if success else world.failure_stage(lifted)
    return _record(world, cell, trial, success, steps, stage, start, query_s, sim_s, infos) | world.extras()


def _record(world: World, cell: str, trial: int, success: bool, steps: int, stage: str | None, start: float,
            query_s: list[float], sim_s: float, infos: list) -> EpisodeRecord:
    return EpisodeRecord(
        cell=cell, axis=world.axis, trial=trial, success=success, steps=steps, failure_stage=stage,
        wall_s=round(time.perf_counter() - start, 3), queries=len(query_s),
        query_ms_median=round(float(np.median(query_s)) * 1e3, 3) if query_s else None,
        sim_ms_per_step=round(sim_s / max(steps, 1) * 1e3, 3), grounding=world.grounding, reguide=infos)


def summarised(record: EpisodeRecord, method: str) -> EpisodeRecord:
    """A benchmark's record of a run record: the method, and what the report reads of the
    replies' maps in place of the maps."""
    rest = {k: v for k, v in record.items() if k != "reguide"}
    return EpisodeRecord(**rest, method=method, **summarise(record["reguide"]))


def summarise(replies: list[dict | None]) -> dict:
    """What the report reads of an episode's reply infos: transports started, replans under
    transport by cause, guidance time per replan, the mode of each replan, the first hand-back's
    stage and the replans the replacement study replaced."""
    infos = [i for i in replies if i]
    unguided = Counter(i.get("cause") for i in infos if "derived_episode" in i and not i.get("derived"))
    return {
        "transports": sum("started" in i.get("event", "") for i in infos),
        "causes": dict(Counter(i["cause"] for i in infos if i.get("mode") == "transport")),
        "guidance_ms": [i.get("guidance_ms", 0.0) for i in infos],
        "timeline": [i.get("mode", "") for i in infos],
        "triggers": [i.get("trigger") or trigger(i["cause"]) if i.get("mode") == "transport" else "" for i in infos],
        "first_hand_back": next((i["first_hand_back"] for i in infos if "first_hand_back" in i), None),
        "replaced_replans": sum("replaced" in i for i in infos),
        "derived": next((i["derived"] for i in infos if i.get("derived")), None),
        "derived_cause": unguided.most_common(1)[0][0] if unguided else None,
    }


def trigger(cause: str) -> str:
    """The mechanism id of a cause: its last ``(S4)``-like tag, or ``other`` (a reply's own
    ``trigger`` says it since the engine's triggers became an enum; older runs have only this)."""
    ids = re.findall(r"\(([SGAU]\d+)\)", cause)
    return ids[-1] if ids else "other"


def read_log(path: Path, skip: int = 0) -> list[EpisodeRecord]:
    """The records of an ``episodes.jsonl`` after its first `skip` lines; a torn last line (a
    run killed while writing it) is dropped, and a line that is not a record names its line."""
    lines = path.read_text().splitlines()[skip:]
    records = []
    for n, line in enumerate(lines, start=skip + 1):
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            if n == skip + len(lines):
                break
            raise SimInputError(f"{path}, line {n}: not JSON") from None
        missing = sorted((REQUIRED | {"method"}) - (set(r) if isinstance(r, dict) else set()))
        if missing:
            raise SimInputError(f"{path}, line {n}: not an episode record (no {', '.join(missing)})")
        records.append(r)
    return records
