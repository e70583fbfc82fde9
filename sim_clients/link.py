"""The episode clients' end of the openpi wire (our world's and LIBERO's): connect and read the
server's metadata, then one query per replan, with the project's codec (`proxy.wire`)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import websockets
from websockets.sync.client import ClientConnection, connect

from proxy import wire

from .errors import SimError


class EpisodeError(SimError, RuntimeError):
    """The server could not be reached, or answered something that is not a result."""


@contextmanager
def open_link(server: str, api_key: str | None = None) -> Iterator[tuple[ClientConnection, dict]]:
    """A connection to an openpi-protocol server (or the proxy) and the metadata it sends first,
    open for the ``with`` block."""
    headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
    try:
        ws = connect(server, compression=None, max_size=None, additional_headers=headers, open_timeout=10)
    except (OSError, websockets.InvalidHandshake, TimeoutError) as exc:
        raise EpisodeError(f"cannot connect to {server}: {exc}") from None
    with ws:
        try:
            metadata = wire.unpackb(ws.recv(timeout=60))
        except (websockets.ConnectionClosed, TimeoutError, wire.WireError) as exc:
            raise EpisodeError(f"{server} sent no metadata: {exc}") from None
        yield ws, metadata


def query(ws: ClientConnection, obs: dict[str, Any], replan_steps: int) -> tuple[list[np.ndarray], dict | None, float]:
    """Send one observation; the first `replan_steps` rows of the chunk, the reply's ``reguide``
    info (None from a bare server) and the round trip [s]."""
    t = time.perf_counter()
    try:
        ws.send(wire.packb(obs))
        reply = ws.recv(timeout=600)
    except websockets.ConnectionClosed as exc:
        raise EpisodeError(f"server closed the connection: {exc}") from None
    seconds = time.perf_counter() - t
    if isinstance(reply, str):
        raise EpisodeError(f"server error:\n{reply}")
    try:
        result = wire.unpackb(reply)
        chunk = np.asarray(result["actions"])
    except (KeyError, TypeError, wire.WireError) as exc:
        raise EpisodeError(f"bad reply from the server: {exc}") from None
    if chunk.ndim != 2 or len(chunk) < replan_steps:
        raise EpisodeError(f"action chunk of shape {chunk.shape} has fewer than {replan_steps} rows")
    return list(chunk[:replan_steps]), result.get("reguide"), seconds
