"""The openpi wire codec: msgpack with numpy arrays, byte-identical to `openpi_client.msgpack_numpy`.

What openpi writes (its `openpi_client.msgpack_numpy`):
- an ndarray becomes a map with *bytes* keys, in this order: ``__ndarray__: True``,
  ``data: arr.tobytes()`` (C order), ``dtype: arr.dtype.str``, ``shape: list``;
- a numpy scalar becomes ``{__npgeneric__: True, data: item, dtype: str}``; `np.float64` and
  `np.str_` are Python subclasses, so msgpack writes them as plain float and str;
- dtype kinds ``V`` (void/structured), ``O`` (object) and ``c`` (complex) are refused.

Decoding uses msgpack's defaults as openpi does (``raw=False``, ``strict_map_key=True``) and
returns read-only arrays that share the frame's memory. It is stricter than openpi in one way:
it checks an array map (dtype allowed, shape valid, buffer length matching) and raises
`WireError` with a clear message, where openpi would raise whatever numpy raises. No pickle,
ever: an object dtype is refused on the way in as on the way out.

`split_observation` is the proxy's hot path: it checks a whole observation frame and cuts the
``reguide/*`` entries out of its top-level map by byte ranges, so the bytes sent upstream are
exactly the bytes the client would have packed without those keys, and a frame without them is
forwarded as the very same `bytes` object.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from .errors import WireError

REFUSED_DTYPE_KINDS = frozenset("VOc")
"""Dtype kinds openpi refuses to pack: void/structured, object (would need pickle), complex."""


def _pack_default(obj: Any) -> Any:
    """msgpack `default` hook: the same maps, in the same key order, as openpi's `pack_array`."""
    if isinstance(obj, (np.ndarray, np.generic)):
        if obj.dtype.kind in REFUSED_DTYPE_KINDS:
            raise WireError(f"unsupported dtype {obj.dtype} (openpi refuses kinds V, O and c)")
        if isinstance(obj, np.ndarray):
            return {
                b"__ndarray__": True,
                b"data": obj.tobytes(),
                b"dtype": obj.dtype.str,
                b"shape": obj.shape,
            }
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise WireError(f"cannot encode a value of type {type(obj).__name__} in openpi's format")


def _array_from_map(obj: dict) -> Any:
    """msgpack `object_hook`: turn openpi's array and scalar maps back into numpy values."""
    if b"__ndarray__" in obj:
        try:
            dtype = np.dtype(obj[b"dtype"])
            shape = tuple(obj[b"shape"])
            data = obj[b"data"]
        except (KeyError, TypeError, ValueError) as exc:
            raise WireError(f"malformed ndarray map: {exc}") from None
        _check_dtype(dtype)
        if not isinstance(data, bytes):
            raise WireError(f"malformed ndarray map: data is {type(data).__name__}, not bytes")
        if not all(isinstance(n, int) and n >= 0 for n in shape):
            raise WireError(f"malformed ndarray map: shape {list(shape)} is not a list of sizes")
        expected = dtype.itemsize * math.prod(shape)
        if expected != len(data):
            raise WireError(
                f"malformed ndarray map: shape {list(shape)} of {dtype.str} needs "
                f"{expected} bytes, data has {len(data)}"
            )
        return np.ndarray(buffer=data, dtype=dtype, shape=shape)
    if b"__npgeneric__" in obj:
        try:
            dtype = np.dtype(obj[b"dtype"])
            _check_dtype(dtype)
            with np.errstate(over="ignore"):  # openpi gives inf for an out-of-range float too
                return dtype.type(obj[b"data"])
        except WireError:
            raise
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise WireError(f"malformed numpy scalar map: {exc}") from None
    return obj


def _check_dtype(dtype: np.dtype) -> None:
    if dtype.kind in REFUSED_DTYPE_KINDS:
        raise WireError(f"unsupported dtype {dtype.str} (openpi refuses kinds V, O and c)")


def packb(obj: Any) -> bytes:
    """Encode `obj` exactly as `openpi_client.msgpack_numpy.packb` does.

    Raises `WireError` for a value openpi cannot encode (refused dtypes, unknown types).
    """
    try:
        return msgpack.packb(obj, default=_pack_default)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError(f"cannot encode value: {exc}") from None


