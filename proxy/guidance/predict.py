"""S2 endpoint prediction (Eq. 2): where the unexecuted chunk remainder leads.

    q_hat = q_t + sum_a kappa_p sigma_p u(a),   R_hat = exp([sum_a kappa_R sigma_R w(a)]_x) R_t
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from . import rot as R

if TYPE_CHECKING:
    from .profiles import DeltaEef


def endpoint(q: np.ndarray, rot: np.ndarray, remainder: np.ndarray, profile: DeltaEef,
             kappa_p: float, kappa_r: float) -> tuple[np.ndarray, np.ndarray]:
    """Predicted moving point [m] and end-effector orientation (3x3) after `remainder` (rows, D)."""
    a = np.clip(np.asarray(remainder, dtype=float), -profile.limit, profile.limit)
    u = kappa_p * profile.pos_scale * a[:, profile.pos].sum(axis=0)
    w = kappa_r * profile.rot_scale * a[:, profile.rot].sum(axis=0)
    return q + u, R.exp(w) @ rot
