"""Push guidance (the paper's appendix "Pushing"): the push frame (U1) and the push's execution
(U2), on the statistics of the demonstrated pushes (`stats.schema.PushStats`).

* U1, `Line`: the instructed object-destination line, with longitudinal (toward the
  destination), lateral and vertical axes, from the object's centre at rest.
* U2, approaching: the demonstrated pre-contact configuration on that line (`target`: the gap
  behind the object's rear face, the lateral offset and the height over its bottom, the yaw to
  the line), reached by a bounded transport over the hover altitude (`plan_approach`); a chunk
  that sets the hand down on the object off the instructed line is a direction mismatch
  (`off_line`).
* U2, pushing (from the moment the object moves with the hand at it, `pushing`, or a transport
  landed behind it): a chunk whose predicted TCP leaves the line's band, goes back, or moves
  more across the line than along it, for n replans, commits to another direction
  (`Watch.heading_off`; `Watch.rival` names the habitual destination it heads for where there
  is one); a transport then pushes along the instructed line (`Watch.plan`), first going back
  behind the object where the hand is not (`Watch.behind`), until the object stops where the
  demonstrations stopped it relative to the destination (`Watch.reached`, for n
  observations). Meanwhile the policy's rows keep the tool within the demonstrated lateral
  band and height (`keep_on_line`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from stats.geometry import box_offset, push_frame, rear
from stats.schema import PushStats

from ..side_channel import Entity
from . import rot as R
from . import target as tgt
from .gains import Gains
from .profiles import DeltaEef
from .transport import plan, step_line


@dataclass(frozen=True)
class Line:
    """U1: the push frame. `axes` rows: longitudinal, lateral, vertical (world)."""

    origin: np.ndarray   # the object's centre at rest [m]
    axes: np.ndarray
    goal: np.ndarray     # the destination's centre [m]

    @staticmethod
    def of(rest: np.ndarray, dest: Entity) -> Line:
        goal = np.asarray(dest.pos, dtype=float)
        return Line(np.asarray(rest, dtype=float), push_frame(rest, goal), goal)

    def coords(self, p: np.ndarray) -> np.ndarray:
        """`p` in the push frame, from the object's centre at rest [m]."""
        return self.axes @ (np.asarray(p, dtype=float) - self.origin)

    @property
    def yaw(self) -> float:
        return math.atan2(self.axes[0, 1], self.axes[0, 0])


def target(line: Line, obj: Entity, push: PushStats, ee_rot: np.ndarray) -> tgt.Target:
    """The demonstrated pre-contact configuration on `line` (U1): `push.gap` behind the
    object's rear face, `push.lateral` beside the line, `push.height` over its bottom, turned to
    the line's yaw plus `push.yaw` (the nearer of the gripper's two half turns); its set is
    `push.tolerance` and `push.posture` around it (G4)."""
    x, y = line.axes[0], line.axes[1]
    back = rear(obj.half, line.axes) + push.gap
    bottom = float(obj.pos[2] - obj.half[2])
    xy = obj.pos[:2] - back * x[:2] + push.lateral * y[:2]
    rot = R.rz(line.yaw + push.yaw)
    if R.angle((rot @ R.HALF_TURN_Z).T @ ee_rot) < R.angle(rot.T @ ee_rot):
        rot = rot @ R.HALF_TURN_Z
    top = float(obj.pos[2] + obj.half[2])
    return tgt.Target(np.array([xy[0], xy[1], bottom + push.height]), rot, False, push.tolerance, push.tolerance,
                      push.posture, None, push.hover, top)