def unpackb(data: bytes) -> Any:
    """Decode one openpi frame. Raises `WireError` (never another exception) on bad input."""
    try:
        return msgpack.unpackb(data, object_hook=_array_from_map, raw=False, strict_map_key=True)
    except WireError:
        raise
    except msgpack.ExtraData as exc:
        raise WireError(f"malformed msgpack frame: {len(exc.extra)} trailing bytes") from None
    except Exception as exc:  # msgpack raises many types: FormatError, StackError, ValueError...
        text = _describe(exc)
        if "incomplete input" in text or "exceeds max_" in text:  # a length past the frame's end
            text = f"truncated ({text})"
        raise WireError(f"malformed msgpack frame: {text}") from None


def _describe(exc: Exception) -> str:
    text = str(exc) or type(exc).__name__
    return text if len(text) <= 200 else text[:200] + "..."


def map_header(n: int) -> bytes:
    """The msgpack header of a map with `n` entries, as msgpack's packer writes it."""
    if n < 16:
        return bytes((0x80 | n,))
    if n < 1 << 16:
        return b"\xde" + struct.pack(">H", n)
    return b"\xdf" + struct.pack(">I", n)


def read_map_header(frame: bytes) -> tuple[int, int]:
    """(number of entries, header length) of a frame that is one msgpack map.

    Raises `WireError` if the frame does not start with a map header.
    """
    if not frame:
        raise WireError("empty frame")
    first = frame[0]
    if 0x80 <= first <= 0x8F:
        return first & 0x0F, 1
    if first == 0xDE and len(frame) >= 3:
        return struct.unpack_from(">H", frame, 1)[0], 3
    if first == 0xDF and len(frame) >= 5:
        return struct.unpack_from(">I", frame, 1)[0], 5
    raise WireError("frame is not a msgpack map")


def append_entry(frame: bytes, key: str, value: Any) -> bytes:
    """`frame` (one msgpack map) with the entry ``key: value`` added last, without decoding it.

    Byte-identical to unpacking the map, setting ``map[key] = value`` and packing it again,
    provided `key` is not in the map already (the caller checks where it matters).
    """
    n, header = read_map_header(frame)
    return b"".join((map_header(n + 1), memoryview(frame)[header:], packb(key), packb(value)))


def patch_entry(frame: bytes, key: str, change: Callable[[Any], Any]) -> bytes:
    """`frame` (one msgpack map) with the value of its top-level entry `key` replaced by
    ``change(value)``, decoding that value alone; `frame` itself when it has no such entry.

    Byte-identical to unpacking the map, setting ``map[key] = change(map[key])`` and packing it
    again: the other entries keep their bytes, and the new value is packed as `packb` packs it
    inside a map. Raises `WireError` if the frame is not a msgpack map.
    """
    count, _ = read_map_header(frame)
    unpacker = msgpack.Unpacker(raw=False, strict_map_key=False, max_buffer_size=len(frame))
    unpacker.feed(frame)
    try:
        unpacker.read_map_header()
        for _ in range(count):
            if unpacker.unpack() == key:
                start = unpacker.tell()
                unpacker.skip()
                view, end = memoryview(frame), unpacker.tell()
                return b"".join((view[:start], packb(change(unpackb(view[start:end]))), view[end:]))
            unpacker.skip()
    except (ValueError, msgpack.OutOfData, msgpack.UnpackException) as exc:
        raise WireError(f"frame is not a msgpack map: {_describe(exc)}") from None
    return frame


@dataclass(frozen=True)
class SplitFrame:
    """An observation frame cut in two by `split_observation`.

    forward: the frame to send upstream: the client's frame itself (the same object, bytes or a
        view) when it has no side-channel entries, else new bytes without them.
    side: the side-channel entries, decoded, keyed by their full names (``reguide/...``).
    observation: the entries that go upstream, decoded (read-only arrays), in frame order; None
        when the frame was recognised by its `FrameLayout` and not decoded.
    """

    forward: bytes
    side: Mapping[str, Any]
    observation: Mapping[Any, Any] | None


