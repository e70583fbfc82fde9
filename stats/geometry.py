"""Geometry shared by mining and guidance: box offsets, canonical frames, rotation residuals.

Quaternions are (w, x, y, z). Paper references: Eq. 3 (box offset), App. A.6 (canonical frame).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

HALF_TURN_Z = Rotation.from_euler("z", np.pi)
"""A parallel gripper looks the same turned half a turn about its approach axis."""


def rotations(quat_wxyz: np.ndarray) -> Rotation:
    """scipy rotations from (..., 4) quaternions in (w, x, y, z) order."""
    q = np.asarray(quat_wxyz, dtype=float)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1))


def box_offset(q: np.ndarray, centre: np.ndarray, half: np.ndarray, eps: float = 0.0) -> np.ndarray:
    """delta_e(q) = max(|q - c_e| - b_e, 0) per axis (Eq. 3); components below `eps` count as 0."""
    d = np.maximum(np.abs(np.asarray(q) - centre) - half, 0.0)
    return np.where(d < eps, 0.0, d)


def yaw_of(rot: Rotation) -> np.ndarray:
    """Heading about the world z axis [rad] of the rotation's x axis."""
    x = rot.apply(np.array([1.0, 0.0, 0.0]))
    return np.arctan2(x[..., 1], x[..., 0])


ROUND_FILL = 0.9
"""A square footprint is round, and its yaw unobservable, when its top covers less than this
share of it (the shape descriptor's top fill: a disc covers pi/4 of its square, and the
simulator's descriptor reads a can at 0.84); a square box covers all of it, and its yaw counts
modulo a quarter turn."""


def square(half_local: np.ndarray, eps: float) -> bool:
    """Whether the footprint's two widths agree within `eps`."""
    return bool(abs(2 * half_local[0] - 2 * half_local[1]) <= eps)


def symmetric(half_local: np.ndarray, eps: float, top_fill: float | None = None) -> bool:
    """Whether the footprint is rotationally symmetric within `eps` (its yaw is unobservable,
    G1): square and round. A square box (a milk carton) is not: the open jaws straddle its
    faces, not its diagonal, so its yaw is observed modulo a quarter turn."""
    return square(half_local, eps) and (top_fill is None or top_fill < ROUND_FILL)


def quarter(yaw: float, toward: float) -> float:
    """The yaw of `yaw` + k pi/2 nearest `toward` (a square box's axes, G1) [rad]."""
    return yaw + math.pi / 2 * round((toward - yaw) / (math.pi / 2))


def canonical_frame(
    entity_rot: Rotation, half_local: np.ndarray, eps: float, toward: np.ndarray | None, round_: bool
) -> Rotation:
    """The gravity-aligned canonical frame R_e C_e (G1): z up, x along the wider horizontal
    extent at rest. For a rotationally symmetric footprint (`round_`, `symmetric`) the yaw is
    not observable: x then points at `toward` (a horizontal direction, e.g. the hand's
    heading), or along world x. For a square box x is the face normal nearest `toward`."""
    if round_:
        return Rotation.from_euler("z", heading(toward))
    wide = np.array([1.0, 0.0, 0.0]) if half_local[0] >= half_local[1] else np.array([0.0, 1.0, 0.0])
    axis = entity_rot.apply(wide)
    yaw = float(np.arctan2(axis[1], axis[0]))
    if square(half_local, eps) and toward is not None and np.any(toward[:2]):
        yaw = quarter(yaw, heading(toward))
    return Rotation.from_euler("z", yaw)


def heading(toward: np.ndarray | None) -> float:
    """The yaw of a horizontal direction [rad]; 0 (world x) without one."""
    return 0.0 if toward is None or not np.any(toward[:2]) else float(np.arctan2(toward[1], toward[0]))


def gripper_angle(a: Rotation, b: Rotation) -> np.ndarray:
    """Geodesic angle between gripper orientations modulo the half turn about the approach
    axis (G4), [rad]."""
    d1 = (a.inv() * b).magnitude()
    d2 = (a.inv() * b * HALF_TURN_Z).magnitude()
    return np.minimum(d1, d2)


def medoid(rots: Rotation) -> Rotation:
    """The sample that minimises the summed gripper angle to all others."""
    n = len(rots)
    if n == 1:
        return rots[0]
    cost = np.array([gripper_angle(rots[i], rots).sum() for i in range(n)])
    return rots[int(np.argmin(cost))]


def push_frame(rest: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """U1: the push frame's axes as rows (longitudinal, lateral, vertical): the horizontal unit
    vector from the object's centre `rest` to the destination's centre `goal`, the table's
    vertical, and the lateral completing them (to the left of the push)."""
    d = np.r_[np.asarray(goal[:2], float) - np.asarray(rest[:2], float), 0.0]
    n = math.hypot(d[0], d[1])
    x = d / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
    z = np.array([0.0, 0.0, 1.0])
    return np.array([x, np.cross(z, x), z])


def rear(half: np.ndarray, axes: np.ndarray) -> float:
    """How far an axis-aligned box of half-extents `half` reaches behind its centre along the
    push's longitudinal axis (the first row of `axes`) [m]."""
    return float(abs(axes[0, 0]) * half[0] + abs(axes[0, 1]) * half[1])
