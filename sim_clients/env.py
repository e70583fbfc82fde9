"""The simulated tabletop: step a layout's model with 7-D actions, read entities, render cameras.

`TabletopEnv` is synchronous and owns one `mujoco.MjData`. Observations are built on demand,
so a client renders only when it sends one.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from . import hand
from .scene import IMAGE_SIZE, Layout, compile_layout


@dataclass(frozen=True)
class Pose:
    """Position [m] and orientation quaternion (w, x, y, z) in the world frame."""

    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    @staticmethod
    def planar(x: float, y: float, yaw: float = 0.0, z: float = 0.0) -> Pose:
        return Pose((float(x), float(y), float(z)), (float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))))


@dataclass(frozen=True)
class InitialState:
    """Where everything starts: each entity's pose and the TCP position [m]."""

    poses: dict[str, Pose]
    hand_pos: tuple[float, float, float] = tuple(hand.HOME)

    def to_json(self) -> dict:
        return {"hand_pos": list(self.hand_pos),
                "poses": {k: {"pos": list(p.pos), "quat": list(p.quat)} for k, p in self.poses.items()}}

    @staticmethod
    def from_json(data: dict) -> InitialState:
        return InitialState({k: Pose(tuple(v["pos"]), tuple(v["quat"])) for k, v in data["poses"].items()},
                            tuple(data["hand_pos"]))


