"""The engine's phases, the one table of the transitions between them, and the driver contract.

Two state variables describe a session, and nothing else encodes them:

* `Phase`, the flow of Algorithm 1 for the active clause. An approach stage (`APPROACH`, a
  `TRANSPORT` to the pre-contact set, the `DESCENT` after its hand-back) is followed by a carry
  stage (`CARRY`, a `PLACEMENT` transport, the policy `PLACING` under the completion
  certificates, the `ESCORT` of the release); a push clause's approach stage is followed by the
  policy `PUSHING` and the `PUSH_TRANSPORT` along the instructed line (U2); `ARMING` waits for
  the hand to leave a completed clause's object, and `DONE` follows the last clause.
* `Interaction`, the execution state of App. A.4 that the same detector tracks (P3): free,
  near, attached, effecting (held) and detaching.

What exists only in a phase lives in that phase's state object, which `Machine.state` holds:
`Descent` (the corridor of the hand-back), `Moving` (the transport under way, which carries the
state it returns to), `Placing` (the placement watched and the watch's counts), `Pushing` (the
push's line and counts) and `Arming` (the object the hand is to leave). The other phases hold
nothing: their state is the `Phase` itself.

`Machine.go` is the only place a phase changes, and it refuses a transition that `TRANSITIONS`
does not list (a bug in the engine, raised as `TransitionError`). `Contract` enforces the order
in which a driver calls the engine (see `engine.GuidanceEngine`).
"""

from __future__ import annotations

import enum
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from ..errors import ProxyError

if TYPE_CHECKING:
    from .carry import Place
    from .decision import Transport
    from .push import Watch
    from .target import Target


class Phase(enum.Enum):
    APPROACH = "approach"      # the policy approaches the instructed object
    TRANSPORT = "transport"    # a bounded transport to its pre-contact configuration (G3, G4, G6)
    DESCENT = "descent"        # after that transport's hand-back: the policy descends in the corridor (G8, G9)
    CARRY = "carry"            # the object is held and the policy carries it (S5)
    PLACEMENT = "placement"    # a transport carries it to the instructed placement (G5, G7)
    PLACING = "placing"        # the policy places it, watched by the completion certificates (G8, G11)
    ESCORT = "escort"          # the escorted descent and release over the placement (G11)
    PUSHING = "pushing"        # the policy pushes the object, watched for a direction mismatch (U2)
    PUSH_TRANSPORT = "push transport"  # a transport pushes it along the instructed line (U2)
    ARMING = "arming"          # a clause is done; the next arms once the hand has left its object (P4)
    DONE = "done"              # every clause is done

    @property
    def carrying(self) -> bool:
        return self in CARRY_STAGE


CARRY_STAGE = frozenset({Phase.CARRY, Phase.PLACEMENT, Phase.PLACING, Phase.ESCORT})


class Interaction(enum.Enum):
    """P3, App. A.4: the hand and the instructed object."""

    FREE = "free"              # the hand is away from it
    NEAR = "near"              # the hand is at it (within the contact margin of its box)
    ATTACHED = "attached"      # at it, and it moves with the hand, not yet lifted
    EFFECTING = "effecting"    # held: lifted clear of its rest in this stage and moving with the hand
    DETACHING = "detaching"    # it stopped moving with the hand this observation (released or dropped)


_FROM_APPROACH = {Phase.APPROACH, Phase.TRANSPORT, Phase.DESCENT, Phase.CARRY, Phase.PUSHING}
_FROM_PUSH = {Phase.PUSHING, Phase.PUSH_TRANSPORT, Phase.APPROACH, Phase.ARMING, Phase.DONE}
_FROM_CARRY = {Phase.CARRY, Phase.PLACEMENT, Phase.PLACING, Phase.ESCORT, Phase.APPROACH, Phase.ARMING, Phase.DONE}
TRANSITIONS: dict[Phase, frozenset[Phase]] = {
    # an instance switch (P4) re-enters APPROACH for another clause
    Phase.APPROACH: frozenset(_FROM_APPROACH - {Phase.DESCENT}),
    Phase.TRANSPORT: frozenset(_FROM_APPROACH - {Phase.TRANSPORT}),  # landed, dissolved, or grasped
    Phase.DESCENT: frozenset(_FROM_APPROACH),
    Phase.CARRY: frozenset(_FROM_CARRY - {Phase.CARRY}),
    Phase.PLACEMENT: frozenset(_FROM_CARRY - {Phase.PLACEMENT}),
    Phase.PLACING: frozenset(_FROM_CARRY - {Phase.PLACING}),
    Phase.ESCORT: frozenset(_FROM_CARRY - {Phase.ESCORT, Phase.PLACEMENT}),
    Phase.PUSHING: frozenset(_FROM_PUSH - {Phase.PUSHING}),
    Phase.PUSH_TRANSPORT: frozenset(_FROM_PUSH - {Phase.PUSH_TRANSPORT}),
    Phase.ARMING: frozenset({Phase.APPROACH, Phase.CARRY, Phase.PUSHING}),
    Phase.DONE: frozenset(),
}
"""Phase -> the phases it may go to. A new episode starts with a new machine, in APPROACH."""


