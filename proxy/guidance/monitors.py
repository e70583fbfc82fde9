"""The mechanisms the engine composes. Each is handed what it needs and returns a verdict; none
changes the engine's phase (only `engine.GuidanceEngine` does, through `phases.Machine`).

* `Contact`: the interaction state of the hand and the instructed object (P3).
* `Budget`: transports per stage and the completion certificate of a second one (G10).
* `Habits`: the retrieved training scene and its habitual destinations (S1).
* `Referents`: geometric identity (G2) and the candidates of the commitment test (S1, S3).
* `ApproachMonitor`: wrong binding, posture mismatch, failure to bind, unseen object (S4, S6-S8).
* `CarryMonitor`: destination mismatch (S5) and the carry's own failure to progress (G11).
* `PlacementWatch`: the completion certificates while the policy places (G11).

Under A1 the engine is built with `NaiveApproach` and `NaiveCarry` instead; what the commitment
test decides (A3) and the watch set (A2) are strategies the monitors are handed (`strategies`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from stats import embedding
from stats.constants import GRIPPER_REST, Progress
from stats.geometry import box_offset
from stats.schema import ClassStats, Stats

from ..side_channel import Entity, SideChannel
from . import approach, carry
from . import target as tgt
from .commit import Box
from .gains import Gains
from .identity import Identity, TypeTable
from .margins import CONTACT, HELD_DRIFT, HELD_SWING, REACH, SAME_BOX
from .phases import Interaction, Placing
from .strategies import Commitment, Rivals
from .triggers import Cause, Trigger

# -- P3 --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Reading:
    state: Interaction
    at_object: bool     # the hand is at the instructed object (near, attached, or holding it)
    held: bool


class Contact:
    """P3 from relative motion: held when the object was lifted `onset` clear of its rest in
    this stage and keeps its offset to the TCP within the hand's reach; the hand is at it within
    `margins.CONTACT` of its box. Not latched: a hand that touched and left is free again."""

    def __init__(self, onset: float) -> None:
        self.onset = onset
        self.rest_z: dict[str, float] = {}
        self.prev_rel: np.ndarray | None = None
        self.lifted = False

    def new_stage(self) -> None:
        self.lifted = False

    def read(self, g: SideChannel, obj: Entity, carrying: bool) -> Reading:
        at = not box_offset(g.ee_pos, obj.pos, obj.half + CONTACT).any()
        self.rest_z.setdefault(obj.name, float(obj.pos[2]))
        rel = obj.pos - g.ee_pos
        drift = HELD_SWING if carrying else HELD_DRIFT  # hysteresis
        with_hand = self.prev_rel is not None and float(np.linalg.norm(rel - self.prev_rel)) < drift
        with_hand = with_hand and not box_offset(g.ee_pos, obj.pos, obj.half + drift + REACH).any()
        self.prev_rel = rel
        if obj.pos[2] > self.rest_z[obj.name] + self.onset:
            self.lifted = True
        held = self.lifted and with_hand
        if held:
            state = Interaction.EFFECTING
        elif carrying:
            state = Interaction.DETACHING
        elif at:
            state = Interaction.ATTACHED if with_hand else Interaction.NEAR
        else:
            state = Interaction.FREE
        return Reading(state, at, held)


# -- G10 -------------------------------------------------------------------------------------


class Budget:
    """G10: each stage (clause, approach or carry) has `per_stage` transports, kept across
    re-entries (a regrasp does not refill it); a second one needs a completion certificate."""

    def __init__(self, per_stage: int) -> None:
        self.per_stage = per_stage
        self.left = per_stage
        self.saved: dict[tuple[int, bool], int] = {}
        self.certified = False

    def move(self, old: tuple[int, bool], new: tuple[int, bool]) -> None:
        """Leave stage `old` (clause index, carrying) for `new`, which starts uncertified."""
        self.saved[old] = self.left
        self.left = self.saved.get(new, self.per_stage)
        self.certified = False

    def certify(self) -> None:
        """A completion certificate (G11, or S7's failure to bind) holds: a second transport may start."""
        self.certified = True

    def may_start(self) -> bool:
        return self.left > 0 and (self.left == self.per_stage or self.certified)

    def spend(self) -> None:
        self.left -= 1
        self.certified = False


# -- S1 --------------------------------------------------------------------------------------


class Habits:
    """S1: the training scene nearest to the episode's first settled frame; the goal predicates
    of its tasks give the habitual destinations (names and classes), every clause of every task
    counting. (Habitual objects need no list of their own: every movable object is a candidate
    referent, as the watch set.)"""

    def __init__(self, stats: Stats) -> None:
        self.stats = stats
        self.embed = embedding.encoder(stats.config.scene_encoder)  # the encoder mining used
        self.library = {k: np.asarray(v.embedding) for k, v in stats.scenes.items() if v.embedding}
        self.clear()

    def clear(self) -> None:
        self.scene: str | None = None
        self.destinations: set[str] | None = None
        self.classes: set[str] = set()

    def retrieve(self, image: np.ndarray) -> str | None:
        """The scene, or None when the statistics hold no scene embeddings."""
        if not self.library:
            return None
        try:
            scene, _ = embedding.nearest(self.embed(image), self.library)
        except ValueError:
            return None
        self.scene = scene
        self.destinations, self.classes = set(), set()
        for task in self.stats.scenes[scene].tasks:
            for c in task.clauses:
                self.destinations.add(c.destination)
                self.classes.add(c.cls)
        return scene

    def habitual(self, e: Entity, g: SideChannel) -> bool:
        """Whether a destination entity is habitual: by name if the scene has it, else by class
        (without a retrieval every other destination competes)."""
        if self.destinations is None:
            return True
        if e.name.split("/")[0] in self.destinations or e.name in self.destinations:
            return True
        named = any(d in g.entities or any(x.startswith(d + "/") for x in g.entities) for d in self.destinations)
        return not named and e.cls in self.classes


# -- G2, S3 ----------------------------------------------------------------------------------


class Referents:
    """G2 identities, cached for the episode (geometry does not change), and the boxes of the
    commitment test with their radii rho_e."""

    def __init__(self, stats: Stats, eps: float, rivals: Rivals) -> None:
        self.stats, self.rivals = stats, rivals
        self.types = TypeTable(stats.types, eps)
        self.pushed = TypeTable(stats.types, eps, pushed=True)
        self.rhos = {k: t.commitment_radius or 0.0 for k, t in stats.types.items()}
        self.known: dict[str, tuple] = {}

    def clear(self) -> None:
        self.known = {}

    def identify(self, e: Entity, push: bool = False) -> Identity | None:
        """G2 for a grasp; with `push`, against the types the demonstrations pushed (U2)."""
        if push:
            return self.pushed.identify(e.shape, e.half)
        known = self.known.get(e.name)
        moved = e.shape is None and known is not None and not np.allclose(known[1], e.half, atol=SAME_BOX)
        if known is None or known[0] != e.shape or moved:
            known = (e.shape, e.half, self.types.identify(e.shape, e.half))
            self.known[e.name] = known
        return known[2]

    def rho(self, type_: str) -> float:
        return self.rhos.get(type_, 0.0)

    def candidates(self, g: SideChannel, instructed: str) -> list[Box]:
        """S1: the instructed object and the watch set (every other movable object; under A2
        none, `strategies.NoRivals`)."""
        objects = [e for e in g.entities.values() if e.kind == "object"
                   and (e.movable or e.name == instructed) and self.rivals.admits(e, instructed)]
        fresh = [e for e in objects if e.name not in self.known or self.known[e.name][0] != e.shape]
        for e, ident in zip(fresh, self.types.identify_many([(e.shape, e.half) for e in fresh])):
            self.known[e.name] = (e.shape, e.half, ident)
        boxes = []
        for e in objects:
            ident = self.identify(e)
            boxes.append(Box(e.name, e.pos, e.half, self.rho(ident.type) if ident else 0.0))
        return boxes


# -- S4, S6, S7, S8 --------------------------------------------------------------------------


@dataclass(frozen=True)
class ApproachVerdict:
    cause: Cause | None = None       # a trigger that wants a transport
    switch_to: int | None = None     # P4: the policy commits to another unsatisfied clause's object


class ApproachMonitor:
    """The approach-stage triggers, in the order of Algorithm 1; what the commitment test
    decides is `binding`'s (`strategies.Commitment`, or under A3 `strategies.Proximity`)."""

    def __init__(self, gains: Gains, binding: Commitment, windows: tuple[int, int]) -> None:
        self.gains, self.binding = gains, binding
        self.windows = windows   # N and N after a completed clause [steps]
        self.restart()

    def restart(self) -> None:
        """S7 counts afresh (a new clause, a new transport)."""
        self.progress = Progress(self.gains.s, self.gains.s_r)

    def touch(self, step: int) -> None:
        """The hand is at the instructed object: S7 does not count meanwhile."""
        self.progress.touch(step)

    def verdict(self, g: SideChannel, obj: Entity, ident: Identity, referent: str | None, other_clause: int | None,
                reference: tgt.Target | None, r_hat: np.ndarray, first: bool, at_object: bool,
                after_clause: bool, rho: float) -> ApproachVerdict:
        """`first`: the episode's first decision; `other_clause`: the unsatisfied clause whose
        object `referent` is, if any."""
        b = self.binding
        if b.unseen(ident, first):
            return ApproachVerdict(Cause(Trigger.UNSEEN, "unseen object: first decision (S8)"))
        if referent is not None and referent != obj.name:
            if other_clause is not None:
                return ApproachVerdict(switch_to=other_clause)
            far = float(np.linalg.norm(box_offset(g.ee_pos, obj.pos, obj.half))) >= rho
            if b.binds_wrong(far, at_object):
                text = f"wrong binding: policy commits to {referent} (S4)"
                return ApproachVerdict(Cause(Trigger.WRONG_BINDING, text))
        if reference is None or at_object or not b.local:
            return ApproachVerdict()
        stalled = self._stalled(g, reference, after_clause)
        if stalled is not None:
            text = f"failure to bind: {stalled} steps without progress (S7)"
            return ApproachVerdict(Cause(Trigger.FAILURE_TO_BIND, text))
        if g.ee_pos[2] > reference.top and approach.posture_mismatch(reference, g.ee_rot, r_hat, self.gains.s_r):
            return ApproachVerdict(Cause(
                Trigger.POSTURE, "posture mismatch: the chunk does not turn the hand to the demonstrated posture (S6)"))
        return ApproachVerdict()

    def _stalled(self, g: SideChannel, reference: tgt.Target, after_clause: bool) -> int | None:
        """S7: steps without progress once they reach N, else None."""
        if g.step is None:
            return None
        point = reference.grasp if reference.grasp is not None else reference.pos
        since = self.progress.update(g.step, float(np.linalg.norm(g.ee_pos - point)),
                                     tgt.posture_error(reference, g.ee_rot), g.gripper)
        limit = self.windows[1] if after_clause else self.windows[0]
        return since if since >= limit else None


class NaiveApproach(ApproachMonitor):
    """A1: one transport over the instructed object at the episode's first decision, no other
    approach trigger."""

    def verdict(self, g: SideChannel, obj: Entity, ident: Identity, referent: str | None, other_clause: int | None,
                reference: tgt.Target | None, r_hat: np.ndarray, first: bool, at_object: bool,
                after_clause: bool, rho: float) -> ApproachVerdict:
        if first:
            text = "naive transport: over the instructed object at the start (A1)"
            return ApproachVerdict(Cause(Trigger.NAIVE, text))
        return ApproachVerdict()


# -- S5, G11 (carrying) ----------------------------------------------------------------------


@dataclass(frozen=True)
class CarryVerdict:
    cause: Cause | None
    rival: str          # the destination the carry commits to instead ("" if none)


class CarryMonitor:
    """S5: a carry that commits to another (habitual) destination, by heading for n consecutive
    chunks or by dwelling over it, without committing to the instructed one, with a stable grasp
    (S5 gate) and the held object inside the demonstrated height envelope; and the carry's own
    failure to progress toward its destination for N steps (G11, a completion certificate).
    Under A3 (`strategies.Proximity`) the first of these alone. With `predicted_dwell` (X3,
    beyond the paper) dwelling also asks the chunk's predicted position of the held object (S2)
    to stay within the rival's radius: a carry that passes over a rival on its way is no
    commitment to it. With `passing` (X4, beyond the paper) dwelling over a rival does not count
    while the chunk brings the held object at least one carry step (s_carry) nearer the
    instructed destination's footprint: it is on its way there."""

    def __init__(self, gains: Gains, binding: Commitment, window: int, predicted_dwell: bool = False,
                 passing: bool = False) -> None:
        self.gains, self.binding, self.window = gains, binding, window
        self.predicted_dwell, self.passing = predicted_dwell, passing
        self.verdicts = 0
        self.chunks = 0   # the carry stage's chunks so far
        self.prev_gripper: float | None = None   # the finger opening at the previous chunk
        self.new_clause()

    def restart(self) -> None:
        """The object was grasped: the stage's chunks and heading verdicts count afresh."""
        self.verdicts = self.chunks = 0

    def new_clause(self) -> None:
        self.progress = Progress(self.gains.s_carry, self.gains.s_r)

    def verdict(self, g: SideChannel, obj: Entity, dest: Entity, dest_cls: ClassStats | None, q_hat: np.ndarray,
                rivals: list[tuple[Entity, float]]) -> CarryVerdict:
        """The verdict on one of the carry's chunks; `rivals`: the habitual destinations other
        than the instructed one, with their carry radii."""
        self.chunks += 1
        return self._verdict(g, obj, dest, dest_cls, q_hat, rivals)

    def _verdict(self, g: SideChannel, obj: Entity, dest: Entity, dest_cls: ClassStats | None, q_hat: np.ndarray,
                 rivals: list[tuple[Entity, float]]) -> CarryVerdict:
        eps = self.gains.eps
        radius = (dest_cls.carry_radius or 0.0) if dest_cls else 0.0
        instructed = carry.heading_to(dest, radius, obj.pos[:2], q_hat[:2]) or carry.dwelling_at(
            dest, radius, obj.pos[:2])
        rival, dwelling = None, False
        onward = self.passing and carry.nearing(dest, obj.pos[:2], q_hat[:2], self.gains.s_carry)   # X4
        for e, r in rivals:
            stays = (not self.predicted_dwell or carry.dwelling_at(e, r, q_hat[:2])) and not onward   # X3, X4
            if carry.dwelling_at(e, r, obj.pos[:2]) and stays:
                rival, dwelling = e.name, True
                break
            if carry.heading_to(e, r, obj.pos[:2], q_hat[:2]):
                rival = e.name
        committed = bool(rival) and not instructed
        self.verdicts = self.verdicts + 1 if committed else 0
        stable = self.prev_gripper is not None and abs(g.gripper - self.prev_gripper) < GRIPPER_REST
        self.prev_gripper = g.gripper
        place_ = carry.place(dest, dest_cls) if dest_cls else None
        inside = True   # S5 gate: inside the height envelope (else the floor lifts it)
        if place_ is not None:
            floor = carry.floor_height(place_, float(np.linalg.norm(obj.pos[:2] - place_.object_target[:2])))
            inside = floor is None or float(obj.pos[2] - obj.half[2]) - place_.surface >= floor - eps
        if self.binding.carries_wrong(committed, dwelling, self.verdicts >= self.gains.n, stable, inside):
            text = f"wrong destination: carry {'dwells at' if dwelling else 'heads to'} {rival} (S5)"
            return CarryVerdict(Cause(Trigger.WRONG_DESTINATION, text), rival)
        if place_ is not None and g.step is not None and self.binding.local:
            dist = float(np.linalg.norm(obj.pos[:2] - place_.object_target[:2]))
            since = self.progress.update(g.step, dist, 0.0, 0.0)
            if since >= self.window and not carry.dwelling_at(dest, radius, obj.pos[:2]):
                text = f"carry: no progress toward the destination for {since} steps (G11)"
                return CarryVerdict(Cause(Trigger.CERTIFICATE, text), rival or "")
        return CarryVerdict(None, rival or "")


class NaiveCarry(CarryMonitor):
    """A1: one transport over the destination at the carry's first chunk, no other carry trigger."""

    def _verdict(self, g: SideChannel, obj: Entity, dest: Entity, dest_cls: ClassStats | None, q_hat: np.ndarray,
                 rivals: list[tuple[Entity, float]]) -> CarryVerdict:
        if self.chunks == 1:
            return CarryVerdict(Cause(Trigger.NAIVE, "naive transport: over the destination after the grasp (A1)"), "")
        return CarryVerdict(None, "")


# -- G11 (placing) ---------------------------------------------------------------------------


class Watch(enum.Enum):
    QUIET = "quiet"
    AGAIN = "again"      # the object dwells beside Omega_d longer than the demonstrated dwell: transport again
    ESCORT = "escort"    # it dwells over Omega_d without descending for that long: escort the release


class PlacementWatch:
    """G11 after a carry hand-back, or once the policy has carried the object over its
    instructed destination (an unmasked class) itself: leaving Omega_d for n observations
    certifies a second transport; dwelling outside it within the carry radius for longer than
    the Q.95 demonstrated dwell transports it again; staying inside it without descending for
    that long starts the escort (descend to the release height over the target, then open).
    The counts of one placing phase are its state's (`phases.Placing`); the time spent dwelling
    beside the placement outlives it, until `restart`."""

    def __init__(self, gains: Gains, replan: int) -> None:
        self.gains, self.replan = gains, replan
        self.dwell_outside = 0

    def restart(self) -> None:
        self.dwell_outside = 0

    def update(self, p: Placing, obj: Entity, dest: Entity, cls: ClassStats | None) -> tuple[bool, Watch]:
        """(whether the object has been outside Omega_d for n observations: a certificate, what
        to do)."""
        eps = self.gains.eps
        bottom = float(obj.pos[2] - obj.half[2])
        inside = float(np.linalg.norm(obj.pos[:2] - p.place.object_target[:2])) <= p.place.tolerance
        descending = p.prev_bottom is not None and bottom < p.prev_bottom - eps
        p.prev_bottom = bottom
        limit = (cls.dwell_steps if cls else None) or math.inf
        if not inside:
            p.dwell = 0
            p.outside += 1
            near = carry.dwelling_at(dest, (cls.carry_radius if cls else None) or 0.0, obj.pos[:2])
            self.dwell_outside = self.dwell_outside + self.replan if near else 0
            return p.outside >= self.gains.n, Watch.AGAIN if self.dwell_outside > limit else Watch.QUIET
        p.outside = self.dwell_outside = 0
        p.dwell = 0 if descending else p.dwell + self.replan
        return False, Watch.ESCORT if p.dwell > limit else Watch.QUIET
