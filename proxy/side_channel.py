"""The ``reguide/*`` side channel as one typed value, with its encoder and its parser
(docs/side-channel.md).

`SideChannel` is what every producer builds (the simulated, LIBERO and robot clients, the
proxy's own derivation from a client profile) and what the guidance core reads. `to_wire`
gives the observation keys a client sends; `SideChannel.from_wire` reads them back, or raises
`GroundingError` with a reason, which the engine turns into a pass-through decision, never an
exception to the client. `from_wire(x.to_wire())` holds the same values as `x`.

Units: metres, radians. World frame, z up. Quaternions (w, x, y, z).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from perception.camera import quat_matrix
from perception.errors import GroundingError
from stats.model import Clause
from stats.schema import Shape

__all__ = ["Entity", "GroundingError", "KEYS", "PREFIX", "SideChannel", "quat_matrix", "scene_keys", "shape_of"]

PREFIX = "reguide/"
"""Observation keys with this prefix are for the proxy and never reach the policy server."""
KEYS = ("episode", "step", "ee_pos", "ee_quat", "joints", "gripper", "entities", "task")
"""The keys of the side channel, without the prefix."""
QUAT_NORM = (0.5, 2.0)
"""A quaternion whose norm lies outside this is refused, not normalised: it is not a rotation
that lost precision on the way, it is something else."""
IDENTITY = (1.0, 0.0, 0.0, 0.0)


class Entity(NamedTuple):
    """One entity of the scene (an object, a fixture, or a region of a fixture)."""

    name: str
    kind: str                # object, fixture or region
    pos: np.ndarray          # centre of its axis-aligned box, world [m], (3,)
    quat: np.ndarray         # orientation (w, x, y, z), world, (4,)
    half: np.ndarray         # half-extents of that box, world axes [m], (3,)
    joint: str = "none"      # free, slide, hinge or none
    shape: Shape | None = None   # the geometric identity descriptor (G2), where the producer has one
    cls: str | None = None   # the destination class of a fixture or region
    half_turn: bool = False  # its yaw is known only up to a half turn (a footprint seen, not a front: G1)

    @property
    def movable(self) -> bool:
        return self.joint in ("free", "slide", "hinge")

    @property
    def rot(self) -> np.ndarray:
        """Orientation as a 3x3 matrix (computed when asked: most entities never are)."""
        return quat_matrix(self.quat)

    def to_wire(self) -> dict[str, Any]:
        out = {"name": self.name, "kind": self.kind, "pos": np.asarray(self.pos, dtype=float),
               "quat": np.asarray(self.quat, dtype=float), "half_extents": np.asarray(self.half, dtype=float),
               "joint": self.joint}
        if self.shape is not None:
            out["shape"] = {"height": float(self.shape.height), "widths": [float(w) for w in self.shape.widths],
                            "top_fill": float(self.shape.top_fill)}
        if self.cls is not None:
            out["class"] = self.cls
        if self.half_turn:
            out["half_turn"] = True
        return out


def shape_of(value: Mapping | Shape | None) -> Shape | None:
    """A `Shape` from the side channel's map (``height``, ``widths``, ``top_fill``), or None."""
    if value is None or isinstance(value, Shape):
        return value
    return Shape(float(value["height"]), tuple(float(w) for w in value["widths"]), float(value.get("top_fill", 1.0)))


@dataclass(frozen=True)
class SideChannel:
    """The side channel of one observation. `ee_rot` is `ee_quat` as a matrix, computed once.

    `entities` by name, in the order they were given; `clauses` the instructed task, each
    naming entities of `entities`; `joints` the arm's joint positions for the joint profile."""

    ee_pos: np.ndarray                 # tool centre point, world [m], (3,)
    ee_quat: np.ndarray                # tool orientation (w, x, y, z), world, (4,)
    gripper: float                     # finger opening [m], 0 closed
    entities: dict[str, Entity]
    clauses: tuple[Clause, ...]
    episode: str | None = None
    step: int | None = None
    joints: np.ndarray | None = None   # [rad or m], (n,)
    ee_rot: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "ee_rot", quat_matrix(self.ee_quat))

    @staticmethod
    def of(ee_pos, ee_quat, gripper: float, entities: Iterable[Entity], clauses: Iterable[Clause],
           episode: str | None = None, step: int | None = None, joints=None) -> SideChannel:
        """A side channel from a producer's values (any sequences; entities in a list)."""
        return SideChannel(np.asarray(ee_pos, dtype=float), np.asarray(ee_quat, dtype=float), float(gripper),
                           {e.name: e for e in entities}, tuple(clauses), episode,
                           None if step is None else int(step),
                           None if joints is None else np.asarray(joints, dtype=float))

    def to_wire(self) -> dict[str, Any]:
        """The ``reguide/*`` keys of an observation (openpi-encodable values); without entities
        or clauses, their keys are left out (a client that sends its kinematics alone)."""
        out: dict[str, Any] = {}
        if self.episode is not None:
            out[PREFIX + "episode"] = self.episode
        if self.step is not None:
            out[PREFIX + "step"] = self.step
        out[PREFIX + "ee_pos"] = np.asarray(self.ee_pos, dtype=float)
        out[PREFIX + "ee_quat"] = np.asarray(self.ee_quat, dtype=float)
        if self.joints is not None:
            out[PREFIX + "joints"] = np.asarray(self.joints, dtype=float)
        out[PREFIX + "gripper"] = np.array([self.gripper], dtype=float)
        return out | scene_keys(self.entities.values(), self.clauses)

    @staticmethod
    def from_wire(side: Mapping[str, Any]) -> SideChannel:
        """Read the ``reguide/*`` keys of one observation; `GroundingError` says what is missing
        or malformed."""
        return _parse(side)


