"""What the simulated world is made of: object types and destination classes, as plain data.

Each type is a list of primitive parts in the object's own frame (z up, origin at the centre
of its footprint on the surface it rests on), so that a scene can build it with MjSpec, the
demonstrator can know where to hold it, and its geometric identity can be measured. Names are
for people: identity in ReGuide is decided by geometry, never by these names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class Part:
    """One primitive: ``kind`` is box (size = half-extents), cylinder (radius, half-height) or
    sphere (radius); `pos` is its centre in the parent frame [m], `yaw` its turn about z [rad]."""

    kind: str
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float = 0.0
    rgba: tuple[float, float, float, float] | None = None
    collide: bool = True


@dataclass(frozen=True)
class ObjectType:
    """A movable object. `grasp` is where the fingertip centre goes to hold it, in the object
    frame [m], with `grasp_yaw` the turn of the closing axis about z [rad] (0: closing along
    the object's y axis). `mass` [kg]. A `round` type looks the same at every turn about its
    vertical axis, so nobody who sees it can tell its yaw: the demonstrator holds it in the
    table's frame."""

    name: str
    parts: tuple[Part, ...]
    grasp: tuple[float, float, float]
    grasp_yaw: float = 0.0
    mass: float = 0.15
    rgba: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)
    round: bool = False

    @property
    def half_extents(self) -> np.ndarray:
        """Half-extents of the axis-aligned box around the parts, object frame [m]."""
        lo, hi = _bounds(self.parts)
        return (hi - lo) / 2

    @property
    def height(self) -> float:
        return float(_bounds(self.parts)[1][2])


@dataclass(frozen=True)
class FixtureClass:
    """A destination body. `regions` name the areas an object can be put on or in, each an
    axis-aligned box in the fixture frame (centre, half-extents) [m]; `relation` is ``on`` or
    ``in``; `side_approach` marks classes reached horizontally (a shelf compartment)."""

    name: str
    parts: tuple[Part, ...]
    regions: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]]
    """Region name -> (centre, half-extents); the bottom face of each box is the supporting surface."""
    relation: str = "on"
    side_approach: bool = False
    movable: bool = False
    mass: float = 0.5

    @property
    def half_extents(self) -> np.ndarray:
        lo, hi = _bounds(self.parts)
        return (hi - lo) / 2

    @property
    def centre(self) -> np.ndarray:
        """Centre of the axis-aligned box around the parts, fixture frame [m]."""
        lo, hi = _bounds(self.parts)
        return (hi + lo) / 2


def _bounds(parts: tuple[Part, ...]) -> tuple[np.ndarray, np.ndarray]:
    los, his = [], []
    for p in parts:
        if p.kind == "box":
            c, s = math.cos(p.yaw), math.sin(p.yaw)
            hx = abs(c) * p.size[0] + abs(s) * p.size[1]
            hy = abs(s) * p.size[0] + abs(c) * p.size[1]
            half = np.array([hx, hy, p.size[2]])
        elif p.kind == "cylinder":
            half = np.array([p.size[0], p.size[0], p.size[1]])
        else:
            half = np.full(3, p.size[0])
        los.append(np.asarray(p.pos) - half)
        his.append(np.asarray(p.pos) + half)
    return np.min(los, axis=0), np.max(his, axis=0)


def _ring(radius: float, height: float, thickness: float, segments: int, z0: float, rgba=None) -> tuple[Part, ...]:
    """Walls of a round container as `segments` boxes on a circle."""
    seg = 2 * radius * math.tan(math.pi / segments) * 1.02
    return tuple(
        Part("box", (thickness / 2, seg / 2, height / 2),
             (radius * math.cos(a), radius * math.sin(a), z0 + height / 2), yaw=a, rgba=rgba)
        for a in (2 * math.pi * k / segments for k in range(segments))
    )


def _walls(hx: float, hy: float, height: float, t: float, z0: float, rgba=None) -> tuple[Part, ...]:
    """Four walls of a rectangular container of outer half-sizes (hx, hy)."""
    z = z0 + height / 2
    return (
        Part("box", (hx, t / 2, height / 2), (0, hy - t / 2, z), rgba=rgba),
        Part("box", (hx, t / 2, height / 2), (0, -hy + t / 2, z), rgba=rgba),
        Part("box", (t / 2, hy - t, height / 2), (hx - t / 2, 0, z), rgba=rgba),
        Part("box", (t / 2, hy - t, height / 2), (-hx + t / 2, 0, z), rgba=rgba),
    )


