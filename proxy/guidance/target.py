"""G3 approach target (Eq. 4) and G4 pre-contact set (Eq. 5).

    p*_xy = c_xy + [R_e C_e (o_bar + t_e)]_xy,  p*_z = z_top + z_bar,  R* = R_e C_e R_bar
    K_e = {(p, R) : ||p - p*|| <= s, ||Pi_perp (p - p*)|| <= r_e, theta(R*, R) <= tau_R}

While the yaw residual exceeds its tolerance the target hovers at the demonstrated alignment
altitude instead (App. A.6). A yaw-free slice (a symmetric object held near its axis) keeps
the hand's own yaw and constrains only the approach axis. R* is the one of its two half turns
about the tool axis nearer to the hand's posture (G4 measures the posture modulo that turn), so
that no transport turns the hand half round for nothing. G1's first axis lies along the wider
extent, a line: for an entity whose producer knows its yaw only up to a half turn
(`Entity.half_turn`: a silhouette shows a box's footprint, not its front), the frame is the one of
the two that puts R* nearer the hand's posture (the hand approaching as demonstrated tells the
way the axis points: LIBERO's pudding stands at 180 degrees and is registered at 5, and through
that frame R*, whose demonstrated grasp leans, was 13 degrees farther from the scripted hand).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from stats.geometry import square
from stats.schema import SliceStats, TypeStats

from ..side_channel import Entity
from . import rot as R
from .margins import ANY_POSTURE


@dataclass(frozen=True)
class Target:
    pos: np.ndarray
    rot: np.ndarray          # 3x3 world
    yaw_free: bool
    step: float            # s of Eq. 5 [m]
    lateral: float         # r_e [m]
    posture: float         # tau_R [rad]
    yaw_tolerance: float | None
    hover: float           # the raised altitude over the object top while the yaw is off [m]
    top: float             # z of the object's top face [m]
    grasp: np.ndarray | None = None  # the demonstrated grasp point (S7's position channel) [m]

    @property
    def raised(self) -> np.ndarray:
        return np.array([self.pos[0], self.pos[1], max(self.pos[2], self.top + self.hover)])


def approach_target(entity: Entity, type_stats: TypeStats, slice_: SliceStats, ee_pos: np.ndarray,
                    ee_rot: np.ndarray, step: float, eps: float) -> Target:
    half_local = np.asarray(type_stats.half_extents_local)
    yaw_free = slice_.yaw_free
    # the hand's heading picks the frame of a round footprint and the face of a square box (G1)
    squared = square(half_local, eps)
    toward = ee_rot[:, 0] if yaw_free or squared else ee_pos - entity.pos
    frame = R.canonical_frame(entity.rot, half_local, eps, toward, type_stats.symmetric or yaw_free)
    grasp = R.from_quat(slice_.grasp_rotation)
    if entity.half_turn and not (yaw_free or type_stats.symmetric or squared):
        turned = frame @ R.rz(math.pi)   # the wide axis pointing the other way (G1)
        if _off(_jaws(turned @ grasp, ee_rot), ee_rot) < _off(_jaws(frame @ grasp, ee_rot), ee_rot):
            frame = turned
    top = float(entity.pos[2] + entity.half[2])
    offset = np.asarray(slice_.grasp_offset, dtype=float)
    shift = frame @ offset
    xy = entity.pos[:2] + shift[:2]
    if yaw_free:  # the hand's yaw holds up to a half turn: take the nearer of the two grasp points
        turned = frame @ R.rz(math.pi)
        other = turned @ offset
        if np.linalg.norm(entity.pos[:2] + other[:2] - ee_pos[:2]) < np.linalg.norm(xy - ee_pos[:2]):
            frame, shift = turned, other
            xy = entity.pos[:2] + shift[:2]
    entry = type_stats.entry_altitude or 0.0
    z = top + entry
    rot = _jaws(frame @ grasp, ee_rot)
    align = type_stats.alignment_altitude
    return Target(np.array([xy[0], xy[1], z]), rot, yaw_free, step, slice_.lateral_tolerance or step,
                  slice_.posture_tolerance or ANY_POSTURE, slice_.yaw_tolerance,
                  align if align is not None else entry, top, np.array([xy[0], xy[1], top + shift[2]]))


def _jaws(rot: np.ndarray, ee_rot: np.ndarray) -> np.ndarray:
    """`rot` or `rot` turned half round its tool axis, whichever is nearer `ee_rot`: the jaws are
    symmetric under that turn (G4)."""
    turned = rot @ R.HALF_TURN_Z
    return turned if _off(turned, ee_rot) < _off(rot, ee_rot) else rot


def _off(rot: np.ndarray, ee_rot: np.ndarray) -> float:
    """The geodesic angle from `rot` to `ee_rot` [rad]."""
    return R.angle(rot.T @ ee_rot)


def retry_target(reference: Target, landed: Target, eps: float) -> Target:
    """X2, beyond the paper: the pre-contact configuration a stage's next approach transport
    goes to after a hand-back at `landed` made no progress. The demonstrations give two
    altitudes over the same grasp point and posture (G3): the entry altitude z_bar of p* and
    the alignment altitude (the hover). The rule: the one `landed` was not at, the hover if it
    landed within epsilon of the entry altitude, else the entry altitude (`reference` itself).
    Where the two coincide within epsilon there is no other member, and `reference` is kept."""
    entry = float(reference.pos[2] - reference.top)
    if abs(reference.hover - entry) <= eps or abs(float(landed.pos[2] - landed.top) - entry) > eps:
        return reference
    pos = np.array([reference.pos[0], reference.pos[1], reference.top + reference.hover])
    return replace(reference, pos=pos)


def fixed_target(entity: Entity, ee_rot: np.ndarray, height: float, step: float) -> Target:
    """A1/A4: `height` over the referent's box centre, keeping the hand's posture; landing is
    coming within one step of it (no posture target, no descent tolerance)."""
    top = float(entity.pos[2] + entity.half[2])
    return Target(np.array([entity.pos[0], entity.pos[1], top + height]), ee_rot, True, step, step, ANY_POSTURE,
                  None, height, top)


def yaw_residual(target: Target, rot: np.ndarray) -> float:
    """|yaw error| modulo the gripper's half turn [rad] (0 for a yaw-free target)."""
    if target.yaw_free:
        return 0.0
    e = R.yaw(target.rot) - R.yaw(rot)
    return abs((e + math.pi / 2) % math.pi - math.pi / 2)


def posture_error(target: Target, rot: np.ndarray) -> float:
    if target.yaw_free:  # only the tool axis counts
        return math.acos(max(-1.0, min(1.0, float(target.rot[:, 2] @ rot[:, 2]))))
    return R.gripper_angle(target.rot, rot)


def in_precontact(target: Target, pos: np.ndarray, rot: np.ndarray) -> bool:
    """Membership of K_e (Eq. 5); the approach axis is the target's tool axis."""
    d = pos - target.pos
    axis = target.rot[:, 2]
    lateral = d - np.dot(d, axis) * axis
    return bool(math.sqrt(d @ d) <= target.step and math.sqrt(lateral @ lateral) <= target.lateral
                and posture_error(target, rot) <= target.posture)
