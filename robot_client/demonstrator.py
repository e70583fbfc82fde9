"""The twin's scripted demonstrator, in joint space as an xArm6 teleoperation would record it:
Cartesian waypoints of the tool (hover, descend, close, lift, carry, lower, open, retreat; for a
push: close, set down behind the object, push along the line to the zone, back off), followed
at a bounded tool speed, each tick's tool pose turned into absolute joint targets by inverse
kinematics on the arm's own model (`proxy.guidance.kinematics.Chain`, from the previous tick's
answer). Every target also passes the safety layer, as the client's do.

It reads the twin's state (privileged, as an operator sees the table). Each demonstration draws
its own habits (hover height, speed, grasp offsets), so that the statistics mined from them
have spread. `record` writes demonstrations in the CSV table layout `reguide-stats mine` reads:
per frame the tool pose in ReGuide's convention, the opening, the 7-D action (six joint targets
and the gripper, 0 open, 1 closed) and every entity's box centre and orientation.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from . import tasks as T
from . import xarm6
from .loop import TICK, tool_pose
from .safety import SafetyLayer
from .twin import TwinArm, arm_spec

MAX_TICKS = 400
VERSION = 1
"""Bumped whenever what the demonstrator does changes: the twin backbone's cached training set
is rebuilt for another version."""


@dataclass(frozen=True)
class Habits:
    hover: float       # [m] over the grasp point
    speed: float       # [m/s] of the tool along the path
    lift: float        # [m] of the carry over the table
    jitter: np.ndarray  # [m] grasp offset (x, y) in the object's frame
    release: np.ndarray  # [m] release offset (x, y) from the destination's centre

    @staticmethod
    def draw(rng: np.random.Generator) -> Habits:
        return Habits(float(rng.uniform(0.07, 0.11)), float(rng.uniform(0.12, 0.18)), float(rng.uniform(0.12, 0.17)),
                      rng.normal(0, 0.003, 2), rng.normal(0, 0.01, 2))


class Demonstrator:
    """Joint targets for one task on the twin `arm` (stepped by the caller, 0.1 s a tick)."""

    def __init__(self, arm: TwinArm, task: T.TwinTask, rng: np.random.Generator) -> None:
        self.arm, self.task, self.rng = arm, task, rng
        self.habits = Habits.draw(rng)
        self.chain = _chain(tuple(arm.limits))
        self.safety = SafetyLayer(arm.limits)
        self.q = np.asarray(arm.get_servo_angle()[1][:6])   # the last target sent: where IK starts from

    # -- what it sees ------------------------------------------------------------------------

    def box(self, name: str) -> tuple[np.ndarray, np.ndarray, float]:
        """Centre [m], world half extents [m] and yaw [rad] of an entity."""
        return box(self.arm, name)

    def tool(self) -> np.ndarray:
        """[m] The tool centre point now."""
        return xarm6.tool_frame(self.arm.get_servo_angle()[1][:6])[:3, 3]

    # -- the plan ----------------------------------------------------------------------------

    def actions(self) -> Iterator[np.ndarray]:
        if self.task.relation == "push_toward":
            yield from self._push()
        else:
            yield from self._pick_place()

    def _pick_place(self) -> Iterator[np.ndarray]:
        h = self.habits
        centre, half, yaw = self.box(self.task.object)
        spec = T.OBJECTS[self.task.object]
        grasp_yaw = yaw if spec.shape == "box" else 0.0
        offset = Rotation.from_euler("z", yaw).apply(np.r_[h.jitter, 0.0])
        grasp = centre + offset
        grasp[2] = max(centre[2], 0.02)
        here = self.tool()
        yield from self._go(np.r_[here[:2], max(here[2], h.lift)], 0.0, 0.0)
        yield from self._go(grasp + [0, 0, h.hover], grasp_yaw, 0.0)
        yield from self._go(grasp, grasp_yaw, 0.0, slow=True)
        yield from self._hold(grasp, grasp_yaw, 1.0, 6)
        yield from self._go(np.r_[grasp[:2], h.lift], grasp_yaw, 1.0)
        dest, dhalf, _ = self.box(self.task.destination)
        carried = grasp[2] - (centre[2] - half[2])          # tool over the object's bottom
        place = np.r_[dest[:2] + np.clip(h.release, -0.5 * dhalf[:2], 0.5 * dhalf[:2]),
                      dest[2] + dhalf[2] + carried + 0.012]
        yield from self._go(np.r_[place[:2], h.lift], grasp_yaw, 1.0)
        yield from self._go(place, grasp_yaw, 1.0, slow=True)
        yield from self._hold(place, grasp_yaw, 0.0, 6)
        yield from self._go(place + [0, 0, 0.08], grasp_yaw, 0.0)

    def _push(self) -> Iterator[np.ndarray]:
        h = self.habits
        centre, half, _ = self.box(self.task.object)
        goal, _, _ = self.box(self.task.destination)
        line = goal[:2] - centre[:2]
        u = line / max(float(np.linalg.norm(line)), 1e-6)
        reach = float(np.max(half[:2])) + 0.03
        behind = centre[:2] - u * reach
        low = max(centre[2] - 0.3 * half[2], 0.015)
        yaw = math.atan2(u[1], u[0])     # the fingers' closing axis across the line
        here = self.tool()
        yield from self._hold(here, 0.0, 1.0, 4)
        yield from self._go(np.r_[here[:2], max(here[2], centre[2] + half[2] + h.hover)], 0.0, 1.0)
        yield from self._go(np.r_[behind, centre[2] + half[2] + h.hover], yaw, 1.0)
        yield from self._go(np.r_[behind, low], yaw, 1.0, slow=True)
        for _ in range(60):
            centre, half, _ = self.box(self.task.object)
            remaining = float(np.dot(goal[:2] - centre[:2], u))
            if remaining < 0.01:
                break
            ahead = centre[:2] - u * (float(np.max(half[:2])) + 0.012) + u * min(remaining, 0.03)
            yield from self._go(np.r_[ahead, low], yaw, 1.0, slow=True, max_ticks=3)
        yield from self._go(np.r_[self.tool()[:2] - 0.04 * u, low + 0.06], yaw, 1.0)

    # -- motion ------------------------------------------------------------------------------

    def _target(self, pos: np.ndarray, yaw: float, grip: float) -> np.ndarray:
        res = self.chain.ik(np.asarray(pos, dtype=float), Rotation.from_euler("z", yaw).as_matrix(), self.q)
        q = res.q if res.ok else self.q
        verdict = self.safety.check(self.q, q)
        self.q = verdict.q
        return np.r_[self.q, grip]

    def _go(self, goal, yaw: float, grip: float, slow: bool = False, max_ticks: int = 80) -> Iterator[np.ndarray]:
        """Along the straight line to `goal` at this demonstration's speed (a third of it near
        contact), the yaw turned on the way; ends once the tool is within 4 mm."""
        goal = np.asarray(goal, dtype=float)
        step = self.habits.speed * TICK / (3.0 if slow else 1.0)
        start_yaw = self._target_yaw()
        turn = (yaw - start_yaw + math.pi / 2) % math.pi - math.pi / 2   # the nearer half turn
        origin = self.tool()
        path = goal - origin
        n = max(1, math.ceil(float(np.linalg.norm(path)) / step))
        for k in range(1, n + 1):
            yield self._target(origin + path * k / n, start_yaw + turn * k / n, grip)
        for _ in range(max_ticks):
            if np.linalg.norm(goal - self.tool()) < 0.004:
                return
            yield self._target(goal, start_yaw + turn, grip)

    def _hold(self, pos, yaw: float, grip: float, ticks: int) -> Iterator[np.ndarray]:
        for _ in range(ticks):
            yield self._target(pos, yaw, grip)

    def _target_yaw(self) -> float:
        """[rad] The tool's yaw at the last target sent."""
        _, quat = tool_pose(self.q)
        w, x, y, z = quat
        return float(Rotation.from_quat([x, y, z, w]).as_euler("ZYX")[0])