def _bowl(rgba) -> ObjectType:
    r, wall_h, t = 0.055, 0.045, 0.006
    parts = (Part("cylinder", (0.035, 0.004), (0, 0, 0.004), rgba=rgba),) + _ring(r, wall_h, t, 14, 0.004, rgba)
    return ObjectType("bowl", parts, grasp=(r, 0.0, 0.03), grasp_yaw=math.pi / 2, mass=0.12, rgba=rgba,
                      round=True)


OBJECTS: dict[str, ObjectType] = {t.name: t for t in (
    _bowl((0.08, 0.08, 0.08, 1)),
    replace(_bowl((0.93, 0.93, 0.9, 1)), name="white_bowl"),
    ObjectType("mug", (Part("cylinder", (0.032, 0.04), (0, 0, 0.04)),
                       Part("box", (0.012, 0.005, 0.025), (0.042, 0, 0.045))),
               grasp=(0.0, 0.0, 0.055), mass=0.15, rgba=(0.95, 0.95, 0.95, 1), round=True),
    ObjectType("bottle", (Part("cylinder", (0.03, 0.065), (0, 0, 0.065)),
                          Part("cylinder", (0.014, 0.03), (0, 0, 0.16))),
               grasp=(0.0, 0.0, 0.16), mass=0.2, rgba=(0.35, 0.05, 0.1, 1), round=True),
    ObjectType("can", (Part("cylinder", (0.033, 0.05), (0, 0, 0.05)),),
               grasp=(0.0, 0.0, 0.07), mass=0.15, rgba=(0.85, 0.2, 0.1, 1), round=True),
    ObjectType("carton", (Part("box", (0.035, 0.035, 0.09), (0, 0, 0.09)),),
               grasp=(0.0, 0.0, 0.15), mass=0.18, rgba=(0.92, 0.92, 0.85, 1)),
    ObjectType("book", (Part("box", (0.05, 0.03, 0.0125), (0, 0, 0.0125)),),
               grasp=(0.0, 0.0, 0.01), mass=0.1, rgba=(0.9, 0.8, 0.1, 1)),
    ObjectType("block", (Part("box", (0.02, 0.02, 0.02), (0, 0, 0.02)),),
               grasp=(0.0, 0.0, 0.012), mass=0.05, rgba=(0.1, 0.5, 0.9, 1)),
    ObjectType("cheese_box", (Part("box", (0.03, 0.022, 0.016), (0, 0, 0.016)),),
               grasp=(0.0, 0.0, 0.01), mass=0.08, rgba=(0.3, 0.4, 0.9, 1)),
    ObjectType("cereal_box", (Part("box", (0.045, 0.02, 0.06), (0, 0, 0.06)),),
               grasp=(0.0, 0.0, 0.09), mass=0.12, rgba=(0.95, 0.55, 0.1, 1)),
    ObjectType("jar", (Part("cylinder", (0.028, 0.03), (0, 0, 0.03)),
                       Part("cylinder", (0.031, 0.008), (0, 0, 0.068))),
               grasp=(0.0, 0.0, 0.055), mass=0.12, rgba=(0.55, 0.3, 0.15, 1), round=True),
    ObjectType("pudding", (Part("box", (0.025, 0.025, 0.022), (0, 0, 0.022)),),
               grasp=(0.0, 0.0, 0.014), mass=0.06, rgba=(0.35, 0.2, 0.1, 1)),
)}
"""Movable object types (12: the white bowl is the bowl in another colour). Grasp points are
set by hand, for the demonstrator only."""


