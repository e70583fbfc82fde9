"""Synthetic demonstrations with known answers, for tests and the mining benchmark.

Each demonstration approaches a box-shaped object, grasps it at a known offset from its top
face in its canonical frame with a known rotation, carries it to a plate-like destination
along a known height profile, and releases it at a known offset. The realised motion is
exactly `kappa` times the commanded one, so the miner must recover `SyntheticTruth`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .model import Clause, Demo, EntityMeta


@dataclass(frozen=True)
class SyntheticTruth:
    kappa_p: float = 0.6
    kappa_R: float = 0.5
    pos_scale: float = 0.05
    rot_scale: float = 0.5
    speed: float = 0.8           # |u| of the approach and carry commands
    grasp_offset: tuple[float, float, float] = (0.012, 0.0, -0.01)   # canonical frame, from the top face [m]
    grasp_yaw: float = 0.4       # TCP yaw relative to the canonical frame [rad]
    hover: float = 0.08          # height of the hover above the grasp point [m]
    carry_height: float = 0.1    # height of the object's bottom over the surface, far out [m]
    ramp: float = 0.1            # distance over which it comes down to the surface [m]
    release_offset: tuple[float, float] = (0.01, -0.005)  # object at release, fixture frame [m]
    object_half: tuple[float, float, float] = (0.04, 0.02, 0.02)

    def profile(self, d: np.ndarray) -> np.ndarray:
        """The true height of the held object's bottom over the surface at distance d [m]."""
        return self.carry_height * np.clip(d / self.ramp, 0.0, 1.0)


def _rot(yaw: float) -> Rotation:
    return Rotation.from_euler("z", yaw)


def _quat(r: Rotation) -> np.ndarray:
    q = r.as_quat()
    return np.r_[q[3], q[:3]]


