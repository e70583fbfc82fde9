"""The upstream pool: persistent connections to unmodified openpi policy servers.

Each `Slot` is one websocket connection carrying one request at a time, since an openpi server
runs one inference at a time anyway; requests wait in the slot's queue. A client session is
pinned to a slot while that slot is healthy. When a connection drops, its request in flight is
queued again at the front (policy servers are stateless, so sending it again is safe), the
queue moves to another slot that is up if there is one, and the slot reconnects with
exponential backoff. A request fails only when no upstream answers before
`ProxyConfig.upstream_timeout`.

An upstream's own error (openpi sends the traceback as a text frame, then closes with 1011) is
not retried: it is the answer to that request and goes back to that client alone.

Requests are sent from picows callbacks, without a task switch, when the slot is free: the
client's frame goes upstream while the proxy is still inside the callback that received it.
"""

from __future__ import annotations

import asyncio
import collections
from collections.abc import Callable
from dataclasses import dataclass

from picows import WSError, WSListener, WSMsgType, WSTransport, ws_connect

from .config import ProxyConfig
from .errors import UpstreamFailed, UpstreamUnavailable
from .logs import log_event
from .metrics import ProxyMetrics
from .ws import MessageReader

_CONNECT_ERRORS = (OSError, WSError, asyncio.TimeoutError, ConnectionError, RuntimeError)

Result = bytes | UpstreamFailed | UpstreamUnavailable
"""What a request ends with: the upstream's binary reply, or why there is none."""


class Request:
    """One observation frame on its way upstream, and whom to tell when it is answered.

    `frame` may be a view into a picows read buffer until `own()` copies it; `on_done` is
    called exactly once with a `Result`.
    """

    __slots__ = ("frame", "pin", "on_done", "timer", "done", "sends")

    def __init__(self, frame: bytes | memoryview, pin: Pin, on_done: Callable[[Result], None]) -> None:
        self.frame, self.pin, self.on_done = frame, pin, on_done
        self.timer: asyncio.TimerHandle | None = None
        self.done = False
        self.sends = 0

    def own(self) -> bytes:
        """Make `frame` a `bytes` of its own (kept for a possible resend), and return it."""
        if not isinstance(self.frame, bytes):
            self.frame = bytes(self.frame)
        return self.frame

    def finish(self, result: Result) -> None:
        if self.done:
            return
        self.done = True
        if self.timer is not None:
            self.timer.cancel()
        self.on_done(result)


class _UpstreamListener(WSListener):
    """picows callbacks of one upstream connection: whole messages go to the slot."""

    def __init__(self, slot: Slot) -> None:
        self._slot = slot
        self._reader = MessageReader(limit=None)  # no size limit on replies, as in openpi

    def on_ws_frame(self, transport: WSTransport, frame) -> None:
        message = self._reader.feed(transport, frame)
        if message is not None:
            self._slot._on_message(self, *message)

    def on_ws_disconnected(self, transport: WSTransport) -> None:
        why = f"closed {self._reader.close_code or ''} {self._reader.close_reason}".strip()
        self._slot._on_lost(self, why)