@dataclass
class Descent:
    """DESCENT: the policy descends after an approach hand-back, kept to the approach axis of
    `corridor`, the landed target (G9)."""

    corridor: Target
    phase: ClassVar[Phase] = Phase.DESCENT


@dataclass
class Moving:
    """A transport under way: `phase` is TRANSPORT, PLACEMENT, ESCORT or PUSH_TRANSPORT; the
    transport carries the state it returns to (`Transport.back`)."""

    phase: Phase
    transport: Transport


@dataclass
class Placing:
    """PLACING: the policy places, watched over `place` by the completion certificates (G11);
    the watch's counts of this phase [steps, observations] and the held object's last bottom."""

    place: Place
    dwell: int = 0
    outside: int = 0
    prev_bottom: float | None = None
    phase: ClassVar[Phase] = Phase.PLACING


@dataclass
class Pushing:
    """PUSHING: the policy pushes along the line of `watch` (U2)."""

    watch: Watch
    phase: ClassVar[Phase] = Phase.PUSHING


@dataclass
class Arming:
    """ARMING: a clause is done; the next arms once the hand has left `left`, its object (P4)."""

    left: str
    phase: ClassVar[Phase] = Phase.ARMING


State = Phase | Descent | Moving | Placing | Pushing | Arming
"""What a phase holds: the phase itself where it holds nothing."""


class TransitionError(ProxyError, RuntimeError):
    """The engine asked for a transition its machine does not have (a bug, never bad input)."""


class DriverOrderError(ProxyError, RuntimeError):
    """The engine was called out of the order its driver contract states."""


RECENT = 64
"""How many of its latest transitions a machine keeps for a person debugging a session."""


class Machine:
    """The current phase, its state, and its latest transitions."""

    def __init__(self) -> None:
        self.state: State = Phase.APPROACH
        self.changes: deque[str] = deque(maxlen=RECENT)

    @property
    def phase(self) -> Phase:
        return self.state if isinstance(self.state, Phase) else self.state.phase

    @phase.setter
    def phase(self, phase: Phase) -> None:
        """Put the machine in `phase`, holding nothing, outside the table (a test's setup)."""
        self.state = phase

    def go(self, to: State, why: str) -> None:
        """Enter `to`, a phase or a phase's state object (staying in a phase replaces its state
        and logs nothing); raises `TransitionError` for a transition the table does not list."""
        old, new = self.phase, to if isinstance(to, Phase) else to.phase
        if new is not old:
            if new not in TRANSITIONS[old]:
                raise TransitionError(f"no transition {old.value} -> {new.value} ({why})")
            self.changes.append(f"{old.value} -> {new.value}: {why}")
        self.state = to


class Contract:
    """The driver contract: `observe` for every observation; then, when the engine wants the
    episode's first frame, `set_first_frame` once; then `on_chunk` once, only if the decision
    asked for the policy (the policy may also fail, and the next `observe` comes instead)."""

    def __init__(self) -> None:
        self.observed = False       # an observation is waiting for its chunk
        self.first_frame = False    # ... and for the episode's first frame

    def observe(self, query: bool, wants_first_frame: bool) -> None:
        self.observed, self.first_frame = query, wants_first_frame

    def frame(self) -> None:
        if not self.first_frame:
            raise DriverOrderError("set_first_frame: the engine did not ask for a first frame since the last observe")
        self.first_frame = False

    def chunk(self) -> None:
        if not self.observed:
            raise DriverOrderError("on_chunk without an observe whose decision asked for the policy")
        self.observed = self.first_frame = False