def plan_approach(pos: np.ndarray, rot: np.ndarray, t: tgt.Target, rows: int, grip: float, gains: Gains,
                  layout: DeltaEef) -> np.ndarray:
    """G6 to the pre-contact configuration of a push: turning by s_R a row throughout; a hand
    that is not yet over it goes up to the hover altitude first (where it is lower), then over
    it, then down, so that it never sweeps through the object on the way."""
    s, kappa_p = gains.s, gains.kappa_p
    out = plan(pos, rot, replace(t, yaw_tolerance=None), rows, grip, s, gains.s_r, kappa_p, gains.kappa_r, layout)
    if math.hypot(*(pos[:2] - t.pos[:2])) <= t.lateral:
        return out
    hover = t.raised
    waypoints = ([np.r_[pos[:2], hover[2]]] if pos[2] < hover[2] - t.step else []) + [hover, t.pos]
    gain = kappa_p * layout.pos_scale
    k = 0
    for w in waypoints:
        while k < rows and np.linalg.norm(w - pos) > 1e-9:
            out[k, layout.pos], pos = step_line(pos, w, s, gain, layout.limit)
            k += 1
    out[k:, layout.pos] = 0.0
    return out


def pushing(obj: Entity, rest: np.ndarray, ee: np.ndarray, push: PushStats, eps: float) -> bool:
    """U2: a push is under way when the object has moved more than eps from where it rested,
    with the hand at it: within the demonstrated gap and tolerance of its box (the TCP of a
    pushing hand sits behind the fingers that touch it)."""
    if math.hypot(*(obj.pos[:2] - rest[:2])) <= eps:
        return False
    reach = push.gap + push.tolerance
    return not box_offset(ee, obj.pos, obj.half + np.array([reach, reach, push.tolerance])).any()


def set_down(ee: np.ndarray, rows: np.ndarray, top: float, kappa_p: float, layout: DeltaEef) -> np.ndarray | None:
    """Where the chunk's predicted TCP (Eq. 2, row by row) first goes under `top`, or None."""
    gain, pos = kappa_p * layout.pos_scale, np.asarray(ee, dtype=float)
    for row in rows:
        pos = pos + gain * np.clip(row[layout.pos], -layout.limit, layout.limit)
        if pos[2] < top:
            return pos
    return None


def off_line(line: Line, obj: Entity, t: tgt.Target, ee: np.ndarray, down: np.ndarray | None) -> bool:
    """U2 approaching: the chunk brings the hand, still over the object's top, down at the
    object (`down`, where it goes under the top, within the gap and tolerance of its box) but
    not behind it on the instructed line: in front of its rear face, or wholly beside it."""
    if ee[2] <= t.top or down is None:
        return False
    if math.hypot(*(down[:2] - obj.pos[:2])) > float(np.linalg.norm(t.pos[:2] - obj.pos[:2])) + t.lateral:
        return False
    c = line.coords(down)
    side = float(abs(line.axes[1, 0]) * obj.half[0] + abs(line.axes[1, 1]) * obj.half[1])
    return c[0] > -rear(obj.half, line.axes) or abs(c[1]) > side + t.lateral


