"""G6 bounded transport (Eq. 6) and G12 action envelope.

    u = Delta/|Delta| * min(|Delta|, s) / (kappa_p sigma_p),   w = omega * min(theta, s_R) / (kappa_R sigma_R)

A transport chunk plans H rows ahead under the same prediction as Eq. 2, so each row steps
from where the previous one is expected to leave the hand.
"""

from __future__ import annotations

import math

import numpy as np

from . import rot as R
from .profiles import DeltaEef


def plan_unbounded(pos: np.ndarray, rot: np.ndarray, goal: np.ndarray, goal_rot: np.ndarray, rows: int, grip: float,
                   profile: DeltaEef) -> np.ndarray:
    """A5: the residual clipped to the action range, with no step bound and no gains."""
    out = np.zeros((rows, profile.dim))
    out[:, profile.grip] = grip
    out[:, profile.pos] = np.clip((goal - pos) / profile.pos_scale, -profile.limit, profile.limit)
    out[:, profile.rot] = np.clip(R.log(goal_rot @ rot.T) / profile.rot_scale, -profile.limit, profile.limit)
    return out


def _steps(total: float, bound: float, rows: int) -> np.ndarray:
    """How far each of `rows` bounded steps goes to cover `total`: `bound` each, then what is left."""
    return np.minimum(np.maximum(total - bound * np.arange(rows), 0.0), bound)


def _line(
    pos: np.ndarray, goal: np.ndarray, rows: int, s: float, gain: float, limit: float
) -> tuple[np.ndarray, np.ndarray]:
    """Commands (rows, 3) of a straight bounded approach from `pos` to `goal`, and where it ends.
    A command keeps its direction: its step is capped so that no component exceeds `limit`."""
    delta = goal - pos
    dist = math.sqrt(float(delta @ delta))
    if rows == 0 or dist < 1e-9:
        return np.zeros((rows, 3)), pos
    direction = delta / dist
    step = min(s, gain * limit / float(np.max(np.abs(direction))))
    adv = _steps(dist, step, rows)
    return direction[None, :] * (adv / gain)[:, None], pos + direction * float(adv.sum())


def step_line(pos: np.ndarray, goal: np.ndarray, s: float, gain: float, limit: float) -> tuple[np.ndarray, np.ndarray]:
    """One row of `_line`: the command (3,) of a bounded step from `pos` toward `goal`, and
    where it leaves the hand."""
    cmd, end = _line(pos, goal, 1, s, gain, limit)
    return cmd[0], end


def plan_line(
    pos: np.ndarray, goal: np.ndarray, rows: int, grip: float, s: float, kappa_p: float, profile: DeltaEef
) -> np.ndarray:
    """(rows, D) bounded commands (Eq. 6) along the straight line from `pos` to `goal`, the
    posture kept."""
    out = np.zeros((rows, profile.dim))
    out[:, profile.grip] = grip
    out[:, profile.pos] = _line(pos, goal, rows, s, kappa_p * profile.pos_scale, profile.limit)[0]
    return out


def plan(
    pos: np.ndarray,
    rot: np.ndarray,
    target,
    rows: int,
    grip: float,
    s: float,
    s_r: float,
    kappa_p: float,
    kappa_r: float,
    profile: DeltaEef,
) -> np.ndarray:
    """(rows, D) bounded commands toward a `target.Target` (Eq. 6), each row starting where the
    previous one is expected to leave the hand (Eq. 2). The rotation error lies about one fixed
    axis and shrinks by s_R a row; the position goes to the raised hover while the predicted
    yaw residual exceeds its tolerance (it only shrinks), then to the target (G3)."""
    from .target import yaw_residual

    out = np.zeros((rows, profile.dim))
    out[:, profile.grip] = grip
    gain_p, gain_r = kappa_p * profile.pos_scale, kappa_r * profile.rot_scale
    err = R.log(target.rot @ rot.T)
    theta = math.sqrt(float(err @ err))
    if theta > 1e-12:
        axis = err / theta
        rstep = _steps(theta, min(s_r, gain_r * profile.limit / float(np.max(np.abs(axis)))), rows)
        out[:, profile.rot] = axis[None, :] * (rstep / gain_r)[:, None]
    else:
        axis, rstep = np.zeros(3), np.zeros(rows)
    k_align = 0
    if target.yaw_tolerance is not None:  # the first row whose predicted yaw residual is within
        turned = np.concatenate([[0.0], np.cumsum(rstep)[:-1]])  # tolerance; it only shrinks: bisect
        lo, hi = 0, rows
        while lo < hi:
            mid = (lo + hi) // 2
            if yaw_residual(target, R.exp(axis * turned[mid]) @ rot) > target.yaw_tolerance:
                lo = mid + 1
            else:
                hi = mid
        k_align = lo
    first, pos = _line(pos, target.raised, k_align, s, gain_p, profile.limit)
    rest, _ = _line(pos, target.pos, rows - k_align, s, gain_p, profile.limit)
    out[:k_align, profile.pos], out[k_align:, profile.pos] = first, rest
    return out


