"""The safety layer below the wrapper: every joint target sent to the arm passes through
`SafetyLayer.check`, whatever the policy, the proxy or the operator asked for.

The limits (the paper's appendix "Real-World Setup"):
- a joint's step is at most `max_step` (0.30 rad) a tick, and its speed at most `max_speed`
  (2.0 rad/s), so at 10 Hz a step is at most min(0.30, 2.0 x 0.1) = 0.20 rad;
- every joint stays `margin` (2 degrees) inside the controller's limits for the arm's model
  number (`xarm6.joint_limits`, the SDK's own table);
- the tool centre point and the flange stay above `floor` over the table (an arm already under
  it may only rise).

A target outside the joint range is clipped into it; a step over the bound is shortened along
its own direction (the arm goes the same way, slower); a target whose tool would go under the
floor is refused and the arm holds where it is. Each is counted and logged. A target that is
not a finite vector of the arm's joints (NaN, the wrong length) raises `SafetyStop`: the client
brings the arm to a stop, since the stream it came from can no longer be trusted.

`backstops` are the controller's own limits, configured at start through the SDK, beneath ours:
reduced-mode joint ranges and joint speed, the TCP fence box, the TCP offset and the payload.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from . import xarm6
from .errors import RobotError, RobotInputError

log = logging.getLogger("reguide.robot.safety")

MAX_STEP = 0.30
"""[rad] The largest change of a joint target in one tick."""
MAX_SPEED = 2.0
"""[rad/s] The largest joint speed."""
MARGIN = math.radians(2.0)
"""[rad] How far inside the controller's joint limits the targets stay."""
FLOOR = 0.01
"""[m] The lowest the tool centre point may go, over the table's surface."""
FENCE = (0.80, -0.20, 0.60, -0.60, 0.70, -0.01)
"""[m] The controller's TCP fence: x_max, x_min, y_max, y_min, z_max, z_min in the base frame."""


class SafetyStop(RobotError, RuntimeError):
    """A command the arm must not follow at all: the client stops the arm."""


@dataclass(frozen=True)
class Verdict:
    q: np.ndarray              # the joint target to send [rad]
    clipped: tuple[str, ...]   # which limits shortened or moved it
    refused: str | None        # why the arm holds instead (None: it goes to `q`)


@dataclass
class SafetyLayer:
    """The checks for one arm at one control rate."""

    limits: tuple[tuple[float, float], ...] = field(default_factory=xarm6.joint_limits)
    tick: float = 0.1                  # [s]
    max_step: float = MAX_STEP
    max_speed: float = MAX_SPEED
    margin: float = MARGIN
    floor: float = FLOOR
    table_z: float = 0.0               # [m] the table's surface in the base frame
    counts: Counter = field(default_factory=Counter)

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.limits, dtype=float).T
        self.lo, self.hi = lo + self.margin, hi - self.margin
        if np.any(self.lo >= self.hi):
            raise RobotInputError("a joint range is narrower than twice the safety margin")

    @property
    def step_bound(self) -> float:
        """[rad] The largest step a tick allows: the step limit or the speed limit, the tighter."""
        return min(self.max_step, self.max_speed * self.tick)

    @staticmethod
    def lowest(q: np.ndarray) -> float:
        """[m] The height of the lower of the flange and the tool centre point."""
        flange = xarm6.fk_urdf(q)
        return float(min(flange[2, 3], xarm6.tcp(flange)[2, 3]))

    def check(self, q_now, q_target) -> Verdict:
        """The target to send for `q_target` from the measured `q_now` (both [rad])."""
        q_now = _vector(q_now, "measured joint positions")
        target = _vector(q_target, "joint target")
        clipped = []
        inside = np.clip(target, self.lo, self.hi)
        if not np.array_equal(inside, target):
            clipped.append("joint range")
        # From a start outside the margins (an arm parked at a limit) the first ticks come back in.
        start = np.clip(q_now, self.lo, self.hi)
        step = inside - start
        biggest = float(np.max(np.abs(step)))
        if biggest > self.step_bound:
            step *= self.step_bound / biggest
            clipped.append("joint step" if self.max_step <= self.max_speed * self.tick else "joint speed")
        q = np.clip(start + step, self.lo, self.hi)
        for what in clipped:
            self._count(what, f"{what}: target {np.round(target, 4).tolist()} -> {np.round(q, 4).tolist()}")
        low = self.lowest(q)
        if low < self.table_z + self.floor and low < self.lowest(start):
            self._count("floor", f"floor: target {np.round(q, 4).tolist()} puts the tool under {self.floor} m; holding")
            return Verdict(start, tuple(clipped), "floor")
        return Verdict(q, tuple(clipped), None)

    def _count(self, what: str, message: str) -> None:
        self.counts[what] += 1
        log.warning("safety: %s", message)

    def backstops(self, tcp_offset: float = xarm6.TCP_OFFSET, payload: float = xarm6.GRIPPER_MASS,
                  fence: tuple[float, ...] = FENCE) -> dict:
        """The controller's own limits, as the SDK's calls take them (radians, millimetres)."""
        ranges = [v for lo, hi in zip(self.lo, self.hi) for v in (float(lo), float(hi))]
        return {
            "set_reduced_joint_range": {"joint_range": ranges, "is_radian": True},
            "set_reduced_max_joint_speed": {"speed": self.max_speed, "is_radian": True},
            "set_reduced_tcp_boundary": {"boundary": [round(v * 1000.0, 1) for v in fence]},
            "set_fence_mode": {"on": True},
            "set_reduced_mode": {"on": True},
            "set_tcp_offset": {"offset": [0, 0, tcp_offset * 1000.0, 0, 0, 0], "is_radian": True},
            "set_tcp_load": {"weight": payload, "center_of_gravity": [0, 0, 48.0]},
        }


def _vector(q, what: str) -> np.ndarray:
    try:
        v = np.asarray(q, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise SafetyStop(f"{what} is not a numeric vector: {q!r}") from None
    if v.shape != (xarm6.JOINTS,):
        raise SafetyStop(f"{what} has {v.size} values; the xArm6 takes {xarm6.JOINTS}")
    if not np.all(np.isfinite(v)):
        raise SafetyStop(f"{what} is not finite: {v.tolist()}")
    return v
