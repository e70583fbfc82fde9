"""The simulated tabletop: step a layout's model with 7-D actions, read entities, render cameras.

`TabletopEnv` is synchronous and owns one `mujoco.MjData`. Observations are built on demand,
so a client renders only when it sends one.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from . import geometry, hand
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
        return geometry.aabb(self.model, self.data, self._geoms[name])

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
        """Geometric identity descriptor of the entity at rest (`geometry.shape`)."""
        return geometry.shape(self.model, self.data, {int(self.body[name])}, *self.box(name), grid=grid)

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
