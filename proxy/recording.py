"""Session recording (``reguide-proxy serve --record DIR``) and replay (``reguide-proxy replay``).

Each session is one file, ``DIR/session-<id>-<UTC time>.rgrec``: a stream of msgpack maps
(plain msgpack; read it with `read`, or with ``msgpack.Unpacker(open(path, "rb"), raw=False)``).

- The first map is the header: ``format`` ("reguide-recording"), ``version`` (1), ``session``
  (the proxy's session id), ``peer``, ``started`` (ISO 8601, UTC), ``upstream`` (the URL the
  session was pinned to) and ``metadata`` (the upstream's metadata frame, bytes).
- Then one map per request: ``step`` (1, 2, ...), ``t`` (Unix time the reply was sent [s]),
  ``observation`` (the client's frame, bytes, side channel included), ``upstream`` (the
  upstream's result frame, bytes; nil when the proxy answered with a transport of its own),
  ``reply`` (the frame the client received, bytes), ``upstream_ms``, ``proxy_ms``,
  ``guidance_ms``, ``reguide`` (the proxy's decision: the map the reply carries), ``shadow``
  (with ``--shadow``: the shadow upstream's result frame, bytes; nil when the observation was
  not mirrored, the shadow being busy or down, or when its answer came after the next step)
  and ``shadow_ms`` (its round trip).

The frames are openpi's msgpack with its numpy encoding: `read` decodes them
(`proxy.wire.unpackb`, byte-compatible with ``openpi_client.msgpack_numpy``), so images and
chunks come back as numpy arrays. Disk use is bounded: when the folder grows over its cap, the
oldest finished recordings are deleted and each deletion is logged.
"""

from __future__ import annotations

import datetime
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from . import wire
from .logs import log_event

FORMAT, VERSION = "reguide-recording", 1
SUFFIX = ".rgrec"
FRAMES = ("observation", "upstream", "reply", "shadow")


class RecordingError(ValueError):
    """A file that is not a recording of this format, with its path in the message."""


class Recorder:
    """Writes one session's recording; `Recordings` owns the folder and its cap."""

    def __init__(self, folder: Recordings, session: int, peer: str) -> None:
        self.folder = folder
        stamp = datetime.datetime.now(datetime.timezone.utc)
        self.path = folder.path / f"session-{session:05d}-{stamp:%Y%m%dT%H%M%S}{SUFFIX}"
        self._file = open(self.path, "wb")
        self._packer = msgpack.Packer(use_bin_type=True)
        self._header = {"format": FORMAT, "version": VERSION, "session": session, "peer": peer,
                        "started": stamp.isoformat()}
        self.steps = 0
        self._held: dict | None = None  # a step waiting for the shadow's answer
        self._early: dict[int, tuple[bytes | None, float]] = {}  # shadow answers that beat the primary

    def start(self, upstream: str, metadata: bytes) -> None:
        self._write(self._header | {"upstream": upstream, "metadata": bytes(metadata)})

    def step(self, observation: bytes | memoryview, upstream: bytes | None, reply: bytes, info: dict[str, Any],
             shadowed: bool = False) -> None:
        """One request; `shadowed`: the shadow has its observation, so the record waits for its
        answer (until it comes, the next step is recorded, or the session ends)."""
        self._flush()
        self.steps += 1
        record = {"step": self.steps, "t": round(datetime.datetime.now().timestamp(), 6),
                  "observation": bytes(observation), "upstream": None if upstream is None else bytes(upstream),
                  "reply": bytes(reply), "upstream_ms": info.get("upstream_ms"), "proxy_ms": info.get("proxy_ms"),
                  "guidance_ms": info.get("guidance_ms"), "reguide": info, "shadow": None, "shadow_ms": None}
        if self.steps in self._early:
            record["shadow"], record["shadow_ms"] = self._early.pop(self.steps)
        elif shadowed:
            self._held = record
            return
        self._write(record)

    def shadow(self, step: int, frame: bytes | None, ms: float) -> None:
        """The shadow's answer for `step` (None: it failed or timed out); a late one is dropped."""
        if self._held is not None and self._held["step"] == step:
            self._held["shadow"], self._held["shadow_ms"] = frame, round(ms, 4)
            self._flush()
        elif step > self.steps:
            self._early[step] = (frame, round(ms, 4))

    def _flush(self) -> None:
        if self._held is not None:
            record, self._held = self._held, None
            self._write(record)

    def _write(self, record: dict) -> None:
        self._file.write(self._packer.pack(record))
        self.folder.grew(len(record.get("observation", b"")) + len(record.get("reply", b"")))

    def close(self) -> None:
        if not self._file.closed:
            self._flush()
            self._file.close()
            self.folder.finished(self.path)