def scene_keys(entities: Iterable[Entity], clauses: Iterable[Clause]) -> dict[str, Any]:
    """The ``reguide/entities`` and ``reguide/task`` keys alone, each left out when empty: for a
    producer whose kinematics another part of the client sends (the robot's grounding hook)."""
    out: dict[str, Any] = {}
    entities = [e.to_wire() for e in entities]
    if entities:
        out[PREFIX + "entities"] = entities
    clauses = [{"object": c.object, "destination": c.destination, "relation": c.relation} for c in clauses]
    if clauses:
        out[PREFIX + "task"] = {"clauses": clauses}
    return out


# -- the parser ------------------------------------------------------------------------------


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


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    norm = math.sqrt(float(v @ v))
    if not QUAT_NORM[0] < norm < QUAT_NORM[1]:
        raise GroundingError(f"{what} is not a unit quaternion (norm {norm:.3g})")
    return v


def _culprit(raw: list) -> None:
    """Raise the error that names the first malformed entity."""
    for e in raw:
        d = {"pos": e.get("pos"), "quat": e.get("quat", IDENTITY), "half_extents": e.get("half_extents")}
        for key, n in (("pos", 3), ("quat", 4), ("half_extents", 3)):
            if d[key] is None:
                raise GroundingError(f"entity {e['name']!r}: missing {key}")
            try:
                _vec(d, key, n)
            except GroundingError as exc:
                raise GroundingError(f"entity {e['name']!r}: {exc}") from None
    raise GroundingError(f"{PREFIX}entities could not be read")


def _shape(e: dict) -> Shape | None:
    """An entity's descriptor: a map of `height`, two `widths` and optionally `top_fill`."""
    shape = e.get("shape")
    if not isinstance(shape, dict):
        return None
    try:
        out = shape_of(shape)
    except (KeyError, TypeError, ValueError):
        out = None
    if out is None or len(out.widths) != 2 or not math.isfinite(out.height + sum(out.widths) + out.top_fill):
        raise GroundingError(f"entity {e['name']!r}: shape must hold a height, two widths and optionally a top_fill")
    return out


def _entities(raw) -> dict[str, Entity]:
    if not isinstance(raw, list) or not raw:
        raise GroundingError(f"missing {PREFIX}entities (a list of entity maps)")
    for i, e in enumerate(raw):
        if not isinstance(e, dict) or not isinstance(e.get("name"), str):
            raise GroundingError(f"{PREFIX}entities[{i}] is not a map with a name")
    try:  # all entities at once; on any trouble, entity by entity to name the culprit
        pos = np.asarray([e["pos"] for e in raw], dtype=float)
        quat = np.asarray([e.get("quat", IDENTITY) for e in raw], dtype=float)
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
    return {e["name"]: Entity(e["name"], str(e.get("kind", "object")), pos[i], quat[i], half[i],
                              str(e.get("joint", "none")), _shape(e), e.get("class"), _half_turn(e))
            for i, e in enumerate(raw)}


def _half_turn(e: dict) -> bool:
    value = e.get("half_turn", False)
    if not isinstance(value, bool):
        raise GroundingError(f"entity {e['name']!r}: half_turn must be true or false")
    return value


def _clauses(task, entities: Mapping[str, Entity]) -> tuple[Clause, ...]:
    if not isinstance(task, dict) or not isinstance(task.get("clauses"), list) or not task["clauses"]:
        raise GroundingError(f"missing {PREFIX}task with a non-empty clauses list")
    clauses = []
    for c in task["clauses"]:
        if not isinstance(c, dict):
            raise GroundingError(f"a {PREFIX}task clause is not a map")
        for role in ("object", "destination"):
            if c.get(role) not in entities:
                raise GroundingError(f"clause {role} {c.get(role)!r} is not an entity of the scene")
        clauses.append(Clause(c["object"], c["destination"], relation=str(c.get("relation", "on"))))
    return tuple(clauses)


def _joints(side: Mapping) -> np.ndarray | None:
    if side.get(PREFIX + "joints") is None:
        return None
    try:
        joints = np.asarray(side[PREFIX + "joints"], dtype=float).ravel()
    except (TypeError, ValueError):
        raise GroundingError(f"{PREFIX}joints must be numbers") from None
    if not np.all(np.isfinite(joints)):
        raise GroundingError(f"{PREFIX}joints must be finite")
    return joints


def _parse(side: Mapping[str, Any]) -> SideChannel:
    ee_pos = _vec(side, PREFIX + "ee_pos", 3)
    ee_quat = _unit(_vec(side, PREFIX + "ee_quat", 4), PREFIX + "ee_quat")
    gripper = float(_vec(side, PREFIX + "gripper", 1)[0])
    entities = _entities(side.get(PREFIX + "entities"))
    clauses = _clauses(side.get(PREFIX + "task"), entities)
    episode, step = side.get(PREFIX + "episode"), side.get(PREFIX + "step")
    return SideChannel(ee_pos, ee_quat, gripper, entities, clauses,
                       episode if isinstance(episode, str) else None,
                       int(step) if isinstance(step, (int, np.integer)) and not isinstance(step, bool) else None,
                       _joints(side))
