"""One client connection's state, free of I/O: the server feeds it frames and times.

For now every session is a transparent relay (mode ``passthrough``); the guidance engine
plugs in here, between the observation's side channel and the upstream's chunk.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from . import wire
from .errors import WireError

INFO_KEY = "reguide"
"""The result entry in which the proxy says what it did (a map of scalars and strings)."""
INFO_KEY_PACKED = wire.packb(INFO_KEY)

SIDE_CHANNEL_PREFIX = "reguide/"
"""Observation keys with this prefix are for the proxy and never reach the policy server."""


@dataclass(frozen=True)
class Timing:
    """Times of one request [ms]: upstream round trip and the proxy's own work before the reply."""

    upstream_ms: float
    proxy_ms: float


class Session:
    """State of one client connection: its id, request count and (later) guidance state."""

    def __init__(self, session_id: int, peer: str) -> None:
        self.id = session_id
        self.peer = peer
        self.requests = 0
        self.side_keys_seen: set[str] = set()

    def prepare(self, frame: bytes) -> wire.SplitFrame:
        """Split the side channel off a client frame (its top level is checked here, the rest
        by `wire.check_observation` while the upstream works). Raises `WireError`."""
        split = wire.split_observation(frame, SIDE_CHANNEL_PREFIX)
        self.requests += 1
        self.side_keys_seen.update(split.side)
        return split

    def info(self, split: wire.SplitFrame, timing: Timing) -> dict[str, Any]:
        """The ``reguide`` map added to a result: scalars and strings only (openpi's
        ActionChunkBroker slices every array leaf of a result)."""
        return {
            "mode": "passthrough",
            "cause": "guidance not configured",
            "stage": "none",
            "transports_left": 0,
            "upstream_ms": round(timing.upstream_ms, 4),
            "guidance_ms": 0.0,
            "proxy_ms": round(timing.proxy_ms, 4),
            "session": self.id,
            "request": self.requests,
            "side_keys": len(split.side),
        }

    def finish(self, reply: bytes, split: wire.SplitFrame, timing: Timing) -> bytes:
        """The frame to send the client: the upstream's result with the ``reguide`` map added.

        A relayed result is not decoded: the entry is appended to the upstream's bytes, which
        stay as they were. Raises `WireError` if the reply is not a msgpack map, or already
        has a ``reguide`` entry.
        """
        if INFO_KEY_PACKED in reply:
            result = wire.unpackb(reply)
            if isinstance(result, dict) and INFO_KEY in result:
                raise WireError(f"upstream result already has a {INFO_KEY!r} entry")
        return wire.append_entry(reply, INFO_KEY, self.info(split, timing))
