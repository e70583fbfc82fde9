"""The parts of the method an ablation replaces (paper Sec. 4.3, App. C.3), as strategies.

The engine is built with one of each (`ablations.Ablations.strategies` picks them from the
ablation ids) and never asks which: the full method is `Commitment`, `Rivals`, `Demonstrated`,
`Assist` and the bounded `planner.Planner`.

* `Commitment` (S3, and what rests on it) or, under A3, `Proximity`.
* `Rivals` (S1: the watch set and the habitual destinations) or, under A2 and A1, `NoRivals`.
* `Demonstrated` (G3-G5: the pre-contact configurations and placements) or, under A4 and A1,
  `Fixed`.
* `Assist` (G9, G11: the corridor, the floor, the push band, the escort and the completion
  watch); under A1 `NaiveAssist`, under A6 `Unassisted`.
"""

from __future__ import annotations

import numpy as np

from stats.geometry import box_offset
from stats.schema import ClassStats, PushStats

from ..side_channel import Entity
from . import approach, carry, push
from . import target as tgt
from .commit import Box, policy_referent
from .identity import Identity
from .profiles import DeltaEef

# -- S3 --------------------------------------------------------------------------------------


class Commitment:
    """S3 (the paper): the policy's referent is the object its chunk commits to (Eq. 2, 3).
    On it rest the suppression of a wrong binding while the hand is at the instructed object,
    the unseen object's first-decision rule (S8), the local triggers (S6, S7 and the carry's
    failure to progress, G11), the carry's consecutive verdicts and gates (S5), the push's
    direction tests (U2) and the dissolution of a transport that stops progressing (G10)."""

    local = True   # S6, S7 and the carry's failure to progress count

    def referent(self, boxes: list[Box], ee: np.ndarray, q_hat: np.ndarray, eps: float) -> str | None:
        return policy_referent(boxes, ee, q_hat, eps)

    def unseen(self, ident: Identity, first: bool) -> bool:
        """S8: an unseen object at the episode's first decision."""
        return not ident.seen and first

    def binds_wrong(self, far: bool, at_object: bool) -> bool:
        """S4 for a chunk committed to another object: not while the hand is at the instructed
        one, nor within its commitment radius (`far`)."""
        return far and not at_object

    def carries_wrong(self, committed: bool, dwelling: bool, repeated: bool, stable: bool, inside: bool) -> bool:
        """S5 for a carry `committed` to another destination: dwelling over it or heading for it
        n chunks running (`repeated`), with a stable grasp, inside the height envelope."""
        return committed and (dwelling or repeated) and stable and inside

    def stuck(self, errors: list[float], n: int, eps: float) -> bool:
        """G10: the error has not fallen by more than eps over n replans."""
        return len(errors) > n and errors[-n - 1] - min(errors[-n:]) <= eps

    def sets_down_off_line(self, line: push.Line, obj: Entity, reference: tgt.Target, ee: np.ndarray,
                           delta: np.ndarray, kappa_p: float, layout: DeltaEef) -> bool:
        """U2 approaching: the chunk sets the hand down at the object off the instructed line."""
        down = push.set_down(ee, delta, reference.top, kappa_p, layout)
        return push.off_line(line, obj, reference, ee, down)

    def pushes_off(self, watch: push.Watch, ee: np.ndarray, q_hat: np.ndarray, eps: float) -> bool:
        """U2 pushing: the chunk leaves the instructed line n chunks running."""
        return watch.heading_off(ee, q_hat, eps)


class Proximity(Commitment):
    """A3: the referent is the nearest object within its radius of the hand, and nothing that
    rests on the commitment test is left (see `Commitment`)."""

    local = False

    def referent(self, boxes: list[Box], ee: np.ndarray, q_hat: np.ndarray, eps: float) -> str | None:
        return nearest_within(boxes, ee)

    def unseen(self, ident: Identity, first: bool) -> bool:
        return False

    def binds_wrong(self, far: bool, at_object: bool) -> bool:
        return True

    def carries_wrong(self, committed: bool, dwelling: bool, repeated: bool, stable: bool, inside: bool) -> bool:
        return committed

    def stuck(self, errors: list[float], n: int, eps: float) -> bool:
        return False

    def sets_down_off_line(self, line: push.Line, obj: Entity, reference: tgt.Target, ee: np.ndarray,
                           delta: np.ndarray, kappa_p: float, layout: DeltaEef) -> bool:
        return False

    def pushes_off(self, watch: push.Watch, ee: np.ndarray, q_hat: np.ndarray, eps: float) -> bool:
        return False


def nearest_within(boxes: list[Box], q: np.ndarray) -> str | None:
    """A3: the referent by proximity: the nearest box whose distance is within its radius."""
    best, best_d = None, np.inf
    for b in boxes:
        d = float(np.linalg.norm(box_offset(q, b.centre, b.half)))
        if d <= b.rho and d < best_d:
            best, best_d = b.name, d
    return best


