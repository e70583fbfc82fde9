"""A scripted joint-space policy to check the whole chain (client, proxy, server, arm) before a
VLA is put behind it: it reaches a fixed joint configuration at a bounded joint speed and
closes the gripper there. It reads only the state of the observation (six joints first), the
way a policy does, and answers with chunks of absolute joint targets ``[q1..q6, gripper]``
(the `joint` profile's layout; gripper 0 open, 1 closed)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from . import xarm6
from .errors import RobotInputError

REACH = (0.3, 0.05, -1.05, 0.0, 1.0, 0.3)
"""[rad] Where the check goes: in front of the base, the tool pointing down and low."""


class ReachPolicy:
    def __init__(self, goal=REACH, chunk: int = 10, speed: float = 0.8, tick: float = 0.1,
                 state_key: str = "observation/state") -> None:
        self.goal, self.chunk, self.step = np.asarray(goal, dtype=float), chunk, speed * tick
        self.state_key = state_key

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        start = time.monotonic()
        try:
            q = np.asarray(obs[self.state_key], dtype=float).reshape(-1)[: xarm6.JOINTS]
        except KeyError:
            raise RobotInputError(f"observation lacks {self.state_key!r}") from None
        rows = []
        for _ in range(self.chunk):
            delta = self.goal - q
            q = q + delta * min(1.0, self.step / max(float(np.max(np.abs(delta))), 1e-9))
            rows.append(np.r_[q, 1.0 if np.max(np.abs(self.goal - q)) < 1e-3 else 0.0])
        return {"actions": np.asarray(rows), "policy_timing": {"infer_ms": (time.monotonic() - start) * 1e3}}

    def reset(self) -> None:
        pass
