"""LIBERO's simulator as our episode loop sees it: openpi's LIBERO observation, LIBERO's own
success check, and the oracle ``reguide/*`` side channel read from LIBERO's MuJoCo model.

`LiberoWorld` wraps one BDDL problem in LIBERO's `OffScreenRenderEnv`. It resets softly
(robosuite's ``hard_reset=False``: the model is compiled once, a reset costs 0.04 s against
1.5-2.3 s; the same samplers place the scene, then the stored state sets every joint), where
openpi's example rebuilds the model at every reset. Its camera observables are switched off;
`images()` renders the two cameras with the same call robosuite's observables make (so the
arrays are identical), only when an observation is sent: with a replan every 5 steps that is
one render in 5 steps.

The side channel (the project's docs/side-channel.md):

* every object and fixture of the BDDL problem but the host surface (the table or counter),
  named as in the BDDL, with the world box of its collision geoms, its orientation, its joint
  (``free`` for movable objects, ``none`` for fixtures), its G2 shape descriptor measured at rest
  and its category as ``class``;
* every region of a fixture or object that the problem declares (a MuJoCo site of the same name),
  as ``{parent}/{region}``, kind ``region``, its box the site's box, its class the parent's
  category (``wooden_cabinet_1_top_region`` becomes ``wooden_cabinet_1/top_region``);
* the task: the BDDL goal's ``On``/``In`` predicates as clauses.

Runs in LIBERO's own virtual environment (``make env-libero``): it imports LIBERO, robosuite
and LIBERO's MuJoCo, never the project's simulator.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from proxy.side_channel import Entity, SideChannel, shape_of  # noqa: E402
from stats.model import Clause  # noqa: E402

from .. import geometry  # noqa: E402

CAMERAS = ("agentview", "robot0_eye_in_hand")
"""The two cameras of openpi's LIBERO example: the scene and the wrist."""
CAMERA_SIZE = 256
"""openpi's LIBERO example renders 256 x 256 and the policy sees them resized (with padding) to 224."""
IDLE = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)
"""openpi's LIBERO idle action: hold still, fingers open."""
HOST_SURFACES = ("table", "kitchen_table", "living_room_table", "study_table", "floor")
"""Fixture categories that are the scene's support, not entities of the task."""


@dataclass(frozen=True)
class Render:
    """Rendering settings (what a step costs; `reguide-libero speed` measures them). The
    defaults are LIBERO's. LIBERO's lights cast no shadows, so there is no shadow pass to save;
    multisampling and reflections change the images the policy sees."""

    multisamples: int | None = None   # None: the model's own (4)
    reflection: bool = True


def region_entity_name(parent: str, site: str) -> str | None:
    """``wooden_cabinet_1_top_region`` of `parent` ``wooden_cabinet_1`` -> ``wooden_cabinet_1/top_region``."""
    prefix = parent + "_"
    return parent + "/" + site[len(prefix):] if site.startswith(prefix) and len(site) > len(prefix) else None


