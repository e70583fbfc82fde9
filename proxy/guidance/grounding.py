"""The side channel read into typed values (shared/design/side-channel.md).

`parse` returns a `Grounding` or raises `GroundingError` with a reason; the engine turns that
reason into a pass-through decision, never an exception to the client.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..errors import ProxyError
from . import rot as R


class GroundingError(ProxyError):
    """The side channel lacks what guidance needs, or holds something malformed."""


@dataclass(frozen=True)
class Entity:
    name: str
    kind: str
    pos: np.ndarray          # centre of its axis-aligned box, world [m]
    quat: np.ndarray         # orientation (w, x, y, z), world
    half: np.ndarray         # half-extents of that box [m]
    joint: str
    shape: dict | None
    cls: str | None

    @property
    def movable(self) -> bool:
        return self.joint in ("free", "slide", "hinge")

    @property
    def rot(self) -> np.ndarray:
        """Orientation as a 3x3 matrix (computed when asked: most entities never are)."""
        return R.from_quat(self.quat)


@dataclass(frozen=True)
class Clause:
    object: str
    destination: str
    relation: str


@dataclass(frozen=True)
class Grounding:
    episode: str | None
    step: int | None
    ee_pos: np.ndarray
    ee_rot: np.ndarray       # 3x3 world
    gripper: float
    entities: dict[str, Entity]
    clauses: tuple[Clause, ...]


def _vec(side: Mapping, key: str, n: int) -> np.ndarray:
    if key not in side:
        raise GroundingError(f"missing {key}")
    try:
        v = np.asarray(side[key], dtype=float).ravel()
    except (TypeError, ValueError):
        raise GroundingError(f"{key} must be {n} numbers") from None
    if v.shape != (n,) or not math.isfinite(float(v.sum())):
        raise GroundingError(f"{key} must be {n} finite numbers, got shape {v.shape}")
    return v


def _quat(v: np.ndarray, what: str) -> np.ndarray:
    norm = math.sqrt(float(v @ v))
    if not 0.5 < norm < 2.0:
        raise GroundingError(f"{what} is not a unit quaternion (norm {norm:.3g})")
    return R.from_quat(v)


def parse(side: Mapping[str, Any]) -> Grounding:
    """Read the `reguide/*` keys of one observation."""
    ee_pos = _vec(side, "reguide/ee_pos", 3)
    ee_rot = _quat(_vec(side, "reguide/ee_quat", 4), "reguide/ee_quat")
    gripper = float(_vec(side, "reguide/gripper", 1)[0])
    raw = side.get("reguide/entities")
    if not isinstance(raw, list) or not raw:
        raise GroundingError("missing reguide/entities (a list of entity maps)")
    entities: dict[str, Entity] = {}
    for i, e in enumerate(raw):
        if not isinstance(e, dict) or not isinstance(e.get("name"), str):
            raise GroundingError(f"reguide/entities[{i}] is not a map with a name")
        d = {"reguide/pos": e.get("pos"), "reguide/quat": e.get("quat", [1, 0, 0, 0]), "reguide/half": e.get("half_extents")}
        try:
            pos, quat, half = _vec(d, "reguide/pos", 3), _vec(d, "reguide/quat", 4), _vec(d, "reguide/half", 3)
        except GroundingError as exc:
            raise GroundingError(f"entity {e['name']!r}: {exc}".replace("reguide/", "")) from None
        shape = e.get("shape") if isinstance(e.get("shape"), dict) else None
        q2 = float(quat @ quat)
        if not 0.25 < q2 < 4.0:
            raise GroundingError(f"entity {e['name']!r} quat is not a unit quaternion")
        entities[e["name"]] = Entity(e["name"], str(e.get("kind", "object")), pos, quat, np.abs(half),
                                     str(e.get("joint", "none")), shape, e.get("class"))
    task = side.get("reguide/task")
    if not isinstance(task, dict) or not isinstance(task.get("clauses"), list) or not task["clauses"]:
        raise GroundingError("missing reguide/task with a non-empty clauses list")
    clauses = []
    for c in task["clauses"]:
        if not isinstance(c, dict):
            raise GroundingError("a reguide/task clause is not a map")
        for role in ("object", "destination"):
            if c.get(role) not in entities:
                raise GroundingError(f"clause {role} {c.get(role)!r} is not an entity of the scene")
        clauses.append(Clause(c["object"], c["destination"], str(c.get("relation", "on"))))
    step = side.get("reguide/step")
    return Grounding(side.get("reguide/episode") if isinstance(side.get("reguide/episode"), str) else None,
                     int(step) if isinstance(step, (int, np.integer)) else None, ee_pos, ee_rot, gripper, entities,
                     tuple(clauses))
