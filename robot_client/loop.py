"""The control loop: 10 Hz joint targets to the arm, action chunks from an openpi server (the
ReGuide proxy in front of the policy), the next chunk fetched before the current one runs out.

Two threads share the work:
- the **tick** (the caller's thread) reads the joints, takes this tick's row of the newest
  chunk, passes it through the safety layer and sends it (`Arm.command`); it does nothing that
  can block for long, so that its period holds;
- the **query** thread captures both cameras, builds the observation, sends it and waits for
  the chunk.

Chunks are aligned by timestep: an observation captured at tick k yields a chunk whose row i is
meant for tick k + i, so the rows already past when it arrives are dropped. A query starts when
the current chunk has `replan_steps - lead` rows executed, `lead` being the measured round trip
in ticks (rounded up), so that the next chunk is there when it is due.

A reply later than the chunk's last row leaves the arm holding its last target (mode 6 keeps it
there) and the tick counted as starved; what stops the arm (a clean stop: `Arm.stop`, then the
reason raised as `LoopStopped`) is a lost connection to the server or no reply within
`server_timeout`, a malformed chunk or a NaN in it (`safety.SafetyStop`), a camera that stops
delivering (`camera.CameraStalled`), a controller error, and Ctrl-C.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from proxy.side_channel import SideChannel

from . import xarm6
from .arm import Arm, ArmError
from .camera import Camera, CameraStalled, policy_image
from .errors import RobotError, RobotInputError
from .safety import SafetyStop

log = logging.getLogger("reguide.robot.loop")

TICK = 0.1
"""[s] The control period (10 Hz)."""
DEFAULT_KEYS = {"image": "observation/image", "wrist_image": "observation/wrist_image",
                "state": "observation/state"}
"""Observation keys when the server's metadata names none (``observation_keys`` there wins)."""


class LoopStopped(RobotError, RuntimeError):
    """The loop stopped the arm; the text says why."""


def tool_pose(q) -> tuple[np.ndarray, np.ndarray]:
    """The tool centre point [m] and ReGuide's tool orientation (w, x, y, z) for joints `q`."""
    from scipy.spatial.transform import Rotation

    t = xarm6.tool_frame(q)
    x, y, z, w = Rotation.from_matrix(t[:3, :3]).as_quat()
    return t[:3, 3], np.array([w, x, y, z])


@dataclass
class TickLog:
    """Per-tick timing and what was sent, for the run's log."""

    start: list[float] = field(default_factory=list)      # [s] monotonic start of each tick
    busy_ms: list[float] = field(default_factory=list)    # time the tick itself took
    query_ms: list[float] = field(default_factory=list)   # round trip of each query
    dropped: list[int] = field(default_factory=list)      # rows of each chunk already past on arrival
    first_action_s: float | None = None                   # first observation to first executed action
    starved: int = 0                                      # ticks with no row left (a late reply): the arm held

    def jitter_ms(self) -> np.ndarray:
        """|actual - scheduled| start of every tick after the first [ms]."""
        s = np.asarray(self.start)
        if len(s) < 2:
            return np.zeros(0)
        return np.abs(s - (s[0] + TICK * np.arange(len(s)))) * 1e3

    def summary(self) -> dict:
        j, q = self.jitter_ms(), np.asarray(self.query_ms)

        def pct(a, p):
            return float(np.percentile(a, p)) if len(a) else None

        return {"ticks": len(self.start), "jitter_p50_ms": pct(j, 50), "jitter_p99_ms": pct(j, 99),
                "tick_busy_p99_ms": pct(np.asarray(self.busy_ms), 99), "query_p50_ms": pct(q, 50),
                "query_p99_ms": pct(q, 99), "rows_dropped": int(sum(self.dropped)), "ticks_starved": self.starved,
                "first_action_s": self.first_action_s}


