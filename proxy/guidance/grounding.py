"""The side channel read into typed values (docs/side-channel.md).

`parse` returns a `Grounding` or raises `GroundingError` with a reason; the engine turns that
reason into a pass-through decision, never an exception to the client.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from stats.model import Clause
from stats.schema import Shape

from ..errors import ProxyError
from . import rot as R


class GroundingError(ProxyError):
    """The side channel lacks what guidance needs, or holds something malformed."""


class Entity(NamedTuple):
    name: str
    kind: str
    pos: np.ndarray          # centre of its axis-aligned box, world [m]
    quat: np.ndarray         # orientation (w, x, y, z), world
    half: np.ndarray         # half-extents of that box [m]
    joint: str
    shape: Shape | None      # the geometric identity descriptor (G2), where the side channel gives one
    cls: str | None

    @property
    def movable(self) -> bool:
        return self.joint in ("free", "slide", "hinge")

    @property
    def rot(self) -> np.ndarray:
        """Orientation as a 3x3 matrix (computed when asked: most entities never are)."""
        return R.from_quat(self.quat)


@dataclass(frozen=True)
class Grounding:
    episode: str | None
    step: int | None
    ee_pos: np.ndarray
    ee_rot: np.ndarray       # 3x3 world
    gripper: float
    entities: dict[str, Entity]
    clauses: tuple[Clause, ...]
    joints: np.ndarray | None = None  # the arm's joint positions, for the joint profile [rad or m]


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


QUAT_NORM = (0.5, 2.0)
"""A quaternion whose norm lies outside this is refused, not normalised: it is not a rotation
that lost precision on the way, it is something else."""


def _quat(v: np.ndarray, what: str) -> np.ndarray:
    norm = math.sqrt(float(v @ v))
    if not QUAT_NORM[0] < norm < QUAT_NORM[1]:
        raise GroundingError(f"{what} is not a unit quaternion (norm {norm:.3g})")
    return R.from_quat(v)


def _culprit(raw: list) -> None:
    """Raise the error that names the first malformed entity."""
    for e in raw:
        d = {"pos": e.get("pos"), "quat": e.get("quat", [1, 0, 0, 0]), "half_extents": e.get("half_extents")}
        for key, n in (("pos", 3), ("quat", 4), ("half_extents", 3)):
            if d[key] is None:
                raise GroundingError(f"entity {e['name']!r}: missing {key}")
            try:
                _vec(d, key, n)
            except GroundingError as exc:
                raise GroundingError(f"entity {e['name']!r}: {exc}") from None
    raise GroundingError("reguide/entities could not be read")


def _shape(e: dict) -> Shape | None:
    """An entity's descriptor: a map of `height`, two `widths` and optionally `top_fill`."""
    shape = e.get("shape")
    if not isinstance(shape, dict):
        return None
    try:
        widths = tuple(float(w) for w in shape["widths"])
        out = Shape(float(shape["height"]), widths, float(shape.get("top_fill", 1.0)))
    except (KeyError, TypeError, ValueError):
        out = None
    if out is None or len(widths) != 2 or not math.isfinite(out.height + sum(widths) + out.top_fill):
        raise GroundingError(f"entity {e['name']!r}: shape must hold a height, two widths and optionally a top_fill")
    return out


def parse(side: Mapping[str, Any]) -> Grounding:
    """Read the `reguide/*` keys of one observation."""
    ee_pos = _vec(side, "reguide/ee_pos", 3)
    ee_rot = _quat(_vec(side, "reguide/ee_quat", 4), "reguide/ee_quat")
    gripper = float(_vec(side, "reguide/gripper", 1)[0])
    raw = side.get("reguide/entities")
    if not isinstance(raw, list) or not raw:
        raise GroundingError("missing reguide/entities (a list of entity maps)")
    for i, e in enumerate(raw):
        if not isinstance(e, dict) or not isinstance(e.get("name"), str):
            raise GroundingError(f"reguide/entities[{i}] is not a map with a name")
    try:  # all entities at once; on any trouble, entity by entity to name the culprit
        pos = np.asarray([e["pos"] for e in raw], dtype=float)
        quat = np.asarray([e.get("quat", (1.0, 0.0, 0.0, 0.0)) for e in raw], dtype=float)
        half = np.abs(np.asarray([e["half_extents"] for e in raw], dtype=float))
        n = len(raw)
        ok = (pos.shape == (n, 3) and quat.shape == (n, 4) and half.shape == (n, 3)
              and math.isfinite(float(pos.sum() + quat.sum() + half.sum())))
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        _culprit(raw)
    q2 = np.einsum("ij,ij->i", quat, quat)
    off = (q2 <= QUAT_NORM[0] ** 2) | (q2 >= QUAT_NORM[1] ** 2)
    if np.any(off):
        bad = raw[int(np.argmax(off))]["name"]
        raise GroundingError(f"entity {bad!r} quat is not a unit quaternion")
    entities: dict[str, Entity] = {}
    for i, e in enumerate(raw):
        entities[e["name"]] = Entity(e["name"], str(e.get("kind", "object")), pos[i], quat[i], half[i],
                                     str(e.get("joint", "none")), _shape(e), e.get("class"))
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
        clauses.append(Clause(c["object"], c["destination"], relation=str(c.get("relation", "on"))))
    step = side.get("reguide/step")
    joints = None
    if side.get("reguide/joints") is not None:
        try:
            joints = np.asarray(side["reguide/joints"], dtype=float).ravel()
        except (TypeError, ValueError):
            raise GroundingError("reguide/joints must be numbers") from None
        if not np.all(np.isfinite(joints)):
            raise GroundingError("reguide/joints must be finite")
    return Grounding(side.get("reguide/episode") if isinstance(side.get("reguide/episode"), str) else None,
                     int(step) if isinstance(step, (int, np.integer)) else None, ee_pos, ee_rot, gripper, entities,
                     tuple(clauses), joints)
