"""The asyncio shell: with `upstream`, the only code of the proxy that touches sockets.

Per client connection, in a fixed order: send the pinned upstream's metadata frame; then for
each binary message: validate it and split off the side channel (`Session.prepare`), query the
upstream, add the ``reguide`` info (`Session.finish`), send. Errors go back the openpi way (a
text frame with the reason, then close 1011 with openpi's reason), to that client alone.
The same port answers ``GET /healthz`` and ``GET /metrics``.
"""

from __future__ import annotations

import asyncio
import collections
import hmac
import itertools
import time
from http import HTTPStatus

from picows import (WSCloseCode, WSListener, WSMsgType, WSTransport, WSUpgradeRequest, WSUpgradeResponse,
                    WSUpgradeResponseWithListener, ws_create_server)

from . import wire
from .config import ProxyConfig
from .errors import UpstreamFailed, UpstreamUnavailable, WireError
from .logs import log_event
from .metrics import ProxyMetrics
from .session import Session, Timing
from .upstream import Pin, UpstreamPool
from .ws import MessageReader, MessageTooBig, close_with_error

HARD_LIMIT_FACTOR = 2
"""A frame over this many times ``--max-message-bytes`` is cut off from its header alone
(close 1009, nothing buffered); one between the two limits is read, then refused with a text
frame that explains it, as a client shows the user only what ``recv()`` returns."""


class _ClientListener(WSListener):
    """picows callbacks of one client connection: whole messages go to the session's inbox."""

    def __init__(self, limit: int, peer: str) -> None:
        self.peer = peer
        self.transport: WSTransport | None = None
        self._reader = MessageReader(limit)
        self._inbox: collections.deque = collections.deque()
        self._waiter: asyncio.Future | None = None
        self.on_connect = None

    def on_ws_connected(self, transport: WSTransport) -> None:
        self.transport = transport
        self.on_connect(self)

    def on_ws_frame(self, transport: WSTransport, frame) -> None:
        try:
            message = self._reader.feed(transport, frame)
        except MessageTooBig as exc:
            message = exc
        if message is not None:
            self._put((time.perf_counter(), message))

    def on_ws_disconnected(self, transport: WSTransport) -> None:
        self._put(None)

    def _put(self, item) -> None:
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(item)
        else:
            self._inbox.append(item)

    async def next(self):
        """``(arrival time, (is_text, payload) or MessageTooBig)``, or None once disconnected."""
        if self._inbox:
            return self._inbox.popleft()
        self._waiter = asyncio.get_running_loop().create_future()
        try:
            return await self._waiter
        finally:
            self._waiter = None