class Observer:
    """Builds the observation of one instant: both images (the centred square, resized as the
    server's metadata asks), the state (six joints and the gripper's opening as a fraction),
    the prompt and the ``reguide/*`` side channel (kinematics, and what `grounding` adds)."""

    def __init__(self, arm: Arm, cameras: dict[str, Camera], prompt: str, episode: str,
                 metadata: dict | None = None, grounding: Callable[[dict, int, np.ndarray], dict] | None = None,
                 camera_timeout: float = 0.25) -> None:
        metadata = metadata or {}
        self.camera_timeout = camera_timeout   # [s] 7 frames at 30 fps: a camera later than this has stalled
        self.arm, self.cameras, self.prompt, self.episode = arm, cameras, prompt, episode
        self.keys = {**DEFAULT_KEYS, **(metadata.get("observation_keys") or {})}
        self.size = metadata.get("image_size", 224)
        self.grounding = grounding

    def release(self) -> None:
        """Let the cameras free what belongs to the thread that read them."""
        for cam in self.cameras.values():
            if hasattr(cam, "release"):
                cam.release()

    def __call__(self, step: int) -> dict[str, Any]:
        frames = {name: cam.read(self.camera_timeout) for name, cam in self.cameras.items()}
        q = self.arm.joints()
        opening = self.arm.gripper_opening()
        pos, quat = tool_pose(q)
        obs = {
            self.keys["image"]: policy_image(frames["base"].rgb, self.size),
            self.keys["wrist_image"]: policy_image(frames["wrist"].rgb, self.size),
            self.keys["state"]: np.r_[q, opening / xarm6.GRIPPER_STROKE].astype(np.float32),
            "prompt": self.prompt,
        } | SideChannel.of(pos, quat, opening, (), (), self.episode, step, q).to_wire()
        if self.grounding is not None:
            obs |= self.grounding(frames, step, q)   # the frames and the joints read with them
        return obs


class _Query:
    """One query in flight on the loop's query thread (one thread for all queries: a camera's
    rendering context belongs to the thread that made it)."""

    def __init__(self, pool: ThreadPoolExecutor, client, observe: Observer, tick: int) -> None:
        self.tick, self.result, self.error, self.stage = tick, None, None, "observation"
        self.sent_at = time.monotonic()
        self.rtt = None
        self._future = pool.submit(self._run, client, observe)

    def _run(self, client, observe) -> None:
        try:
            obs = observe(self.tick)
            self.stage = "server"
            self.result = client.infer(obs)
        except BaseException as exc:   # re-raised on the tick thread
            self.error = exc
        self.rtt = time.monotonic() - self.sent_at

    @property
    def done(self) -> bool:
        return self._future.done()

    def join(self, timeout: float) -> None:
        try:
            self._future.result(timeout)
        except FutureTimeout:
            pass


