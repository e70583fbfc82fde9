"""What the engine decides, and what a running transport holds."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .carry import Place
from .phases import Phase, State
from .target import Target
from .triggers import Cause


class Mode(enum.Enum):
    POLICY = "policy"
    TRANSPORT = "transport"
    PASSTHROUGH = "passthrough"


@dataclass
class Decision:
    """What to do with an observation or a chunk. `query`: ask the policy; `chunk`: send this
    (shape and dtype of the backbone's); `info`: scalars for the reguide map and the trace."""

    query: bool
    chunk: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class Transport:
    """A running transport: toward a pre-contact configuration (approach), along a push's line,
    or to a placement (carry; its escorted release is the phase ESCORT). `errors`: its error per
    replan (G10); `back`: the state the engine returns to when it ends."""

    target: Target | None      # approach: the pre-contact configuration
    cause: Cause
    back: State = Phase.APPROACH
    errors: list[float] = field(default_factory=list)
    place: Place | None = None  # carry: the placement
    push: bool = False          # approach: to a push's pre-contact configuration (U2)