class ProxyServer:
    """The proxy: a websocket server in front of an `UpstreamPool`."""

    def __init__(self, config: ProxyConfig, metrics: ProxyMetrics | None = None) -> None:
        self.config = config
        self.metrics = metrics or ProxyMetrics()
        self.pool = UpstreamPool(config, self.metrics)
        self._server: asyncio.Server | None = None
        self._ids = itertools.count(1)
        self._tasks: set[asyncio.Task] = set()
        self._clients: set[WSTransport] = set()

    @property
    def port(self) -> int:
        assert self._server is not None, "start() first"
        return self._server.sockets[0].getsockname()[1]

    async def start(self) -> int:
        """Listen, start connecting to the upstreams, and return the bound port."""
        self._server = await ws_create_server(
            self._route,
            self.config.host,
            self.config.port,
            max_frame_size=HARD_LIMIT_FACTOR * self.config.max_message_bytes,
            enable_auto_ping=True,  # find clients that vanished; picows answers their pings itself
            auto_ping_idle_timeout=20,
            auto_ping_reply_timeout=20,
            websocket_handshake_timeout=10,
        )
        self._spawn(self.pool.warm())
        log_event("proxy_listening", host=self.config.host, port=self.port, upstreams=list(self.config.upstreams))
        return self.port

    async def serve_forever(self) -> None:
        assert self._server is not None, "start() first"
        await self._server.serve_forever()

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for transport in list(self._clients):
            transport.send_close(WSCloseCode.GOING_AWAY, b"proxy shutting down")
            transport.disconnect()
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        await self.pool.close()
        if self._server is not None:
            await self._server.wait_closed()

    def _spawn(self, coro) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _route(self, request: WSUpgradeRequest):
        """Called on every HTTP request: health, metrics, authentication, then the upgrade."""
        path = request.path.split(b"?", 1)[0]
        if path == b"/healthz":
            return _http(WSUpgradeResponse.create_ok_response(b"OK\n"))
        if path == b"/metrics":
            body = self.metrics.render()
            return _http(WSUpgradeResponse.create_ok_response(body, {"Content-Type": self.metrics.content_type}))
        peer = request.headers.get("X-Forwarded-For", "")
        key = self.config.api_key
        if key is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {key}".encode()):
                log_event("client_unauthorized", peer=peer)
                return _http(WSUpgradeResponse.create_error_response(
                    HTTPStatus.UNAUTHORIZED, b"missing or wrong 'Authorization: Api-Key <key>' header\n"))
        if request.headers.get("Upgrade", "").lower() != "websocket":
            return _http(WSUpgradeResponse.create_error_response(
                HTTPStatus.UPGRADE_REQUIRED, b"Failed to open a WebSocket connection: this is a websocket endpoint.\n",
                {"Upgrade": "websocket"}))
        listener = _ClientListener(self.config.max_message_bytes, peer)
        listener.on_connect = lambda lst: self._spawn(self._run_session(lst))
        return listener

    async def _run_session(self, client: _ClientListener) -> None:
        transport = client.transport
        peer = _peer(transport)
        session = Session(next(self._ids), peer)
        self._clients.add(transport)
        self.metrics.sessions.inc()
        self.metrics.active_sessions.inc()
        log_event("session_start", session=session.id, peer=peer)
        pin, end = None, "client_closed"
        try:
            try:
                pin = await self.pool.open_session()
            except UpstreamUnavailable as exc:
                end = "upstream_unavailable"
                close_with_error(transport, f"reguide proxy: {exc}")
                return
            transport.send(WSMsgType.BINARY, pin.metadata)
            while (item := await client.next()) is not None:
                end = await self._serve_one(transport, session, pin, *item)
                if end is not None:
                    break
                end = "client_closed"
        finally:
            self._clients.discard(transport)
            if pin is not None:
                self.pool.release(pin)
            self.metrics.active_sessions.dec()
            log_event("session_end", session=session.id, peer=peer, requests=session.requests, end=end,
                      upstream=pin.slot.label if pin else None, side_keys=sorted(session.side_keys_seen))

    async def _serve_one(self, transport: WSTransport, session: Session, pin: Pin, t_in: float, message) -> str | None:
        """Answer one client message; return why the session ends, or None to go on."""
        if isinstance(message, MessageTooBig):
            return self._refuse(transport, "too_big", f"reguide proxy: {message}; raise --max-message-bytes to accept it",
                                WSCloseCode.MESSAGE_TOO_BIG, "message too big")
        is_text, payload = message
        if is_text:
            return self._refuse(transport, "bad_request",
                                "reguide proxy: expected a binary frame (a msgpack observation), got a text frame")
        try:
            split = session.prepare(payload)
        except WireError as exc:
            return self._refuse(transport, "bad_request", f"reguide proxy: bad observation frame: {exc}")
        t_up = time.perf_counter()
        try:
            # The rest of the frame is checked while the upstream works on it (it would fail
            # there too); a bad frame is refused once the reply is in, as an error of ours.
            reply = await self.pool.request(pin, split.forward, lambda: wire.check_observation(split.forward))
        except WireError as exc:
            return self._refuse(transport, "bad_request", f"reguide proxy: bad observation frame: {exc}")
        except UpstreamFailed as exc:
            return self._refuse(transport, "upstream_error", exc.text)
        except UpstreamUnavailable as exc:
            return self._refuse(transport, "upstream_unavailable", f"reguide proxy: {exc}")
        t_back = time.perf_counter()
        try:
            out = session.finish(reply, split, Timing((t_back - t_up) * 1e3, (t_up - t_in) * 1e3))
        except WireError as exc:
            return self._refuse(transport, "upstream_error", f"reguide proxy: bad reply from upstream {pin.slot.label}: {exc}")
        if transport.is_disconnected:
            self.metrics.requests.labels("client_gone").inc()
            return "client_gone"
        transport.send(WSMsgType.BINARY, out)
        self.metrics.observe_ok(t_in, t_up, t_back, time.perf_counter())
        return None

    def _refuse(self, transport: WSTransport, outcome: str, text: str, code: WSCloseCode = WSCloseCode.INTERNAL_ERROR,
                reason: str | None = None) -> str:
        self.metrics.requests.labels(outcome).inc()
        if reason is None:
            close_with_error(transport, text, code)
        else:
            close_with_error(transport, text, code, reason)
        return outcome


def _http(response: WSUpgradeResponse) -> WSUpgradeResponseWithListener:
    return WSUpgradeResponseWithListener(response, None)


def _peer(transport: WSTransport) -> str:
    addr = transport.underlying_transport.get_extra_info("peername")
    return f"{addr[0]}:{addr[1]}" if addr else "?"