class ControlLoop:
    """One episode: `run(max_ticks)` drives the arm until the budget, `done()` or a stop."""

    def __init__(self, arm: Arm, client, observe: Observer, replan_steps: int = 5, tick: float = TICK,
                 server_timeout: float = 10.0, done: Callable[[], bool] | None = None, lockstep=None) -> None:
        """`lockstep`: a twin without its real-time thread (`TwinArm(realtime=False)`) that the
        loop itself advances a tick at a time, each query answered before time goes on: the
        benchmark's mode, as fast as the machine allows and the same on any machine (its
        timing figures say nothing of real time)."""
        if replan_steps < 1:
            raise RobotInputError("--replan-steps must be at least 1")
        self.lockstep = lockstep
        self.arm, self.client, self.observe = arm, client, observe
        self.replan, self.tick_s, self.timeout = replan_steps, tick, server_timeout
        self.done = done or (lambda: False)
        self.log = TickLog()
        self.replies: list[dict] = []

    def _chunk(self, query: _Query) -> tuple[np.ndarray, int]:
        if query.error is not None:
            exc = query.error
            if isinstance(exc, (CameraStalled, SafetyStop, ArmError, KeyboardInterrupt)) or query.stage != "server":
                raise exc
            raise LoopStopped(f"the server connection failed: {type(exc).__name__}: {exc}") from exc
        try:
            actions = np.asarray(query.result["actions"], dtype=float)
        except (KeyError, TypeError, ValueError) as exc:
            raise SafetyStop(f"a reply without a numeric action chunk ({exc})") from None
        if actions.ndim != 2 or actions.shape[1] != xarm6.JOINTS + 1:
            raise SafetyStop(f"an action chunk of shape {actions.shape}; the joint profile sends (H, 7)")
        if not np.all(np.isfinite(actions)):
            raise SafetyStop("a NaN or infinite value in the action chunk")
        info = query.result.get("reguide") or {}
        self.replies.append(info)
        hook = getattr(self.observe.grounding, "reply", None)
        if hook is not None:   # perception applies it at the next observation, on that one's frames
            hook(info)
        self.log.query_ms.append(query.rtt * 1e3)
        return actions, query.tick

    def run(self, max_ticks: int) -> TickLog:
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="reguide-query")
        try:
            self._run(max_ticks)
        except KeyboardInterrupt:
            self.arm.stop()
            raise LoopStopped("interrupted by the operator (Ctrl-C); the arm is stopped") from None
        except (CameraStalled, SafetyStop, ArmError, LoopStopped) as exc:
            self.arm.stop()
            raise LoopStopped(f"{exc}; the arm is stopped") from exc
        except BaseException:   # anything else (a scene that does not register, a bug): stop, then say it
            self.arm.stop()
            raise
        finally:
            # the cameras' rendering contexts are the query thread's: released there
            release = self._pool.submit(self.observe.release)
            try:
                release.result(timeout=2.0)
            except Exception as exc:   # the query thread is stuck (a hung camera): leave it
                log.warning("cameras not released: %s", exc)
            self._pool.shutdown(wait=False, cancel_futures=True)
        return self.log

    def _run(self, max_ticks: int) -> None:
        query = _Query(self._pool, self.client, self.observe, 0)
        query.join(self.timeout)
        if not query.done:
            raise LoopStopped(f"no reply from the server in {self.timeout:.0f} s")
        chunk, origin = self._chunk(query)
        first_observed = query.sent_at
        query, next_at = None, time.monotonic()
        for tick in range(max_ticks):
            delay = next_at - time.monotonic()
            if delay > 0 and self.lockstep is None:
                time.sleep(delay)
            start = time.monotonic()
            self.log.start.append(start)
            if query is not None and query.done:
                chunk, origin = self._chunk(query)
                # the elapsed ticks since the query's observation are past: dropped, not replayed
                self.log.dropped.append(max(0, min(tick - origin, len(chunk))))
                query = None
            row = tick - origin
            if row >= len(chunk):   # starved: the arm holds its last target while the reply is late
                if query is None:
                    query = _Query(self._pool, self.client, self.observe, tick)
                elif time.monotonic() - query.sent_at > self.timeout:
                    raise LoopStopped(f"no reply from the server in {self.timeout:.0f} s (the query at its "
                                      f"{query.stage})")
                self.log.starved += 1
                self.log.busy_ms.append((time.monotonic() - start) * 1e3)
                next_at += self.tick_s
                if self.lockstep is not None:
                    query.join(self.timeout)
                continue
            self.arm.command(chunk[row, :xarm6.JOINTS], chunk[row, xarm6.JOINTS])
            if self.log.first_action_s is None:
                self.log.first_action_s = time.monotonic() - first_observed
            if self.lockstep is not None:   # the tick's motion, then the next tick's observation
                self.lockstep.advance(self.tick_s)
                lead = 0
            else:
                lead = math.ceil(np.median(self.log.query_ms) / 1e3 / self.tick_s) if self.log.query_ms else 1
            if query is None and row + 1 >= max(1, self.replan - lead):
                query = _Query(self._pool, self.client, self.observe, tick + 1)
                if self.lockstep is not None:
                    query.join(self.timeout)
            self.log.busy_ms.append((time.monotonic() - start) * 1e3)
            if self.done():
                break
            next_at += self.tick_s
        if query is not None:
            query.join(self.timeout)
