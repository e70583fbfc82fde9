"""What starts a transport, as an enum: the trigger of every transport replan, by mechanism id.

A `Cause` is a trigger with the sentence the trace shows (``info["cause"]``); the decision also
carries the trigger's id (``info["trigger"]``), which the benchmark's report groups by.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Trigger(enum.Enum):
    NAIVE = "A1"                # the naive transport of ablation A1: at the start, after the grasp
    UNSEEN = "S8"               # an unseen object at the first decision
    WRONG_BINDING = "S4"        # the chunk commits to another object
    POSTURE = "S6"              # the chunk does not turn the hand to the demonstrated posture
    FAILURE_TO_BIND = "S7"      # N steps without progress toward the instructed object
    DIRECTION = "U2"            # a push off the instructed line
    WRONG_DESTINATION = "S5"    # the carry commits to another destination
    CERTIFICATE = "G11"         # a completion certificate: no progress of the carry, dwelling beside the placement
    ESCORT = "G11 escort"       # the escorted descent and release over the placement

    @property
    def id(self) -> str:
        """The mechanism id (`docs/mechanisms.md`)."""
        return self.value.split()[0]

    @property
    def certifies(self) -> bool:
        """A trigger that is itself a completion certificate: it may start the stage's second
        transport (G10)."""
        return self in (Trigger.FAILURE_TO_BIND, Trigger.CERTIFICATE)


@dataclass(frozen=True)
class Cause:
    trigger: Trigger
    text: str       # the trace's sentence, ending in the mechanism id

    def __str__(self) -> str:
        return self.text
