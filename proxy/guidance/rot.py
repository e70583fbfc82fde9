"""Rotations as plain 3x3 numpy matrices, for the hot path (scipy's `Rotation` costs tens of
microseconds a call; these cost about one). Quaternions are (w, x, y, z)."""

from __future__ import annotations

import math

import numpy as np

from stats import geometry as G

from ..side_channel import quat_matrix as from_quat  # noqa: F401 - the core's name for it

I3 = np.eye(3)


def exp(v) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    v = np.asarray(v, dtype=float)
    theta = math.sqrt(float(v @ v))
    if theta < 1e-12:
        return I3.copy()
    k = v / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return I3 + math.sin(theta) * kx + (1 - math.cos(theta)) * (kx @ kx)


def log(r: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix."""
    c = max(-1.0, min(1.0, (float(np.trace(r)) - 1) / 2))
    theta = math.acos(c)
    if theta < 1e-9:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    s = math.sin(theta)
    if s > 1e-6:
        return axis / (2 * s) * theta
    # near a half turn: the axis from the diagonal
    d = np.sqrt(np.maximum((np.diag(r) + 1) / 2, 0.0))
    i = int(np.argmax(d))
    k = (r[:, i] + I3[:, i]) / (2 * d[i]) if d[i] > 0 else I3[:, i]
    return k / np.linalg.norm(k) * theta


def angle(r: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, (float(np.trace(r)) - 1) / 2)))


HALF_TURN_Z = np.diag([-1.0, -1.0, 1.0])


def gripper_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Geodesic angle between two gripper orientations modulo the half turn about the tool
    axis (G4) [rad]."""
    rel = a.T @ b
    return min(angle(rel), angle(rel @ HALF_TURN_Z))


def yaw(r: np.ndarray) -> float:
    """Heading of the rotated x axis about world z [rad]."""
    return math.atan2(r[1, 0], r[0, 0])


def rz(angle_: float) -> np.ndarray:
    c, s = math.cos(angle_), math.sin(angle_)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def canonical_frame(
    entity_rot: np.ndarray, half_local: np.ndarray, eps: float, toward: np.ndarray | None, round_: bool
) -> np.ndarray:
    """G1 canonical frame R_e C_e (see stats.geometry.canonical_frame, whose twin this is)."""
    if round_:
        return rz(G.heading(toward))
    axis = entity_rot[:, 0] if half_local[0] >= half_local[1] else entity_rot[:, 1]
    y = math.atan2(axis[1], axis[0])
    if G.square(half_local, eps) and toward is not None and np.any(toward[:2]):
        y = G.quarter(y, G.heading(toward))  # a square box: the face normal nearest `toward`
    return rz(y)
