"""Registration of the declared instances to point-cloud segments (the grounding appendix):
once, when the instruction is issued, every declared instance of the scene is assigned at most
one segment, one to one, by maximum weight under gates on its resting top height and its
footprint (`scipy.optimize.linear_sum_assignment`; a gated-out pair gets a large finite cost
and is dropped afterwards, since scipy refuses an infeasible matrix). An object's position is
the centre of its segment's top-surface slice, a fixture's the centre of its segment's box.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from .errors import GroundingError
from .segment import Plane, Segment

HEIGHT_GATE = (0.015, 0.3)
"""A segment's top may differ from the declared height by at most the larger of 1.5 cm and 30 %
of it (occlusion by the hand or a neighbour lowers a measured top; the depth of a thin rim is
noisy)."""
FOOTPRINT_GATE = (0.4, 1.35, 0.015)
"""A measured side may be 40 % to 135 % of the declared one, plus 1.5 cm (occlusion shortens
what the camera sees; a segment's pixel fringe lengthens it)."""
TOP_SLICE = 0.01
"""[m] The points within this of a segment's top are its top surface."""
GATED = 1e6
"""The cost of a pair the gates exclude: large and finite."""
PRIOR_SCALE = 0.05
"""[m] With prior estimates (a registration in motion), each this far of a segment from an
instance's estimate costs as much as a whole footprint's mismatch: of identical instances,
each keeps the segment nearest its estimate."""


class RegistrationError(GroundingError):
    """An instructed object or destination that no segment registers (no oracle fallback)."""


def noun(name: str) -> str:
    """The category word of an instance name: ``akita_black_bowl_1`` -> ``bowl``."""
    words = [w for w in re.split(r"[_\W]+", name.lower()) if w and not w.isdigit()]
    return words[-1] if words else name


@dataclass(frozen=True)
class Declared:
    """What the user declares of an instance: its name, kind (``object`` or ``fixture``), its
    resting height and footprint sides (longer first) [m], and optionally its colour (RGB in
    [0, 1]), its destination class, which axis of its own frame the longer side lies along
    (``x`` or ``y``, for its yaw), and the phrase an image detector is asked for (its
    vocabulary entry; by default the category word of its name, `noun`)."""

    name: str
    kind: str
    height: float
    footprint: tuple[float, float]
    colour: tuple[float, float, float] | None = None
    cls: str | None = None
    long_axis: str = "x"
    phrase: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("object", "fixture"):
            raise GroundingError(f"declared instance {self.name!r}: kind {self.kind!r} is not object or fixture")
        if len(self.footprint) != 2 or not all(math.isfinite(v) and v > 0 for v in (self.height, *self.footprint)):
            raise GroundingError(f"declared instance {self.name!r} needs a positive height and two footprint sides "
                                 f"(its category declares no geometry: height {self.height!r}, footprint "
                                 f"{self.footprint!r})")

    @property
    def word(self) -> str:
        """Its phrase in a detector's vocabulary."""
        return (self.phrase or noun(self.name)).lower().strip()


@dataclass(frozen=True)
class Registered:
    name: str
    pos: np.ndarray      # the centre of its box, world [m]
    half: np.ndarray     # its half-extents [m] (the declared size, in its own frame)
    segment: int         # the index of its segment
    cost: float
    yaw: float = 0.0     # [rad] its turn about the vertical, in (-pi/2, pi/2] (a square's modulo a quarter turn)
    bottom: float = 0.0  # [m] the Q.05 height of its segment's points over the table (`Segment.bottom`)


def _cost(d: Declared, s: Segment) -> float:
    if s.label is not None and s.label != d.word:   # an image detection of another category
        return GATED
    floor, share = HEIGHT_GATE
    if abs(s.top - d.height) > max(floor, share * d.height):
        return GATED
    lo, hi, pad = FOOTPRINT_GATE
    for seen, want in zip(s.footprint, d.footprint):
        if not lo * want <= seen <= hi * want + pad:
            return GATED
    cost = abs(s.top - d.height) / d.height + sum(abs(a - b) / b for a, b in zip(s.footprint, d.footprint))
    if d.colour is not None:
        cost += float(np.linalg.norm(s.colour - np.asarray(d.colour)))
    return cost + (1.0 - s.score)


def register(segments: list[Segment], plane: Plane, declared: list[Declared],
             required: tuple[str, ...] = (), prior: dict[str, np.ndarray] | None = None) -> dict[str, Registered]:
    """The one-to-one assignment of `declared` instances to `segments`; raises
    `RegistrationError` naming every `required` instance (the instructed object and
    destination) that it leaves out. `prior`: the instances' current positions, where they are
    known (a registration in motion), which then weigh the horizontal distance to them."""
    if not declared:
        raise GroundingError("nothing is declared to register")
    out: dict[str, Registered] = {}
    if segments:
        cost = np.array([[_cost(d, s) for s in segments] for d in declared])
        for i, d in enumerate(declared):
            if prior and d.name in prior:
                far = np.array([np.linalg.norm(s.centre[:2] - np.asarray(prior[d.name])[:2]) for s in segments])
                cost[i] += np.where(cost[i] < GATED, far / PRIOR_SCALE, 0.0)
        for i, j in zip(*linear_sum_assignment(cost)):
            if cost[i, j] >= GATED:
                continue
            d, s = declared[i], segments[j]
            out[d.name] = Registered(d.name, _position(d, s, plane), half_extents(d), int(j), float(cost[i, j]),
                                     _yaw(d, s, plane), s.bottom)
    missing = [n for n in required if n not in out]
    if missing:
        raise RegistrationError(f"not registered: {', '.join(missing)} (no segment passes the gates of its "
                                "declared height and footprint)")
    return out


def _top(s: Segment, plane: Plane) -> np.ndarray:
    """The points of `s` on its top surface."""
    return s.points[plane.height(s.points) >= s.top - TOP_SLICE]


def _position(d: Declared, s: Segment, plane: Plane) -> np.ndarray:
    if d.kind == "object":
        top = _top(s, plane)
        xy = top[:, :2].mean(axis=0) if len(top) else s.centre[:2]
    else:
        xy = s.centre[:2]
    z = plane.a * xy[0] + plane.b * xy[1] + plane.c + d.height / 2
    return np.array([xy[0], xy[1], z])


SQUARE = 1.15
"""A footprint whose sides differ by less than this ratio shows no yaw."""


def _yaw(d: Declared, s: Segment, plane: Plane) -> float:
    """The turn of the declared long axis: the principal axis of the segment's top surface (an
    object) or of all its points (a fixture), seen from above, modulo a half turn; for a square
    footprint, the turn of the smallest box about the top surface, modulo a quarter turn
    (`_square_yaw`)."""
    pts = s.points if d.kind == "fixture" else _top(s, plane)
    xy = pts[:, :2] - pts[:, :2].mean(axis=0)
    if len(xy) < 3:
        return 0.0
    if d.footprint[0] < SQUARE * d.footprint[1]:
        return _square_yaw(xy, d.footprint[1])
    _, vecs = np.linalg.eigh(xy.T @ xy)
    angle = math.atan2(vecs[1, 1], vecs[0, 1]) - (math.pi / 2 if d.long_axis == "y" else 0.0)
    return (angle + math.pi / 2) % math.pi - math.pi / 2


CORNERED = 1.15
"""A square top shows its turn where the area of the box about it, seen from above, changes by
this ratio as the box turns (a square's doubles at 45 degrees; a disc's stays the same)..."""
WHOLE_TOP = 0.6
"""... and where that top spans at least this share of the declared side: a box's top is its
footprint, a bottle's cap is a few points whose box turns at random."""
TURNS = np.radians(np.arange(0.0, 90.0, 1.0))
"""The turns tried for a square top, a degree apart."""


def _square_yaw(xy: np.ndarray, side: float) -> float:
    """The turn in (-pi/4, pi/4] of the smallest box about the points `xy` (centred, seen from
    above; their 2-98 % extents, against stray points), or 0 where no turn stands out (a round
    top) or the top is much narrower than the declared `side` [m] (a bottle's cap)."""
    c, s = np.cos(TURNS), np.sin(TURNS)
    u, v = xy @ np.stack([c, s]), xy @ np.stack([-s, c])
    lo_u, hi_u = np.quantile(u, [0.02, 0.98], axis=0)
    lo_v, hi_v = np.quantile(v, [0.02, 0.98], axis=0)
    area = (hi_u - lo_u) * (hi_v - lo_v)
    best = int(np.argmin(area))
    if area.max() < CORNERED * area[best] or min(hi_u[best] - lo_u[best], hi_v[best] - lo_v[best]) < WHOLE_TOP * side:
        return 0.0
    turn = float(TURNS[best])
    return (turn + math.pi / 4) % (math.pi / 2) - math.pi / 4


def half_extents(d: Declared) -> np.ndarray:
    """The half-extents of a declared instance's box in its own frame."""
    long, short = d.footprint[0] / 2, d.footprint[1] / 2
    return np.array([long, short, d.height / 2] if d.long_axis == "x" else [short, long, d.height / 2])
