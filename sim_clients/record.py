"""Demonstrations on disk, in the robomimic / LIBERO HDF5 layout.

    data/                      attrs: suite names, env (JSON), total
      demo_0/                  attrs: task, instruction, suite, host, clauses, entities (JSON),
                                      seed, success, num_samples
        actions                (T, 7) float64, the commanded 7-D action
        obs/ee_pos             (T, 3)  TCP position, world [m]
        obs/ee_quat            (T, 4)  tool orientation, world, (w, x, y, z)
        obs/gripper            (T, 1)  finger opening [m]
        obs/state              (T, 8)  openpi's LIBERO state (ee pos, axis-angle, finger qpos)
        obs/entity_pos         (T, E, 3) centre of every entity's axis-aligned box, world [m], in `entities` order
        obs/entity_quat        (T, E, 4) every entity's orientation (w, x, y, z)
        obs/agentview_rgb      (T, 224, 224, 3) uint8, only with images
        obs/eye_in_hand_rgb    (T, 224, 224, 3) uint8, only with images
        first_frame            (224, 224, 3) uint8, the agent view at frame 0 (for scene retrieval)
        time                   (T,) [s]

Frame t holds the observation before action t is applied.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import h5py
import numpy as np

from . import hand
from .demonstrator import Demonstrator
from .env import InitialState, Pose, TabletopEnv
from .errors import SimInputError
from .predicates import goal_holds
from .scene import Entity, Layout
from .tasks import Task

MAX_DEMO_STEPS = 600


@dataclass(frozen=True)
class Perturbation:
    """Disturbances injected into the executed actions of a demonstration while the recorded
    action stays the demonstrator's own (DART, Laskey et al. 2017): the demonstration visits
    states a little off its path and shows how it comes back to it, which a behaviour-cloning
    policy needs once its own errors take it there. The kicks are sparse (a share `rate` of the
    moving steps, none while the hand is still) so that every phase still converges."""

    scale: float = 0.3    # std of a kick on x, y, z and yaw, action units (0.3 is 15 mm, 0.15 rad)
    rate: float = 0.15    # share of the moving steps that get a kick
    seed_offset: int = 5_000   # perturbed demonstrations start from initial states of their own
    spread: float = 1.0        # ... whose positions jitter this many times the task's placements'

    def kick(self, action: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The action executed for the demonstrator's `action`."""
        if not np.any(action[:6]) or rng.random() >= self.rate:
            return action
        out = action.copy()
        out[[0, 1, 2, 5]] += rng.normal(0.0, self.scale, 4)
        return np.clip(out, -1.0, 1.0)


@dataclass
class Demo:
    """One demonstration in memory (what a file stores for one ``demo_k``)."""

    task: str
    instruction: str
    suite: str
    host: str
    clauses: list[dict]
    entities: list[dict]
    seed: int
    success: bool
    actions: np.ndarray
    obs: dict[str, np.ndarray] = field(default_factory=dict)
    time: np.ndarray | None = None
    first_frame: np.ndarray | None = None


@lru_cache(maxsize=64)
def type_shape(kind: str, type_: str) -> dict:
    """The shape descriptor of an entity type, measured alone at rest with zero yaw."""
    env = TabletopEnv(Layout("kitchen_table", (Entity("probe", kind, type_),)))
    env.reset(InitialState({"probe": Pose.planar(0.0, 0.0)}, hand_pos=(0.3, 0.3, 0.5)), settle=False)
    return env.shape("probe")


def entity_metadata(env: TabletopEnv) -> list[dict]:
    """What a grounding module knows of each entity (side-channel fields), at the current state."""
    out = []
    for e in env.layout.entities:
        centre, half = env.box(e.name)
        meta = {"name": e.name, "kind": e.kind, "type": e.type, "joint": "free" if e.movable else "none",
                "half_extents": half.tolist(), "half_extents_local": e.spec.half_extents.tolist(),
                "shape": type_shape(e.kind, e.type)}
        if e.kind == "fixture":
            meta["class"] = e.type
            meta["regions"] = {r: [c.tolist(), h.tolist()] for r in e.spec.regions
                               for c, h in [env.region_box(e.name, r)]}
        out.append(meta)
    return out


def demonstrate(task: Task, seed: int, images: bool = False, env: TabletopEnv | None = None,
                perturb: Perturbation | None = None) -> Demo:
    """Run the scripted demonstrator on `task` from its initial state `seed`; with `perturb`,
    the executed actions are disturbed and the recorded ones are the demonstrator's."""
    env = env if env is not None and env.layout == task.layout else TabletopEnv(task.layout)
    env.reset(task.sample(seed, 1.0 if perturb is None else perturb.spread))
    rng = np.random.default_rng(seed + 7_919)
    kicks = np.random.default_rng(seed + 104_729)
    names = [e.name for e in task.entities]
    rows: dict[str, list] = {k: [] for k in ("ee_pos", "ee_quat", "gripper", "state", "entity_pos", "entity_quat")}
    if images:
        rows |= {"agentview_rgb": [], "eye_in_hand_rgb": []}
    actions, times = [], []
    entities = entity_metadata(env)
    first_frame = env.render("agentview")
    for action in Demonstrator(env, task, rng).actions():
        _observe(env, names, rows, images)
        actions.append(action)
        times.append(env.time)
        env.step(action if perturb is None else perturb.kick(action, kicks))
        if len(actions) >= MAX_DEMO_STEPS:
            break
    for _ in range(5):  # let go and let the object settle before judging
        env.step(np.r_[np.zeros(6), -1.0])
    return Demo(task.name, task.instruction, task.suite, task.host, [c.__dict__ for c in task.clauses], entities, seed,
                bool(goal_holds(env, task.clauses)), np.asarray(actions),
                {k: np.asarray(v) for k, v in rows.items()}, np.asarray(times), first_frame)