def quat_to_axis_angle(quat_xyzw: np.ndarray) -> np.ndarray:
    """A rotation vector from a robosuite quaternion (x, y, z, w), as openpi's LIBERO example
    builds its state."""
    q = np.asarray(quat_xyzw, dtype=float).copy()
    q[3] = np.clip(q[3], -1.0, 1.0)
    s = np.sqrt(1.0 - q[3] * q[3])
    if np.isclose(s, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * np.arccos(q[3]) / s


class LiberoWorld:
    """One LIBERO problem (a BDDL file): reset to a stored state, step 7-D OSC deltas, observe."""

    def __init__(self, bddl: str | Path, camera_size: int = CAMERA_SIZE, render: Render = Render(),
                 cameras: bool = True) -> None:
        from libero.libero.envs import OffScreenRenderEnv

        self.bddl = Path(bddl)
        if not self.bddl.is_file():
            raise FileNotFoundError(f"no BDDL file {self.bddl}")
        self.camera_size = camera_size
        self.cameras = cameras
        self.env = OffScreenRenderEnv(bddl_file_name=str(self.bddl), camera_heights=camera_size,
                                      camera_widths=camera_size, use_camera_obs=False,
                                      has_offscreen_renderer=cameras, hard_reset=False)
        self.inner = self.env.env
        self.render = render
        problem = self.inner.parsed_problem
        self.instruction = " ".join(problem["language_instruction"])
        self.category = {n: c for group in ("objects", "fixtures") for c, names in problem[group].items()
                         for n in names}
        self.fixtures = {n for names in problem["fixtures"].values() for n in names}
        self.names = [n for n in self.category if self.category[n] not in HOST_SURFACES]
        self.goal = [tuple(g) for g in problem["goal_state"]]
        self._declared_regions = problem["regions"]
        self._shapes: dict[str, dict] = {}
        self._bind()
        self.steps = 0

    # -- the episode ----------------------------------------------------------------------

    def reset(self, state: np.ndarray, seed: int = 0) -> None:
        """LIBERO's reset, then the stored MuJoCo state, as openpi's example does. LIBERO samples
        the fixtures' placement (a few mm) from NumPy's global generator at each reset and the
        state does not hold it, so `seed` is set first: a trial's scene is the same for every
        method. The shapes (G2) are measured here, at rest."""
        self.env.seed(seed)
        self.env.reset()
        self._start(state)

    def reset_from_xml(self, xml: str, state: np.ndarray) -> None:
        """A reset to a saved model (a LIBERO dataset's ``model_file``: it holds the fixtures'
        placement), then `state`."""
        self.env.reset_from_xml_string(xml)
        self._start(state)

    def model_xml(self) -> str:
        """The current model as MJCF (fixture placement included), as LIBERO's datasets save it."""
        return self.inner.sim.model.get_xml()

    def _start(self, state: np.ndarray) -> None:
        self._bind()   # a reset may have built a new model and simulator
        self._obs = self.env.set_init_state(np.asarray(state))
        self._shapes = {n: geometry.shape(self.model, self.data, self._bodies[n], *self.box(n)) for n in self.names}
        self.steps = 0

    def step(self, action: np.ndarray) -> None:
        self._obs, _, _, _ = self.env.step(np.asarray(action, dtype=float))
        self.steps += 1

    def success(self) -> bool:
        return bool(self.env.check_success())

    def unmet(self) -> list[str]:
        """The goal's predicates that do not hold now, as BDDL text."""
        return [" ".join(p) for p in self.goal if not self.holds(p)]

    def surface_top(self) -> float:
        """Height [m] of the host surface's top (the table's or the floor's)."""
        bodies = set()
        for name, cat in self.category.items():
            if cat in HOST_SURFACES:   # the arena's body: named as the fixture, its category, or "table"
                ids = (mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, n) for n in (name, cat, "table"))
                bodies |= self._subtree(next(i for i in ids if i >= 0))
        centre, half = geometry.aabb(self.model, self.data, self._collision_geoms(bodies))
        return float(centre[2] + half[2])

    def lift_to(self, obj: str, bottom: float) -> None:
        """Raise a movable object (still) so that its box's bottom is at `bottom` [m]."""
        centre, half = self.box(obj)
        self._set_free(obj, self.data.xpos[self.inner.obj_body_id[obj]] + [0.0, 0.0, bottom - (centre[2] - half[2])])

    def state(self) -> np.ndarray:
        """The flattened MuJoCo state, in the layout of LIBERO's ``states`` datasets."""
        return np.asarray(self.env.get_sim_state())

    def close(self) -> None:
        self.env.close()

    # -- what is sent ---------------------------------------------------------------------

    def images(self) -> dict[str, np.ndarray]:
        """The two cameras as robosuite's observables render them (OpenGL convention: upside down)."""
        if not self.cameras:
            raise RuntimeError("this world was made without cameras")
        return {c: self.inner.sim.render(camera_name=c, width=self.camera_size, height=self.camera_size)
                for c in CAMERAS}

    def tcp(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """TCP position, orientation (w, x, y, z) and the two finger positions, read from the
        simulator as robosuite's ``robot0_eef_pos``, ``robot0_eef_quat`` and
        ``robot0_gripper_qpos`` observables read them."""
        robot = self.inner.robots[0]
        pos = self.data.site_xpos[robot.eef_site_id].copy()
        quat = self.data.xquat[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, robot.robot_model.eef_name)]
        return pos, quat.copy(), self.data.qpos[robot._ref_gripper_joint_pos_indexes].copy()

    def proprio(self) -> np.ndarray:
        """openpi's LIBERO state from the observation LIBERO's step returned: TCP position, its
        rotation vector, the two finger positions. (robosuite samples its observables within
        the step, so they differ from `tcp` by up to 0.2 mm; the policy was trained on these.)"""
        o = self._obs
        return np.concatenate([o["robot0_eef_pos"], quat_to_axis_angle(o["robot0_eef_quat"]),
                               o["robot0_gripper_qpos"]])

    def set_state(self, state: np.ndarray) -> None:
        """Put the simulator in a flattened MuJoCo state (a frame of a ``states`` dataset)."""
        self.env.set_state(np.asarray(state))
        self.inner.sim.forward()

    def box(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Centre and half-extents [m] of an entity's world box, or of a region's site."""
        if name in self._regions:
            site, _ = self._regions[name]
            xmat = self.data.site_xmat[site].reshape(3, 3)
            return self.data.site_xpos[site].copy(), np.abs(xmat) @ self.model.site_size[site]
        return geometry.aabb(self.model, self.data, self._geoms[name])

    def orientation(self, name: str) -> np.ndarray:
        """World orientation (w, x, y, z) of an entity's body, or of a region's site."""
        if name in self._regions:
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, self.data.site_xmat[self._regions[name][0]])
            return quat
        return self.data.xquat[self.inner.obj_body_id[name]].copy()

    def entities(self) -> list[Entity]:
        """Every entity the side channel reports (module docstring), as the simulator has it now."""
        out = []
        for n in self.names:
            centre, half = self.box(n)
            fixed = n in self.fixtures
            out.append(Entity(n, "fixture" if fixed else "object", centre, self.orientation(n), half,
                              "none" if fixed else "free", shape_of(self._shapes.get(n)), self.category[n]))
        for name in self._sent:
            centre, half = self.box(name)
            out.append(Entity(name, "region", centre, self.orientation(name), half, "none", None,
                              self.category[self._regions[name][1]]))
        return out

    def clauses(self, goal: list[tuple] | None = None) -> list[dict]:
        """The placements of the goal (by default the problem's) as side-channel clauses."""
        return [{"object": args[0], "destination": self.entity_name(args[1]), "relation": pred}
                for pred, *args in self.placements(goal)]

    def placements(self, goal: list[tuple] | None = None) -> list[tuple]:
        """The goal's (by default the problem's) placement predicates, ``(relation, object,
        BDDL target)``, in its order."""
        return [p for p in (self.goal if goal is None else goal) if p[0] in ("on", "in") and len(p) == 3]

    def holds(self, predicate: tuple) -> bool:
        """Whether a BDDL predicate (``("on", object, target)`` and the like) holds now."""
        return bool(self.inner._eval_predicate(list(predicate)))

    def entity_name(self, target: str) -> str:
        """The side channel's name of a BDDL goal target: a region's entity, else the target."""
        return self._site_entity.get(target, target)

    def put(self, obj: str, destination: str) -> None:
        """Move a movable object (still) to just above its destination entity's box, centred on
        it: on a support its bottom 1 cm above the top (a region of the host surface: above the
        surface), in a container region at the region's centre."""
        centre, half = self.box(obj)
        d_centre, d_half = self.box(destination)
        target = d_centre.copy()
        parent = self._regions[destination][1] if destination in self._regions else None
        if parent is not None and parent not in self.names:
            target[2] = self.surface_top() + half[2] + 0.01
        elif parent is None or d_half[2] < half[2]:
            target[2] = d_centre[2] + d_half[2] + half[2] + 0.01
        self._set_free(obj, self.data.xpos[self.inner.obj_body_id[obj]] + (target - centre))

    def _set_free(self, obj: str, pos: np.ndarray) -> None:
        joint = self.inner.get_object(obj).joints[-1]
        quat = self.data.xquat[self.inner.obj_body_id[obj]].copy()
        self.inner.sim.data.set_joint_qpos(joint, np.concatenate([pos, quat]))
        self.inner.sim.data.set_joint_qvel(joint, np.zeros(6))
        self.inner.sim.forward()

    def grounding(self, episode: str, step: int) -> SideChannel:
        """The oracle side channel of the current state."""
        self.inner.sim.forward()   # the kinematics of the state reached (a step leaves its last substep's start)
        pos, quat, fingers = self.tcp()
        clauses = [Clause(c["object"], c["destination"], relation=c["relation"]) for c in self.clauses()]
        return SideChannel.of(pos, quat, float(fingers[0] - fingers[1]), self.entities(), clauses, episode, step)

    def side_channel(self, episode: str, step: int) -> dict:
        """`grounding`'s ``reguide/*`` keys."""
        return self.grounding(episode, step).to_wire()

    # -- helpers --------------------------------------------------------------------------

    def _bind(self) -> None:
        """Read the current model (ids, geoms, region sites) and apply the render settings."""
        sim = self.inner.sim
        self.model: mujoco.MjModel = sim.model._model
        self.data: mujoco.MjData = sim.data._data
        self._bodies = {n: self._subtree(self.inner.obj_body_id[n]) for n in self.names}
        self._geoms = {n: self._collision_geoms(b) for n, b in self._bodies.items()}
        goal_targets = {a for _, *args in self.goal for a in args[1:]}
        self._regions, self._site_entity, self._sent = {}, {}, []   # every declared region; those sent
        for i in range(self.model.nsite):
            site = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_SITE, i)
            region = self._declared_regions.get(site)
            name = region and region_entity_name(region["target"], site)
            if name:
                self._regions[name] = (i, region["target"])
                self._site_entity[site] = name
                if region["target"] in self.names or site in goal_targets:
                    self._sent.append(name)   # the host surface's regions only where the goal names them
        context = sim._render_context_offscreen
        if context is not None:
            if self.render.multisamples is not None and self.model.vis.quality.offsamples != self.render.multisamples:
                self.model.vis.quality.offsamples = self.render.multisamples
                context._set_mujoco_context_and_buffers()   # the sample count is read when a context is made
            context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = self.render.reflection

    def _subtree(self, root: int) -> set[int]:
        parent = self.model.body_parentid
        out = set()
        for b in range(self.model.nbody):
            a = b
            while a not in (0, root):
                a = int(parent[a])
            if a == root:
                out.add(b)
        return out

    def _collision_geoms(self, bodies: set[int]) -> np.ndarray:
        inside = np.isin(self.model.geom_bodyid, list(bodies))
        collides = (self.model.geom_contype != 0) | (self.model.geom_conaffinity != 0)
        geoms = np.flatnonzero(inside & collides)
        return geoms if len(geoms) else np.flatnonzero(inside)
