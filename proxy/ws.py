"""The websocket layer under the proxy, on `picows` (a Cython websocket library for asyncio).

picows hands over frames, not messages, from a callback, and its frames point into its read
buffer. `MessageReader` turns them into whole messages (bytes or str) with a size limit, and
answers a peer's close; `ws_frame_error` closes a connection the openpi way.

Why picows and not `websockets`: a do-nothing relay built on `websockets` adds about 0.55 ms
to a 301 kB LIBERO round trip on a 2-core machine, more than the proxy's whole latency budget;
one on picows adds about 0.17 ms (see the closing note of the proxy foundation issue).
"""

from __future__ import annotations

import asyncio

from picows import WSCloseCode, WSFrame, WSMsgType, WSTransport

OPENPI_ERROR_REASON = "Internal server error. Traceback included in previous frame."
"""The close reason of openpi's server after an error; clients may match on it."""

CLOSE_GRACE_S = 1.0
"""How long a connection we closed waits for the peer's close frame before the socket is shut."""


class MessageTooBig(Exception):
    """A message grew past the reader's limit; `size` is how big it was when noticed."""

    def __init__(self, size: int, limit: int) -> None:
        super().__init__(f"message of {size} bytes exceeds the limit of {limit} bytes")
        self.size, self.limit = size, limit


class MessageReader:
    """Assembles data frames into messages; handles the peer's close frame.

    `feed` returns ``(is_text, payload)`` for a complete message, or None. A message made of
    several frames is joined; one over `limit` bytes raises `MessageTooBig`. With
    ``copy=False`` a one-frame message comes as a memoryview into picows's read buffer, valid
    only until the callback that received it returns.
    """

    def __init__(self, limit: int | None) -> None:
        self.limit = limit
        self._parts: list[bytes] = []
        self._size = 0
        self._text = False
        self.close_code: int | None = None
        self.close_reason = ""

    def feed(self, transport: WSTransport, frame: WSFrame, copy: bool = True) -> tuple[bool, bytes | memoryview] | None:
        kind = frame.msg_type
        if kind is WSMsgType.CLOSE:
            self._on_close(transport, frame)
            return None
        if kind is WSMsgType.PING or kind is WSMsgType.PONG:
            return None  # picows answers pings itself
        size = self._size + frame.payload_size
        if self.limit is not None and size > self.limit:
            self._parts, self._size = [], 0
            raise MessageTooBig(size, self.limit)
        if kind is not WSMsgType.CONTINUATION:
            self._text = kind is WSMsgType.TEXT
            self._parts, self._size = [], 0
        if frame.fin and not self._parts:
            return self._text, frame.get_payload_as_bytes() if copy else frame.get_payload_as_memoryview()
        self._parts.append(frame.get_payload_as_bytes())
        self._size = size
        if not frame.fin:
            return None
        payload = b"".join(self._parts)
        self._parts, self._size = [], 0
        return self._text, payload

    def _on_close(self, transport: WSTransport, frame: WSFrame) -> None:
        code = WSCloseCode.OK
        try:
            code = frame.get_close_code()
            self.close_code = code.value if isinstance(code, WSCloseCode) else int(code)
            self.close_reason = frame.get_close_reason() or ""
        except Exception:  # a malformed close payload still closes the connection
            self.close_code = WSCloseCode.PROTOCOL_ERROR.value
        if not transport.is_close_frame_sent:
            transport.send_close(
                code if isinstance(code, WSCloseCode) and code is not WSCloseCode.NO_INFO else WSCloseCode.OK
            )
        transport.disconnect()


def close_with_error(
    transport: WSTransport, text: str, code: WSCloseCode = WSCloseCode.INTERNAL_ERROR, reason: str = OPENPI_ERROR_REASON
) -> None:
    """Report an error as openpi's server does: `text` as a text frame, then a close frame.

    The socket is shut once the peer answers the close, or after `CLOSE_GRACE_S`, so that the
    text is not lost to a reset while the peer is still sending.
    """
    if transport.is_disconnected:
        return
    if not transport.is_close_frame_sent:
        transport.send(WSMsgType.TEXT, text.encode())
        transport.send_close(code, reason.encode())
    asyncio.get_running_loop().call_later(CLOSE_GRACE_S, _disconnect_if_open, transport)


def _disconnect_if_open(transport: WSTransport) -> None:
    if not transport.is_disconnected:
        transport.disconnect()
