"""The carry stage's geometry: destination commitment (S5), placement target (G5), the height
the held object follows (G7), and the landing test of the carry hand-back (G8).

Destination statistics are pooled per class (the fixture's declared class): carry radius,
release offset in the fixture frame and its Q.95 tolerance, release height, the median height
profile m_f and its lower envelope (Q.05) against horizontal distance, and the mask of classes
reached from the side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stats.geometry import box_offset
from stats.schema import ClassStats, Profile

from ..side_channel import Entity
from . import rot as R
from .margins import ACCEPT_MIN


@dataclass(frozen=True)
class Place:
    """Where the held object goes: its bottom centre's target (world), the acceptance region
    Omega_d (a disc of `tolerance` around it, within the destination's footprint), the
    destination surface height, and the class profile."""

    name: str
    object_target: np.ndarray
    tolerance: float
    surface: float
    release_height: float
    profile: Profile | None
    masked: bool
    carry_radius: float


def place(dest: Entity, cls_stats: ClassStats, scatter_only: bool = False) -> Place:
    """G5: the median release offset in the fixture frame (rotated by its yaw) from the
    destination area's centre, on its supporting surface (the area's bottom face). The
    acceptance region is the Q.95 release scatter within the destination's footprint, or the
    scatter alone (V1 variant)."""
    yaw = R.yaw(dest.rot)
    off = np.asarray(cls_stats.release_offset, dtype=float)
    c, s = math.cos(yaw), math.sin(yaw)
    xy = dest.pos[:2] + np.array([c * off[0] - s * off[1], s * off[0] + c * off[1]])
    surface = float(dest.pos[2] - dest.half[2])
    tol = cls_stats.release_tolerance or 0.0
    if not scatter_only and min(dest.half[:2]) > 0:
        tol = min(max(tol, ACCEPT_MIN), float(min(dest.half[:2])))
    return Place(dest.name, np.array([xy[0], xy[1], surface]), tol, surface, cls_stats.release_height or 0.0,
                 cls_stats.profile, cls_stats.masked, cls_stats.carry_radius or 0.0)


def fixed_place(dest: Entity, height: float, step: float) -> Place:
    """A1/A4: `height` over the destination's centre; landing is reaching it within a step."""
    surface = float(dest.pos[2] - dest.half[2])
    return Place(dest.name, np.array([dest.pos[0], dest.pos[1], surface]), step, surface, height, None, False, 0.0)


def heading_to(dest: Entity, radius: float, now_xy: np.ndarray, hat_xy: np.ndarray) -> bool:
    """S5 heading: the predicted horizontal position of the held object comes within the
    destination's footprint grown by the class carry radius, and closer than it is now."""
    g_hat = _gap(dest, hat_xy)
    return g_hat <= radius and g_hat < _gap(dest, now_xy)


def dwelling_at(dest: Entity, radius: float, now_xy: np.ndarray) -> bool:
    """S5 dwelling: the held object is over the destination, within the carry radius (mining
    counts G11's demonstrated dwell with the same footprint distance)."""
    return _gap(dest, now_xy) <= radius


def nearing(dest: Entity, now_xy: np.ndarray, hat_xy: np.ndarray, step: float) -> bool:
    """X4: the predicted horizontal position of the held object is at least `step` [m] nearer
    the destination's footprint than it is now."""
    return _gap(dest, now_xy) - _gap(dest, hat_xy) >= step


def _gap(dest: Entity, xy: np.ndarray) -> float:
    """Horizontal distance [m] from `xy` to the destination's footprint (0 over it, Eq. 3)."""
    d = box_offset(xy, dest.pos[:2], dest.half[:2])
    return math.sqrt(float(d @ d))


def target_height(place_: Place, distance: float, here: float) -> float | None:
    """G7: the height of the held object's bottom over the surface to aim for at `distance`
    from the destination: the median profile there, floored by the crest of the lower envelope
    between the destination and the nearer of `here` and the profile's first peak. None when
    the class is masked or has no profile (keep the current height)."""
    prof = place_.profile
    if place_.masked or not prof:
        return None
    return max(float(np.interp(distance, prof.distance, prof.median)), floor_height(place_, here))


