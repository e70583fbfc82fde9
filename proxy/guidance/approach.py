"""Approach-stage monitors: failure to bind (S7), posture compatibility (S6), and the lateral
descent corridor after a hand-back (G9)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import target as tgt
from .profiles import ActionProfile


@dataclass
class Progress:
    """S7: steps since the last demonstrated step of progress on any of three channels: the
    position residual to the grasp configuration (in units of s), the posture residual (in
    units of s_R), the gripper closing. Counts control steps (from ``reguide/step``)."""

    best_pos: float = math.inf
    best_rot: float = math.inf
    best_grip: float = math.inf
    since_step: int | None = None
    last_step: int | None = None

    def update(self, step: int, pos_res: float, rot_res: float, grip: float, s: float, s_r: float) -> int:
        progress = (pos_res < self.best_pos - s or rot_res < self.best_rot - s_r or grip < self.best_grip - 0.002)
        self.best_pos, self.best_rot = min(self.best_pos, pos_res), min(self.best_rot, rot_res)
        self.best_grip = min(self.best_grip, grip)
        if progress or self.since_step is None:
            self.since_step = step
        self.last_step = step
        return step - self.since_step


def posture_mismatch(target: tgt.Target, rot_now: np.ndarray, rot_hat: np.ndarray, s_r: float) -> bool:
    """S6: the predicted posture error exceeds tau_R and is not better than the current error
    by more than one rotation step."""
    e_hat = tgt.posture_error(target, rot_hat)
    return e_hat > target.posture and e_hat >= tgt.posture_error(target, rot_now) - s_r


def corridor(
    chunk: np.ndarray, ee: np.ndarray, target: tgt.Target, kappa_p: float, profile: ActionProfile
) -> np.ndarray:
    """G9: the policy's rows with their translation trimmed so that the predicted TCP stays
    within r_e of the target's approach axis (the line through p* along its tool axis)."""
    out = chunk.copy()
    gain = kappa_p * profile.pos_scale
    axis = target.rot[:, 2]
    pos = ee.astype(float).copy()
    for k in range(len(out)):
        nxt = pos + gain * out[k, profile.pos]
        d = nxt - target.pos
        lateral = d - (d @ axis) * axis
        n = math.sqrt(float(lateral @ lateral))
        if n > target.lateral:
            nxt = nxt - lateral * (1 - target.lateral / n)
            out[k, profile.pos] = np.clip((nxt - pos) / gain, -profile.limit, profile.limit)
            nxt = pos + gain * out[k, profile.pos]
        pos = nxt
    return out
