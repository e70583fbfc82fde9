"""S3 commitment (Eq. 3) and the policy's referent.

chi_t(e) = 1 when the predicted endpoint's box offset delta_e has at most one nonzero
component (components below epsilon count as zero), that component is below the commitment
radius rho_e, and it is smaller than at the current point. The policy's referent is the
qualifying box nearest to the endpoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stats.geometry import box_offset


@dataclass(frozen=True)
class Box:
    name: str
    centre: np.ndarray
    half: np.ndarray
    rho: float


def committed(box: Box, q_now: np.ndarray, q_hat: np.ndarray, eps: float) -> bool:
    d_hat = box_offset(q_hat, box.centre, box.half, eps)
    if np.count_nonzero(d_hat) > 1:
        return False
    d_now = box_offset(q_now, box.centre, box.half, eps)
    if not d_hat.any():  # the endpoint is inside the box: committed if it comes from outside
        return bool(d_now.any())
    i = int(np.argmax(d_hat))
    return bool(d_hat[i] < box.rho and d_hat[i] < d_now[i])


def policy_referent(boxes: list[Box], q_now: np.ndarray, q_hat: np.ndarray, eps: float) -> str | None:
    """The committed box nearest to the predicted endpoint, or None (`committed`, for all
    boxes at once)."""
    if not boxes:
        return None
    centre = np.array([b.centre for b in boxes])
    half = np.array([b.half for b in boxes])
    rho = np.array([b.rho for b in boxes])
    raw_hat = np.maximum(np.abs(q_hat - centre) - half, 0.0)
    d_hat = np.where(raw_hat < eps, 0.0, raw_hat)
    d_now = np.maximum(np.abs(q_now - centre) - half, 0.0)
    d_now = np.where(d_now < eps, 0.0, d_now)
    nonzero = np.count_nonzero(d_hat, axis=1)
    i = np.argmax(d_hat, axis=1)
    rows = np.arange(len(boxes))
    inside = nonzero == 0
    approaching = (d_hat[rows, i] < rho) & (d_hat[rows, i] < d_now[rows, i])
    ok = (nonzero <= 1) & np.where(inside, d_now.any(axis=1), approaching)
    if not ok.any():
        return None
    dist = np.where(ok, np.linalg.norm(raw_hat, axis=1), np.inf)
    return boxes[int(np.argmin(dist))].name
