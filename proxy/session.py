"""One client connection's state: its id, counters, guidance engine and trace.

The server feeds it frames and times; it never touches a socket. Without a statistics file
every session is a transparent relay (mode ``passthrough``): the upstream's result goes back
byte for byte with the ``reguide`` entry appended. With one, each observation goes through the
guidance engine first (which may answer with a transport chunk of its own, without asking the
policy), and each policy chunk after it. Should the engine itself fail (a bug, never the
client's input), the session logs its traceback (``guidance_error``), answers that request
with the policy's own chunk and relays the rest of the session unguided, each reply saying so:
a client is never left waiting, and the upstream connection, shared with other sessions, is
untouched.
"""

from __future__ import annotations

import json
import logging
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import wire
from .derive.steps import Blocked, Ready, Waiting
from .errors import WireError
from .guidance import Decision, GuidanceEngine
from .logs import log_event
from .recording import Recorder
from .side_channel import PREFIX

if TYPE_CHECKING:
    from .derive.stage import Derivation

INFO_KEY = "reguide"
"""The result entry in which the proxy says what it did (a map of scalars and strings)."""
INFO_KEY_PACKED = wire.packb(INFO_KEY)

SIDE_CHANNEL_PREFIX = PREFIX
"""Observation keys with this prefix are for the proxy and never reach the policy server."""


@dataclass(frozen=True)
class Timing:
    """Times of one request [ms]: upstream round trip and the proxy's own work before it."""

    upstream_ms: float
    proxy_ms: float


