"""The upstream pool: persistent connections to unmodified openpi policy servers.

Each `Slot` is one websocket connection carrying one request at a time, since an openpi server
runs one inference at a time anyway. A client session is pinned to a slot while that slot is
healthy; when its connection drops, the pool reconnects with exponential backoff (to the same
slot, or to another one that is up) and sends the in-flight request again, which is safe
because policy servers are stateless between requests. A request fails only when no upstream
answers before `ProxyConfig.upstream_timeout`.

An upstream's own error (openpi sends the traceback as a text frame, then closes with 1011) is
not retried: it is the answer to that request and goes back to that client alone.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field

import websockets
from websockets.asyncio.client import ClientConnection, connect
from websockets.protocol import State

from .config import ProxyConfig
from .errors import UpstreamFailed, UpstreamUnavailable
from .logs import log_event
from .metrics import ProxyMetrics


class _Lost(Exception):
    """The slot's connection is gone or could not be opened; the pool may retry."""


class Slot:
    """One connection to one upstream URL; one request in flight at a time."""

    def __init__(self, index: int, url: str, config: ProxyConfig, metrics: ProxyMetrics) -> None:
        self.index = index
        self.url = url
        self.label = f"{index}:{url}"
        self.pinned = 0
        self.metadata: bytes | None = None
        self._config = config
        self._metrics = metrics
        self._conn: ClientConnection | None = None
        self._lock = asyncio.Lock()
        self._connections = 0
        self._closing: set[asyncio.Task] = set()

    @property
    def connected(self) -> bool:
        return self._conn is not None and self._conn.state is State.OPEN

    async def ready(self, timeout: float | None) -> bytes:
        """Connect if needed and return the upstream's metadata frame (raw bytes)."""
        async with self._lock:
            await self._ensure_connected(timeout)
            assert self.metadata is not None
            return self.metadata

    async def exchange(self, frame: bytes, timeout: float | None) -> bytes:
        """Send one observation frame and return the upstream's binary reply.

        Raises `_Lost` if the connection dropped before a reply (the request may be re-sent),
        `UpstreamFailed` if the upstream answered with an error, `asyncio.TimeoutError` if no
        reply came within `timeout` (the connection is then closed, so that a late reply can
        never be taken for the answer to the next request).
        """
        async with self._lock:
            await self._ensure_connected(timeout)
            conn = self._conn
            assert conn is not None
            try:
                await conn.send(frame)
                reply = await asyncio.wait_for(conn.recv(), timeout)
            except websockets.ConnectionClosed as exc:
                self._drop("closed", detail=str(exc))
                raise _Lost(str(exc)) from None
            except BaseException:  # timeout or cancellation: the alternation is now unknown
                self._drop("abandoned")
                raise
            if isinstance(reply, str):
                self._drop("upstream_error")
                raise UpstreamFailed(reply)
            return reply

    async def _ensure_connected(self, timeout: float | None) -> None:
        if self.connected:
            return
        self._conn = None
        headers = None
        if self._config.upstream_api_key:
            headers = {"Authorization": f"Api-Key {self._config.upstream_api_key}"}
        try:
            conn = await asyncio.wait_for(
                connect(
                    self.url,
                    compression=None,
                    max_size=None,
                    ping_interval=None,  # an openpi server cannot answer pings during inference
                    additional_headers=headers,
                    open_timeout=None,
                ),
                timeout,
            )
        except (OSError, asyncio.TimeoutError, websockets.WebSocketException) as exc:
            raise _Lost(f"cannot connect: {type(exc).__name__}: {exc}") from None
        try:
            metadata = await asyncio.wait_for(conn.recv(), timeout)  # the server speaks first
        except (asyncio.TimeoutError, websockets.ConnectionClosed) as exc:
            await conn.close()
            raise _Lost(f"no metadata frame: {type(exc).__name__}: {exc}") from None
        if isinstance(metadata, str):
            await conn.close()
            raise _Lost(f"metadata frame was text: {metadata[:200]!r}")
        if self._connections:
            self._metrics.upstream_reconnects.labels(self.label).inc()
            if self.metadata is not None and metadata != self.metadata:
                log_event("upstream_metadata_changed", upstream=self.label)
        self._connections += 1
        self._conn, self.metadata = conn, metadata
        self._metrics.upstream_connected.labels(self.label).set(1)
        log_event("upstream_connected", upstream=self.label, connection=self._connections)

    def _drop(self, why: str, detail: str = "") -> None:
        conn, self._conn = self._conn, None
        self._metrics.upstream_connected.labels(self.label).set(0)
        log_event("upstream_lost", upstream=self.label, why=why, detail=detail[:200])
        if conn is not None and conn.state is not State.CLOSED:
            task = asyncio.get_running_loop().create_task(conn.close())
            self._closing.add(task)
            task.add_done_callback(self._closing.discard)

    async def close(self) -> None:
        if self._conn is not None:
            await self._conn.close()
            self._conn = None


