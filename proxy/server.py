"""The asyncio shell: the only code of the proxy that touches sockets (with `upstream`).

Per client connection, in a fixed order: send the pinned upstream's metadata frame; then for
each binary frame: validate and split off the side channel (`Session.prepare`), query the
upstream, add the ``reguide`` info (`Session.finish`), send. Errors go back the openpi way: a
text frame with the reason, then close code 1011 with openpi's reason, for that client alone.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import itertools
import time

import websockets
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.frames import CloseCode
from websockets.http11 import Request, Response
from websockets.protocol import State

from .config import ProxyConfig
from .errors import UpstreamFailed, UpstreamUnavailable, WireError
from .logs import log_event
from .metrics import ProxyMetrics
from .session import Session, Timing
from .upstream import UpstreamPool

OPENPI_ERROR_REASON = "Internal server error. Traceback included in previous frame."
"""The close reason of openpi's server after an error; clients may match on it."""


class _Connection(ServerConnection):
    """A client connection that explains an oversize frame before closing with 1009.

    websockets rejects a frame over ``max_size`` from its header alone and fails the connection
    with 1009; openpi clients read replies with ``recv()``, so a text frame sent just before
    the close is what they show the user.
    """

    def __init__(self, protocol, *args, **kwargs) -> None:
        super().__init__(protocol, *args, **kwargs)
        fail = protocol.fail

        def explain_then_fail(code, reason=""):
            if code == CloseCode.MESSAGE_TOO_BIG and protocol.state is State.OPEN:
                protocol.send_text(f"reguide proxy: {reason}; raise --max-message-bytes to accept it".encode())
            return fail(code, reason)

        protocol.fail = explain_then_fail


class ProxyServer:
    """The proxy: a websockets server in front of an `UpstreamPool`."""

    def __init__(self, config: ProxyConfig, metrics: ProxyMetrics | None = None) -> None:
        self.config = config
        self.metrics = metrics or ProxyMetrics()
        self.pool = UpstreamPool(config, self.metrics)
        self._server: Server | None = None
        self._ids = itertools.count(1)

    @property
    def port(self) -> int:
        assert self._server is not None, "start() first"
        return self._server.sockets[0].getsockname()[1]

    async def start(self) -> int:
        """Listen, start connecting to the upstreams, and return the bound port."""
        self._server = await serve(
            self._handle,
            self.config.host,
            self.config.port,
            compression=None,
            max_size=self.config.max_message_bytes,
            process_request=self._process_request,
            create_connection=_Connection,
        )
        self._warm = asyncio.get_running_loop().create_task(self.pool.warm())
        log_event("proxy_listening", host=self.config.host, port=self.port, upstreams=list(self.config.upstreams))
        return self.port

    async def serve_forever(self) -> None:
        assert self._server is not None, "start() first"
        await self._server.serve_forever()

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        await self.pool.close()

    def _process_request(self, conn: ServerConnection, request: Request) -> Response | None:
        path = request.path.split("?", 1)[0]
        if path == "/healthz":
            return conn.respond(http.HTTPStatus.OK, "OK\n")
        if path == "/metrics":
            response = conn.respond(http.HTTPStatus.OK, "")
            response.body = self.metrics.render()
            response.headers["Content-Type"] = self.metrics.content_type
            response.headers["Content-Length"] = str(len(response.body))
            return response
        key = self.config.api_key
        if key is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {key}".encode()):
                log_event("client_unauthorized", peer=_peer(conn))
                return conn.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong 'Authorization: Api-Key <key>' header\n")
        return None

    async def _handle(self, ws: ServerConnection) -> None:
        session = Session(next(self._ids), _peer(ws))
        self.metrics.sessions.inc()
        self.metrics.active_sessions.inc()
        log_event("session_start", session=session.id, peer=session.peer)
        pin, end = None, "client_closed"
        try:
            try:
                pin = await self.pool.open_session()
            except UpstreamUnavailable as exc:
                end = "upstream_unavailable"
                await _fail(ws, f"reguide proxy: {exc}")
                return
            await ws.send(pin.metadata)
            while True:
                try:
                    message = await ws.recv()
                except websockets.ConnectionClosed:
                    break
                end = await self._serve_one(ws, session, pin, message)
                if end is not None:
                    break
                end = "client_closed"
        except websockets.ConnectionClosed:
            end = "client_gone"
        finally:
            if pin is not None:
                self.pool.release(pin)
            self.metrics.active_sessions.dec()
            log_event(
                "session_end", session=session.id, peer=session.peer, requests=session.requests, end=end,
                upstream=pin.slot.label if pin else None, side_keys=sorted(session.side_keys_seen),
            )

    async def _serve_one(self, ws: ServerConnection, session: Session, pin, message) -> str | None:
        """Answer one client frame; return why the session ends, or None to go on."""
        t_in = time.perf_counter()
        if isinstance(message, str):
            self.metrics.requests.labels("bad_request").inc()
            await _fail(ws, "reguide proxy: expected a binary frame (a msgpack observation), got a text frame")
            return "bad_request"
        try:
            split = session.prepare(message)
        except WireError as exc:
            self.metrics.requests.labels("bad_request").inc()
            await _fail(ws, f"reguide proxy: bad observation frame: {exc}")
            return "bad_request"
        t_up = time.perf_counter()
        try:
            reply = await self.pool.request(pin, split.forward)
        except UpstreamFailed as exc:
            self.metrics.requests.labels("upstream_error").inc()
            await _fail(ws, exc.text)
            return "upstream_error"
        except UpstreamUnavailable as exc:
            self.metrics.requests.labels("upstream_unavailable").inc()
            await _fail(ws, f"reguide proxy: {exc}")
            return "upstream_unavailable"
        t_back = time.perf_counter()
        upstream_s = t_back - t_up
        try:
            out = session.finish(reply, split, Timing(upstream_s * 1e3, (t_up - t_in) * 1e3))
        except WireError as exc:
            self.metrics.requests.labels("upstream_error").inc()
            await _fail(ws, f"reguide proxy: bad reply from upstream {pin.slot.label}: {exc}")
            return "upstream_error"
        try:
            await ws.send(out)
        except websockets.ConnectionClosed:
            self.metrics.requests.labels("client_gone").inc()
            return "client_gone"
        total_s = time.perf_counter() - t_in
        self.metrics.requests.labels("ok").inc()
        self.metrics.request_seconds.observe(total_s)
        self.metrics.upstream_seconds.observe(upstream_s)
        self.metrics.overhead_seconds.observe(total_s - upstream_s)
        return None


async def _fail(ws: ServerConnection, text: str) -> None:
    """Report an error the openpi way: the text as a text frame, then close 1011."""
    try:
        await ws.send(text)
        await ws.close(CloseCode.INTERNAL_ERROR, OPENPI_ERROR_REASON)
    except websockets.ConnectionClosed:
        pass


def _peer(conn: ServerConnection) -> str:
    addr = conn.remote_address
    return f"{addr[0]}:{addr[1]}" if addr else "?"