class Slot:
    """One connection to one upstream URL; one request in flight at a time, the rest queued."""

    def __init__(self, index: int, url: str, pool: UpstreamPool) -> None:
        self.index = index
        self.url = url
        self.label = f"{index}:{url}"
        self.pinned = 0
        self.metadata: bytes | None = None
        self.queue: collections.deque[Request] = collections.deque()
        self._pool = pool
        self._config: ProxyConfig = pool.config
        self._metrics: ProxyMetrics = pool.metrics
        self._transport: WSTransport | None = None
        self._listener: _UpstreamListener | None = None
        self._inflight: Request | None = None
        self._metadata_waiter: asyncio.Future | None = None
        self._connecting: asyncio.Task | None = None
        self._connections = 0
        self.connected_event = asyncio.Event()

    @property
    def connected(self) -> bool:
        return self._transport is not None and self.metadata is not None and self.connected_event.is_set()

    @property
    def idle(self) -> bool:
        """Connected, with nothing in flight or queued."""
        return self.connected and self._inflight is None and not self.queue

    # -- requests --------------------------------------------------------------------------

    def enqueue(self, request: Request) -> None:
        """Send `request` now if the connection is free, else queue it (and connect if needed)."""
        if self.connected and self._inflight is None and not self.queue:
            self._send(request)
            return
        request.own()
        self.queue.append(request)
        if not self.connected:
            self.reconnect()

    def _send(self, request: Request) -> None:
        assert self._transport is not None
        if request.sends:
            log_event("request_resent", upstream=self.label)
        self._inflight = request
        request.sends += 1
        self._transport.send(WSMsgType.BINARY, request.frame)
        request.own()

    def _pump(self) -> None:
        while self.connected and self._inflight is None and self.queue:
            request = self.queue.popleft()
            if not request.done:
                self._send(request)

    def expire(self, request: Request) -> None:
        """`request` ran out of time: take it out of the queue, or give up its connection."""
        if request is self._inflight:
            self._inflight = None  # so that the loss below does not queue it again
            self.drop("request_timeout")
        else:
            try:
                self.queue.remove(request)
            except ValueError:
                pass

    def _on_message(self, listener: _UpstreamListener, is_text: bool, payload: bytes) -> None:
        if listener is not self._listener:
            return  # a connection already given up
        if self._metadata_waiter is not None:
            if not self._metadata_waiter.done():
                self._metadata_waiter.set_result((is_text, payload))
            return
        request, self._inflight = self._inflight, None
        if request is None:
            self.drop("unexpected_message")  # the alternation is broken: start afresh
            return
        if is_text:
            self.drop("upstream_error")
            request.finish(UpstreamFailed(payload.decode(errors="replace")))
            return
        request.finish(payload)
        self._pump()

    # -- connection ------------------------------------------------------------------------

    def reconnect(self) -> None:
        """Start connecting in the background, with backoff, unless already under way."""
        if self._connecting is None or self._connecting.done():
            self._connecting = asyncio.get_running_loop().create_task(self._connect_with_backoff())

    async def _connect_with_backoff(self) -> None:
        delay, largest = self._config.reconnect_backoff
        while not self.connected:
            try:
                await self._connect()
            except _Lost as exc:
                log_event("upstream_connect_failed", upstream=self.label, detail=str(exc), retry_in_s=delay)
                if not self.queue and not self._pool.waiting_for_metadata:
                    return  # nobody waits: connect again on the next request
                await asyncio.sleep(delay)
                delay = min(delay * 2, largest)
        self._pump()

    async def _connect(self) -> None:
        headers = None
        if self._config.upstream_api_key:
            headers = {"Authorization": f"Api-Key {self._config.upstream_api_key}"}
        loop = asyncio.get_running_loop()
        self._metadata_waiter = loop.create_future()

        def factory() -> _UpstreamListener:
            self._listener = _UpstreamListener(self)  # the metadata frame may come at once
            return self._listener

        try:
            try:
                transport, _ = await asyncio.wait_for(
                    ws_connect(factory, self.url, max_frame_size=2**62, extra_headers=headers,
                               websocket_handshake_timeout=10, enable_auto_ping=False,
                               ssl_context=self._config.upstream_ssl(self.url)),
                    timeout=10)
            except _CONNECT_ERRORS as exc:
                self._listener = None
                raise _Lost(f"cannot connect: {type(exc).__name__}: {exc}") from None
            self._transport = transport
            try:
                is_text, metadata = await asyncio.wait_for(self._metadata_waiter, timeout=10)  # server speaks first
            except (asyncio.TimeoutError, _Lost) as exc:
                self.drop("no_metadata")
                raise _Lost(f"no metadata frame: {type(exc).__name__} {exc}") from None
            if is_text:
                self.drop("text_metadata")
                raise _Lost(f"metadata frame was text: {metadata[:200]!r}")
        finally:
            self._metadata_waiter = None
        if self._connections:
            self._metrics.upstream_reconnects.labels(self.label).inc()
            if self.metadata is not None and metadata != self.metadata:
                log_event("upstream_metadata_changed", upstream=self.label)
        self._connections += 1
        self.metadata = metadata
        self.connected_event.set()
        self._metrics.upstream_connected.labels(self.label).set(1)
        log_event("upstream_connected", upstream=self.label, connection=self._connections)
        self._pool.adopt(self)

    def drop(self, why: str) -> None:
        """Give up the current connection (its replies are no longer trusted)."""
        transport, listener = self._transport, self._listener
        if listener is not None:
            self._on_lost(listener, why)
        if transport is not None and not transport.is_disconnected:
            transport.disconnect()

    def _on_lost(self, listener: _UpstreamListener, why: str) -> None:
        if listener is not self._listener:
            return
        self._transport = self._listener = None
        was_up = self.connected_event.is_set()
        self.connected_event.clear()
        if self._metadata_waiter is not None and not self._metadata_waiter.done():
            self._metadata_waiter.set_exception(_Lost(why))
        request, self._inflight = self._inflight, None
        if request is not None and not request.done:
            self.queue.appendleft(request)  # sent again, here or on another slot
        if was_up:
            self._metrics.upstream_connected.labels(self.label).set(0)
            log_event("upstream_lost", upstream=self.label, why=why, queued=len(self.queue))
        self._pool.rehome(self)

    async def close(self) -> None:
        if self._connecting is not None:
            self._connecting.cancel()
        self.drop("proxy_closing")