class TabletopEnv:
    """One scene: physics, entity state, cameras."""

    SETTLE_STEPS = 10
    """Control steps of physics run (hand holding still) after a reset so that objects rest."""

    def __init__(self, layout: Layout) -> None:
        self.layout = layout
        self.model = compile_layout(layout)
        self.data = mujoco.MjData(self.model)
        self.hand = hand.HandIO(self.model)
        self.body = {e.name: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, e.name) for e in layout.entities}
        self._qadr = {}
        for e in layout.entities:
            if e.movable:
                j = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, f"{e.name}/joint")
                self._qadr[e.name] = self.model.jnt_qposadr[j]
        self._geoms = {n: np.flatnonzero(self.model.geom_bodyid == b) for n, b in self.body.items()}
        self._renderers: dict[int, mujoco.Renderer] = {}   # by image size: making one costs ~0.1 s
        self.steps = 0

    # -- state -----------------------------------------------------------------------------

    def reset(self, state: InitialState, settle: bool = True) -> None:
        mujoco.mj_resetData(self.model, self.data)
        for name, pose in state.poses.items():
            b = self.body[name]
            if name in self._qadr:
                a = self._qadr[name]
                self.data.qpos[a:a + 3] = pose.pos
                self.data.qpos[a + 3:a + 7] = pose.quat
            else:
                m = self.model.body_mocapid[b]
                self.data.mocap_pos[m] = pose.pos
                self.data.mocap_quat[m] = pose.quat
        self.hand.set_pose(self.data, np.asarray(state.hand_pos), Rotation.identity())
        mujoco.mj_forward(self.model, self.data)
        if settle:
            for _ in range(self.SETTLE_STEPS):
                self.step(np.zeros(7) - np.r_[np.zeros(6), 1.0])
        self.steps = 0

    def step(self, action: np.ndarray) -> None:
        """Advance one control step (1/20 s) under a 7-D action."""
        self.hand.apply(self.data, action)
        mujoco.mj_step(self.model, self.data, nstep=hand.SUBSTEPS)
        self.steps += 1

    @property
    def time(self) -> float:
        return float(self.data.time)

    def pose(self, name: str) -> Pose:
        b = self.body[name]
        return Pose(tuple(self.data.xpos[b]), tuple(self.data.xquat[b]))

    def box(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Centre and half-extents of the entity's world axis-aligned bounding box [m]."""
        geoms = self._geoms[name]
        local = self.model.geom_aabb[geoms]  # (n, 6): centre, half-size in the geom frame
        xmat = self.data.geom_xmat[geoms].reshape(-1, 3, 3)
        centre = self.data.geom_xpos[geoms] + np.einsum("nij,nj->ni", xmat, local[:, :3])
        half = np.einsum("nij,nj->ni", np.abs(xmat), local[:, 3:])
        lo, hi = (centre - half).min(axis=0), (centre + half).max(axis=0)
        return (lo + hi) / 2, (hi - lo) / 2

    def region_box(self, fixture: str, region: str) -> tuple[np.ndarray, np.ndarray]:
        """Centre and half-extents of a fixture's region, world axis-aligned [m]."""
        site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, f"{fixture}/{region}")
        xmat = self.data.site_xmat[site].reshape(3, 3)
        return self.data.site_xpos[site].copy(), np.abs(xmat) @ self.model.site_size[site]

    def velocity(self, name: str) -> float:
        """Linear speed of a movable entity [m/s] (0 for static fixtures)."""
        if name not in self._qadr:
            return 0.0
        j = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, f"{name}/joint")
        a = self.model.jnt_dofadr[j]
        return float(np.linalg.norm(self.data.qvel[a:a + 3]))

    def touching_hand(self, name: str) -> bool:
        """True when a finger pad is in contact with the entity."""
        geoms = set(self._geoms[name].tolist())
        for c in self.data.contact[: self.data.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            if (g1 in self.hand.pads and g2 in geoms) or (g2 in self.hand.pads and g1 in geoms):
                return True
        return False

    def shape(self, name: str, grid: int = 24) -> dict:
        """Geometric identity descriptor (paper App. A.6): height, the two horizontal widths
        (wider first) of the box at rest, and the top fill: the share of a grid x grid lattice
        of downward rays over the footprint whose first hit on the entity lies in its top quarter."""
        centre, half = self.box(name)
        xs = np.linspace(centre[0] - half[0], centre[0] + half[0], grid + 2)[1:-1]
        ys = np.linspace(centre[1] - half[1], centre[1] + half[1], grid + 2)[1:-1]
        top, height = centre[2] + half[2], 2 * half[2]
        start_z = top + 0.05
        geomid = np.zeros(1, dtype=np.int32)
        body = self.body[name]
        hits = 0
        for x in xs:
            for y in ys:
                dist = mujoco.mj_ray(self.model, self.data, np.array([x, y, start_z]), np.array([0.0, 0.0, -1.0]),
                                     None, 1, -1, geomid)
                if dist >= 0 and self.model.geom_bodyid[geomid[0]] == body and start_z - dist >= top - height / 4:
                    hits += 1
        widths = sorted((2 * half[0], 2 * half[1]), reverse=True)
        return {"height": float(height), "widths": [float(w) for w in widths], "top_fill": hits / grid**2}

    # -- observations ----------------------------------------------------------------------

    def renderer(self, size: int = IMAGE_SIZE) -> mujoco.Renderer:
        """This scene's renderer of square `size` px images (kept; its offscreen buffer is grown
        to fit), in RGB mode."""
        if size not in self._renderers:
            vis = self.model.vis.global_
            vis.offwidth, vis.offheight = max(vis.offwidth, size), max(vis.offheight, size)
            self._renderers[size] = mujoco.Renderer(self.model, size, size)
        return self._renderers[size]

    def render(self, camera: str) -> np.ndarray:
        """An RGB image, uint8 (224, 224, 3)."""
        renderer = self.renderer()
        renderer.update_scene(self.data, camera=camera)
        return renderer.render()

    def proprio(self) -> np.ndarray:
        """openpi's LIBERO state: TCP position (3), axis-angle (3), finger positions (2); float64 (8,)."""
        rot = hand.DOWN * self.hand.rotation(self.data)
        fingers = self.data.qpos[self.hand.qadr[6:8]]
        return np.concatenate([self.hand.pos(self.data), rot.as_rotvec(), fingers])

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