@functools.lru_cache(maxsize=4)
def _chain(limits: tuple):
    """The arm's kinematic chain for the demonstrator's inverse kinematics (compiled once)."""
    from proxy.guidance.kinematics import Chain

    return Chain(arm_spec(limits, fingers=False).compile(), "tcp", [f"joint{k}" for k in range(1, 7)])


def box(arm: TwinArm, name: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre [m], world-axis half extents [m] and yaw [rad] of a twin entity."""
    spec = T.OBJECTS.get(name) or T.DESTINATIONS[name]
    with arm.lock:
        bid = mujoco.mj_name2id(arm.model, mujoco.mjtObj.mjOBJ_BODY, name)
        centre = arm.data.xpos[bid].copy()
        rot = arm.data.xmat[bid].reshape(3, 3).copy()
    local = np.array(spec.size if spec.shape == "box" else (spec.size[0], spec.size[0], spec.size[1]))
    half = np.abs(rot) @ local
    return centre, half, float(math.atan2(rot[1, 0], rot[0, 0]))


def placed(arm: TwinArm, task: T.TwinTask) -> bool:
    """The task's goal: the object's centre over the destination's area (for a push, its
    centre within the zone), resting, and the gripper not holding it (open, for a placement)."""
    centre, half, _ = box(arm, task.object)
    dest, dhalf, _ = box(arm, task.destination)
    over = bool(np.all(np.abs(centre[:2] - dest[:2]) <= dhalf[:2]))
    if task.relation == "push_toward":
        return over
    resting = centre[2] - half[2] <= dest[2] + dhalf[2] + 0.01
    released = arm.get_gripper_position()[1] > 0.5 * xarm6.GRIPPER_OPEN_PULSE
    return over and resting and released


@dataclass
class TwinDemo:
    task: T.TwinTask
    seed: int
    success: bool
    frames: dict    # time, ee_pos, ee_quat, gripper, actions, entity_pos, entity_quat
    entities: list[dict]


def demonstrate(task: T.TwinTask, seed: int, images: int | None = None) -> TwinDemo:
    """One demonstration of `task` from the layout of `seed`, the twin stepped in lockstep; with
    `images`, both cameras as the policy sees them (`camera.policy_image` at that size) and the
    state it is served (six joints, the opening as a fraction) are kept per frame too."""
    objects = T.draw(task, seed)
    arm = TwinArm(objects, realtime=False)
    cameras = None
    if images:
        from .camera import TwinCamera, policy_image

        cameras = [TwinCamera(arm, "base"), TwinCamera(arm, "wrist")]
    arm.motion_enable(True)
    arm.set_mode(6)
    arm.set_state(0)
    arm.set_gripper_enable(True)
    arm.advance(0.3)   # let the objects settle
    names = [o.name for o in objects]
    rows = {k: [] for k in ("time", "ee_pos", "ee_quat", "gripper", "actions", "entity_pos", "entity_quat")}
    if cameras:
        rows |= {"images": [], "state": []}
    entities = entity_metadata(arm, objects)
    demo = Demonstrator(arm, task, np.random.default_rng(seed + 1))
    t = 0.0
    for action in demo.actions():
        q = np.asarray(arm.get_servo_angle()[1][:6])
        pos, quat = tool_pose(q)
        rows["time"].append(t)
        rows["ee_pos"].append(pos)
        rows["ee_quat"].append(quat)
        rows["gripper"].append(xarm6.gripper_opening(arm.get_gripper_position()[1]))
        if cameras:
            rows["images"].append([policy_image(c.read().rgb, images) for c in cameras])
            rows["state"].append(np.r_[q, rows["gripper"][-1] / xarm6.GRIPPER_STROKE])
        rows["actions"].append(action)
        centres, quats = [], []
        for n in names:
            c, _, yaw = box(arm, n)
            centres.append(c)
            quats.append([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
        rows["entity_pos"].append(centres)
        rows["entity_quat"].append(quats)
        arm.set_servo_angle(angle=list(action[:6]), speed=demo.safety.max_speed, wait=False)
        arm.set_gripper_position(xarm6.gripper_pulse(action[6]), wait=False)
        arm.advance(TICK)
        t += TICK
        if len(rows["time"]) >= MAX_TICKS:
            break
    arm.advance(0.5)
    ok = placed(arm, task)
    arm.disconnect()
    for c in cameras or ():
        c.close()
    frames = {k: np.asarray(v, dtype=np.uint8 if k == "images" else float) for k, v in rows.items()}
    return TwinDemo(task, seed, ok, frames, entities)


def entity_metadata(arm: TwinArm, objects) -> list[dict]:
    """Each entity as the statistics and the side channel describe it."""
    out = []
    for o in objects:
        centre, half, _ = box(arm, o.name)
        size = np.array(o.size if o.shape == "box" else (o.size[0], o.size[0], o.size[1]))
        meta = {"name": o.name, "kind": "fixture" if o.fixture else "object", "type": o.name,
                "joint": "none" if o.fixture else "free", "half_extents": half.tolist(),
                "half_extents_local": size.tolist(), "shape": T.shape(o)}
        if o.fixture:
            meta["class"] = T.CLASSES[o.name]
            top = centre[2] + half[2] + T.REGION_HEIGHT
            meta["regions"] = {T.REGION: [[*centre[:2], top], [half[0], half[1], T.REGION_HEIGHT]]}
        out.append(meta)
    return out


def successful(task: T.TwinTask, per_task: int, images: int | None = None, on_demo=None) -> Iterator[TwinDemo]:
    """The first `per_task` successful demonstrations of `task` (from its demonstration seeds,
    so that every tool gets the same ones; a failure is dropped and reported to `on_demo`)."""
    k = n = 0
    while k < per_task:
        d = demonstrate(task, T.demo_seed(task, n), images)
        n += 1
        if on_demo is not None:
            on_demo(d)
        if d.success:
            k += 1
            yield d
        if n > 3 * per_task:
            raise RuntimeError(f"task {task.name}: only {k} of {n} demonstrations succeeded")


def record(path: Path, tasks: list[T.TwinTask], per_task: int, on_demo=None) -> list[TwinDemo]:
    """`per_task` successful demonstrations of each task (failures dropped and counted), written
    as the CSV table and its sidecar that `reguide-stats mine` reads."""
    from stats.model import Clause, Demo, EntityMeta
    from stats.readers import write_table

    kept = [d for task in tasks for d in successful(task, per_task, on_demo=on_demo)]
    demos = []
    for i, d in enumerate(kept):
        f = d.frames
        entities = tuple(EntityMeta(e["name"], e["kind"], e["type"], e["joint"], np.asarray(e["half_extents"]),
                                    np.asarray(e["half_extents_local"]), e["shape"], e.get("class"),
                                    {r: (np.asarray(c), np.asarray(h)) for r, (c, h) in e.get("regions", {}).items()})
                         for e in d.entities)
        clause = Clause(d.task.object, d.task.destination, T.REGION, d.task.relation)
        demos.append(Demo(f"demo_{i}", str(path), d.task.name, d.task.instruction, (clause,), entities, f["time"],
                          f["ee_pos"], f["ee_quat"], f["gripper"], f["actions"], f["entity_pos"], f["entity_quat"],
                          scene=d.task.scene))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_table(Path(path), demos)
    return kept