def split_observation(frame: bytes, prefix: str = "reguide/") -> SplitFrame:
    """Check a whole observation frame and cut the top-level entries whose key starts with
    `prefix` out of it.

    The frame is decoded once, as openpi's server will decode it, so a frame that would fail
    there fails here, before it is sent. Without side-channel entries the very same object is
    forwarded; with them, the forwarded bytes are spliced from the original frame by byte
    ranges under a new map header: exactly the bytes the client would have packed without
    those keys.

    Raises `WireError` if the frame is not one msgpack map with str or bytes keys.
    """
    if not isinstance(frame, (bytes, bytearray, memoryview)):
        raise WireError(f"expected a binary frame, got {type(frame).__name__}")
    count, _ = read_map_header(frame)
    decoded = unpackb(frame)
    if not isinstance(decoded, dict):  # the object hook made an array of the top-level map
        raise WireError("observation frame must be a map of named values, not a numpy value")
    side = {k: v for k, v in decoded.items() if isinstance(k, str) and k.startswith(prefix)}
    if not side:
        return SplitFrame(forward=frame, side=side, observation=decoded)
    kept = {k: v for k, v in decoded.items() if k not in side}
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=len(frame))
    unpacker.feed(frame)
    unpacker.read_map_header()
    view = memoryview(frame)
    spans = []
    for _ in range(count):
        start = unpacker.tell()
        key = unpacker.unpack()
        unpacker.skip()
        if not (isinstance(key, str) and key.startswith(prefix)):
            spans.append(view[start:unpacker.tell()])
    return SplitFrame(forward=b"".join([map_header(len(spans)), *spans]), side=side, observation=kept)


_MAP_HEADS = frozenset(range(0x80, 0x90)) | {0xDE, 0xDF}
_ARRAY_HEADS = frozenset(range(0x90, 0xA0)) | {0xDC, 0xDD}
_BIN_HEADER_BYTES = {0xC4: 2, 0xC5: 3, 0xC6: 5}


class FrameLayout:
    """Everything of a checked frame but the data bytes of its arrays, to know its successors by.

    A robot sends the same observation every step with new pixels and joint values: the same
    keys, prompt, dtypes and shapes, the array data at the same offsets. Whether openpi's
    decoder accepts a frame does not depend on the contents of an array's ``data`` bytes, only
    on their length (which the bin header, part of the layout, fixes): so a frame of the same
    size that is byte-equal to a checked one outside those spans decodes as surely as it did,
    and `matches` lets it through after comparing a few hundred bytes instead of decoding
    300 kB. Any other difference (a new prompt, another shape, a key more) is decoded afresh.
    Only the data of maps with the ``__ndarray__`` key is skipped: the ``data`` of a numpy
    scalar map is converted by value, so it stays in the layout.
    """

    __slots__ = ("size", "fixed")

    def __init__(self, size: int, fixed: tuple[tuple[int, int, bytes], ...]) -> None:
        self.size, self.fixed = size, fixed

    @classmethod
    def of(cls, frame: bytes) -> FrameLayout | None:
        """The layout of a frame that `split_observation` accepted (None if it cannot be read)."""
        try:
            spans = sorted(_array_data_spans(frame))
        except (RecursionError, ValueError, msgpack.OutOfData, msgpack.UnpackException):
            return None
        view, fixed, start = memoryview(frame), [], 0
        for a, b in [*spans, (len(frame), len(frame))]:
            fixed.append((start, a, bytes(view[start:a])))
            start = b
        return cls(len(frame), tuple(fixed))

    def matches(self, frame: bytes) -> bool:
        """True if `frame` equals the checked frame everywhere but in its array data."""
        if len(frame) != self.size:
            return False
        view = memoryview(frame)
        return all(view[a:b] == ref for a, b, ref in self.fixed)


def _array_data_spans(frame: bytes) -> list[tuple[int, int]]:
    """Byte ranges of the ``data`` of every ndarray map in a frame, nested ones included."""
    unpacker = msgpack.Unpacker(raw=False, strict_map_key=False, max_buffer_size=len(frame))
    unpacker.feed(frame)
    spans: list[tuple[int, int]] = []

    def value() -> tuple[int, int] | None:
        """Read one value; the range of its payload if it is a bin."""
        pos = unpacker.tell()
        head = frame[pos]
        if head in _MAP_HEADS:
            entries = [(unpacker.unpack(), value()) for _ in range(unpacker.read_map_header())]
            if any(key == b"__ndarray__" for key, _ in entries):
                spans.extend(span for key, span in entries if key == b"data" and span is not None)
        elif head in _ARRAY_HEADS:
            for _ in range(unpacker.read_array_header()):
                value()
        else:
            unpacker.skip()
            if head in _BIN_HEADER_BYTES:
                return pos + _BIN_HEADER_BYTES[head], unpacker.tell()
        return None

    value()
    return spans