@dataclass
class Pin:
    """The slot a session is bound to, and the metadata frame that session was given."""

    slot: Slot
    metadata: bytes
    moves: int = field(default=0)


class UpstreamPool:
    """Slots for every ``--upstream`` URL, session pinning, reconnects with backoff."""

    def __init__(self, config: ProxyConfig, metrics: ProxyMetrics) -> None:
        self._config = config
        self.slots = [Slot(i, url, config, metrics) for i, url in enumerate(config.upstreams)]

    async def warm(self) -> None:
        """Try every slot once, so that the first client does not pay the connection."""
        async def one(slot: Slot) -> None:
            try:
                await slot.ready(timeout=5.0)
            except _Lost as exc:
                log_event("upstream_unreachable", upstream=slot.label, detail=str(exc))
        await asyncio.gather(*(one(s) for s in self.slots))

    async def open_session(self) -> Pin:
        """Pin a new session to the least busy healthy slot; wait (with backoff) for one."""
        async def attempt(slot: Slot, timeout: float | None) -> Pin:
            metadata = await slot.ready(timeout)
            slot.pinned += 1
            return Pin(slot, metadata)
        return await self._retry(None, attempt)

    def release(self, pin: Pin) -> None:
        pin.slot.pinned -= 1

    async def request(self, pin: Pin, frame: bytes) -> bytes:
        """The upstream's reply to `frame`, re-sent across reconnects until the deadline."""
        async def attempt(slot: Slot, timeout: float | None) -> bytes:
            if slot is not pin.slot:
                pin.slot.pinned -= 1
                slot.pinned += 1
                pin.slot, pin.moves = slot, pin.moves + 1
            return await slot.exchange(frame, timeout)
        return await self._retry(pin.slot, attempt)

    async def _retry(self, preferred: Slot | None, attempt):
        deadline = None if self._config.deadline_s is None else time.monotonic() + self._config.deadline_s
        delay, largest = self._config.reconnect_backoff
        tries, last = 0, ""
        while True:
            slot = self._choose(preferred, tries)
            remaining = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            try:
                return await attempt(slot, remaining)
            except _Lost as exc:
                last = str(exc)
            except asyncio.TimeoutError:
                last = "no reply in time"
            tries += 1
            if deadline is not None and time.monotonic() >= deadline:
                raise UpstreamUnavailable(
                    f"no upstream answered within --upstream-timeout {self._config.upstream_timeout:g} s "
                    f"({tries} attempts; last: {last})"
                )
            wait = delay if deadline is None else min(delay, max(deadline - time.monotonic(), 0.0))
            await asyncio.sleep(wait)
            delay = min(delay * 2, largest)

    def _choose(self, preferred: Slot | None, tries: int) -> Slot:
        """The preferred slot while it is up; else the least pinned connected one; else rotate."""
        if preferred is not None and (tries == 0 or preferred.connected):
            return preferred
        up = [s for s in self.slots if s.connected]
        if up:
            return min(up, key=lambda s: (s.pinned, s.index))
        start = 0 if preferred is None else preferred.index
        return self.slots[(start + tries) % len(self.slots)]

    async def close(self) -> None:
        await asyncio.gather(*(s.close() for s in self.slots))