def _cabinet_drawer() -> FixtureClass:
    wood = (0.55, 0.35, 0.2, 1)
    body = (Part("box", (0.1, 0.1, 0.1), (0, 0.1, 0.1), rgba=wood),)
    # The open top drawer sticks out towards -y, its floor at z=0.12, walls 0.05 high.
    floor = Part("box", (0.085, 0.07, 0.005), (0, -0.06, 0.125), rgba=wood)
    walls = _walls(0.09, 0.075, 0.05, 0.008, 0.13, wood)
    walls = tuple(Part(p.kind, p.size, (p.pos[0], p.pos[1] - 0.06, p.pos[2]), p.yaw, p.rgba) for p in walls)
    return FixtureClass("drawer", body + (floor,) + walls,
                        regions={"top_drawer": ((0, -0.06, 0.16), (0.07, 0.055, 0.03))}, relation="in", mass=5.0)


def _shelf() -> FixtureClass:
    """An open-fronted shelf: the board is reached from the front (-y), under a top board."""
    wood = (0.45, 0.3, 0.2, 1)
    top = 0.42
    parts = (
        Part("box", (0.12, 0.09, 0.005), (0, 0, 0.005), rgba=wood),          # base board
        Part("box", (0.12, 0.09, 0.005), (0, 0, 0.085), rgba=wood),          # the shelf board
        Part("box", (0.12, 0.09, 0.005), (0, 0, top), rgba=wood),            # top board
        Part("box", (0.005, 0.09, top / 2), (-0.115, 0, top / 2), rgba=wood),
        Part("box", (0.005, 0.09, top / 2), (0.115, 0, top / 2), rgba=wood),
        Part("box", (0.12, 0.005, top / 2), (0, 0.085, top / 2), rgba=wood),  # back
    )
    return FixtureClass("shelf", parts, regions={"shelf_board": ((0, -0.01, 0.11), (0.09, 0.06, 0.02))},
                        relation="on", side_approach=True, mass=5.0)


FIXTURES: dict[str, FixtureClass] = {f.name: f for f in (
    FixtureClass("plate", (Part("cylinder", (0.075, 0.006), (0, 0, 0.006), rgba=(0.95, 0.95, 0.95, 1)),
                           Part("cylinder", (0.05, 0.0015), (0, 0, 0.0135), rgba=(0.85, 0.85, 0.9, 1), collide=False)),
                 regions={"plate": ((0, 0, 0.032), (0.06, 0.06, 0.02))}, relation="on", movable=True, mass=0.3),
    FixtureClass("basket", (Part("box", (0.1, 0.08, 0.004), (0, 0, 0.004), rgba=(0.7, 0.55, 0.3, 1)),)
                 + _walls(0.1, 0.08, 0.07, 0.008, 0.008, (0.7, 0.55, 0.3, 1)),
                 regions={"basket": ((0, 0, 0.048), (0.085, 0.065, 0.04))}, relation="in", movable=True, mass=0.4),
    FixtureClass("tray", (Part("box", (0.11, 0.08, 0.004), (0, 0, 0.004), rgba=(0.2, 0.45, 0.3, 1)),)
                 + _walls(0.11, 0.08, 0.015, 0.006, 0.008, (0.2, 0.45, 0.3, 1)),
                 regions={"tray": ((0, 0, 0.028), (0.095, 0.065, 0.02))}, relation="on", movable=True, mass=0.3),
    FixtureClass("stove", (Part("box", (0.13, 0.1, 0.025), (0, 0, 0.025), rgba=(0.15, 0.15, 0.15, 1)),
                           Part("cylinder", (0.05, 0.002), (-0.06, 0, 0.052), rgba=(0.7, 0.1, 0.05, 1)),
                           Part("cylinder", (0.04, 0.002), (0.07, 0.02, 0.052), rgba=(0.4, 0.4, 0.4, 1))),
                 regions={"burner": ((-0.06, 0, 0.074), (0.05, 0.05, 0.02))}, relation="on", mass=5.0),
    _cabinet_drawer(),
    _shelf(),
    FixtureClass("zone", (Part("box", (0.06, 0.06, 0.0008), (0, 0, 0.0008), rgba=(0.95, 0.75, 0.1, 1), collide=False),),
                 regions={"zone": ((0, 0, 0.03), (0.05, 0.05, 0.03))}, relation="push_toward", mass=1.0),
)}
"""Destination classes (7): plate, basket, tray, stove burner, open cabinet drawer, shelf, and a
marked zone of the table that objects are pushed into."""
