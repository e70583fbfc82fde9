"""A scripted pick-and-place expert for LIBERO's problems, from the simulator's state.

`Expert` is a small state machine over waypoints (`PHASES`): over the object, down to its grasp
height, close, up, over the destination, down, open, up. Each step commands the OSC delta that
covers the way to the current waypoint in `STEPS_TO_GO` steps (clipped to LIBERO's unit
command, 5 cm and 0.5 rad a step), with the orientation held but for a small turn of the wrist
while it carries. An object wider than the open fingers (a bowl) is taken by its rim, on its +y
side, and carried with that offset. It reads only numbers (the TCP, the two boxes), so the same
machine can drive the recorder (`record.py`) or a scripted policy fed the boxes.

It is what LIBERO's demonstrations cannot be here (none is reachable): demonstrations for the
statistics, made in LIBERO's scenes and written in LIBERO's layout. It is not a benchmark
backbone: it has no learned skill and no claim to LIBERO's demonstrators' style.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PHASES = ("approach", "descend", "close", "lift", "carry", "lower", "open", "retreat", "done")
POS_SCALE = 0.05      # LIBERO's OSC: a unit command is 5 cm of translation a step
STEPS_TO_GO = 4       # a waypoint's distance is commanded over this many steps
AT = 0.01             # a waypoint is reached within this [m]
HOVER = 0.10          # approach height over the object's top [m]
CLEARANCE = 0.06      # the held object's bottom over the destination's top while carried [m]
GRIP_STEPS = 12       # steps the fingers are given to close or open
OPENING = 0.075       # the open fingers' span [m]: a wider object is taken by its rim
RIM = 0.012           # the rim grasp: this far in from the side and down from the top [m]
PATIENCE = 60         # steps a waypoint is given before the next phase starts anyway (a contact stops the TCP)
OPEN, CLOSE = -1.0, 1.0
ROT_SCALE = 0.5       # LIBERO's OSC: a unit command is 0.5 rad of rotation a step
UNWIND, TURN = 0.3, 0.4  # the wrist turns (yaw, unit command; up to TURN rad commanded) while it carries: the
#   only rotation the expert makes, so that its demonstrations observe the rotation tracking gain (P1)


@dataclass
class Expert:
    """One pick-and-place episode. `step(tcp, obj, dest)` -> a 7-D action, where `obj` and
    `dest` are (centre, half-extents) boxes [m] and `dest_inside` says whether the destination
    is a container region (the object goes down into it) or a support (onto its top)."""

    dest_inside: bool = False
    phase: str = "approach"
    waited: int = 0
    grasp_z: float | None = None
    held_drop: float = 0.0  # the TCP's height over the held object's bottom
    in_phase: int = 0
    turned: float = 0.0
    offset: np.ndarray | None = None  # the grasp point's horizontal offset from the object's centre

    def step(self, tcp: np.ndarray, obj: tuple[np.ndarray, np.ndarray],
             dest: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        (oc, oh), (dc, dh) = obj, dest
        top = oc[2] + oh[2]
        if self.grasp_z is None:
            if 2 * min(oh[0], oh[1]) > OPENING:   # wider than the fingers open: take its rim (+y side)
                self.offset, self.grasp_z = np.r_[0.0, oh[1] - RIM], top - RIM
            else:
                self.offset, self.grasp_z = np.zeros(2), top - min(0.025, oh[2])
        at = oc[:2] + self.offset
        if self.phase == "approach":
            goal, grip = np.r_[at, top + HOVER], OPEN
        elif self.phase == "descend":
            goal, grip = np.r_[at, self.grasp_z], OPEN
        elif self.phase in ("close", "open"):
            self.waited += 1
            if self.waited >= GRIP_STEPS:
                self.waited = 0
                self.phase = "lift" if self.phase == "close" else "retreat"
                if self.phase == "lift":
                    self.held_drop = tcp[2] - (oc[2] - oh[2])
            return np.r_[np.zeros(6), CLOSE if self.phase in ("close", "lift") else OPEN]
        else:
            carry_z = dc[2] + dh[2] + CLEARANCE + self.held_drop
            if self.phase == "lift":
                goal, grip = np.r_[tcp[:2], carry_z], CLOSE
            elif self.phase == "carry":
                goal, grip = np.r_[dc[:2] + self.offset, carry_z], CLOSE
            elif self.phase == "lower":
                floor = (dc[2] - dh[2] + 0.01) if self.dest_inside else (dc[2] + dh[2] + 0.01)
                goal, grip = np.r_[dc[:2] + self.offset, floor + self.held_drop], CLOSE
            else:  # retreat, done
                goal, grip = np.r_[tcp[:2], carry_z + 0.05], OPEN
        delta = goal - tcp
        self.in_phase += 1
        if (np.linalg.norm(delta) < AT or self.in_phase > PATIENCE) and self.phase != "done":
            self.phase, self.in_phase = PHASES[PHASES.index(self.phase) + 1], 0
        move = np.clip(delta / (POS_SCALE * STEPS_TO_GO), -1.0, 1.0)
        turn = np.zeros(3)
        if self.phase == "carry" and self.turned < TURN:
            turn[2] = UNWIND
            self.turned += UNWIND * ROT_SCALE
        return np.r_[move, turn, grip]