def demonstrations(tasks: list[Task], per_task: int, images: bool = False, keep_failures: bool = False,
                   on_demo=None, first_index: int = 0, perturb: Perturbation | None = None):
    """The training demonstrations, task by task: `per_task` successful ones each (every
    failure counted and dropped), from the fixed seeds ``10000 * task index + k``, so that every
    tool that regenerates them gets the same ones (the index of ``tasks[j]`` is
    ``first_index + j``: a worker that makes one task's demonstrations passes that task's index).
    With `perturb`, perturbed ones from the seeds ``10000 * task index + perturb.seed_offset + k``.
    Yields `Demo`s; `on_demo(demo, failed)` is called after each."""
    base = 0 if perturb is None else perturb.seed_offset
    for i, task in enumerate(tasks, start=first_index):
        kept, seed = 0, 0
        while kept < per_task:
            demo = demonstrate(task, seed=10_000 * i + base + seed, images=images, perturb=perturb)
            seed += 1
            if demo.success or keep_failures:
                kept += 1
                if on_demo is not None:
                    on_demo(demo, False)
                yield demo
            elif on_demo is not None:
                on_demo(demo, True)
            if seed > 3 * per_task:
                raise RuntimeError(f"task {task.name}: only {kept} of {seed} demonstrations succeeded")


def _observe(env: TabletopEnv, names: list[str], rows: dict, images: bool) -> None:
    rot = env.hand.rotation(env.data).as_quat()  # (x, y, z, w)
    rows["ee_pos"].append(env.hand.pos(env.data))
    rows["ee_quat"].append(np.r_[rot[3], rot[:3]])
    rows["gripper"].append([env.hand.gripper(env.data)])
    rows["state"].append(env.proprio())
    rows["entity_pos"].append([env.box(n)[0] for n in names])
    rows["entity_quat"].append([env.pose(n).quat for n in names])
    if images:
        rows["agentview_rgb"].append(env.render("agentview"))
        rows["eye_in_hand_rgb"].append(env.render("wrist"))


def write(path: Path, demos: list[Demo]) -> None:
    """Write demonstrations to an HDF5 file (replacing it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["total"] = sum(len(d.actions) for d in demos)
        data.attrs["env"] = json.dumps({"control_hz": hand.CONTROL_HZ, "pos_scale": hand.POS_SCALE,
                                        "rot_scale": hand.ROT_SCALE, "simulator": "reguide-mujoco"})
        for k, d in enumerate(demos):
            g = data.create_group(f"demo_{k}")
            for key in ("task", "instruction", "suite", "host"):
                g.attrs[key] = getattr(d, key)
            g.attrs["clauses"] = json.dumps(d.clauses)
            g.attrs["entities"] = json.dumps(d.entities)
            g.attrs["seed"] = d.seed
            g.attrs["success"] = d.success
            g.attrs["num_samples"] = len(d.actions)
            g.create_dataset("actions", data=d.actions)
            g.create_dataset("time", data=d.time)
            if d.first_frame is not None:
                g.create_dataset("first_frame", data=d.first_frame, compression="gzip", compression_opts=4)
            obs = g.create_group("obs")
            for key, value in d.obs.items():
                kwargs = {"compression": "gzip", "compression_opts": 4} if value.dtype == np.uint8 else {}
                obs.create_dataset(key, data=value, **kwargs)


def read(path: Path) -> list[Demo]:
    """Read every demonstration of a file written by `write`."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no demonstrations file at {path}")
    demos = []
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise SimInputError(f"{path}: no 'data' group (not a robomimic/LIBERO-style demonstrations file)")
        keys = sorted(f["data"].keys(), key=lambda k: int(k.split("_")[-1]))
        for key in keys:
            g = f["data"][key]
            demos.append(Demo(
                task=str(g.attrs["task"]), instruction=str(g.attrs["instruction"]), suite=str(g.attrs["suite"]),
                host=str(g.attrs["host"]), clauses=json.loads(g.attrs["clauses"]),
                entities=json.loads(g.attrs["entities"]), seed=int(g.attrs["seed"]), success=bool(g.attrs["success"]),
                actions=g["actions"][()], obs={k: v[()] for k, v in g["obs"].items()}, time=g["time"][()],
                first_frame=g["first_frame"][()] if "first_frame" in g else None))
    return demos
