"""The asyncio shell: with `upstream`, the only code of the proxy that touches sockets.

Per client connection, in a fixed order: send the pinned upstream's metadata frame; then for
each binary message, inside the picows callback that delivered it: split off the side channel
and check the frame (`Session.prepare`), hand it to the upstream pool (sent at once when the
connection is free), and when the reply comes, add the ``reguide`` info (`Session.finish`) and
send it. A frame that openpi's server could not decode never reaches it. Errors go back the
openpi way (a text frame with the reason, then close 1011 with openpi's reason), to that client
alone. The same port answers ``GET /healthz`` and ``GET /metrics``.
"""

from __future__ import annotations

import asyncio
import collections
import hmac
import itertools
import logging
import time
from http import HTTPStatus

from picows import (
    WSCloseCode,
    WSListener,
    WSMsgType,
    WSTransport,
    WSUpgradeRequest,
    WSUpgradeResponse,
    WSUpgradeResponseWithListener,
    ws_create_server,
)

from . import wire
from .config import ProxyConfig
from .derive.steps import Blocked, Waiting
from .errors import ConfigError, UpstreamFailed, UpstreamUnavailable, WireError
from .guidance import GuidanceConfig, GuidanceEngine, make
from .guidance.ablations import Ablations
from .guidance.beyond import Beyond, BeyondError
from .logs import log_event
from .metrics import ProxyMetrics
from .recording import Recordings
from .session import Session, Timing
from .shadow import Shadow
from .upstream import Pin, Result, UpstreamPool
from .ws import OPENPI_ERROR_REASON, MessageReader, MessageTooBig, close_with_error

HARD_LIMIT_FACTOR = 2
"""A frame over this many times ``--max-message-bytes`` is cut off from its header alone
(close 1009, nothing buffered); one between the two limits is read, then refused with a text
frame that explains it, as a client shows the user only what ``recv()`` returns."""


class _Client(WSListener):
    """One client connection: picows callbacks, its session, and its request in flight.

    Messages are answered one at a time, in order; one that arrives while another is being
    answered waits in `backlog` (openpi clients never do this, but a client may).
    """

    def __init__(self, server: ProxyServer, limit: int) -> None:
        self.server = server
        self.transport: WSTransport | None = None
        self.session: Session | None = None
        self.pin: Pin | None = None
        self.busy = True  # until the metadata frame is sent
        self.closed = False
        self.end = "client_closed"
        self.backlog: collections.deque = collections.deque()
        self._reader = MessageReader(limit)

    def on_ws_connected(self, transport: WSTransport) -> None:
        self.transport = transport
        self.server._open(self)

    def on_ws_frame(self, transport: WSTransport, frame) -> None:
        if self.closed:
            return
        t_in = time.perf_counter()
        try:
            message = self._reader.feed(transport, frame, copy=self.busy)  # a view is used at once
        except MessageTooBig as exc:
            message = exc
        if message is None:
            return
        if self.busy:
            self.backlog.append((t_in, message))
        else:
            self.server._on_message(self, t_in, message)

    def on_ws_disconnected(self, transport: WSTransport) -> None:
        self.server._close(self)


