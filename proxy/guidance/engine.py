"""The per-session guidance of Algorithm 1 (paper Sec. 3, App. A), as an explicit state machine.

The engine's state is a `phases.Phase` (the flow of Algorithm 1 for the active clause), with
what exists only in that phase in its state object (`phases.Descent`, `Moving`, `Placing`,
`Pushing`, `Arming`; a transport carries the state it returns to), and a `phases.Interaction`
(P3); `phases.TRANSITIONS` lists every change of phase, and `Machine.go`, called only from this
module, refuses any other. The mechanisms are the components of `monitors` and `planner`; the
engine feeds them, reads their verdicts (a `triggers.Cause` for a transport) and changes the
phase. What an ablation replaces is picked once, at construction (`ablations.Strategies`, kept
as `do`); the gains travel as one `gains.Gains`.

Driver contract (the proxy's session is the driver; `phases.Contract` enforces it, raising
`DriverOrderError`):

1. `observe(side)` for every observation, with its ``reguide/*`` keys. It returns a `Decision`:
   ``query`` asks for the policy's chunk; otherwise ``chunk`` is the reply (a transport).
2. When `wants_first_frame` is true after an `observe` (the first observation of an episode),
   `set_first_frame(image)` with the observation's first camera image (S1), once; a driver
   without an image skips it.
3. When the decision asked for the policy, `on_chunk(actions)` once with the policy's chunk; it
   returns the chunk to send. If the policy fails, the next call is `observe` again.

Per observation: track the interaction state (P3) and the active clause (P4); while a transport
runs, end it on entering the pre-contact set (G8: the frozen policy is then queried on the true
observation), dissolve it when its premise changes or its error stops falling (G10), else answer
with the next bounded transport chunk without querying the policy (G6).

Per policy chunk, approaching: predict the endpoint (S2), find the policy's referent (S3); start
a transport to the instructed object's pre-contact configuration (G3, G4) on a wrong binding
(S4), a posture mismatch (S6), a failure to bind (S7) or an unseen object at the first decision
(S8); keep the descent after a hand-back in the lateral corridor (G9). Carrying: a commitment to
another (habitual, S1) destination (S5) starts a transport to the instructed placement (G5)
along the class height profile (G7), which ends with the escorted descent and release onto a
supporting surface, or hands back one step above the release height where the class is
approached from the side (G8, G11); the policy's actions keep the height floor (G9); after a
carry hand-back, completion certificates re-arm a transport or escort the descent and release
(G11). At most two transports per stage, the second with a certificate (G10). The policy's
commands are held within the envelope of the demonstrated commands (G12).

A push clause (relation ``push_toward``, `push`): approaching, the pre-contact configuration is
the demonstrated one on the instructed object-destination line (U1), and a chunk that sets the
hand down at the object off that line is a direction mismatch (U2), beside S4, S6-S8. Once the
object moves with the hand at it the push stage begins (`PUSHING`): a chunk that leaves the
line's demonstrated band for n replans starts a transport along the line (`PUSH_TRANSPORT`),
the policy's rows keep the band and the push height, and the clause is done when the object has
come as far as the demonstrations stopped it.

Beyond the paper, each off unless `GuidanceConfig.beyond` names it (`beyond`; a proxy names
`beyond.DEFAULT` unless told otherwise): after an approach hand-back the grasp-height gate
holds a close above the demonstrated close band and floors the descent (X1, `gate`); the
transport after a hand-back that made no progress goes to the other demonstrated altitude (X2,
`target.retry_target`); S5's dwelling asks the chunk's predicted position to stay over the
rival (X3, `monitors.CarryMonitor`), and does not count while the chunk carries the object
onward to the instructed destination (X4, the same).

The backbone's own actions are read and written through its action profile (P1, `profiles`):
the core plans in one delta layout, and a profile that cannot express a plan (no joint state,
no inverse kinematics within the limits) makes the decision a pass-through that says why.

Missing or malformed input gives a pass-through decision with its reason, never an exception.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import numpy as np

from stats.geometry import box_offset
from stats.schema import Stats

from ..side_channel import Entity, GroundingError, SideChannel
from . import carry, push
from . import target as tgt
from .ablations import Ablations
from .beyond import Beyond
from .decision import Decision, Mode, Transport
from .gains import Gains
from .gate import Gate
from .margins import CONTACT, LEFT
from .monitors import Budget, Contact, Habits, PlacementWatch, Referents, Watch
from .phases import Arming, Contract, Descent, Interaction, Machine, Moving, Phase, Placing, Pushing, State
from .profiles import Profile, ProfileError
from .replacement import MODES as REPLACE_MODES
from .replacement import Replacement
from .triggers import Cause, Trigger


@dataclass(frozen=True, kw_only=True)
class GuidanceConfig:
    profile: Profile
    replan: int = 5
    clamp_policy: bool = True   # G12
    image_key: str = "observation/image"  # the camera whose first frame retrieves the training scene (S1)
    ablations: Ablations = Ablations()
    acceptance: str = "range_and_scatter"  # V1: Omega_d as range and scatter (paper) or scatter only
    replace: str = "none"  # the hand-back replacement study: none, default or hold (`replacement`)
    beyond: Beyond = Beyond()  # the mechanisms beyond the paper switched on (`beyond`: X1-X4); none: the paper's

    def __post_init__(self) -> None:
        if self.acceptance not in ("range_and_scatter", "scatter"):
            raise ValueError(f"acceptance={self.acceptance!r}: choose 'range_and_scatter' or 'scatter'")
        if self.replace not in REPLACE_MODES:
            raise ValueError(f"replace={self.replace!r}: choose one of {', '.join(REPLACE_MODES)}")


class _PolicyChunk(NamedTuple):
    chunk: np.ndarray   # the policy's chunk, NaN and Inf zeroed, in the backbone's layout
    delta: np.ndarray   # the same in the layout the core reasons in (`profiles`)


class GuidanceEngine:
    """One session's guidance. Pure: it is handed observations and chunks, never a socket."""

    def __init__(self, stats: Stats, config: GuidanceConfig) -> None:
        self.stats, self.config = stats, config
        core = config.profile.core(stats)
        self.profile, self.layout = core.profile, core.layout  # P1: the backbone's actions, the layout planned in
        self.gains = k = replace(Gains.of(stats), kappa_p=self.layout.kappa_p, kappa_r=self.layout.kappa_r)
        self.do = config.ablations.strategies(stats, k)   # what the ablations replace, chosen once
        self.planner = self.do.planner(self.layout, k, core.envelopes, stats.push.grip if stats.push else None)
        self.habits = Habits(stats)
        self._referents = Referents(stats, k.eps, self.do.rivals)
        self._contract = Contract()
        self._episode: str | None = None
        self._first_call = True
        self._start_episode()

    def _start_episode(self) -> None:
        c, g = self.stats.config, self.stats.globals
        self._machine = Machine()                  # the phase and what it holds (`phases`)
        self._interaction = Interaction.FREE       # P3
        self._contact = Contact(c.onset_height)
        self._budget = Budget(c.transports_per_stage)
        self._approach = self.do.approach(self.gains, self.do.binding, (g.N, g.N_after_clause))
        self._carry = self.do.carry(self.gains, self.do.binding, g.N, self.config.beyond.dwell,   # X3
                                    self.config.beyond.passing)                                # X4
        self._watch = PlacementWatch(self.gains, self.config.replan)
        self._replacement = Replacement(self.config.replace)
        k = self.gains
        self._gate = Gate(k.n, k.s, self.config.replan, k.eps) if self.config.beyond.gate else None   # X1
        self._landed: tgt.Target | None = None     # X2: where this stage's last approach hand-back was
        self._referents.clear()
        self._stage = 0                            # the active clause (P4)
        self._done: set[int] = set()               # the clauses done
        self._rest: dict[str, np.ndarray] = {}     # U1: where each object rested when its stage began
        self._at_object = False                    # P3: the hand is at the instructed object
        self._decisions = 0                        # the policy's chunks judged this episode
        self._grounding: SideChannel | None = None  # the last observation's side channel
        self._rows: int | None = None              # the policy's chunk length and dtype
        self._dtype: np.dtype | None = None
        self._events: list[str] = []               # what happened since the last decision
        self.first_hand_back: str | None = None  # "before grasp" or "after grasp", for the report

    # -- what a driver or a test may read ------------------------------------------------------

    phase = property(lambda self: self._machine.phase)
    interaction = property(lambda self: self._interaction)
    stage = property(lambda self: self._stage, doc="index of the active clause")
    carrying = property(lambda self: self._machine.phase.carrying)
    budget = property(lambda self: self._budget.left, doc="transports left in this stage (G10)")
    budgets = property(lambda self: dict(self._budget.saved), doc="transports left per (clause, carrying) left")
    certified = property(lambda self: self._budget.certified, doc="a completion certificate holds (G10, G11)")
    may_start = property(lambda self: self._budget.may_start(), doc="a transport may start now (G10)")
    touched = property(lambda self: self._at_object, doc="the hand is at the instructed object (P3)")
    grounding = property(lambda self: self._grounding)
    replacement = property(lambda self: self._replacement, doc="the hand-back replacement study's state")
    scene = property(lambda self: self.habits.scene)
    wants_first_frame = property(lambda self: self._contract.first_frame)
    # views of `gains`, the one object the engine and its components step with
    kappa_p = property(lambda self: self.gains.kappa_p)
    kappa_r = property(lambda self: self.gains.kappa_r)
    s = property(lambda self: self.gains.s)
    s_r = property(lambda self: self.gains.s_r)
    s_carry = property(lambda self: self.gains.s_carry)
    eps = property(lambda self: self.gains.eps)
    n = property(lambda self: self.gains.n)

    @property
    def transport(self) -> Transport | None:
        """The transport under way, if any."""
        s = self._machine.state
        return s.transport if isinstance(s, Moving) else None

    @property
    def corridor(self) -> tgt.Target | None:
        """The target whose axis the descent keeps to (G9)."""
        s = self._resting()
        return s.corridor if isinstance(s, Descent) else None

    @property
    def landed_place(self) -> carry.Place | None:
        """The placement the certificates watch (G11)."""
        s = self._resting()
        return s.place if isinstance(s, Placing) else None

    def _resting(self) -> State:
        """The machine's state, or the one the transport under way returns to."""
        s = self._machine.state
        return s.transport.back if isinstance(s, Moving) else s

    # -- per observation -----------------------------------------------------------------------

    def observe(self, side: Mapping[str, Any] | SideChannel) -> Decision:
        fresh, self._first_call = self._first_call, False
        try:
            g = side if isinstance(side, SideChannel) else SideChannel.from_wire(side)
        except GroundingError as exc:
            self._grounding = None
            decision = Decision(True, info={"mode": Mode.PASSTHROUGH.value, "cause": f"no guidance: {exc}"})
        else:
            if g.episode is not None and g.episode != self._episode:
                self._episode = g.episode
                self._start_episode()
                self.habits.clear()
                fresh = True
            self._grounding = g
            decision = self._observe(g)
        self._contract.observe(decision.query, fresh)
        return decision

    def set_first_frame(self, image: np.ndarray) -> str | None:
        """S1 (`monitors.Habits.retrieve`): the training scene nearest to the episode's first
        settled frame, or None when the statistics hold no scene embeddings."""
        self._contract.frame()
        return self.habits.retrieve(image)

    def _observe(self, g: SideChannel) -> Decision:
        clause = self._clause(g)
        if clause is None:
            return self._decision(True, Mode.POLICY, "all clauses done")
        obj = g.entities[clause.object]
        carrying = self.phase.carrying
        reading = self._contact.read(g, obj, carrying)
        self._interaction, self._at_object = reading.state, reading.at_object
        if reading.at_object:  # contact ends the G9 corridor, and S7 does not count meanwhile
            self._leave_corridor()
            if g.step is not None:
                self._approach.touch(g.step)
        if reading.held and not carrying and not clause.push:   # a pushed object is never grasped (U2)
            self._grasped()
        elif carrying and not reading.held:
            if self._released(g, clause, obj):
                return self._decision(True, Mode.POLICY, "clause done")
        state = self._machine.state
        if isinstance(state, Arming):
            prev = g.entities.get(state.left)
            if prev is not None and not box_offset(g.ee_pos, prev.pos, prev.half + LEFT).any():
                return self._decision(True, Mode.POLICY, "next instance arms once the hand has left")
            self._machine.go(Phase.APPROACH, "the hand left the completed clause's object")
        if self.phase in (Phase.APPROACH, Phase.DESCENT):
            other = self._touched_other(g)
            if other is not None:
                self._switch(g, other, Phase.APPROACH)
                why = f"instance switch: the hand is at clause {other}'s object (P4)"
                return self._decision(True, Mode.POLICY, why)
        if self.phase.carrying:
            return self._observe_carry(g, clause, obj)
        if clause.push:
            rest = self._rest.setdefault(obj.name, obj.pos.copy())
            if self.phase in (Phase.APPROACH, Phase.TRANSPORT, Phase.DESCENT) and self.stats.push is not None \
                    and push.pushing(obj, rest, g.ee_pos, self.stats.push, self.gains.eps):
                self._begin_push(g, clause, rest, "the object moves with the hand")
            if self.phase in (Phase.PUSHING, Phase.PUSH_TRANSPORT):
                return self._observe_push(g, obj)
        if self.phase is not Phase.TRANSPORT:
            return self._decision(True, Mode.POLICY, "policy")
        t = self.transport
        if tgt.in_precontact(t.target, g.ee_pos, g.ee_rot):
            if t.push:  # the push stage begins here, on the instructed line (U2): no descent corridor
                rest = self._rest.get(obj.name, obj.pos)
                self._begin_push(g, clause, rest, "landed at the pre-contact configuration", ending="landed")
            else:
                self._end("landed", Descent(t.target))
                self._landed = t.target
                if self._gate is not None:
                    self._gate.arm(obj.name)
            self._hand_back(g, None if t.target.grasp is None else float(t.target.grasp[2]), after_grasp=False)
            return self._decision(True, Mode.POLICY, "hand-back: entered the pre-contact set")
        k = self.gains
        err = float(np.linalg.norm(g.ee_pos - t.target.pos))
        err += tgt.posture_error(t.target, g.ee_rot) * k.s / k.s_r
        t.errors.append(err)
        if self._stuck(t):
            self._end("dissolved: no progress", t.back)
            return self._decision(True, Mode.POLICY, "transport dissolved: no progress")
        return self._send(g, t.cause, self.planner.approach(g, t, self._chunk_rows()))

    def _leave_corridor(self) -> None:
        """Contact with the instructed object ends the descent corridor (G9), also as the state
        a running transport returns to."""
        s = self._machine.state
        if isinstance(s, Descent):
            self._machine.go(Phase.APPROACH, "contact with the object")
        elif isinstance(s, Moving) and isinstance(s.transport.back, Descent):
            s.transport.back = Phase.APPROACH

    def _begin_push(self, g: SideChannel, clause, rest: np.ndarray, why: str,
                    ending: str = "dissolved: the push began (premise changed)") -> None:
        """U2: the push stage begins (the object moved from rest with the hand at it, or a
        transport landed at its pre-contact configuration), on the line from where it rested to
        the instructed destination (U1), with its own budget; a transport under way ends
        (`ending`)."""
        self._budget.move((self._stage, False), (self._stage, True))
        watch = push.Watch(push.Line.of(rest, g.entities[clause.destination]), self.stats.push, self.gains.n)
        if self.transport is not None:
            self._note(f"transport {ending}")
        self._machine.go(Pushing(watch), why)

    def _push_watch(self) -> push.Watch:
        return self._resting().watch

    def _observe_push(self, g: SideChannel, obj: Entity) -> Decision:
        """U2 per observation: completion (the object stopped where the demonstrations stopped
        it, for n observations) ends the clause; a running push transport goes on along the
        line, or dissolves when it stops making progress (G10)."""
        self._interaction = Interaction.EFFECTING
        w = self._push_watch()
        if w.reached(obj):
            if self.transport is not None:
                self._note("transport push complete")
            self._complete(g, obj)
            return self._decision(True, Mode.POLICY, "clause done")
        if self.phase is Phase.PUSHING:
            return self._decision(True, Mode.POLICY, "policy")
        t = self.transport
        rows, back = self._push_rows(g, obj)
        t.errors.append(abs(w.remaining(obj)) + back)
        if self._stuck(t):
            self._end("dissolved: no progress", t.back)
            return self._decision(True, Mode.POLICY, "transport dissolved: no progress")
        return self._send(g, t.cause, rows)

    def _push_rows(self, g: SideChannel, obj: Entity) -> tuple[np.ndarray, float]:
        """U2's transport: along the line with the object ahead of the hand; where the hand is
        not behind it (it slid past, or the object turned away), back over the hover altitude
        to the pre-contact configuration of where the object is now, and how far that is [m]."""
        w, rows, grip = self._push_watch(), self._chunk_rows(), self.stats.push.grip
        if w.behind(obj, g.ee_pos):
            return w.plan(g.ee_pos, obj, rows, grip, self.gains.kappa_p, self.layout), 0.0
        t = push.target(push.Line.of(obj.pos, g.entities[self._clause(g).destination]), obj, self.stats.push, g.ee_rot)
        out = push.plan_approach(g.ee_pos, g.ee_rot, t, rows, grip, self.gains, self.layout)
        return out, float(np.linalg.norm(g.ee_pos - t.pos))

    def _grasped(self) -> None:
        """P3: the object became held; the carry stage begins with its own budget (G10)."""
        self._budget.move((self._stage, False), (self._stage, True))
        self._carry.restart()
        self._landed = None   # the hand-back made progress: a later approach is no retry (X2)
        if self._gate is not None:
            self._gate.disarm()
        if self.transport is not None:
            self._end("dissolved: object grasped (premise changed)", Phase.CARRY)
        self._machine.go(Phase.CARRY, "the object is held")

    def _released(self, g: SideChannel, clause, obj: Entity) -> bool:
        """P3: the object stopped being held. Placed: the clause is done and the next arms once
        the hand has left (P4; returns True); elsewhere: a certificate (G11), the approach again."""
        self._budget.move((self._stage, True), (self._stage, False))
        if self.transport is not None:
            self._note("transport dissolved: object released or dropped (premise changed)")
        dest = g.entities[clause.destination]
        if not np.any(np.maximum(np.abs(obj.pos[:2] - dest.pos[:2]) - dest.half[:2], 0.0) > 0.0):
            self._complete(g, obj)
            return True
        self._budget.certify()
        self._note("certificate: released outside the destination (G11)")
        self._machine.go(Phase.APPROACH, "released outside the destination")
        return False

    def _observe_carry(self, g: SideChannel, clause, obj: Entity) -> Decision:
        t = self.transport
        if t is None:
            escort = self._certify_placement(g, clause, obj)
            return escort if escort is not None else self._decision(True, Mode.POLICY, "policy")
        k = self.gains
        if self.phase is Phase.PLACEMENT and carry.landed(t.place, obj, k.s_carry):
            release_z = t.place.surface + t.place.release_height + float(g.ee_pos[2] - (obj.pos[2] - obj.half[2]))
            self._hand_back(g, release_z, after_grasp=True)
            if not self.do.assist.escorts(t.place):  # masked classes (side approach) and A6: the policy places
                self._end("landed", Placing(t.place))
                return self._decision(True, Mode.POLICY, "hand-back: one step above the release height")
            # G11: every transport onto a supporting surface ends with the escorted release
            t.cause = Cause(Trigger.ESCORT, "escort: a transport onto a supporting surface ends with the release (G11)")
            self._note("transport landed: escort to the release height")
            self._machine.go(Moving(Phase.ESCORT, t), "landed onto a supporting surface")
        if self.phase is Phase.ESCORT:
            if float(obj.pos[2] - obj.half[2]) - t.place.surface <= t.place.release_height + k.eps:
                self._end("escort released", t.back)
                return self._send(g, Cause(Trigger.ESCORT, "escort: release at the demonstrated height (G11)"),
                                  self.planner.release(self._chunk_rows()))
            return self._send(g, t.cause, self._carry_chunk(g, obj, t))
        t.errors.append(float(np.linalg.norm(obj.pos[:2] - t.place.object_target[:2])))
        if self._stuck(t):
            self._end("dissolved: no progress", t.back)
            return self._decision(True, Mode.POLICY, "transport dissolved: no progress")
        return self._send(g, t.cause, self._carry_chunk(g, obj, t))

    def _certify_placement(self, g: SideChannel, clause, obj: Entity) -> Decision | None:
        """G11 (`monitors.PlacementWatch`) after a carry hand-back, or once the policy has carried
        the object over its instructed destination (an unmasked class) itself."""
        if not self.do.assist.watches:
            return None
        dest = g.entities[clause.destination]
        cls = self.stats.cls(dest.cls)
        state = self._machine.state
        if not isinstance(state, Placing):
            if not cls or cls.masked or not carry.dwelling_at(dest, cls.carry_radius or 0.0, obj.pos[:2]):
                return None
            state = Placing(carry.place(dest, cls, scatter_only=self.config.acceptance == "scatter"))
            self._watch.restart()
            self._machine.go(state, "the policy carried it over its destination")
        left, action = self._watch.update(state, obj, dest, cls)
        if left:
            self._budget.certify()
            self._note("certificate: the object left the acceptance region (G11)")
        if action is Watch.AGAIN and self._budget.may_start():  # dwelling beside it: transport again
            cause = Cause(Trigger.CERTIFICATE, "certificate: the object dwells outside the acceptance region (G11)")
            self._budget.spend()
            self._watch.restart()
            t = Transport(None, cause, back=Phase.CARRY, place=state.place)
            self._note("carry transport started again")
            self._machine.go(Moving(Phase.PLACEMENT, t), cause.text)
            return self._send(g, cause, self._carry_chunk(g, obj, t))
        if action is Watch.ESCORT:
            t = Transport(None, Cause(Trigger.ESCORT, "escort: the object dwells over its destination (G11)"),
                          back=Phase.CARRY, place=state.place)
            self._note("escort started")
            self._machine.go(Moving(Phase.ESCORT, t), "the object dwells over its destination")
            return self._send(g, t.cause, self._carry_chunk(g, obj, t))
        return None

    # -- per policy chunk ---------------------------------------------------------------------

    def on_chunk(self, chunk: np.ndarray) -> Decision:
        self._contract.chunk()
        decision = self._decide(np.asarray(chunk))
        if self._replacement.active and decision.info.get("mode") == Mode.POLICY.value:
            decision.info["replaced"] = self._replacement.mode  # every policy path went through _replaced
        return decision

    def _decide(self, chunk: np.ndarray) -> Decision:
        g = self._grounding
        if g is None or chunk.ndim != 2 or chunk.shape[1] != self.profile.dim:
            why = "no grounding" if g is None else (
                f"chunk of shape {chunk.shape} does not fit profile {self.profile.name}")
            if chunk.ndim == 2 and chunk.shape[1] == self.profile.dim:
                chunk = self.profile.safe(chunk)
            return Decision(False, chunk, {"mode": Mode.PASSTHROUGH.value, "cause": f"no guidance: {why}"})
        self._rows, self._dtype = chunk.shape[0], chunk.dtype
        self._decisions += 1
        finite = np.nan_to_num(chunk.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)  # never trust NaN/Inf
        try:
            delta = self.profile.to_delta(finite, g)  # P1: the chunk in the layout the core reasons in
        except ProfileError as exc:
            return self._decision(False, Mode.PASSTHROUGH, f"no guidance: {exc}", finite)
        policy = _PolicyChunk(finite, delta)
        clause = self._clause(g)
        if clause is None:
            return self._policy(policy, g, "policy", self._clamped(self._replaced(g, delta)))
        obj = g.entities[clause.object]
        if self.phase is Phase.ARMING:  # P4: the next clause is judged once the hand has left the placed object
            return self._policy(policy, g, "the next clause arms once the hand has left (P4)",
                                self._clamped(self._replaced(g, delta)))
        if self.phase in (Phase.PUSHING, Phase.PUSH_TRANSPORT):
            return self._push_check(g, clause, obj, policy)
        if self.phase.carrying:
            extra: dict = {"instructed": clause.destination}
            started = self._carry_check(g, clause, obj, policy, extra)
            if started is not None:
                return started
            act = self._clamped(self._floored(g, clause, obj, self._replaced(g, delta)))
            return self._policy(policy, g, "policy", act, extra)
        ident = self._referents.identify(obj, push=clause.push)
        if ident is None:
            return self._decision(False, Mode.PASSTHROUGH, "no guidance: statistics hold no object type", finite)
        k = self.gains
        q_hat, r_hat = self.profile.endpoint(finite, g, g.ee_pos)
        boxes = self._referents.candidates(g, clause.object)
        referent = self.do.binding.referent(boxes, g.ee_pos, q_hat, k.eps)
        extra = {"referent": referent or "", "instructed": obj.name, "type": ident.type, "seen": ident.seen}
        reference = self._reference(g, obj, ident.type)
        other = self._clause_of(g, referent) if referent is not None and referent != obj.name else None
        verdict = self._approach.verdict(g, obj, ident, referent, other, reference, r_hat, self._decisions == 1,
                                         self._at_object, self._stage != 0, self._referents.rho(ident.type))
        if verdict.switch_to is not None:  # P4: another unsatisfied clause's object is a legitimate referent
            self._switch(g, verdict.switch_to, Phase.APPROACH)
            return self._policy(policy, g,
                                f"instance switch: the policy commits to clause {verdict.switch_to}'s object (P4)",
                                self._clamped(self._replaced(g, delta)), extra)
        cause = verdict.cause
        if cause is None and clause.push and reference is not None and not self._at_object:
            line = push.Line.of(obj.pos, g.entities[clause.destination])
            if self.do.binding.sets_down_off_line(line, obj, reference, g.ee_pos, delta, k.kappa_p, self.layout):
                cause = Cause(Trigger.DIRECTION,
                              "direction mismatch: the chunk sets the hand down off the instructed push line (U2)")
        if cause is not None and cause.trigger.certifies:
            self._budget.certify()  # no progress for N steps certifies a second transport (G10, G11)
        if cause is not None and self._budget.may_start():
            t = self._start(g, obj, reference, cause, pushing=clause.push)
            if t is not None:
                return self._send(g, cause, self.planner.approach(g, t, self._chunk_rows()), extra, finite)
        why = "policy" if cause is None else f"{cause}; " + (
            "budget spent" if self._budget.left <= 0 else "a second transport needs a completion certificate")
        act = self._replaced(g, delta)
        if self.phase is Phase.DESCENT and not self._at_object:  # G9: the descent after a hand-back
            act = self.do.assist.corridor(act, g.ee_pos, self.corridor, k.kappa_p, self.layout)
        if self._gate is not None:  # X1: a close over the object above the demonstrated band waits
            seen = self.stats.type(ident.type) if ident.seen else None
            band = (seen.close_band if seen else None) or self.stats.globals.close_band
            act, note = self._gate.apply(act, g.ee_pos, obj, reference, q_hat, band, ident.seen, self.layout,
                                         k.kappa_p)
            if note is not None:
                self._note(note)
                extra["gate"] = self._gate.holding
        return self._policy(policy, g, why, self._clamped(act), extra)

    def _push_check(self, g: SideChannel, clause, obj: Entity, policy: _PolicyChunk) -> Decision:
        """U2 while the policy pushes: a chunk that leaves the instructed line for n consecutive
        replans starts a transport along it; otherwise the policy's rows, kept on the line's
        demonstrated band and height."""
        w, extra, k = self._push_watch(), {"instructed": clause.destination}, self.gains
        q_hat, _ = self.profile.endpoint(policy.chunk, g, g.ee_pos)
        if self.phase is Phase.PUSHING and self.do.binding.pushes_off(w, g.ee_pos, q_hat, k.eps) \
                and self._budget.may_start():
            rivals = [e for e, _ in self._rivals(g, clause)]
            rival = w.rival(q_hat, g.ee_pos, rivals)
            cause = Cause(Trigger.DIRECTION, "direction mismatch: the push "
                          + (f"heads for {rival}" if rival else "leaves the instructed line") + " (U2)")
            extra["destination_referent"] = rival or ""
            self._budget.spend()
            t = Transport(None, cause, back=self._machine.state)
            self._note("push transport started")
            self._machine.go(Moving(Phase.PUSH_TRANSPORT, t), cause.text)
            return self._send(g, cause, self._push_rows(g, obj)[0], extra, policy.chunk)
        act = self._replaced(g, policy.delta)
        act = self.do.assist.on_line(act, g.ee_pos, w.line, self.stats.push, float(w.line.origin[2] - obj.half[2]),
                                     k.kappa_p, self.layout)
        return self._policy(policy, g, "policy", self._clamped(act), extra)

    def _carry_check(self, g: SideChannel, clause, obj: Entity, policy: _PolicyChunk,
                     extra: dict) -> Decision | None:
        """S5 and the carry's failure to progress (`monitors.CarryMonitor`): a transport to the
        instructed placement (G5)."""
        q_hat, _ = self.profile.endpoint(policy.chunk, g, obj.pos)
        dest = g.entities[clause.destination]
        dest_cls = self.stats.cls(dest.cls)
        rivals = self.do.rivals.destinations(self._rivals(g, clause))
        verdict = self._carry.verdict(g, obj, dest, dest_cls, q_hat, rivals)
        extra["destination_referent"] = verdict.rival
        cause = verdict.cause
        if cause is not None and cause.trigger.certifies:
            self._budget.certify()  # G11: no progress toward the destination for N steps
        if cause is None or not self._budget.may_start():
            return None
        place = self.do.targets.place(dest, dest_cls, self.config.acceptance == "scatter")
        if place is None:
            return None
        self._budget.spend()
        t = Transport(None, cause, back=self._machine.state, place=place)
        self._note("carry transport started: object target " + ", ".join(f"{v:.3f}" for v in place.object_target))
        self._machine.go(Moving(Phase.PLACEMENT, t), cause.text)
        return self._send(g, cause, self._carry_chunk(g, obj, t), extra, policy.chunk)

    def _rivals(self, g: SideChannel, clause) -> list[tuple[Entity, float]]:
        """S5's competing destinations: the habitual (S1) regions and fixtures other than the
        instructed one (a fixture with regions stands through them), and the movable objects of
        a demonstrated destination class (LIBERO's plates, bowls and baskets are objects), with
        their carry radii."""
        out = []
        for e in g.entities.values():
            destination = e.kind in ("region", "fixture") or (e.cls in self.stats.classes and e.name != clause.object)
            if not destination or e.name in (clause.destination, clause.destination.split("/")[0]):
                continue
            if e.kind == "fixture" and any(x.name.startswith(e.name + "/") for x in g.entities.values()):
                continue
            if self.habits.habitual(e, g):
                cls = self.stats.cls(e.cls)
                out.append((e, (cls.carry_radius if cls else None) or 0.0))
        return out

    def _floored(self, g: SideChannel, clause, obj: Entity, chunk: np.ndarray) -> np.ndarray:
        """G9: while carrying, the policy's rows keep the held object over the height floor of
        the destination class (not for masked classes, nor under A1 or A6)."""
        dest = g.entities[clause.destination]
        return self.do.assist.floor(chunk, obj, dest, self.stats.cls(dest.cls), self.gains.kappa_p, self.layout)

    def _reference(self, g: SideChannel, obj: Entity, type_: str) -> tgt.Target | None:
        """The demonstrated pre-contact configuration of the instructed object (G3); for a push,
        on the instructed line (U1)."""
        clause = self._clause(g)
        dest = g.entities[clause.destination]
        if clause.push:
            if self.stats.push is None:
                return None
            return push.target(push.Line.of(obj.pos, dest), obj, self.stats.push, g.ee_rot)
        type_stats = self.stats.type(type_)
        slice_ = self.stats.slice(type_, destination=dest.name.split("/")[0], cls=dest.cls)
        if type_stats is None or slice_ is None:
            return None
        return tgt.approach_target(obj, type_stats, slice_, g.ee_pos, g.ee_rot, self.gains.s, self.gains.eps)

    # -- transitions and their bookkeeping ----------------------------------------------------

    def _start(self, g: SideChannel, obj: Entity, reference: tgt.Target | None, cause: Cause,
               pushing: bool = False) -> Transport | None:
        """A transport to this replan's pre-contact target (`strategies.Demonstrated`; under A1
        and A4 the fixed one), returning to the state it starts from."""
        target, to_push = self.do.targets.approach(obj, reference, g.ee_rot, pushing)
        if target is None:
            return None
        if self.config.beyond.retry and self._landed is not None and not to_push:
            retry = tgt.retry_target(target, self._landed, self.gains.eps)   # X2: another demonstrated member
            if retry is not target:
                self._note(f"hand-back retry: to the {'hover' if retry.pos[2] > target.pos[2] else 'entry'} "
                           "altitude (X2)")
            target = retry
        self._budget.spend()
        self._approach.restart()
        t = Transport(target, cause, back=self._machine.state, push=to_push)
        self._note("transport started: target " + ", ".join(f"{v:.3f}" for v in target.pos))
        self._machine.go(Moving(Phase.TRANSPORT, t), cause.text)
        return t

    def _end(self, why: str, to: State) -> None:
        """The transport under way ends (landed, dissolved); the machine goes to `to`."""
        self._note(f"transport {why}")
        self._machine.go(to, f"transport {why}")

    def _complete(self, g: SideChannel, obj: Entity) -> None:
        """P4: the active clause is done; the next unsatisfied one arms once the hand has left
        `obj` (or every clause is done)."""
        self._done.add(self._stage)
        self._note(f"clause {self._stage} done")
        index = min((i for i in range(len(g.clauses)) if i not in self._done), default=len(g.clauses))
        self._switch(g, index, Phase.DONE if index >= len(g.clauses) else Arming(obj.name))

    def _switch(self, g: SideChannel, index: int, to: State) -> None:
        """P4: make clause `index` the active instance, with a fresh approach stage (a switch
        happens while approaching, or as a carry ends)."""
        self._budget.move((self._stage, False), (index, False))
        self._stage = index
        self._at_object = False
        self._contact.new_stage()
        self._rest.clear()
        self._approach.restart()
        self._carry.new_clause()
        self._landed = None
        if self._gate is not None:
            self._gate.disarm()
        self._machine.go(to, f"clause {index}")

    def _stuck(self, t: Transport) -> bool:
        """G10: the error has not fallen by more than epsilon over n replans (never under A3)."""
        return self.do.binding.stuck(t.errors, self.gains.n, self.gains.eps)

    def _hand_back(self, g: SideChannel, goal_z: float | None, after_grasp: bool) -> None:
        """G8: a transport handed control back (or, onto a supporting surface, began its
        escorted release); the replacement study re-anchors here. `goal_z`: the demonstrated
        TCP height the default replacement descends to (None: none demonstrated)."""
        if self.first_hand_back is None:
            self.first_hand_back = "after grasp" if after_grasp else "before grasp"
        grip = self.layout.grip_close if after_grasp else self.layout.grip_open  # the landed transport's command
        self._replacement.landed(g.ee_pos, g.ee_rot, goal_z, after_grasp, grip)

    # -- helpers --------------------------------------------------------------------------------

    def _clause(self, g: SideChannel):
        return g.clauses[self._stage] if self._stage < len(g.clauses) else None

    def _touched_other(self, g: SideChannel) -> int | None:
        """The index of another unsatisfied clause whose object the hand is at, if any."""
        for i, c in enumerate(g.clauses):
            if i != self._stage and i not in self._done:
                e = g.entities[c.object]
                if not box_offset(g.ee_pos, e.pos, e.half + CONTACT).any():
                    return i
        return None

    def _clause_of(self, g: SideChannel, name: str) -> int | None:
        return next((i for i, c in enumerate(g.clauses) if c.object == name and i not in self._done), None)

    def _chunk_rows(self) -> int:
        return self._rows or self.config.replan

    def _carry_chunk(self, g: SideChannel, obj: Entity, t: Transport) -> np.ndarray:
        chunk, note = self.planner.carry(g, obj, t, self.phase is Phase.ESCORT, self._chunk_rows())
        if note:
            self._note(note)
        return chunk

    def _replaced(self, g: SideChannel, chunk: np.ndarray) -> np.ndarray:
        """The policy's chunk, or after a hand-back under the replacement study the scripted
        one (before the wrapper's constraints; detection has already read the policy's)."""
        return self._replacement.apply(chunk, g.ee_pos, g.ee_rot, self.layout, self.gains)

    def _clamped(self, chunk: np.ndarray) -> np.ndarray:
        return self.planner.clamped(chunk, self.phase.carrying, self.config.clamp_policy)

    def _send(self, g: SideChannel, cause: Cause, rows: np.ndarray, extra: dict | None = None,
              fallback: np.ndarray | None = None) -> Decision:
        """A transport's `rows` (the core's layout) as the backbone's actions (P1), with its
        trigger. Where the profile cannot express them (no joint state, no inverse kinematics
        within the limits) the transport dissolves and the policy acts: its chunk `fallback`,
        or without one the policy is queried."""
        try:
            chunk = self.profile.from_delta(rows, g)
        except ProfileError as exc:
            t = self.transport
            if t is not None:
                self._end(f"dissolved: {exc}", t.back)
            why = f"no guidance: {exc}"
            if fallback is None:
                return self._decision(True, Mode.PASSTHROUGH, why, extra=extra)
            return self._decision(False, Mode.PASSTHROUGH, why, fallback, extra)
        return self._decision(False, Mode.TRANSPORT, cause.text, chunk, (extra or {}) | {"trigger": cause.trigger.id})

    def _policy(self, policy: _PolicyChunk, g: SideChannel, cause: str, rows: np.ndarray,
                extra: dict | None = None) -> Decision:
        """The policy's chunk after the corridor, the floor and the envelope (`rows`, the core's
        layout): as the policy sent it where they changed nothing, else converted back (P1)."""
        if np.array_equal(rows, policy.delta):
            return self._decision(False, Mode.POLICY, cause, policy.chunk, extra)
        try:
            chunk = self.profile.from_delta(rows, g)
        except ProfileError as exc:
            return self._decision(False, Mode.PASSTHROUGH, f"no guidance: {exc}", policy.chunk, extra)
        return self._decision(False, Mode.POLICY, cause, chunk, extra)

    def _note(self, text: str) -> None:
        self._events.append(text)

    def _decision(self, query: bool, mode: Mode, cause: str, chunk: np.ndarray | None = None,
                  extra: dict | None = None) -> Decision:
        """A decision with the ``reguide`` info: the mode, its cause, the stage and the phase,
        the interaction state (P3), and what happened since the last one (``event``). A chunk
        goes out in the backbone's dtype."""
        if chunk is not None:
            chunk = self.profile.safe(chunk)
            if self._dtype is not None:
                chunk = chunk.astype(self._dtype)
        info = {
            "mode": mode.value,
            "cause": cause,
            "stage": f"{'carry' if self.phase.carrying else 'approach'} {self._stage}",
            "phase": self.phase.value,
            "interaction": self._interaction.value,
            "transports_left": self._budget.left,
            "scene": self.habits.scene or "",
        }
        if self.first_hand_back is not None:
            info["first_hand_back"] = self.first_hand_back
        if self._events:
            info["event"] = "; ".join(self._events)
            self._events = []
        return Decision(query, chunk, info | (extra or {}))