class Watch:
    """One push: its line, frozen where the push stage began; the completion and mismatch counts (U2)."""

    def __init__(self, line: Line, push: PushStats, n: int) -> None:
        self.line, self.push, self.n = line, push, n
        self.reached_for = self.off_for = 0

    def stop_at(self) -> float:
        """Where the object is to stop, along the line from the destination's centre [m] (Q.5)."""
        return self.push.end_offset[1]

    def behind(self, obj: Entity, ee: np.ndarray) -> bool:
        """The TCP is where a push goes on from: low behind the object on the line from where it
        is now to the destination, within the demonstrated band, no farther behind its rear face
        than the demonstrated gap and tolerance (and at most a tolerance into it)."""
        line = Line(obj.pos, push_frame(obj.pos, self.line.goal), self.line.goal)
        c = line.coords(ee)
        gap = -c[0] - rear(obj.half, line.axes)
        tol = self.push.tolerance
        low = ee[2] < obj.pos[2] + obj.half[2]
        return abs(c[1]) <= self.push.band and -tol <= gap <= self.push.gap + 2 * tol and low

    def remaining(self, obj: Entity) -> float:
        """How far the object still is from where it is to stop, along the line [m]."""
        return self.stop_at() - float(self.line.axes[0] @ (obj.pos - self.line.goal))

    def reached(self, obj: Entity) -> bool:
        """The object has stopped where the demonstrations stopped it, for n observations: as
        far as their lower quantile along the line from the destination's centre, no farther
        than their upper one and a tolerance (an object that went past has not arrived)."""
        lo, _, hi = self.push.end_offset
        along = float(self.line.axes[0] @ (obj.pos - self.line.goal))
        at = lo <= along <= hi + self.push.tolerance
        self.reached_for = self.reached_for + 1 if at else 0
        return self.reached_for >= self.n

    def heading_off(self, ee: np.ndarray, predicted: np.ndarray, eps: float) -> bool:
        """`mismatch` for n consecutive chunks."""
        self.off_for = self.off_for + 1 if self.mismatch(ee, predicted, eps) else 0
        return self.off_for >= self.n

    def mismatch(self, ee: np.ndarray, predicted: np.ndarray, eps: float) -> bool:
        """U2 pushing: the chunk moves the TCP (more than eps) but not along the line: its
        predicted TCP leaves the demonstrated lateral band, goes back, or moves more across the
        line than along it."""
        move = predicted - ee
        if math.hypot(move[0], move[1]) <= eps:
            return False
        c, now = self.line.coords(predicted), self.line.coords(ee)
        along, across = c[0] - now[0], abs(c[1] - now[1])
        return abs(c[1]) > self.push.band or along < -eps or (across > eps and across > along)

    def rival(self, predicted: np.ndarray, ee: np.ndarray, rivals: list[Entity]) -> str | None:
        """The habitual destination the chunk's push direction is nearer to than the instructed
        line's, if any."""
        move = (predicted - ee)[:2]
        if not rivals or math.hypot(*move) < 1e-9:
            return None
        heading = math.atan2(move[1], move[0])

        def off(p: np.ndarray) -> float:
            d = p[:2] - ee[:2]
            return abs((math.atan2(d[1], d[0]) - heading + math.pi) % (2 * math.pi) - math.pi)

        best = min(rivals, key=lambda e: off(e.pos))
        return best.name if off(best.pos) < off(self.line.goal) else None

    def plan(self, ee: np.ndarray, obj: Entity, rows: int, grip: float, kappa_p: float,
             layout: DeltaEef) -> np.ndarray:
        """G6 along the instructed line: the TCP onto the line at the demonstrated height and
        forward, the object ahead of it, until the object would stop where the demonstrations
        stopped it; steps of the demonstrated push step."""
        c = self.line.coords(ee)
        ahead = float(self.line.axes[0] @ (obj.pos - ee))   # the object's lead on the TCP along the line
        stop = float(self.line.axes[0] @ (self.line.goal - self.line.origin)) + self.stop_at() - ahead
        bottom = float(self.line.origin[2]) - float(obj.half[2])
        goal = self.line.origin + self.line.axes[0] * max(stop, c[0]) + self.line.axes[1] * self.push.lateral
        goal[2] = bottom + self.push.height
        out = np.zeros((rows, layout.dim))
        out[:, layout.grip] = grip
        gain, pos = kappa_p * layout.pos_scale, np.asarray(ee, dtype=float)
        for k in range(rows):
            out[k, layout.pos], pos = step_line(pos, goal, self.push.step, gain, layout.limit)
        return out


def keep_on_line(chunk: np.ndarray, ee: np.ndarray, line: Line, push: PushStats, bottom: float, kappa_p: float,
                 layout: DeltaEef) -> np.ndarray:
    """The policy's rows while it pushes, their predicted TCP kept within the demonstrated
    lateral band of the line and within the pre-contact tolerance of the push height."""
    out = chunk.copy()
    gain = kappa_p * layout.pos_scale
    height = bottom + push.height
    pos = np.asarray(ee, dtype=float).copy()
    for k in range(len(out)):
        nxt = pos + gain * out[k, layout.pos]
        c = line.coords(nxt)
        lateral = float(np.clip(c[1], -push.band, push.band))
        z = float(np.clip(nxt[2], height - push.tolerance, height + push.tolerance))
        if lateral != c[1] or z != nxt[2]:
            fixed = nxt + line.axes[1] * (lateral - c[1])
            fixed[2] = z
            out[k, layout.pos] = np.clip((fixed - pos) / gain, -layout.limit, layout.limit)
            nxt = pos + gain * out[k, layout.pos]
        pos = nxt
    return out
