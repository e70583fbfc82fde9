"""Approach-stage geometry: posture compatibility (S6) and the lateral descent corridor after a
hand-back (G9). The failure-to-bind rule (S7) is `stats.constants.Progress`, shared with mining."""

from __future__ import annotations

import math

import numpy as np

from . import target as tgt
from .profiles import DeltaEef


def posture_mismatch(target: tgt.Target, rot_now: np.ndarray, rot_hat: np.ndarray, s_r: float) -> bool:
    """S6: the predicted posture error exceeds tau_R and is not better than the current error
    by more than one rotation step."""
    e_hat = tgt.posture_error(target, rot_hat)
    return e_hat > target.posture and e_hat >= tgt.posture_error(target, rot_now) - s_r


def corridor(
    chunk: np.ndarray, ee: np.ndarray, target: tgt.Target, kappa_p: float, profile: DeltaEef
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