def make_demo(k: int, truth: SyntheticTruth = SyntheticTruth(), frames: int | None = None, seed: int = 0) -> Demo:
    """Demonstration `k`; with `frames`, idle frames pad it to that length (for benchmarks)."""
    rng = np.random.default_rng(seed * 100_003 + k)
    t = truth
    half = np.asarray(t.object_half)
    obj_yaw = rng.uniform(-0.5, 0.5)
    obj = np.r_[rng.uniform(-0.15, 0.0), rng.uniform(-0.15, 0.0), half[2]]
    dest = np.r_[rng.uniform(0.1, 0.2), rng.uniform(0.1, 0.2), 0.0]
    dest_yaw = rng.uniform(-0.3, 0.3)
    frame = _rot(obj_yaw)  # object's x is its wider axis: the canonical frame is its yaw
    top = obj + np.r_[0, 0, half[2]]
    grasp = top + frame.apply(t.grasp_offset)
    grasp_rot = frame * _rot(t.grasp_yaw)

    v = t.kappa_p * t.pos_scale * t.speed  # realised step length of every moving frame [m]
    poses: list[tuple[np.ndarray, Rotation, float]] = []   # TCP position, rotation, gripper command
    objs: list[np.ndarray] = []                           # object centre per frame
    grips: list[float] = []

    def line(a: np.ndarray, b: np.ndarray) -> list[np.ndarray]:
        n = max(int(np.ceil(np.linalg.norm(b - a) / v)), 1)
        return [a + (b - a) * (i + 1) / n for i in range(n)]

    start = np.r_[rng.uniform(-0.05, 0.05), -0.3, 0.3]
    poses.append((start, Rotation.identity(), -1.0))
    hover_path = line(start, grasp + np.r_[0, 0, t.hover])
    for i, p in enumerate(hover_path):  # turn to the grasp yaw while travelling
        frac = (i + 1) / len(hover_path)
        poses.append((p, Rotation.from_rotvec(frac * grasp_rot.as_rotvec()), -1.0))
    for p in line(poses[-1][0], grasp):
        poses.append((p, grasp_rot, -1.0))
    n_free = len(poses)
    for _ in range(4):
        poses.append((grasp.copy(), grasp_rot, 1.0))
    held = obj - grasp  # object centre from the TCP while held
    lift_to = grasp + np.r_[0, 0, t.carry_height]
    for p in line(grasp, lift_to):
        poses.append((p, grasp_rot, 1.0))
    release_obj = dest + np.r_[_rot(dest_yaw).apply(np.r_[t.release_offset, 0.0])[:2], half[2]]
    xy0, xy1 = poses[-1][0][:2], (release_obj - held)[:2]
    steps = max(int(np.ceil(np.linalg.norm(xy1 - xy0) / v)), 1)
    for i in range(steps):  # carry: height of the object's bottom follows the known profile
        xy = xy0 + (xy1 - xy0) * (i + 1) / steps
        d = np.linalg.norm(xy + held[:2] - dest[:2])
        poses.append((np.r_[xy, t.profile(np.array([d]))[0] + half[2] - held[2]], grasp_rot, 1.0))
    for p in line(poses[-1][0], release_obj - held):  # set it down
        poses.append((p, grasp_rot, 1.0))
    n_held = len(poses)
    for _ in range(3):
        poses.append((poses[-1][0], grasp_rot, -1.0))
    for p in line(poses[-1][0], poses[-1][0] + np.r_[0, 0, 0.08]):
        poses.append((p, grasp_rot, -1.0))
    while frames is not None and len(poses) < frames:
        poses.append((poses[-1][0], grasp_rot, -1.0))
    if frames is not None:
        poses = poses[:frames]
    for i, (p, _, _) in enumerate(poses):
        objs.append(obj if i <= n_free else (p + held if i < n_held else release_obj))
        grips.append(0.08 if i < n_free or i >= n_held + 1 else 2 * half[1])
    rows = []
    for i, (p, r, g) in enumerate(poses):  # actions reproduce the next pose exactly: realised = kappa * commanded
        if i + 1 < len(poses):
            u = (poses[i + 1][0] - p) / (t.kappa_p * t.pos_scale)
            w = (poses[i + 1][1] * r.inv()).as_rotvec() / (t.kappa_R * t.rot_scale)
        else:
            u, w = np.zeros(3), np.zeros(3)
        rows.append((p, r, np.r_[u, w, g], objs[i], _rot(obj_yaw), grips[i]))

    n = len(rows)
    fixture_centre = dest + np.r_[0, 0, 0.006]
    entities = (
        EntityMeta("box_1", "object", "box", "free", np.abs(frame.as_matrix()[:, :]) @ half, half,
                   {"height": 2 * half[2], "widths": [2 * half[0], 2 * half[1]], "top_fill": 1.0}),
        EntityMeta("dish_1", "fixture", "dish", "free", np.r_[0.08, 0.08, 0.006], np.r_[0.08, 0.08, 0.006], None,
                   "dish", {"dish": (dest + np.r_[0, 0, 0.02], np.r_[0.06, 0.06, 0.02])}),
    )
    ent_pos = np.zeros((n, 2, 3))
    ent_quat = np.zeros((n, 2, 4))
    for i, (_, _, _, p, r, _) in enumerate(rows):
        ent_pos[i, 0], ent_quat[i, 0] = p, _quat(r)
        ent_pos[i, 1], ent_quat[i, 1] = fixture_centre, _quat(_rot(dest_yaw))
    return Demo(
        id=f"demo_{k}", source="synthetic", task="synthetic_box_dish", instruction="put the box on the dish",
        clauses=(Clause("box_1", "dish_1", "dish", "on"),), entities=entities,
        time=np.arange(n) * 0.05, ee_pos=np.array([r[0] for r in rows]),
        ee_quat=np.array([_quat(r[1]) for r in rows]), gripper=np.array([r[5] for r in rows]),
        actions=np.array([r[2] for r in rows]), entity_pos=ent_pos, entity_quat=ent_quat, scene="synthetic")


def make_demos(count: int, truth: SyntheticTruth = SyntheticTruth(), frames: int | None = None,
               seed: int = 0) -> list[Demo]:
    return [make_demo(k, truth, frames, seed) for k in range(count)]