def floor_height(place_: Place, here: float) -> float | None:
    """G7/G9: the crest of the lower envelope between the destination and the nearer of the
    object (`here`, its horizontal distance) and the first peak of the median profile."""
    prof = place_.profile
    if place_.masked or not prof:
        return None
    d = np.asarray(prof.distance)
    peak = d[int(np.argmax(prof.median))]
    reach = min(here, peak)
    return float(np.asarray(prof.lower)[d <= max(reach, d[0])].max())


def raise_to_floor(chunk: np.ndarray, obj: Entity, place_: Place, kappa_p: float, pos_scale: float,
                   z_index: int, limit: float) -> np.ndarray:
    """G9 while carrying: rows of the policy's chunk lifted so that the held object's
    predicted bottom never goes under the floor at its predicted distance to the target."""
    out = chunk.copy()
    gain = kappa_p * pos_scale
    bottom = float(obj.pos[2] - obj.half[2]) - place_.surface
    xy = obj.pos[:2].copy()
    for k in range(len(out)):
        xy = xy + gain * out[k, z_index - 2:z_index]
        bottom += gain * out[k, z_index]
        dist = float(np.linalg.norm(xy - place_.object_target[:2]))
        floor = floor_height(place_, dist)
        if floor is not None and dist > place_.tolerance and bottom < floor:
            lift = min((floor - bottom) / gain, limit - out[k, z_index])
            out[k, z_index] += lift
            bottom += gain * lift
    return out


@dataclass(frozen=True)
class Obstacle:
    """A fixture the held object must not be carried through: its footprint grown by the
    object's horizontal half-extents and a margin (lo, hi, world xy), and its top [m]."""

    name: str
    lo: np.ndarray
    hi: np.ndarray
    top: float


def obstacles(obj: Entity, fixtures: list[Entity], margin: float) -> list[Obstacle]:
    grow = obj.half[:2] + margin
    return [Obstacle(f.name, f.pos[:2] - f.half[:2] - grow, f.pos[:2] + f.half[:2] + grow, float(f.pos[2] + f.half[2]))
            for f in fixtures]


def path_floor(obstacles_: list[Obstacle], a: np.ndarray, b: np.ndarray) -> float | None:
    """G7 over what is in the way: the highest top among the obstacles whose footprint the
    straight horizontal path from `a` to `b` crosses (None: it crosses none). The class height
    profile keeps the heights the demonstrations carried at; a fixture they never passed (a
    tall shelf of another scene) is gone over."""
    top = None
    d = b - a
    for o in obstacles_:
        t0, t1 = 0.0, 1.0  # the slab test of the segment against the box
        for i in (0, 1):
            if abs(d[i]) < 1e-12:
                if not (o.lo[i] <= a[i] <= o.hi[i]):
                    t0, t1 = 1.0, 0.0
                continue
            ta, tb = sorted(((o.lo[i] - a[i]) / d[i], (o.hi[i] - a[i]) / d[i]))
            t0, t1 = max(t0, ta), min(t1, tb)
        if t0 <= t1:
            top = o.top if top is None else max(top, o.top)
    return top


def way_out(obj: Entity, fixtures: list[Entity], margin: float) -> tuple[str, np.ndarray] | None:
    """G6 from inside a fixture: where the held object's box overlaps the box of a fixture
    other than its destination (a shelf it was carried into, a container it dwells in), the
    fixture and the displacement that takes the object out of it the shortest way, along one
    horizontal axis or up, `margin` beyond its box. None when it overlaps none. A carry
    transport leaves first, so that it does not drive the object through the fixture's walls
    on its way to the instructed destination."""
    lo, hi = obj.pos - obj.half, obj.pos + obj.half
    for f in fixtures:
        f_lo, f_hi = f.pos - f.half, f.pos + f.half
        if not (np.all(hi > f_lo) and np.all(lo < f_hi)):
            continue
        ways = [(hi[i] - f_lo[i], i, -1.0) for i in (0, 1)] + [(f_hi[i] - lo[i], i, 1.0) for i in (0, 1, 2)]
        depth, axis, sign = min(ways)
        move = np.zeros(3)
        move[axis] = sign * (depth + margin)
        return f.name, move
    return None


def landed(place_: Place, obj: Entity, step: float) -> bool:
    """G8 (carry): the held object is over Omega_d, one step above its release height."""
    bottom = float(obj.pos[2] - obj.half[2])
    dxy = obj.pos[:2] - place_.object_target[:2]
    return math.sqrt(float(dxy @ dxy)) <= place_.tolerance and bottom - place_.surface <= place_.release_height + step