@dataclass
class Pin:
    """The slot a session is bound to, and the metadata frame that session was given."""

    slot: Slot
    metadata: bytes


class UpstreamPool:
    """Slots for every ``--upstream`` URL, session pinning, failover, request deadlines."""

    def __init__(self, config: ProxyConfig, metrics: ProxyMetrics) -> None:
        self.config = config
        self.metrics = metrics
        self.waiting_for_metadata = 0
        self.slots = [Slot(i, url, self) for i, url in enumerate(config.upstreams)]

    def warm(self) -> None:
        """Connect every slot in the background, so that the first client does not wait."""
        for slot in self.slots:
            slot.reconnect()

    async def open_session(self) -> Pin:
        """Pin a new session to the least busy connected slot, waiting for one if need be."""
        self.waiting_for_metadata += 1
        try:
            return await asyncio.wait_for(self._pin_when_up(), self.config.deadline_s)
        except asyncio.TimeoutError:
            raise UpstreamUnavailable(self._why_unavailable()) from None
        finally:
            self.waiting_for_metadata -= 1

    async def _pin_when_up(self) -> Pin:
        while True:
            slot = self._best_connected()
            if slot is not None:
                slot.pinned += 1
                assert slot.metadata is not None
                return Pin(slot, slot.metadata)
            for s in self.slots:
                s.reconnect()
            waits = [asyncio.ensure_future(s.connected_event.wait()) for s in self.slots]
            try:
                await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for w in waits:
                    w.cancel()

    def release(self, pin: Pin) -> None:
        pin.slot.pinned -= 1

    def submit(self, pin: Pin, frame: bytes | memoryview, on_done: Callable[[Result], None]) -> Request:
        """Send `frame` on the session's slot (now, if it is free); `on_done` gets the result."""
        request = Request(frame, pin, on_done)
        if self.config.deadline_s is not None:
            request.timer = asyncio.get_running_loop().call_later(self.config.deadline_s, self._expire, request)
        slot = pin.slot
        if not slot.connected:
            slot = self._best_connected() or slot
            self._repin(pin, slot)
        slot.enqueue(request)
        return request

    def _expire(self, request: Request) -> None:
        request.timer = None
        request.pin.slot.expire(request)
        request.finish(UpstreamUnavailable(self._why_unavailable()))

    def adopt(self, up: Slot) -> None:
        """`up` just connected: it takes the queues of the slots that are still down."""
        for other in self.slots:
            if other is not up and not other.connected:
                self.rehome(other)

    def rehome(self, lost: Slot) -> None:
        """After `lost` dropped: move its queue to a slot that is up, or reconnect `lost`."""
        target = self._best_connected()
        if target is None:
            if lost.queue or self.waiting_for_metadata:
                lost.reconnect()
            return
        while lost.queue:
            request = lost.queue.popleft()
            if not request.done:
                self._repin(request.pin, target)
                target.enqueue(request)

    def _repin(self, pin: Pin, slot: Slot) -> None:
        if pin.slot is not slot:
            pin.slot.pinned -= 1
            slot.pinned += 1
            pin.slot = slot

    def _best_connected(self) -> Slot | None:
        up = [s for s in self.slots if s.connected]
        return min(up, key=lambda s: (s.pinned, s.index)) if up else None

    def _why_unavailable(self) -> str:
        return (f"no upstream answered within --upstream-timeout {self.config.upstream_timeout:g} s "
                f"({', '.join(s.url for s in self.slots)})")

    async def close(self) -> None:
        await asyncio.gather(*(s.close() for s in self.slots))


class _Lost(Exception):
    """A connection attempt failed or a connection went away."""
