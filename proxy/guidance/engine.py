"""The per-session state machine of Algorithm 1 (paper Sec. 3, App. A).

Per observation (`observe`): read the side channel; track the interaction state (P3: held
when lifted and moving with the hand within its reach; contact while the hand is at the
object) and the active clause (P4); while a transport runs, end it on entering the
pre-contact set (G8: the frozen policy is then queried on the true observation), dissolve it
when its premise changes or its error stops falling (G10), else answer with the next bounded
transport chunk without querying the policy (G6).

Per policy chunk (`on_chunk`), approaching: predict the endpoint (S2), find the policy's
referent (S3); start a transport to the instructed object's pre-contact configuration (G3, G4)
on a wrong binding (S4), a posture mismatch (S6), a failure to bind (S7) or an unseen object at
the first decision (S8); keep the descent after a hand-back in the lateral corridor (G9).
Carrying: a commitment to another (habitual, S1) destination (S5) starts a transport to the
instructed placement (G5) along the class height profile (G7), which ends with the escorted
descent and release onto a supporting surface, or hands back one step above the release
height where the class is approached from the side (G8, G11); the policy's actions keep the
height floor (G9); after a carry hand-back, completion certificates re-arm a transport or
escort the descent and release (G11). At most two transports per stage, the second with a
certificate (G10). The policy's commands are held within the envelope of the demonstrated
commands (G12).

Missing or malformed input gives a pass-through decision with its reason, never an exception.
Carry-stage methods live in `carry_stage` (a mixin); ablations in `ablations`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from stats import embedding
from stats.geometry import box_offset
from stats.schema import Stats

from . import approach, carry
from . import target as tgt
from .ablations import FIXED_HEIGHT, Ablations
from .carry_stage import CarryStage
from .commit import Box, policy_referent
from .decision import Decision, Mode, Transport
from .grounding import Grounding, GroundingError, parse
from .identity import TypeTable
from .predict import endpoint
from .profiles import ActionProfile
from .replacement import MODES as REPLACE_MODES
from .replacement import Replacement
from .transport import clamp_to_envelope, plan, plan_unbounded

ONSET = 0.03


@dataclass(frozen=True)
class GuidanceConfig:
    profile: ActionProfile
    replan: int = 5
    clamp_policy: bool = True   # G12
    image_key: str = "observation/image"  # the camera whose first frame retrieves the training scene (S1)
    ablations: Ablations = Ablations()
    acceptance: str = "range_and_scatter"  # V1: Omega_d as range and scatter (paper) or scatter only
    replace: str = "none"  # the hand-back replacement study: none, default or hold (`replacement`)

    def __post_init__(self) -> None:
        if self.acceptance not in ("range_and_scatter", "scatter"):
            raise ValueError(f"acceptance={self.acceptance!r}: choose 'range_and_scatter' or 'scatter'")
        if self.replace not in REPLACE_MODES:
            raise ValueError(f"replace={self.replace!r}: choose one of {', '.join(REPLACE_MODES)}")


class GuidanceEngine(CarryStage):
    """One session's guidance. Pure: it is handed observations and chunks, never a socket."""

    def __init__(self, stats: Stats, config: GuidanceConfig) -> None:
        self.stats, self.config, self.profile = stats, config, config.profile
        g, c = stats.globals, stats.config
        self.kappa_p, self.kappa_r = float(g["kappa_p"]), float(g["kappa_R"])
        self.s, self.s_r = float(g["step_approach"]), float(g["step_rot"])
        self.s_carry = float(g["step_carry"])
        self.eps, self.n = float(c["epsilon"]), int(c["n_consecutive"])
        self.budget_per_stage = int(c["transports_per_stage"])
        self.ab = config.ablations
        self.types = TypeTable(stats.raw["types"], self.eps)
        self.embed = embedding.encoder(c.get("scene_encoder", embedding.DEFAULT))  # S1: the encoder mining used
        self._rhos: dict[str, float] = {}  # commitment radius per training type (fixed by the statistics)
        self.episode: str | None = None
        self.scene: str | None = None
        self.habitual: dict | None = None
        self.reset()
        self.wants_first_frame = True  # also for clients that send no reguide/episode

    def reset(self) -> None:
        self.stage = 0
        self.carrying = False
        self.budget = self.budget_per_stage
        self.transport: Transport | None = None
        self.decisions = 0
        self.rest_z: dict[str, float] = {}
        self.budgets: dict[tuple[int, bool], int] = {}
        self.grounding: Grounding | None = None
        self.shape: tuple[int, ...] | None = None
        self.dtype: np.dtype | None = None
        self.touched = False
        self.event = ""
        self._identities: dict = {}
        self.prev_rel: np.ndarray | None = None
        self.prev_gripper: float | None = None
        self.lifted = False
        self.verdicts = 0
        self.progress = approach.Progress()
        self.corridor: tgt.Target | None = None
        self.wants_first_frame = False
        self.decisions_in_carry = 0
        self.certified = False
        self.done: set[int] = set()
        self.arming_from: str | None = None
        self.carry_progress = approach.Progress()
        self.landed_place: carry.Place | None = None
        self.dwell = self.outside = self.dwell_outside = 0
        self.prev_bottom: float | None = None
        self.replacement = Replacement(self.config.replace)
        self.first_hand_back: str | None = None  # "before grasp" or "after grasp", for the report

    # -- per observation -----------------------------------------------------------------------

    def observe(self, side: Mapping[str, Any]) -> Decision:
        try:
            g = parse(side)
        except GroundingError as exc:
            self.grounding = None
            return Decision(True, info={"mode": Mode.PASSTHROUGH.value, "cause": f"no guidance: {exc}"})
        if g.episode is not None and g.episode != self.episode:
            self.episode = g.episode
            self.reset()
            self.scene = self.habitual = None
            self.wants_first_frame = True
        self.grounding = g
        clause = self._clause(g)
        if clause is None:
            return Decision(True, info=self._info(Mode.POLICY, "all clauses done"))
        obj = g.entities[clause.object]
        self._contact(g, obj)
        held = self._held(g, obj)
        if held and not self.carrying:
            self._phase(carrying=True)
            self.corridor = None
            self.decisions_in_carry = 0
            self.certified = False
            self.verdicts = 0
            if self.transport is not None:
                self._end("dissolved: object grasped (premise changed)")
        elif self.carrying and not held:
            self._phase(carrying=False)
            self.landed_place = None
            if self.transport is not None:
                self._end("dissolved: object released or dropped (premise changed)")
            if self._placed(g, clause, obj):  # P4: the next clause arms once the hand has left
                self.done.add(self.stage)
                self.arming_from = obj.name
                self.event = (self.event + "; " if self.event else "") + f"clause {self.stage} done"
                self._switch(g, min((i for i in range(len(g.clauses)) if i not in self.done), default=len(g.clauses)))
                return Decision(True, info=self._info(Mode.POLICY, "clause done"))
            self.certified = True  # G11: it rests outside the destination, the policy let go
            released = "certificate: released outside the destination (G11)"
            self.event = (self.event + "; " if self.event else "") + released
        if self.arming_from is not None:
            prev = g.entities.get(self.arming_from)
            if prev is not None and not box_offset(g.ee_pos, prev.pos, prev.half + 0.02).any():
                return Decision(True, info=self._info(Mode.POLICY, "next instance arms once the hand has left"))
            self.arming_from = None
        other = self._touched_other(g)
        if other is not None and not self.carrying and self.transport is None:
            self._switch(g, other)
            return Decision(
                True, info=self._info(Mode.POLICY, f"instance switch: the hand is at clause {other}'s object (P4)")
            )
        if self.carrying:
            return self._observe_carry(g, clause, obj)
        if self.transport is None:
            return Decision(True, info=self._info(Mode.POLICY, "policy"))
        t = self.transport
        if tgt.in_precontact(t.target, g.ee_pos, g.ee_rot):
            self._end("landed")
            self.corridor = t.target
            self._hand_back(g, None if t.target.grasp is None else float(t.target.grasp[2]), after_grasp=False)
            return Decision(True, info=self._info(Mode.POLICY, "hand-back: entered the pre-contact set"))
        err = float(np.linalg.norm(g.ee_pos - t.target.pos)) + tgt.posture_error(t.target, g.ee_rot) * self.s / max(
            self.s_r, 1e-6
        )
        t.errors.append(err)
        if self._stuck(t):
            self._end("dissolved: no progress")
            return Decision(True, info=self._info(Mode.POLICY, "transport dissolved: no progress"))
        return Decision(False, self._transport_chunk(g, t), self._info(Mode.TRANSPORT, t.cause))

    def set_first_frame(self, image: np.ndarray) -> str | None:
        """S1: retrieve the training scene nearest to the episode's first settled frame; the
        goal predicates of its tasks give the habitual destinations (names and classes), every
        clause of every task counting. (Habitual objects need no list of their own here: every
        movable object is a candidate referent, as the watch set.) Returns the scene, or None
        when the statistics hold no scene embeddings."""
        library = {k: np.asarray(v["embedding"]) for k, v in self.stats.raw["scenes"].items() if v.get("embedding")}
        if not library:
            return None
        try:
            scene, _ = embedding.nearest(self.embed(image), library)
        except ValueError:
            return None
        self.scene = scene
        self.habitual = {"destinations": set(), "classes": set()}
        for task in self.stats.raw["scenes"][scene]["tasks"]:
            for c in task["clauses"]:
                self.habitual["destinations"].add(c["destination"])
                self.habitual["classes"].add(c["class"])
        return scene

    def _habitual_destination(self, e, g: Grounding) -> bool:
        """Whether a destination entity is habitual: by name if the scene has it, else by class."""
        if self.habitual is None:
            return True  # no retrieval: every other destination competes
        base = e.name.split("/")[0]
        if base in self.habitual["destinations"] or e.name in self.habitual["destinations"]:
            return True
        named = any(
            d in g.entities or any(x.startswith(d + "/") for x in g.entities) for d in self.habitual["destinations"]
        )
        return not named and (e.cls in self.habitual["classes"])

    def _contact(self, g: Grounding, obj) -> None:
        """P3 near/attached: the hand at the object now (not latched: a hand that touched and
        left is free again, and S4/S7 watch it again). Contact ends the G9 corridor, and the
        S7 counter does not run while in contact."""
        self.touched = not box_offset(g.ee_pos, obj.pos, obj.half + 0.005).any()
        if self.touched:
            self.corridor = None
            if g.step is not None:
                self.progress.since_step = g.step

    def _held(self, g: Grounding, obj) -> bool:
        """P3 held: the object was lifted clear of its rest in this stage and moves with the
        hand (its offset to the TCP kept since the last observation)."""
        self.rest_z.setdefault(obj.name, float(obj.pos[2]))
        rel = obj.pos - g.ee_pos
        # Hysteresis: 1 cm of drift to become held, 3 cm to stop being held (a swinging load
        # between two observations is still held).
        tolerance = 0.03 if self.carrying else 0.01
        with_hand = self.prev_rel is not None and float(np.linalg.norm(rel - self.prev_rel)) < tolerance
        # ... and within the hand's reach: a hand at rest far above a resting object keeps its
        # offset too.
        with_hand = with_hand and not box_offset(g.ee_pos, obj.pos, obj.half + tolerance + 0.02).any()
        self.prev_rel = rel
        if obj.pos[2] > self.rest_z[obj.name] + ONSET:
            self.lifted = True
        return self.lifted and with_hand

    def _placed(self, g: Grounding, clause, obj) -> bool:
        dest = g.entities[clause.destination]
        return not np.any(np.maximum(np.abs(obj.pos[:2] - dest.pos[:2]) - dest.half[:2], 0.0) > 0.0)

    # -- per policy chunk ---------------------------------------------------------------------

    def on_chunk(self, chunk: np.ndarray) -> Decision:
        decision = self._decide(np.asarray(chunk))
        if self.replacement.active and decision.info.get("mode") == Mode.POLICY.value:
            decision.info["replaced"] = self.replacement.mode  # every policy path went through _replaced
        return decision

    def _decide(self, chunk: np.ndarray) -> Decision:
        g = self.grounding
        if g is None or chunk.ndim != 2 or chunk.shape[1] != self.profile.dim:
            why = (
                "no grounding"
                if g is None
                else f"chunk of shape {chunk.shape} does not fit profile {self.profile.name}"
            )
            return Decision(False, chunk, {"mode": Mode.PASSTHROUGH.value, "cause": f"no guidance: {why}"})
        self.shape, self.dtype = chunk.shape, chunk.dtype
        self.decisions += 1
        finite = np.nan_to_num(chunk.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)  # never trust NaN/Inf
        clause = self._clause(g)
        if clause is None:
            return Decision(
                False, self._clamped(self._replaced(g, finite), chunk.dtype), self._info(Mode.POLICY, "policy")
            )
        obj = g.entities[clause.object]
        if self.carrying:
            self.decisions_in_carry += 1
            extra: dict = {"instructed": clause.destination}
            started = self._carry_check(g, clause, obj, finite, extra)
            if started is not None:
                return started
            return Decision(
                False,
                self._clamped(self._floored(g, clause, obj, self._replaced(g, finite)), chunk.dtype),
                self._info(Mode.POLICY, "policy") | extra,
            )
        ident = self._identify(obj)
        if ident is None:
            return Decision(
                False, chunk, {"mode": Mode.PASSTHROUGH.value, "cause": "no guidance: statistics hold no object type"}
            )
        q_hat, r_hat = endpoint(g.ee_pos, g.ee_rot, finite, self.profile, self.kappa_p, self.kappa_r)
        boxes = self._candidates(g, clause.object)
        referent = (
            policy_referent(boxes, g.ee_pos, q_hat, self.eps)
            if self.ab.commitment
            else _nearest_within(boxes, g.ee_pos)
        )  # A3: proximity replaces the endpoint test
        info_extra = {"referent": referent or "", "instructed": obj.name, "type": ident.type, "seen": ident.seen}
        reference = self._reference(g, obj, ident.type)
        cause = None
        if self.ab.naive:
            if self.decisions == 1:
                cause = "naive transport: over the instructed object at the start (A1)"
        elif not ident.seen and self.decisions == 1 and self.ab.commitment:
            cause = "unseen object: first decision (S8)"
        elif referent is not None and referent != obj.name and self._clause_of(g, referent) is not None:
            j = self._clause_of(g, referent)  # P4: another unsatisfied clause's object is a legitimate referent
            self._switch(g, j)
            return Decision(
                False,
                self._clamped(self._replaced(g, finite), chunk.dtype),
                self._info(Mode.POLICY, f"instance switch: the policy commits to clause {j}'s object (P4)")
                | info_extra,
            )
        elif referent is not None and referent != obj.name:
            rho = self._rho(ident.type)
            far = float(np.linalg.norm(box_offset(g.ee_pos, obj.pos, obj.half))) >= rho
            if (far and not self.touched) or not self.ab.commitment:
                cause = f"wrong binding: policy commits to {referent} (S4)"
        if cause is None and reference is not None and not self.touched and self.ab.commitment and not self.ab.naive:
            stalled = self._stalled(g, reference)
            if stalled is not None:
                cause = f"failure to bind: {stalled} steps without progress (S7)"
            elif g.ee_pos[2] > reference.top and approach.posture_mismatch(reference, g.ee_rot, r_hat, self.s_r):
                cause = "posture mismatch: the chunk does not turn the hand to the demonstrated posture (S6)"
        if cause is not None and cause.startswith("failure to bind"):
            self.certified = True  # no progress for N steps certifies a second transport (G10, G11)
        if cause is not None and self._may_start():
            t = self._start(g, obj, reference, cause)
            if t is not None:
                return Decision(False, self._transport_chunk(g, t), self._info(Mode.TRANSPORT, cause) | info_extra)
        why = (
            "policy"
            if cause is None
            else f"{cause}; "
            + ("budget spent" if self.budget <= 0 else "a second transport needs a completion certificate")
        )
        act = self._replaced(g, finite)
        if self.corridor is not None and not self.touched and self.ab.assist:  # G9: the descent after a hand-back
            act = approach.corridor(act, g.ee_pos, self.corridor, self.kappa_p, self.profile)
        return Decision(False, self._clamped(act, chunk.dtype), self._info(Mode.POLICY, why) | info_extra)

    def _stuck(self, t: Transport) -> bool:
        """G10: the error has not fallen by more than epsilon over n replans (never under A3)."""
        return (
            self.ab.commitment
            and len(t.errors) > self.n
            and t.errors[-self.n - 1] - min(t.errors[-self.n :]) <= self.eps
        )

    def _reference(self, g: Grounding, obj, type_: str) -> tgt.Target | None:
        """The demonstrated pre-contact configuration of the instructed object (G3)."""
        type_stats = self.stats.type(type_)
        clause = self._clause(g)
        dest = g.entities[clause.destination]
        slice_ = self.stats.slice(type_, destination=clause.destination.split("/")[0], cls=dest.cls)
        if type_stats is None or slice_ is None:
            return None
        return tgt.approach_target(obj, type_stats, slice_, g.ee_pos, g.ee_rot, self.s, self.eps)

    def _stalled(self, g: Grounding, reference: tgt.Target) -> int | None:
        """S7: steps without progress once they reach N (N after a completed clause), else None."""
        if g.step is None:
            return None
        point = reference.grasp if reference.grasp is not None else reference.pos
        since = self.progress.update(
            g.step,
            float(np.linalg.norm(g.ee_pos - point)),
            tgt.posture_error(reference, g.ee_rot),
            g.gripper,
            self.s,
            self.s_r,
        )
        limit = int(self.stats.globals["N"] if self.stage == 0 else self.stats.globals["N_after_clause"])
        return since if since >= limit else None

    # -- internals ----------------------------------------------------------------------------

    def _clause(self, g: Grounding):
        return g.clauses[self.stage] if self.stage < len(g.clauses) else None

    def _phase(self, carrying: bool) -> None:
        """Enter the approach or carry stage of the active clause. Each stage keeps its own
        budget of transports (G10) across re-entries: a regrasp does not refill it."""
        self.budgets[(self.stage, self.carrying)] = self.budget
        self.carrying = carrying
        self.budget = self.budgets.get((self.stage, carrying), self.budget_per_stage)

    def _switch(self, g: Grounding, index: int) -> None:
        """P4: make clause `index` the active instance, with a fresh stage."""
        self.budgets[(self.stage, self.carrying)] = self.budget
        self.stage = index
        self.budget = self.budgets.get((index, self.carrying), self.budget_per_stage)
        self.touched = self.lifted = self.certified = False
        self.corridor = None
        self.progress = approach.Progress()
        self.carry_progress = approach.Progress()

    def _touched_other(self, g: Grounding) -> int | None:
        """The index of another unsatisfied clause whose object the hand is at, if any."""
        for i, c in enumerate(g.clauses):
            if i != self.stage and i not in self.done:
                e = g.entities[c.object]
                if not box_offset(g.ee_pos, e.pos, e.half + 0.005).any():
                    return i
        return None

    def _clause_of(self, g: Grounding, name: str) -> int | None:
        for i, c in enumerate(g.clauses):
            if c.object == name and i not in self.done:
                return i
        return None

    def _identify(self, e):
        """G2 identity of an entity, cached for the episode (geometry does not change)."""
        known = self._identities.get(e.name)
        if known is None or known[0] != e.shape or (e.shape is None and not np.allclose(known[1], e.half, atol=1e-3)):
            known = (e.shape, e.half, self.types.identify(e.shape, e.half))
            self._identities[e.name] = known
        return known[2]

    def _rho(self, type_: str) -> float:
        rho = self._rhos.get(type_)
        if rho is None:
            t = self.stats.type(type_) or {}
            rho = self._rhos[type_] = float(t.get("commitment_radius") or 0.0)
        return rho

    def _candidates(self, g: Grounding, instructed: str) -> list[Box]:
        """S1: the instructed object and the watch set (every other movable object); under A2
        the instructed object alone."""
        boxes = []
        objects = [
            e
            for e in g.entities.values()
            if e.kind == "object"
            and (e.movable or e.name == instructed)
            and (self.ab.competitors or e.name == instructed)
        ]
        fresh = [e for e in objects if e.name not in self._identities or self._identities[e.name][0] != e.shape]
        for e, ident in zip(fresh, self.types.identify_many([(e.shape, e.half) for e in fresh])):
            self._identities[e.name] = (e.shape, e.half, ident)
        for e in objects:
            ident = self._identify(e)
            boxes.append(Box(e.name, e.pos, e.half, self._rho(ident.type) if ident else 0.0))
        return boxes

    def _start(self, g: Grounding, obj, reference: tgt.Target | None, cause: str) -> Transport | None:
        """A transport to `reference` (this replan's pre-contact target), or under A4 to the fixed one."""
        target = reference if self.ab.precontact else tgt.fixed_target(obj, g.ee_rot, FIXED_HEIGHT, self.s)
        if target is None:
            return None
        self._spend()
        self.progress = approach.Progress()
        self.transport = Transport(target, cause)
        self.event = "transport started: target " + ", ".join(f"{v:.3f}" for v in target.pos)
        return self.transport

    def _may_start(self) -> bool:
        """G10: two transports per stage at most, the second only with a completion certificate."""
        return self.budget > 0 and (self.budget == self.budget_per_stage or self.certified)

    def _spend(self) -> None:
        self.budget -= 1
        self.certified = False

    def _end(self, why: str) -> None:
        self.transport = None
        self.event = (self.event + "; " if self.event else "") + f"transport {why}"

    def _transport_chunk(self, g: Grounding, t: Transport) -> np.ndarray:
        rows = self.shape[0] if self.shape else self.config.replan
        if self.ab.bounded:
            chunk = plan(
                g.ee_pos,
                g.ee_rot,
                t.target,
                rows,
                self.profile.grip_open,
                self.s,
                self.s_r,
                self.kappa_p,
                self.kappa_r,
                self.profile,
            )
        else:
            chunk = plan_unbounded(
                g.ee_pos, g.ee_rot, t.target.pos, t.target.rot, rows, self.profile.grip_open, self.profile
            )
        return chunk.astype(self.dtype) if self.dtype is not None else chunk

    def _hand_back(self, g: Grounding, goal_z: float | None, after_grasp: bool) -> None:
        """G8: a transport handed control back (or, onto a supporting surface, began its
        escorted release); the replacement study re-anchors here. `goal_z`: the demonstrated
        TCP height the default replacement descends to (None: none demonstrated)."""
        if self.first_hand_back is None:
            self.first_hand_back = "after grasp" if after_grasp else "before grasp"
        grip = self.profile.grip_close if after_grasp else self.profile.grip_open  # the landed transport's command
        self.replacement.landed(g.ee_pos, g.ee_rot, goal_z, after_grasp, grip)

    def _replaced(self, g: Grounding, chunk: np.ndarray) -> np.ndarray:
        """The policy's chunk, or after a hand-back under the replacement study the scripted
        one (before the wrapper's constraints; detection has already read the policy's)."""
        return self.replacement.apply(
            chunk, g.ee_pos, g.ee_rot, self.profile, self.s, self.s_r, self.kappa_p, self.kappa_r, self.eps
        )

    def _clamped(self, chunk: np.ndarray, dtype: np.dtype) -> np.ndarray:
        """G12: the policy's commands within the envelope of the demonstrated commands, in its dtype."""
        if self.config.clamp_policy:
            g = self.stats.globals
            chunk = clamp_to_envelope(
                chunk, g["envelope_carry" if self.carrying else "envelope_approach"], g["envelope_rot"], self.profile
            )
        return chunk.astype(dtype)

    def _info(self, mode: Mode, cause: str) -> dict[str, Any]:
        info = {
            "mode": mode.value,
            "cause": cause,
            "stage": f"{'carry' if self.carrying else 'approach'} {self.stage}",
            "transports_left": self.budget,
            "scene": self.scene or "",
        }
        if self.first_hand_back is not None:
            info["first_hand_back"] = self.first_hand_back
        if self.event:
            info["event"], self.event = self.event, ""
        return info


def _nearest_within(boxes: list[Box], q: np.ndarray) -> str | None:
    """A3: the referent by proximity: the nearest box whose distance is within its radius."""
    best, best_d = None, np.inf
    for b in boxes:
        d = float(np.linalg.norm(box_offset(q, b.centre, b.half)))
        if d <= b.rho and d < best_d:
            best, best_d = b.name, d
    return best
