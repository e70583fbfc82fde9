"""The in-memory demonstration model every reader produces and the miner consumes.

Per frame: time, end-effector (TCP) pose, gripper opening, commanded action, entity poses;
per demonstration: task, instruction, clauses, entity metadata. Frames are in order; frame t
is the state before action t. Units: metres, radians, seconds; quaternions (w, x, y, z).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import StatsInputError


@dataclass(frozen=True)
class EntityMeta:
    """What is known of an entity. `pos` in the frames is the centre of its axis-aligned box.

    half_extents: of that world box at the first frame [m]. half_extents_local: of the box in
    the entity's own frame (defaults to half_extents). shape: the descriptor (height, widths,
    top_fill) when measured. cls: the destination class of a fixture. regions: name ->
    (centre, half-extents) of its destination areas at the first frame, world [m].
    """

    name: str
    kind: str
    type: str
    joint: str
    half_extents: np.ndarray
    half_extents_local: np.ndarray
    shape: dict | None = None
    cls: str | None = None
    regions: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    @property
    def movable(self) -> bool:
        return self.joint in ("free", "slide", "hinge")


@dataclass(frozen=True)
class Clause:
    """One goal clause, the same type in the simulator, the statistics and the guidance:
    relocate (or push) `object` onto or into `destination`. Where the destination is a fixture
    with several areas, `region` names the area; in the side channel the destination is the
    area's own entity (``fixture/area``) and `region` is None. `relation`: on, in or
    push_toward."""

    object: str
    destination: str
    region: str | None = None
    relation: str = "on"

    @property
    def push(self) -> bool:
        return self.relation == PUSH


PUSH = "push_toward"
"""The relation of a push clause: the object's centre is to come to rest over the destination."""


@dataclass(frozen=True)
class Demo:
    """One demonstration. Arrays: time (T,), ee_pos (T, 3), ee_quat (T, 4), gripper (T,),
    actions (T, 7), entity_pos (T, E, 3), entity_quat (T, E, 4), entities in `entities` order."""

    id: str
    source: str
    task: str
    instruction: str
    clauses: tuple[Clause, ...]
    entities: tuple[EntityMeta, ...]
    time: np.ndarray
    ee_pos: np.ndarray
    ee_quat: np.ndarray
    gripper: np.ndarray
    actions: np.ndarray
    entity_pos: np.ndarray
    entity_quat: np.ndarray
    scene: str = ""
    first_frame: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.time)
        checks = {"ee_pos": (n, 3), "ee_quat": (n, 4), "gripper": (n,), "actions": (n, 7),
                  "entity_pos": (n, len(self.entities), 3), "entity_quat": (n, len(self.entities), 4)}
        if n < 2:
            raise StatsInputError(self.source, f"has {n} frames; at least 2 are needed", self.id, "time")
        for name, shape in checks.items():
            value = getattr(self, name)
            if value.shape != shape:
                raise StatsInputError(self.source, f"shape {value.shape}, expected {shape}", self.id, name)
            if not np.all(np.isfinite(value)):
                raise StatsInputError(self.source, "holds NaN or infinite values", self.id, name)
        if np.any(np.diff(self.time) <= 0):
            raise StatsInputError(self.source, "times do not increase", self.id, "time")
        names = [e.name for e in self.entities]
        for c in self.clauses:
            for role, name in (("object", c.object), ("destination", c.destination)):
                if name not in names:
                    raise StatsInputError(self.source, f"clause {role} {name!r} is not an entity ({', '.join(names)})",
                                          self.id, "clauses")

    def index(self, name: str) -> int:
        for i, e in enumerate(self.entities):
            if e.name == name:
                return i
        raise KeyError(name)

    def entity(self, name: str) -> EntityMeta:
        return self.entities[self.index(name)]

    @property
    def dt(self) -> float:
        return float(np.median(np.diff(self.time)))