def clamp_to_envelope(chunk: np.ndarray, pos_bound: float, rot_bound: float, profile: DeltaEef) -> np.ndarray:
    """G12: scale each row's translation and rotation command so that its norm stays within the
    demonstrated envelope of commanded actions (`action_envelope` of the statistics, in the
    profile's action units); the gripper is untouched. NaN/Inf become 0.

    The envelope is in action space, not in realised steps: the transport bound s of Eq. 6 is a
    typical step, and holding the policy to it would slow the very moves (a saturated descent,
    a turn to the grasp yaw) its demonstrations made, changing *how* it acts."""
    out = np.array(chunk, dtype=float)
    out[~np.isfinite(out)] = 0.0
    for sl, bound in ((profile.pos, pos_bound), (profile.rot, rot_bound)):
        part = out[:, sl]
        norm = np.sqrt(np.einsum("ij,ij->i", part, part))
        over = norm > bound
        if over.any():
            part[over] *= (bound / norm[over])[:, None]
    return out


def plan_carry(
    ee: np.ndarray,
    held: np.ndarray,
    place,
    rows: int,
    grip: float,
    s: float,
    kappa_p: float,
    profile: DeltaEef,
    obstacles: list = (),
    clearance: float = 0.0,
) -> np.ndarray:
    """(rows, D) bounded commands that carry the held object to `place` (a `carry.Place`):
    horizontally toward its target, the object's bottom following the class height profile
    with its floor (G7) and coming down to the release height over the target. `held` is the
    TCP minus the object's bottom centre [m]. Where the straight path crosses one of
    `obstacles` (`carry.Obstacle`), the object first rises to `clearance` over the highest of
    them and keeps over it until the path is clear."""
    from .carry import path_floor, target_height

    out = np.zeros((rows, profile.dim))
    out[:, profile.grip] = grip
    gain = kappa_p * profile.pos_scale
    goal_xy = place.object_target[:2]
    for k in range(rows):
        bottom = ee - held
        to_go = goal_xy - bottom[:2]
        dist = math.sqrt(float(to_go @ to_go))
        over = path_floor(obstacles, bottom[:2], goal_xy) if obstacles else None
        if over is not None and bottom[2] < over + clearance:  # straight up first
            nxt, z = bottom[:2], over + clearance
        else:
            nxt = bottom[:2] + (to_go / dist * min(dist, s) if dist > 1e-9 else 0.0)
            d_next = math.sqrt(float((goal_xy - nxt) @ (goal_xy - nxt)))
            if d_next <= place.tolerance:
                z = place.surface + place.release_height
            else:
                h = target_height(place, d_next, dist)
                z = bottom[2] if h is None else place.surface + h
            ahead = path_floor(obstacles, nxt, goal_xy) if obstacles else None
            if ahead is not None:
                z = max(z, ahead + clearance)
        delta = np.array([nxt[0], nxt[1], z]) + held - ee
        size = math.sqrt(float(delta @ delta))
        if size > 1e-9:
            u = np.clip(delta / size * min(size, s) / gain, -profile.limit, profile.limit)
            out[k, profile.pos] = u
            ee = ee + gain * u
    return out