# -- S1 --------------------------------------------------------------------------------------


class Rivals:
    """S1 (the paper): every other movable object is a candidate referent (the watch set) and
    every habitual destination other than the instructed one competes with it."""

    def admits(self, e: Entity, instructed: str) -> bool:
        return True

    def destinations(self, rivals: list[tuple[Entity, float]]) -> list[tuple[Entity, float]]:
        return rivals


class NoRivals(Rivals):
    """A2: the instructed referent alone, no watch set and no competing destination."""

    def admits(self, e: Entity, instructed: str) -> bool:
        return e.name == instructed

    def destinations(self, rivals: list[tuple[Entity, float]]) -> list[tuple[Entity, float]]:
        return []


# -- G3-G5 -----------------------------------------------------------------------------------


class Demonstrated:
    """G3-G5 (the paper): the demonstrated pre-contact configuration (on the instructed line for
    a push, U1) and the demonstrated placement of the destination class."""

    def approach(self, obj: Entity, reference: tgt.Target | None, ee_rot: np.ndarray,
                 pushing: bool) -> tuple[tgt.Target | None, bool]:
        """The transport's target and whether it is a push's (U2)."""
        return reference, pushing

    def place(self, dest: Entity, cls: ClassStats | None, scatter_only: bool) -> carry.Place | None:
        return carry.place(dest, cls, scatter_only=scatter_only) if cls else None


class Fixed(Demonstrated):
    """A4 (and A1): a fixed `height` over the referent or the destination, no posture target,
    descent tolerance or acceptance region; landing is coming within a step (`s`, `s_carry`)."""

    def __init__(self, height: float, s: float, s_carry: float) -> None:
        self.height, self.s, self.s_carry = height, s, s_carry

    def approach(self, obj: Entity, reference: tgt.Target | None, ee_rot: np.ndarray,
                 pushing: bool) -> tuple[tgt.Target | None, bool]:
        return tgt.fixed_target(obj, ee_rot, self.height, self.s), False

    def place(self, dest: Entity, cls: ClassStats | None, scatter_only: bool) -> carry.Place | None:
        return carry.fixed_place(dest, self.height, self.s_carry)


# -- G9, G11 ---------------------------------------------------------------------------------


class Assist:
    """The hand-back assistance (the paper): the descent corridor after an approach hand-back
    (G9), the height floor while carrying (G9), the push's band (U2), the escorted release onto a
    supporting surface and the completion watch while the policy places (G11)."""

    watches = True   # the completion certificates watch the policy's placing (G11)

    def corridor(self, chunk: np.ndarray, ee: np.ndarray, target: tgt.Target, kappa_p: float,
                 layout: DeltaEef) -> np.ndarray:
        return approach.corridor(chunk, ee, target, kappa_p, layout)

    def floor(self, chunk: np.ndarray, obj: Entity, dest: Entity, cls: ClassStats | None, kappa_p: float,
              layout: DeltaEef) -> np.ndarray:
        if not cls:
            return chunk
        return carry.raise_to_floor(chunk, obj, carry.place(dest, cls), kappa_p, layout.pos_scale,
                                    layout.pos.start + 2, layout.limit)

    def on_line(self, chunk: np.ndarray, ee: np.ndarray, line: push.Line, stats: PushStats, bottom: float,
                kappa_p: float, layout: DeltaEef) -> np.ndarray:
        return push.keep_on_line(chunk, ee, line, stats, bottom, kappa_p, layout)

    def escorts(self, place: carry.Place) -> bool:
        """A landed placement transport escorts the release (else the policy places): onto a
        supporting surface, not for a class approached from the side (masked)."""
        return not place.masked


class NaiveAssist(Assist):
    """A1: the naive transport hands back, keeping the corridor and the escort; no floor, band or
    completion watch."""

    watches = False

    def floor(self, chunk: np.ndarray, obj: Entity, dest: Entity, cls: ClassStats | None, kappa_p: float,
              layout: DeltaEef) -> np.ndarray:
        return chunk

    def on_line(self, chunk: np.ndarray, ee: np.ndarray, line: push.Line, stats: PushStats, bottom: float,
                kappa_p: float, layout: DeltaEef) -> np.ndarray:
        return chunk


class Unassisted(NaiveAssist):
    """A6: no hand-back assistance at all: no corridor and no escort either."""

    def corridor(self, chunk: np.ndarray, ee: np.ndarray, target: tgt.Target, kappa_p: float,
                 layout: DeltaEef) -> np.ndarray:
        return chunk

    def escorts(self, place: carry.Place) -> bool:
        return False
