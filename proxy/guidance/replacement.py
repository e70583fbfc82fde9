"""The hand-back action replacement study (paper, App. "Hand-Back Action Replacement").

A control for the paper's premise that the frozen policy keeps its local skill: from the first
transport landing (a hand-back, G8) to the end of the episode, the action the policy's chunk
would have the robot take is replaced, before the wrapper's constraints (corridor G9, floor
G9, envelope G12), by a scripted one. The policy is still queried at the same cadence and its
chunk still feeds every detector (S2-S7); later transports, envelopes and completion
certificates (G6, G11) stay as they are. Episodes without a hand-back are untouched.

* ``default``: hold the hand-back's horizontal position and orientation and descend, with the
  demonstrated approach step s, to the demonstrated grasp height (the pre-contact target's
  grasp point), then close and hold. After a post-grasp hand-back (a carry landing), descend
  to the demonstrated release height with the gripper closed. With no demonstration target,
  close and hold at the landing height.
* ``hold``: zero translation and rotation, the gripper command at the switch kept (the
  command of the transport that landed).

Every hand-back re-anchors the replacement at the pose where it happened.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .gains import Gains
from .profiles import DeltaEef
from .target import Target
from .transport import plan

MODES = ("none", "default", "hold")


@dataclass(frozen=True)
class Anchor:
    """Where a hand-back happened and what the default action does from there."""

    pos: np.ndarray             # TCP at the landing, world [m]
    rot: np.ndarray             # 3x3 tool orientation at the landing
    goal_z: float | None        # TCP height to descend to [m]; None: no demonstration target
    after_grasp: bool           # a carry landing: keep the gripper closed
    grip: float                 # the gripper command at the switch


class Replacement:
    """One episode's replacement state; `mode` is one of `MODES`."""

    def __init__(self, mode: str) -> None:
        if mode not in MODES:
            raise ValueError(f"replace={mode!r}: choose one of {', '.join(MODES)}")
        self.mode = mode
        self.anchor: Anchor | None = None
        self.closed = False     # default: the gripper closed at the grasp height (latched)

    @property
    def active(self) -> bool:
        return self.mode != "none" and self.anchor is not None

    def landed(self, pos: np.ndarray, rot: np.ndarray, goal_z: float | None, after_grasp: bool, grip: float) -> None:
        """A transport handed back at (pos, rot): from now on (again) replace from here."""
        if self.mode == "none":
            return
        self.anchor = Anchor(np.array(pos, dtype=float), np.array(rot, dtype=float), goal_z, after_grasp, grip)
        self.closed = after_grasp or goal_z is None

    def apply(self, chunk: np.ndarray, pos: np.ndarray, rot: np.ndarray, profile: DeltaEef, gains: Gains) -> np.ndarray:
        """The replaced chunk (same shape as `chunk`), or `chunk` itself before any hand-back."""
        if not self.active:
            return chunk
        a = self.anchor
        out = np.zeros_like(chunk, dtype=float)
        if self.mode == "hold":
            out[:, profile.grip] = a.grip
            return out
        if a.goal_z is not None:
            goal = np.array([a.pos[0], a.pos[1], a.goal_z])
            k = gains
            target = Target(goal, a.rot, False, k.s, k.s, math.pi, None, 0.0, a.goal_z)
            out = plan(pos, rot, target, len(chunk), profile.grip_open, k.s, k.s_r, k.kappa_p, k.kappa_r, profile)
            if a.after_grasp or abs(float(pos[2]) - a.goal_z) <= k.eps:
                self.closed = True
        out[:, profile.grip] = profile.grip_close if self.closed else profile.grip_open
        return out