@dataclass
class Recordings:
    """The ``--record`` folder: new recorders, and the cap on its size (oldest dropped first)."""

    path: Path
    max_bytes: int
    _open: set[Path] = field(default_factory=set)
    _since_check: int = 0

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        self.path.mkdir(parents=True, exist_ok=True)

    def session(self, session: int, peer: str) -> Recorder:
        recorder = Recorder(self, session, peer)
        self._open.add(recorder.path)
        return recorder

    def grew(self, n: int) -> None:
        self._since_check += n
        if self._since_check > self.max_bytes // 20:  # look at the folder now and then, not every step
            self._since_check = 0
            self.enforce()

    def finished(self, path: Path) -> None:
        self._open.discard(path)
        self.enforce()

    def enforce(self) -> None:
        """Delete the oldest finished recordings until the folder is within its cap."""
        files = sorted(self.path.glob(f"*{SUFFIX}"), key=lambda p: p.stat().st_mtime)
        total = sum(p.stat().st_size for p in files)
        for p in files:
            if total <= self.max_bytes:
                break
            if p in self._open:
                continue
            size = p.stat().st_size
            p.unlink()
            total -= size
            log_event("recording_dropped", file=p.name, bytes=size, cap=self.max_bytes)


@dataclass(frozen=True)
class Step:
    """One recorded request, decoded."""

    step: int
    t: float
    observation: dict
    upstream: dict | None
    reply: dict
    reguide: dict
    shadow: dict | None
    raw: dict  # the record as stored (frames as bytes)


def read(path: str | Path) -> tuple[dict, Iterator[Step]]:
    """The header of a recording and its steps, decoded lazily (arrays as numpy arrays)."""
    path = Path(path)
    f = open(path, "rb")
    unpacker = msgpack.Unpacker(f, raw=False, max_buffer_size=2**31 - 1)
    try:
        header = next(unpacker)
    except (StopIteration, ValueError, msgpack.UnpackException) as exc:
        f.close()
        raise RecordingError(f"{path}: not a recording ({exc or 'empty'})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        f.close()
        raise RecordingError(f"{path}: not a {FORMAT} file (header {str(header)[:80]})")
    if header.get("version") != VERSION:
        f.close()
        raise RecordingError(f"{path}: version {header.get('version')} (this proxy reads {VERSION})")

    def steps() -> Iterator[Step]:
        with f:
            try:
                for record in unpacker:
                    frames = {k: None if record.get(k) is None else wire.unpackb(record[k]) for k in FRAMES}
                    yield Step(record["step"], record["t"], frames["observation"], frames["upstream"],
                               frames["reply"], record.get("reguide") or {}, frames["shadow"], record)
            except (ValueError, KeyError, msgpack.UnpackException) as exc:
                raise RecordingError(f"{path}: broken after the last complete step ({exc})") from None

    return header, steps()


def recordings(path: str | Path) -> list[Path]:
    """The recording files a path names: itself, or those of a folder, oldest first."""
    path = Path(path)
    if path.is_dir():
        found = sorted(path.glob(f"*{SUFFIX}"), key=lambda p: (p.stat().st_mtime, p.name))
        if not found:
            raise RecordingError(f"{path}: no {SUFFIX} recordings in this folder")
        return found
    if not path.exists():
        raise RecordingError(f"{path}: no such file or folder")
    return [path]


@dataclass
class ReplayReport:
    """What a replay found: per recording, the steps sent and those whose actions differ."""

    sessions: list[dict] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return all(not s["differing"] for s in self.sessions)


def replay(path: str | Path, upstream: str, atol: float = 1e-6, api_key: str | None = None) -> ReplayReport:
    """Send each recorded observation that went upstream (side channel stripped, as the proxy
    forwarded it) to `upstream`, in order, one connection per recording, and compare the
    actions it answers with the recorded upstream's."""
    from websockets.sync.client import connect

    report = ReplayReport()
    headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
    for file in recordings(path):
        header, steps = read(file)
        differing, sent = [], 0
        with connect(upstream, compression=None, max_size=None, additional_headers=headers, open_timeout=10) as ws:
            ws.recv(timeout=60)  # the metadata frame
            for s in steps:
                if s.upstream is None:
                    continue  # the proxy answered this one itself: nothing went upstream
                ws.send(wire.split_observation(s.raw["observation"]).forward)
                answer = ws.recv(timeout=600)
                sent += 1
                if isinstance(answer, str):
                    differing.append({"step": s.step, "why": "error: " + answer.strip().splitlines()[-1][:200]})
                    break
                why = _differs(s.upstream.get("actions"), wire.unpackb(answer).get("actions"), atol)
                if why:
                    differing.append({"step": s.step, "why": why})
        report.sessions.append({"file": file.name, "session": header.get("session"), "sent": sent,
                                "differing": differing})
    return report


def _differs(want: Any, got: Any, atol: float) -> str | None:
    if not isinstance(want, np.ndarray) or not isinstance(got, np.ndarray):
        return f"actions {type(want).__name__} recorded, {type(got).__name__} now"
    if want.shape != got.shape:
        return f"shape {want.shape} recorded, {got.shape} now"
    diff = float(np.max(np.abs(want.astype(np.float64) - got.astype(np.float64)))) if want.size else 0.0
    return None if diff <= atol else f"max |difference| {diff:.3g}"


def file_size_cap(text: str) -> int:
    """A size such as ``2G``, ``500M`` or ``123456`` [bytes]."""
    units = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}
    text = text.strip().upper().removesuffix("B")
    try:
        value = float(text[:-1]) * units[text[-1]] if text and text[-1] in units else float(text)
    except ValueError:
        raise ValueError(f"size {text!r}: give bytes or a number with K, M, G or T") from None
    if value < 2**20:
        raise ValueError(f"size {text!r}: at least 1M")
    return int(value)