class Session:
    """State of one client connection."""

    def __init__(self, session_id: int, peer: str, engine: GuidanceEngine | None = None,
                 trace_dir: str | None = None, recorder: Recorder | None = None,
                 derivation: Derivation | None = None) -> None:
        self.id = session_id
        self.peer = peer
        self.requests = 0
        self.side_keys_seen: set[str] = set()
        self.engine = engine
        self.unguided = "guidance not configured"   # why a reply is relayed without guidance
        self.pending: Decision | None = None  # the engine's verdict on the observation in flight
        self.guidance_ms = 0.0
        self._layout: wire.FrameLayout | None = None  # of the last frame decoded, when relaying
        self._last_sent: float | None = None  # when this session was last sent a frame (perf_counter)
        self._prev_total_ms: float | None = None  # openpi's prev_total_ms, of this session alone
        self.recorder = recorder
        self._frame: bytes | None = None  # the frame in flight, kept for the recording
        self.shadow_pending: int | None = None  # the step whose observation the shadow has
        self.derivation = derivation  # derives the side channel of a client that sends none (--client)
        self._derived: dict[str, Any] = {}  # what the derivation says of this request, for its reply
        self._trace = None
        if trace_dir is not None:
            path = Path(trace_dir)
            path.mkdir(parents=True, exist_ok=True)
            self._trace = open(path / f"session-{session_id:05d}.jsonl", "w", buffering=1)

    def prepare(self, frame: bytes) -> wire.SplitFrame:
        """Check a client frame and split the side channel off it. Raises `WireError`.

        Relaying, a frame laid out as the last one decoded (same keys, prompt, shapes: a new
        step of the same robot) is let through on that comparison (`wire.FrameLayout`).
        """
        if self._layout is not None and self._layout.matches(frame):
            split = wire.SplitFrame(forward=frame, side={}, observation=None)
        else:
            split = wire.split_observation(frame, SIDE_CHANNEL_PREFIX)
            if self.engine is None and not split.side:
                self._layout = wire.FrameLayout.of(frame)
        self.requests += 1
        self.side_keys_seen.update(split.side)
        if self.recorder is not None:
            self._frame = bytes(frame)  # it may be a view into the socket's read buffer
        return split

    def observe(self, split: wire.SplitFrame) -> Decision | Waiting | None:
        """The engine's decision on an observation (None without guidance). With a derivation
        and no ``reguide/*`` key in the frame, the side channel is derived first; while the
        scene is being registered the answer is a `derive.stage.Waiting`, whose result goes
        to `observe_derived`."""
        if self.engine is None:
            return None
        self._derived = {}
        if self.derivation is not None and not split.side:
            step = self.derivation.observe(split.observation)
            if isinstance(step, Waiting):
                return step
            return self.observe_derived(split, step)
        return self._observe(split, split.side)

    def observe_derived(self, split: wire.SplitFrame, step: Ready | Blocked) -> Decision | None:
        """The engine's decision on a derived side channel, or a pass-through that says why
        there is none."""
        if self.engine is None:
            return None
        d = self.derivation
        self._derived = {"derived_episode": d.episode}
        if d.requests == 1 and d.episodes.count:
            self._derived["boundary"] = d.episodes.last_why
        if isinstance(step, Blocked):
            self.pending = None
            self._derived["cause"] = step.cause
            return None
        self._derived["derived"] = d.describe()
        return self._observe(split, step.side)

    def _observe(self, split: wire.SplitFrame, side) -> Decision | None:
        start = time.perf_counter()
        try:
            self.pending = self.engine.observe(side)
            if self.engine.wants_first_frame:  # S1: once an episode, the first settled frame
                image = split.observation.get(self.engine.config.image_key)
                if isinstance(image, np.ndarray):
                    self.engine.set_first_frame(image)
        except Exception as exc:  # noqa: BLE001 - an engine bug must not take the connection down
            self._engine_failed(exc, "observe")
        self.guidance_ms = (time.perf_counter() - start) * 1e3
        return self.pending

    def _engine_failed(self, exc: Exception, where: str) -> None:
        """Guidance stops for the rest of this session after an error of the engine's own."""
        log_event("guidance_error", logging.ERROR, session=self.id, request=self.requests, where=where,
                  error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())
        self.engine, self.pending = None, None
        self.unguided = (f"guidance stopped for this session: the engine failed in {where} at request "
                         f"{self.requests} ({type(exc).__name__}; its traceback is in the proxy's log)")

    def info(self, split: wire.SplitFrame, timing: Timing, decision: Decision | None = None) -> dict[str, Any]:
        """The ``reguide`` map added to a result: scalars and strings only (openpi's
        ActionChunkBroker slices every array leaf of a result)."""
        base = {"mode": "passthrough", "cause": self.unguided, "stage": "none", "transports_left": 0}
        base |= self._derived
        if decision is not None:
            base |= {k: v for k, v in decision.info.items() if isinstance(v, (str, int, float, bool))}
        return base | {
            "upstream_ms": round(timing.upstream_ms, 4),
            "guidance_ms": round(self.guidance_ms, 4),
            "proxy_ms": round(timing.proxy_ms, 4),
            "session": self.id,
            "request": self.requests,
            "side_keys": len(split.side),
        }

    def sent(self, t: float) -> None:
        """The proxy has just sent this session a frame (the metadata, a reply) at `t`.

        openpi's server reports, from the second reply on, ``server_timing.prev_total_ms``: the
        previous loop of its connection, from when it began waiting for the previous request
        to when it had sent that reply. Upstream connections are shared between sessions, so
        the upstream's figure can be another session's; the proxy measures the same span for
        this session alone, from what it sent this session."""
        if self._last_sent is not None:
            self._prev_total_ms = (t - self._last_sent) * 1e3
        self._last_sent = t

    def _own_timing(self, timing: Any) -> Any:
        """Session isolation: an upstream's ``server_timing`` with ``prev_total_ms`` this
        session's own, and absent from its first reply, as on a direct connection."""
        if isinstance(timing, dict):
            timing.pop("prev_total_ms", None)
            if self._prev_total_ms is not None and self.requests > 1:
                timing["prev_total_ms"] = self._prev_total_ms
        return timing

    def finish(self, reply: bytes, split: wire.SplitFrame, timing: Timing) -> bytes:
        """The frame to send the client for the upstream's `reply`.

        Relayed: the upstream's result with the ``reguide`` entry appended, undecoded; its
        ``server_timing`` made this session's own in place (`wire.patch_entry`: the same bytes
        as decoding and packing it again). Guided: the result decoded, its ``actions`` replaced
        by the engine's chunk, packed again. Raises `WireError` if the reply is not an openpi
        result map.
        """
        if self.engine is None or self.pending is None:
            if INFO_KEY_PACKED in reply:   # the packed key may sit inside a value: look properly
                result = wire.unpackb(reply)
                if not isinstance(result, dict):
                    raise WireError("upstream result is not a map")
                if INFO_KEY in result:
                    raise WireError(f"upstream result already has a {INFO_KEY!r} entry")
            own = wire.patch_entry(reply, "server_timing", self._own_timing) if b"server_timing" in reply else reply
            info = self.info(split, timing)
            if self._derived:   # a derived side channel that could not be had: the trace says why
                self._write_trace(info)
            return self._recorded(reply, wire.append_entry(own, INFO_KEY, info), info)
        result = wire.unpackb(reply)
        if not isinstance(result, dict) or not isinstance(result.get("actions"), np.ndarray):
            raise WireError("upstream result has no 'actions' array")
        self._own_timing(result.get("server_timing"))
        start = time.perf_counter()
        try:
            decision = self.engine.on_chunk(result["actions"])
        except Exception as exc:  # noqa: BLE001 - the request is answered with the policy's own chunk
            self._engine_failed(exc, "on_chunk")
            result[INFO_KEY] = self.info(split, timing)
            return self._recorded(reply, wire.packb(result), result[INFO_KEY])
        self.guidance_ms += (time.perf_counter() - start) * 1e3
        result["actions"] = decision.chunk
        seen = self.pending.info
        if seen.get("event"):  # what happened when the observation came (a landing, a dissolution)
            decision.info["event"] = "; ".join(filter(None, (seen["event"], decision.info.get("event"))))
        if seen.get("cause") not in (None, "policy", decision.info.get("cause")):
            decision.info["observation"] = seen["cause"]
        result[INFO_KEY] = self.info(split, timing, decision)
        self._write_trace(result[INFO_KEY])
        return self._recorded(reply, wire.packb(result), result[INFO_KEY])

    def own_reply(self, split: wire.SplitFrame, decision: Decision, t_in: float) -> bytes:
        """A result of the proxy's own (a transport chunk), in the shape of openpi's."""
        info = self.info(split, Timing(0.0, (time.perf_counter() - t_in) * 1e3), decision)
        self._write_trace(info)
        result = {"actions": decision.chunk, "server_timing": {"infer_ms": round(self.guidance_ms, 4)}}
        self._own_timing(result)
        return self._recorded(None, wire.packb(result | {INFO_KEY: info}), info)

    def _recorded(self, upstream: bytes | None, out: bytes, info: dict) -> bytes:
        """Write the step to the session's recording (with --record), and pass `out` on."""
        if self.recorder is not None and self._frame is not None:
            self.recorder.step(self._frame, upstream, out, info, shadowed=self.shadow_pending == self.requests)
            self._frame = None
        return out

    def shadow_done(self, step: int, result, ms: float) -> None:
        """The shadow's answer to step `step` (bytes, or a failure: recorded as none)."""
        if self.shadow_pending == step:
            self.shadow_pending = None
        if self.recorder is not None:
            self.recorder.shadow(step, result if isinstance(result, bytes) else None, ms)

    def _write_trace(self, info: dict) -> None:
        if self._trace is not None:
            self._trace.write(json.dumps({"t": round(time.time(), 3), **info}) + "\n")

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close()
        if self._trace is not None:
            self._trace.close()
            self._trace = None
