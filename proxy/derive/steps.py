"""What the derivation answers for one observation (`stage.Derivation.observe`): a side
channel (`Ready`), the reason there is none (`Blocked`), or a registration to await first
(`Waiting`). Small values the session and the server read, without the derivation's
dependencies (the perception library, the worker pool), so that a proxy without ``--client``
never loads them."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass

from ..side_channel import SideChannel


@dataclass(frozen=True)
class Ready:
    side: SideChannel


@dataclass(frozen=True)
class Blocked:
    cause: str       # why this observation has no side channel (a pass-through's reason)


@dataclass(frozen=True)
class Waiting:
    """The scene is being registered: await `future`, then call `then(result)`."""

    future: asyncio.Future
    then: Callable[[object], Ready | Blocked]
