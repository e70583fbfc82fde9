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
import collections
import time
from dataclasses import dataclass, field
from typing import Callable

from picows import WSError, WSListener, WSMsgType, WSTransport, ws_connect

from .config import ProxyConfig
from .errors import UpstreamFailed, UpstreamUnavailable
from .logs import log_event
from .metrics import ProxyMetrics
from .ws import MessageReader

_CONNECT_ERRORS = (OSError, WSError, asyncio.TimeoutError, ConnectionError, RuntimeError)


class _Lost(Exception):
    """The slot's connection is gone or could not be opened; the pool may retry.

    `sent`: the request had been sent when the connection was lost (it will be sent again).
    """

    def __init__(self, why: str, sent: bool = False) -> None:
        super().__init__(why)
        self.sent = sent


class _Once:
    """Runs `fn` at the first call; every call returns what that run raised, or None."""

    def __init__(self, fn: Callable[[], None]) -> None:
        self._fn: Callable[[], None] | None = fn
        self._error: Exception | None = None

    def __call__(self) -> Exception | None:
        if self._fn is not None:
            fn, self._fn = self._fn, None
            try:
                fn()
            except Exception as exc:
                self._error = exc
        return self._error


def _expire(waiter: asyncio.Future) -> None:
    if not waiter.done():
        waiter.set_exception(asyncio.TimeoutError())


