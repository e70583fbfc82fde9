"""X1, beyond the paper: the grasp-height gate.

A frozen policy with imperfect local skill, handed back at the demonstrated pre-contact
configuration (G8), often decides to grasp at the wrong height: its close command comes while
the hand is still over the object, above the heights at which the demonstrator closed. The
decision to grasp is the policy's (its *how*); the height is a *where*. The gate holds such a
close open and lets the hand go on down, along the policy's own lateral motion and by steps of
at most s (G6's bound), into the demonstrated band; there the policy's close goes through and
control stays the policy's.

The band is the instructed type's `TypeStats.close_band`: [Q.05, Q.5, Q.95] of the TCP's height
over the object's top at the demonstrator's close command (`stats.mine._close_frame`); for an
unseen object (S8) the pooled `Globals.close_band`. The gate holds a chunk only

* after an approach hand-back at the clause's object, before it is held (`arm`, `disarm`);
* when the chunk commands the gripper closed in the rows the client executes before the next
  replan (a close planned at the end of a descending chunk is the policy's plan, not a close);
* while the TCP is over the object: horizontally within r_e (Eq. 5) of the demonstrated grasp
  point of this replan's pre-contact target (G3);
* while the TCP is above the band's upper end (Q.95) by more than the position resolution
  epsilon (Eq. 3's: a close within it of the band is in the band).

From the same hand-back until the grasp, with the TCP over the object (its footprint grown by
r_e), the policy's rows never take the TCP below the object's bottom (the table). How deep
under the band's lower end the policy grasps is its own: a first version also floored its
free descent at the band's lower end, and lost episodes whose policy grasped deeper than a
narrow band (docs/results/beyond-paper/README.md, "X1 revised").

The gate dissolves for the rest of the stage when the object moves (by `margins.GATE_MOVED` from where
it stood at the first hold), when the policy turns away (the chunk's predicted endpoint, S2,
leaves the object's footprint grown by r_e) or after n replans of holding (the paper's n). A
held chunk descends to the band's median and never takes the TCP below the band's lower end
(Q.05; for an unseen object, whose band is another type's, its bottom only) nor below the
object's bottom.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stats.geometry import box_offset

from ..side_channel import Entity
from . import target as tgt
from .margins import GATE_MOVED
from .profiles import DeltaEef


@dataclass
class _Armed:
    name: str                       # the object whose approach hand-back armed the gate
    rest: np.ndarray | None = None  # where it stood at the first hold
    held: int = 0                   # replans held so far
    dissolved: str | None = None    # why the gate stands down for the rest of the stage


class Gate:
    """X1 for one session: armed by an approach hand-back, disarmed by a grasp or a new stage."""

    def __init__(self, n: int, step: float, replan: int, eps: float) -> None:
        self.n, self.step, self.replan, self.eps = n, step, replan, eps   # eps: the position resolution [m]
        self._armed: _Armed | None = None

    def arm(self, name: str) -> None:
        self._armed = _Armed(name)

    def disarm(self) -> None:
        self._armed = None

    @property
    def holding(self) -> int:
        """Replans held since the last hand-back (0: none, or disarmed)."""
        return self._armed.held if self._armed is not None else 0

    def apply(self, rows: np.ndarray, ee: np.ndarray, obj: Entity, reference: tgt.Target | None,
              endpoint: np.ndarray, band: tuple[float, float, float] | None, seen: bool, layout: DeltaEef,
              kappa_p: float) -> tuple[np.ndarray, str | None]:
        """The policy's `rows` (the core's layout, after the corridor), held open and lowered
        where the gate holds, kept over the floor; with the sentence for the trace (None: the
        rows as given). `seen`: the object is of a training type, whose own band floors the rows
        the gate holds (an unseen one's floor is its bottom)."""
        a = self._armed
        if a is None or a.name != obj.name or a.dissolved or band is None or reference is None:
            return rows, None
        grip = rows[:self.replan, layout.grip]   # the rows the client executes before the next replan
        closing = np.abs(grip - layout.grip_close) < np.abs(grip - layout.grip_open)
        top = float(obj.pos[2] + obj.half[2])
        upper = top + band[2]
        if box_offset(ee[:2], obj.pos[:2], obj.half[:2] + reference.lateral).any():   # not over it: not the gate's
            return rows, None
        floor = float(obj.pos[2] - obj.half[2])   # the object's bottom: the table
        point = reference.pos if reference.grasp is None else reference.grasp
        at_grasp = math.dist(ee[:2], point[:2]) <= reference.lateral
        if not (closing.any() and ee[2] > upper + self.eps and at_grasp):   # no close to hold: keep the floor
            out = _lowered(rows, ee, math.inf, None, floor, self.step, layout, kappa_p)
            if np.array_equal(out, rows):
                return rows, None
            return out, f"grasp-height gate: the descent kept over {floor - top:+.3f} m of the top (X1)"
        if a.rest is None:
            a.rest = obj.pos.copy()
        if float(np.linalg.norm(obj.pos - a.rest)) > GATE_MOVED:
            a.dissolved = "the object moved"
        elif box_offset(endpoint[:2], obj.pos[:2], obj.half[:2] + reference.lateral).any():
            a.dissolved = "the policy turns away"
        elif a.held >= self.n:
            a.dissolved = f"held for {self.n} replans"
        if a.dissolved:
            return rows, f"grasp-height gate stands down: {a.dissolved} (X1)"
        a.held += 1
        goal = max(top + band[1], floor)
        if seen:   # the rows the gate holds stay over the band (an unseen object's band is another type's)
            floor = max(top + band[0], floor)
        return _lowered(rows, ee, upper, goal, floor, self.step, layout, kappa_p), (
            f"grasp-height gate: the close held open {ee[2] - upper:.3f} m over the close band; "
            f"descending to {goal - top:+.3f} m of the top (X1)")


def _lowered(rows: np.ndarray, ee: np.ndarray, upper: float, goal: float | None, floor: float, step: float,
             layout: DeltaEef, kappa_p: float) -> np.ndarray:
    """The rows with the gripper held open while the predicted TCP is above `upper`, their
    vertical motion replaced by a descent of at most `step` a row to `goal` (None: the policy's
    own), and never below `floor` (a TCP under it rises to it by at most `step` a row); the
    lateral motion is the policy's."""
    out = rows.copy()
    gain = kappa_p * layout.pos_scale
    z_col = layout.pos.start + 2
    z = float(ee[2])
    for k in range(len(out)):
        if z > upper:
            out[k, layout.grip] = layout.grip_open
        own = gain * float(out[k, z_col])
        dz = -min(step, z - goal) if goal is not None and z > goal else max(own, min(floor - z, step))
        if dz != own:
            out[k, z_col] = np.clip(dz / gain, -layout.limit, layout.limit)
        z += gain * float(out[k, z_col])
    return out
