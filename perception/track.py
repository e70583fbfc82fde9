"""Perception over an episode: the scene registered from the base view when the instruction is
issued, then kept up to date while the robot moves, from its images and its proprioception only.
The same tracker serves the simulated episode client and the robot client; what differs is the
`Rig`, the robot's eyes and sense of itself.

- **Registration** from the base RGB-D at the start (strict: the instructed object and
  destination must register; `RegistrationError` otherwise): the base estimates.
- **A held object** moves with the hand: a grasp is taken once the fingers have closed from the
  widest they opened since the TCP came into the object's box (`GRASP_MARGIN`, `Reach`), at the
  object's offset in the tool frame; it is let go when they open again past the narrowest
  since. A pushed object is never held.
- **A grasp that missed**: once the hand has lifted past what the height gate could take for
  resting (`LIFT_CHECK`), or moved as far aside, a fresh base view checks that the object left
  its place: a segment still there whose bottom rose by half the hand's lift is the object in
  the hand (a tall one, whose lower part stays in the same column), not a miss.
- **Re-registration** while the hand is near an object it does not hold, or has just let go:
  each instance takes the segment nearest its estimate, gated (`refine.GATES`); an instance under
  the hand (occluded) or that the hand reaches into (cut out with the hand, its rim alone is left:
  `refine.hand_overlaps`) keeps its last pose, and an object no segment registers (it rests on a
  fixture) has its height measured from the depth over it.
- **The wrist** (the robot's protocol, `refine`): at every observation the wrist view, posed by
  the tool pose at capture and the hand-eye transform, refines the instances wholly in it that
  the hand does not reach into (their rim alone is left once the hand is cut out); when
  the proxy reports a transport landed, the stage's target is measured once more and corrected
  by at most 60 mm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .camera import Camera
from .detect import Detector
from .errors import GroundingError
from .refine import GATES, Estimates, hand_overlaps, in_view, without_tool
from .register import HEIGHT_GATE, Declared, Registered, half_extents, register
from .scene import phrased, scene_segments
from .segment import MIN_PIXELS

GRASP_MARGIN = 0.015
"""[m] The hand holds an object when its fingers have closed by this from the widest they opened
(not merely open around it, which would take the offset in the hand too early), are this near
its declared width, and its TCP is this near the object's box in height (`GRASP_REACH` beside
it); it has let go once its fingers opened this far beyond the narrowest they were since the
grasp (a rim grasp of a wide bowl never opens past its width)."""
GRASP_REACH = 0.03
"""[m] How far beside an object's side the TCP may be with the object between the fingers: a
rim grasp of a bowl closes with the TCP up to 2 cm outside its box (the fingers' pads straddle
the wall), and an estimate may be 1 cm off; a policy that closes its fingers in the air beside a
tall object does so 4 cm or more beyond its side (v10's closes beside the wine bottle and the
salad dressing: 4-7 cm)."""
NEAR = 0.06
"""[m] With the TCP this near an object it does not hold (and this low over its top), the hand
may be moving it: the scene is registered again."""
OVER = 0.02
"""[m] A hand whose TCP is over an object's footprint grown by this occludes it from the base
view: a new registration of that object is not taken."""
LIFT_CHECK = 0.04
"""[m] When the hand holding an object has risen this far over its grasp height (and farther
than the registration's height gate allows for it), the base view checks that the object left
the table with it (a grasp that missed leaves it there)."""


def in_grasp_box(tcp: np.ndarray, centre: np.ndarray, half: np.ndarray) -> bool:
    """The TCP is in the object's box (`centre`, world half-extents `half` [m]) grown by
    `GRASP_REACH` sideways and `GRASP_MARGIN` up and down."""
    (x, y, z), (cx, cy, cz), (hx, hy, hz) = (np.asarray(v, dtype=float).tolist() for v in (tcp, centre, half))
    return abs(x - cx) <= hx + GRASP_REACH and abs(y - cy) <= hy + GRASP_REACH and abs(z - cz) <= hz + GRASP_MARGIN


def closed_on(opening: float, widest: float, short_side: float) -> bool:
    """The fingers have closed by `GRASP_MARGIN` from the `widest` they opened, to no wider than
    the object's `short_side` and that margin."""
    return opening <= widest - GRASP_MARGIN and opening <= short_side + GRASP_MARGIN


class Reach:
    """The widest the fingers opened since the TCP entered each object's grasp box
    (`in_grasp_box`), from which `closed_on` counts: a hand that comes in with its fingers already
    closed (a policy that closed them in the air beside the object) has not closed on it."""

    def __init__(self) -> None:
        self._widest: dict[str, float] = {}

    def widest(self, name: str, tcp: np.ndarray, opening: float, centre: np.ndarray, half: np.ndarray
               ) -> float | None:
        """The widest opening since the TCP entered `name`'s grasp box, None while it is outside."""
        if not in_grasp_box(tcp, centre, half):
            self._widest.pop(name, None)
            return None
        self._widest[name] = max(self._widest.get(name, opening), opening)
        return self._widest[name]

    def grasps(self, name: str, tcp: np.ndarray, opening: float, centre: np.ndarray, half: np.ndarray,
               short_side: float) -> bool:
        """Whether the hand now holds `name` (box `centre`, world half-extents `half`): its TCP
        in the grasp box and its fingers closed on it from the widest they opened there."""
        widest = self.widest(name, tcp, opening, centre, half)
        return widest is not None and closed_on(opening, widest, short_side)


def lets_go(opening: float, narrowest: float) -> bool:
    """Whether the fingers opened past the narrowest they were since the grasp by `GRASP_MARGIN`."""
    return opening > narrowest + GRASP_MARGIN


class Rig(Protocol):
    """What perception reads of a robot: a view of a camera, ``base`` or ``wrist``, as (RGB,
    z-depth [m], the camera posed in the world, the tool pose at its capture); the tool pose now
    (4 x 4, ReGuide's tool frame); the fingers' opening [m]; the hand's box in the tool frame
    (cut out of every view before segmentation); and the detector of each camera."""

    hand_box: tuple[np.ndarray, np.ndarray]

    def view(self, camera: str) -> tuple[np.ndarray, np.ndarray, Camera, np.ndarray]: ...

    def tool(self) -> np.ndarray: ...

    def opening(self) -> float: ...

    def detector(self, camera: str) -> Detector | None: ...


@dataclass
class Hold:
    """An object the hand has closed on: its offset in the hand frame and its yaw offset, the
    narrowest finger opening since the grasp, and, until the lift check has run, where it rested
    and the TCP height at the grasp."""

    name: str
    offset: np.ndarray
    dyaw: float
    narrowest: float
    rest: np.ndarray | None
    grasp_z: float
    grasp_xy: np.ndarray | None = None   # where the TCP was, seen from above, at the grasp
    beside: tuple[str, ...] = ()         # other objects the hand may hold instead (whose grasp box held the TCP then)
    tool: np.ndarray | None = None       # the tool pose (4 x 4) when the offset was taken
    seen: dict[str, np.ndarray] = field(default_factory=dict)   # of each of `beside`, the tool of the view placing it


def lifted(hold: Hold, tcp: np.ndarray, height: float) -> bool:
    """Whether the hand holding an object `height` [m] tall has risen (or moved aside) past what
    the registration's height gate could take for it resting on the table (`LIFT_CHECK`): the
    moment to check that the object left its place with the hand."""
    lift = max(LIFT_CHECK, HEIGHT_GATE[1] * height) + LIFT_CHECK / 2
    aside = 0.0 if hold.grasp_xy is None else math.hypot(*(tcp[:2] - hold.grasp_xy).tolist())
    return tcp[2] >= hold.grasp_z + lift or aside >= lift


def turned_half(half: np.ndarray, yaw: float) -> np.ndarray:
    """The world half-extents of a box of half-extents `half` (its own frame) turned by `yaw`."""
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    hx, hy, hz = np.asarray(half, dtype=float).tolist()
    return np.array([c * hx + s * hy, s * hx + c * hy, hz])


PUSH_CONTACT = 0.025
"""[m] A TCP this near a pushed object's box (horizontally, and no higher than its top) is in
contact with it: the fingers' pads are about 1 cm thick, and an estimate may be 1 cm off."""


def pushed_along(pos: np.ndarray, half: np.ndarray, before: np.ndarray, tcp: np.ndarray) -> np.ndarray | None:
    """Where a pushed object stands after the hand, in contact with it at `before`, moved to
    `tcp` (world [m]): moved by the hand's horizontal advance toward it, along the line from the
    hand to its centre (the pusher hides it from a base view in front of it; a fresh view corrects
    the estimate where it sees it). None where the hand was not in contact or does not advance.
    `half`: the object's half-extents, world axes."""
    gap = float(np.linalg.norm(np.maximum(np.abs(before[:2] - pos[:2]) - half[:2], 0.0)))
    towards = pos[:2] - before[:2]
    length = float(np.linalg.norm(towards))
    if gap > PUSH_CONTACT or before[2] > pos[2] + half[2] or length < 1e-9:
        return None
    advance = float((tcp[:2] - before[:2]) @ towards) / length
    if advance <= 0.0:
        return None
    return np.r_[pos[:2] + advance * towards / length, pos[2]]


def box_half(d: Declared, yaw: float) -> np.ndarray:
    """The world half-extents of a declared instance's box turned by `yaw`."""
    return turned_half(half_extents(d), yaw)


class Tracker:
    """The scene of one episode, tracked from `rig` (see the module's docstring). `required`:
    the instructed object and destination of every clause; `pushed`: the objects of push
    clauses; `instruction`: the prompt, for its spatial phrases; `wrist`: refine from the wrist
    camera and at arrival."""

    def __init__(self, rig: Rig, declared: list[Declared], required: tuple[str, ...], instruction: str,
                 pushed: frozenset[str] = frozenset(), wrist: bool = True) -> None:
        self.rig, self.declared = rig, {d.name: d for d in declared}
        self.required, self.pushed, self.instruction, self.wrist = required, pushed, instruction, wrist
        self.estimates = Estimates({n: d.kind for n, d in self.declared.items()})
        self.held: Hold | None = None
        self.registrations = 0
        self.plane = None
        self.reach = Reach()   # a grasp is taken once the fingers closed from the widest they opened at it
        self._register(strict=True)

    @property
    def poses(self) -> dict[str, tuple[np.ndarray, float]]:
        return self.estimates.now

    # -- the views ---------------------------------------------------------------------------

    def _base_view(self, strict: bool = False) -> tuple[dict[str, Registered], np.ndarray]:
        """The instances a fresh base view registers (the hand cut out; `strict`: the instructed
        referents must be among them), and the view's world points."""
        rgb, depth, cam, tool = self.rig.view("base")
        depth = without_tool(depth, cam, tool, *self.rig.hand_box)
        decl = list(self.declared.values())
        plane, segs, _ = scene_segments(rgb, depth, cam, decl, self.rig.detector("base"), self.plane)
        self.plane = self.plane or plane
        if strict:   # the registration when the instruction is issued: spatial phrases, no priors
            reg = phrased(register(segs, plane, decl, self.required), decl, self.required, self.instruction)
        else:        # in motion: each instance keeps the segment nearest its estimate
            reg = register(segs, plane, decl, prior={n: p for n, (p, _) in self.poses.items()})
        return reg, cam.back_project(depth)

    def _wrist_view(self, names=None) -> dict[str, Registered]:
        """The instances (of `names`, or all) wholly in the wrist camera's view, not held and not
        reached into by the hand, registered from its RGB-D on the base registration's table plane."""
        rgb, depth, cam, tool = self.rig.view("wrist")
        depth = without_tool(depth, cam, tool, *self.rig.hand_box)
        held = self.held.name if self.held is not None else None
        view = [d for n, d in self.declared.items() if n in self.poses and n != held and (names is None or n in names)
                and in_view(cam, self.poses[n][0], box_half(d, self.poses[n][1]))
                and not hand_overlaps(tool, *self.rig.hand_box, self.poses[n][0], box_half(d, self.poses[n][1]))]
        if not view:
            return {}
        try:
            plane, segs, _ = scene_segments(rgb, depth, cam, view, self.rig.detector("wrist"), self.plane)
        except GroundingError:   # a view that cannot be used refines nothing
            return {}
        return register(segs, plane, view, prior={d.name: self.poses[d.name][0] for d in view})

    # -- registration ----------------------------------------------------------------------

    def _register(self, strict: bool = False) -> None:
        """A registration from the base view: at the start (`strict`: the instructed referents
        must register), or again in motion, where a view that cannot be used (no table seen)
        changes nothing."""
        try:
            reg, points = self._base_view(strict)
        except GroundingError:
            if strict:
                raise
            return
        self.registrations += 1
        tool = self.rig.tool()
        tcp = tool[:3, 3]
        held = self.held.name if self.held is not None else None
        for name, d in self.declared.items():
            old, r = self.poses.get(name), reg.get(name)
            at = r.pos if r is not None else old[0] if old is not None else None   # where it is now
            if name == held or (old is not None and (
                    bool(np.all(np.abs(tcp[:2] - at[:2]) <= np.asarray(d.footprint) / 2 + OVER))
                    or hand_overlaps(tool, *self.rig.hand_box, old[0], box_half(d, old[1])))):
                continue   # in the hand, under it (occluded), or reached into (its rim alone seen)
            if r is not None and (old is None or float(np.linalg.norm(r.pos[:2] - old[0][:2])) <= GATES[d.kind]):
                self.estimates.set_base(name, r.pos, r.yaw)
            elif old is not None and d.kind == "object":
                self._settle(name, points)

    def _settle(self, name: str, points: np.ndarray) -> None:
        """An object no segment on the table registers (it rests on a fixture: a shelf, a
        basket, a plate) keeps its position, and its height is measured: the top of the points
        over its footprint (their Q.95) less half its declared height."""
        pos, yaw = self.poses[name]
        d = self.declared[name]
        column = points[np.all(np.abs(points[..., :2] - pos[:2]) <= box_half(d, yaw)[:2], axis=-1)]
        column = column[np.isfinite(column[:, 2])]
        if len(column) >= MIN_PIXELS:
            top = float(np.quantile(column[:, 2], 0.95))
            self.estimates.set_base(name, np.array([pos[0], pos[1], top - d.height / 2]), yaw)

    # -- over the episode --------------------------------------------------------------------

    def reply(self, info: dict | None) -> None:
        """What the proxy answered: when a transport landed, its target (the stage's instructed
        referent) is measured once more, from the wrist if it is in view, else from a fresh
        base view, and the estimate corrected by at most 60 mm."""
        if not self.wrist or not info or "transport landed" not in str(info.get("event", "")):
            return
        target = str(info.get("instructed", "")).split("/")[0]
        if target not in self.poses:
            return
        seen = self._wrist_view({target}).get(target)
        if seen is None:
            try:
                seen = self._base_view()[0].get(target)
            except GroundingError:
                return
        if seen is not None:
            self.estimates.arrive(target, seen.pos)

    def _missed(self, hold: Hold, tcp: np.ndarray) -> bool:
        """Once, when the hand has lifted `LIFT_CHECK` over its grasp height: whether a fresh
        base view still registers the object where it was grasped (the fingers closed beside
        it, or it slipped out). Then it keeps that registered pose."""
        if hold.rest is None or not lifted(hold, tcp, self.declared[hold.name].height):
            return False
        rest, hold.rest = hold.rest, None   # checked once
        try:
            r = self._base_view()[0].get(hold.name)
        except GroundingError:
            return False
        if r is None or float(np.linalg.norm(r.pos[:2] - rest[:2])) > GATES["object"] / 2:
            return False
        if r.bottom > max(tcp[2] - hold.grasp_z, 0.0) / 2:   # it rose with the hand: a tall object, lifted
            return False
        self.estimates.set_base(hold.name, r.pos, r.yaw)
        return True

    def track(self) -> None:
        """Bring the estimates up to date with the robot's state now (call once per observation)."""
        tool = self.rig.tool()
        tcp, rot = tool[:3, 3], tool[:3, :3]
        hand_yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
        opening = self.rig.opening()
        hold = self.held
        if hold is not None:
            if lets_go(opening, hold.narrowest):   # the fingers opened: let go
                self.held = None
                self._register()
            elif self._missed(hold, tcp):   # lifted, yet seen where it was grasped: the grasp missed
                self.held = None
            else:
                hold.narrowest = min(hold.narrowest, opening)
                self.estimates.set_base(hold.name, tcp + rot @ hold.offset, hand_yaw + hold.dyaw)
            return
        near = False
        for name, (pos, yaw) in self.poses.items():
            d = self.declared[name]
            if d.kind != "object":
                continue
            half = np.array([*d.footprint, d.height]) / 2
            if name not in self.pushed and self.reach.grasps(name, tcp, opening, pos, box_half(d, yaw),
                                                             d.footprint[1]):
                self.held = Hold(name, rot.T @ (pos - tcp), yaw - hand_yaw, opening, pos, float(tcp[2]), tcp[:2].copy())
                return
            near |= bool(np.hypot(*(tcp[:2] - pos[:2])) <= half[:2].max() + NEAR and tcp[2] <= pos[2] + half[2] + NEAR)
        if near:
            self._register()
        if self.wrist:
            for name, r in self._wrist_view().items():
                self.estimates.fix(name, r.pos, r.yaw)