class _UpstreamListener(WSListener):
    """picows callbacks of one upstream connection: whole messages go to the slot's inbox."""

    def __init__(self, slot: "Slot") -> None:
        self._slot = slot
        self._reader = MessageReader(limit=None)

    def on_ws_frame(self, transport: WSTransport, frame) -> None:
        message = self._reader.feed(transport, frame)  # no size limit on replies, as in openpi
        if message is not None:
            self._slot._deliver(self, message)

    def on_ws_disconnected(self, transport: WSTransport) -> None:
        why = f"closed {self._reader.close_code} {self._reader.close_reason}".strip()
        self._slot._lost(self, why)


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
        self._transport: WSTransport | None = None
        self._listener: _UpstreamListener | None = None
        self._inbox: collections.deque[tuple[bool, bytes]] = collections.deque()
        self._waiter: asyncio.Future | None = None
        self._lock = asyncio.Lock()
        self._connections = 0

    @property
    def connected(self) -> bool:
        return self._transport is not None and not self._transport.is_disconnected

    async def ready(self, timeout: float | None) -> bytes:
        """Connect if needed and return the upstream's metadata frame (raw bytes)."""
        async with self._lock:
            await self._ensure_connected(timeout)
            assert self.metadata is not None
            return self.metadata

    async def exchange(self, frame: bytes, timeout: float | None, meanwhile: _Once | None = None) -> bytes:
        """Send one observation frame and return the upstream's binary reply.

        `meanwhile` runs right after the frame is sent, while the upstream works on it; what it
        raises is raised once the reply is in, so that the connection stays in step.
        Raises `_Lost` if the connection dropped before a reply (the request may be re-sent),
        `UpstreamFailed` if the upstream answered with an error, `asyncio.TimeoutError` if no
        reply came within `timeout` (the connection is then closed, so that a late reply can
        never be taken for the answer to the next request).
        """
        async with self._lock:
            await self._ensure_connected(timeout)
            assert self._transport is not None
            self._transport.send(WSMsgType.BINARY, frame)
            failure = None if meanwhile is None else meanwhile()
            try:
                is_text, reply = await self._next_message(timeout)
            except _Lost as exc:
                raise _Lost(str(exc), sent=True) from None
            except BaseException:  # timeout or cancellation: the alternation is now unknown
                self._drop("abandoned")
                raise
            if is_text:
                self._drop("upstream_error")
            if failure is not None:
                raise failure
            if is_text:
                raise UpstreamFailed(reply.decode(errors="replace"))
            return reply

    async def _next_message(self, timeout: float | None) -> tuple[bool, bytes]:
        if self._inbox:
            return self._inbox.popleft()
        if not self.connected:
            raise _Lost("connection closed")
        loop = asyncio.get_running_loop()
        waiter = self._waiter = loop.create_future()
        timer = None if timeout is None else loop.call_later(timeout, _expire, waiter)
        try:
            return await waiter
        finally:
            self._waiter = None
            if timer is not None:
                timer.cancel()

    def _deliver(self, listener: _UpstreamListener, message: tuple[bool, bytes]) -> None:
        if listener is not self._listener:
            return  # a message on a connection already given up
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(message)
        else:
            self._inbox.append(message)

    def _lost(self, listener: _UpstreamListener, why: str) -> None:
        if listener is not self._listener:
            return
        self._transport = self._listener = None
        self._metrics.upstream_connected.labels(self.label).set(0)
        log_event("upstream_lost", upstream=self.label, why=why)
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_exception(_Lost(why))

    def _drop(self, why: str) -> None:
        """Give up the current connection (its replies are no longer trusted)."""
        transport, listener = self._transport, self._listener
        if listener is not None:
            self._lost(listener, why)
        if transport is not None and not transport.is_disconnected:
            transport.disconnect()

    async def _ensure_connected(self, timeout: float | None) -> None:
        if self.connected:
            return
        self._inbox.clear()
        headers = None
        if self._config.upstream_api_key:
            headers = {"Authorization": f"Api-Key {self._config.upstream_api_key}"}
        listener_box: list[_UpstreamListener] = []

        def factory() -> _UpstreamListener:
            listener = _UpstreamListener(self)
            listener_box.append(listener)
            self._listener = listener  # messages may arrive before ws_connect returns
            return listener

        try:
            connecting = ws_connect(factory, self.url, max_frame_size=2**62, extra_headers=headers,
                                    websocket_handshake_timeout=timeout, enable_auto_ping=False)
            transport, _ = await (connecting if timeout is None else asyncio.wait_for(connecting, timeout))
        except _CONNECT_ERRORS as exc:
            self._listener = None
            raise _Lost(f"cannot connect: {type(exc).__name__}: {exc}") from None
        self._transport = transport
        try:
            is_text, metadata = await self._next_message(timeout)  # the server speaks first
        except (_Lost, asyncio.TimeoutError) as exc:
            self._drop("no_metadata")
            raise _Lost(f"no metadata frame: {type(exc).__name__}: {exc}") from None
        if is_text:
            self._drop("text_metadata")
            raise _Lost(f"metadata frame was text: {metadata[:200]!r}")
        if self._connections:
            self._metrics.upstream_reconnects.labels(self.label).inc()
            if self.metadata is not None and metadata != self.metadata:
                log_event("upstream_metadata_changed", upstream=self.label)
        self._connections += 1
        self.metadata = metadata
        self._metrics.upstream_connected.labels(self.label).set(1)
        log_event("upstream_connected", upstream=self.label, connection=self._connections)

    async def close(self) -> None:
        self._drop("proxy_closing")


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

    async def request(self, pin: Pin, frame: bytes, meanwhile: Callable[[], None] | None = None) -> bytes:
        """The upstream's reply to `frame`, re-sent across reconnects until the deadline.

        `meanwhile` runs once, after the first send (see `Slot.exchange`).
        """
        once = None if meanwhile is None else _Once(meanwhile)
        resend = False

        async def attempt(slot: Slot, timeout: float | None) -> bytes:
            nonlocal resend
            if slot is not pin.slot:
                pin.slot.pinned -= 1
                slot.pinned += 1
                pin.slot, pin.moves = slot, pin.moves + 1
            if resend:
                log_event("request_resent", upstream=slot.label)
            try:
                return await slot.exchange(frame, timeout, once)
            except _Lost as exc:
                resend = resend or exc.sent
                raise
        return await self._retry(pin.slot, attempt)

    async def _retry(self, preferred: Slot | None, attempt):
        deadline = None if self._config.deadline_s is None else time.monotonic() + self._config.deadline_s
        delay, largest = self._config.reconnect_backoff
        tries, last = 0, ""
        while True:
            slot = self._choose(preferred, tries)
            remaining = None if deadline is None else max(deadline - time.monotonic(), 0.001)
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