class ProxyServer:
    """The proxy: a websocket server in front of an `UpstreamPool`."""

    def __init__(self, config: ProxyConfig, metrics: ProxyMetrics | None = None) -> None:
        self.config = config
        self.metrics = metrics or ProxyMetrics()
        self.pool = UpstreamPool(config, self.metrics)
        self.recordings = Recordings(config.record_dir, config.record_max_bytes) if config.record_dir else None
        self.shadow = Shadow(config, self.metrics) if config.shadow else None
        self._server: asyncio.Server | None = None
        self._ids = itertools.count(1)
        self._clients: set[_Client] = set()
        self._tasks: set[asyncio.Task] = set()
        self.stats = None
        if config.stats is not None:
            from stats.schema import load

            self.stats = load(config.stats)  # a bad file fails here, before anything listens
            if config.tolerance_floor is not None:  # the grounding's measured horizontal error
                self.stats = self.stats.floored(config.tolerance_floor)
            try:  # the joint profile's arm too
                self.profile = make(config.profile, config.robot_model, config.robot_site,
                                    list(config.robot_joints) if config.robot_joints else None)
            except ValueError as exc:
                raise ConfigError(f"--profile {config.profile}: {exc}") from None
        try:   # named: X1 refuses a file without the close-height bands; by default it is left off
            self.beyond, note = Beyond.resolve(config.beyond, self.stats)
        except BeyondError as exc:
            raise ConfigError(f"--beyond: {exc}") from None
        if note is not None:
            log_event("beyond_default", logging.WARNING, note=note)
        self.client_profile = self.vocabulary = self.workers = None
        if config.client is not None:
            from .derive.profile import load_profile, segmenter_folder
            from .derive.vocabulary import load_aliases, vocabulary

            self.client_profile = load_profile(config.client)   # a malformed profile fails here, naming the field
            self.vocabulary = vocabulary(self.stats)
            if config.aliases is not None:
                self.vocabulary = load_aliases(config.aliases, self.vocabulary)
            folder = segmenter_folder(config.detector, config.client)
            from .derive.grounding import Workers

            self.workers = Workers(folder, config.grounding_workers)   # a segmenter that cannot load fails here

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
            ssl=self.config.server_ssl(),
        )
        self.pool.warm()
        if self.shadow is not None:
            self.shadow.warm()
        if self.workers is not None:   # the worker processes load the segmenter before the first client
            await asyncio.get_running_loop().run_in_executor(None, self.workers.warm)
        log_event("proxy_listening", host=self.config.host, port=self.port, upstreams=list(self.config.upstreams))
        return self.port

    async def serve_forever(self) -> None:
        assert self._server is not None, "start() first"
        await self._server.serve_forever()

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for client in list(self._clients):
            client.end = "proxy_closing"
            client.transport.send_close(WSCloseCode.GOING_AWAY, b"proxy shutting down")
            client.transport.disconnect()
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        await self.pool.close()
        if self.shadow is not None:
            await self.shadow.close()
        if self.workers is not None:
            self.workers.close()
        if self._server is not None:
            await self._server.wait_closed()

    # -- HTTP ------------------------------------------------------------------------------

    def _route(self, request: WSUpgradeRequest):
        """Called on every HTTP request: health, metrics, authentication, then the upgrade."""
        path = request.path.split(b"?", 1)[0]
        if path == b"/healthz":
            return _http(WSUpgradeResponse.create_ok_response(b"OK\n"))
        if path == b"/metrics":
            body = self.metrics.render()
            return _http(WSUpgradeResponse.create_ok_response(body, {"Content-Type": self.metrics.content_type}))
        key = self.config.api_key
        if key is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {key}".encode()):
                log_event("client_unauthorized", path=path.decode(errors="replace"))
                return _http(WSUpgradeResponse.create_error_response(
                    HTTPStatus.UNAUTHORIZED, b"missing or wrong 'Authorization: Api-Key <key>' header\n"))
        limit = self.config.max_sessions
        if limit is not None and len(self._clients) >= limit:
            log_event("client_refused", reason="max_sessions", open=len(self._clients))
            return _http(WSUpgradeResponse.create_error_response(
                HTTPStatus.SERVICE_UNAVAILABLE,
                f"reguide proxy: {limit} sessions are open, the most this proxy takes (--max-sessions {limit}); "
                "try again when one ends\n".encode()))
        if request.headers.get("Upgrade", "").lower() != "websocket":
            return _http(WSUpgradeResponse.create_error_response(
                HTTPStatus.UPGRADE_REQUIRED, b"Failed to open a WebSocket connection: this is a websocket endpoint.\n",
                {"Upgrade": "websocket"}))
        return _Client(self, self.config.max_message_bytes)

    # -- sessions --------------------------------------------------------------------------

    def _engine(self) -> GuidanceEngine | None:
        if self.stats is None:
            return None
        return GuidanceEngine(self.stats, GuidanceConfig(profile=self.profile, replan=self.config.replan_steps,
                                                         ablations=Ablations.parse(self.config.ablation),
                                                         acceptance=self.config.acceptance,
                                                         replace=self.config.replace, beyond=self.beyond))

    def _open(self, client: _Client) -> None:
        session_id, peer = next(self._ids), _peer(client.transport)
        recorder = self.recordings.session(session_id, peer) if self.recordings is not None else None
        engine = self._engine()
        derivation = None
        if engine is not None and self.workers is not None:
            from .derive.stage import Derivation

            derivation = Derivation(self.client_profile, self.stats, self.vocabulary, self.workers, session_id,
                                    self.config.replan_steps)
        client.session = Session(session_id, peer, engine, self.config.trace_dir, recorder, derivation)
        self._clients.add(client)
        self.metrics.sessions.inc()
        self.metrics.active_sessions.inc()
        log_event("session_start", session=client.session.id, peer=client.session.peer)
        task = asyncio.get_running_loop().create_task(self._send_metadata(client))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _send_metadata(self, client: _Client) -> None:
        try:
            client.pin = await self.pool.open_session()
        except UpstreamUnavailable as exc:
            self._refuse(client, "upstream_unavailable", f"reguide proxy: {exc}")
            return
        if client.closed:
            self.pool.release(client.pin)
            client.pin = None
            return
        client.transport.send(WSMsgType.BINARY, client.pin.metadata)
        client.session.sent(time.perf_counter())
        if client.session.recorder is not None:
            client.session.recorder.start(client.pin.slot.url, client.pin.metadata)
        self._next(client)

    def _close(self, client: _Client) -> None:
        if client not in self._clients:
            return
        client.closed = True
        self._clients.discard(client)
        if client.pin is not None:
            self.pool.release(client.pin)
        self.metrics.active_sessions.dec()
        session = client.session
        session.close()
        log_event("session_end", session=session.id, peer=session.peer, requests=session.requests, end=client.end,
                  upstream=client.pin.slot.label if client.pin else None, side_keys=sorted(session.side_keys_seen))

    def _next(self, client: _Client) -> None:
        """The client is free: answer its next waiting message, if any."""
        client.busy = False
        while client.backlog and not client.busy and not client.closed:
            self._on_message(client, *client.backlog.popleft())

    def _on_message(self, client: _Client, t_in: float, message) -> None:
        """Answer one client message (called inside the picows callback, or from the backlog)."""
        if isinstance(message, MessageTooBig):
            return self._refuse(client, "too_big", f"reguide proxy: {message}; raise --max-message-bytes to accept it",
                                WSCloseCode.MESSAGE_TOO_BIG, "message too big")
        is_text, payload = message
        if is_text:
            return self._refuse(client, "bad_request",
                                "reguide proxy: expected a binary frame (a msgpack observation), got a text frame")
        try:
            split = client.session.prepare(payload)
        except WireError as exc:
            return self._refuse(client, "bad_request", f"reguide proxy: bad observation frame: {exc}")
        client.busy = True
        decision = client.session.observe(split)
        if isinstance(decision, Waiting):   # the scene is being registered, off the loop: this client waits
            decision.future.add_done_callback(lambda done: self._registered(client, split, t_in, decision, done))
            return
        self._decided(client, split, t_in, decision)

    def _registered(self, client: _Client, split: wire.SplitFrame, t_in: float, waiting: Waiting, done) -> None:
        """A derivation's registration came back: decide on the observation it was made for."""
        if client.closed:
            return
        if done.cancelled() or done.exception() is not None:
            why = "cancelled" if done.cancelled() else f"{type(done.exception()).__name__}: {done.exception()}"
            log_event("grounding_failed", logging.WARNING, session=client.session.id, error=why)
            step = Blocked(f"no derived guidance: the registration failed ({why})")
        else:
            step = waiting.then(done.result())
        self._decided(client, split, t_in, client.session.observe_derived(split, step))

    def _decided(self, client: _Client, split: wire.SplitFrame, t_in: float, decision) -> None:
        """Answer an observation the session has decided on: with the proxy's own chunk, or
        through the upstream."""
        if decision is not None and not decision.query:  # a transport chunk of the proxy's own
            client.transport.send(WSMsgType.BINARY, client.session.own_reply(split, decision, t_in))
            client.session.sent(time.perf_counter())
            self.metrics.requests.labels("guided").inc()
            self._next(client)
            return
        t_up = time.perf_counter()
        self.pool.submit(client.pin, split.forward, lambda result: self._on_result(client, split, t_in, t_up, result))
        if self.shadow is not None:  # after the primary's request has gone: it never waits for this
            session, step = client.session, client.session.requests
            if self.shadow.mirror(split.forward, lambda result, ms: session.shadow_done(step, result, ms)):
                session.shadow_pending = step

    def _on_result(self, client: _Client, split: wire.SplitFrame, t_in: float, t_up: float, result: Result) -> None:
        if client.closed:
            self.metrics.requests.labels("client_gone").inc()
            return
        if isinstance(result, UpstreamFailed):
            if self.config.relay_tracebacks:
                return self._refuse(client, "upstream_error", result.text)
            log_event("upstream_traceback", session=client.session.id, upstream=client.pin.slot.label,
                      traceback=result.text)
            return self._refuse(client, "upstream_error",
                                f"reguide proxy: the policy server {client.pin.slot.label} failed on this request; its "
                                "traceback is in the proxy's log (--relay-tracebacks sends it to clients)")
        if isinstance(result, UpstreamUnavailable):
            return self._refuse(client, "upstream_unavailable", f"reguide proxy: {result}")
        t_back = time.perf_counter()
        try:
            out = client.session.finish(result, split, Timing((t_back - t_up) * 1e3, (t_up - t_in) * 1e3))
        except WireError as exc:
            why = f"reguide proxy: bad reply from upstream {client.pin.slot.label}: {exc}"
            return self._refuse(client, "upstream_error", why)
        client.transport.send(WSMsgType.BINARY, out)
        t_sent = time.perf_counter()
        client.session.sent(t_sent)
        self.metrics.observe_ok(t_in, t_up, t_back, t_sent)
        self._next(client)

    def _refuse(
        self,
        client: _Client,
        outcome: str,
        text: str,
        code: WSCloseCode = WSCloseCode.INTERNAL_ERROR,
        reason: str = OPENPI_ERROR_REASON,
    ) -> None:
        """End this client's session with an error, the openpi way."""
        self.metrics.requests.labels(outcome).inc()
        client.end = outcome
        client.busy = True  # nothing more is answered
        client.backlog.clear()
        close_with_error(client.transport, text, code, reason)


def _http(response: WSUpgradeResponse) -> WSUpgradeResponseWithListener:
    return WSUpgradeResponseWithListener(response, None)


def _peer(transport: WSTransport) -> str:
    addr = transport.underlying_transport.get_extra_info("peername")
    return f"{addr[0]}:{addr[1]}" if addr else "?"
