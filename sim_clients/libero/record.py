"""Demonstrations in LIBERO's scenes, written in LIBERO's own HDF5 layout.

No LIBERO dataset is reachable here, so the statistics' LIBERO reader is tested on files made
by `record`: the scripted `expert.Expert` runs a task from its stored initial states, and each
successful episode is written as LIBERO's datasets are::

    data                      attrs: problem_info (JSON), env_args (JSON), bddl_file_name,
                                     macros_image_convention, num_demos, total
    data/demo_N               attrs: num_samples, init_state, model_file (the MJCF, fixtures placed)
    data/demo_N/actions       (T, 7)   the OSC delta commands
    data/demo_N/states        (T, S)   the flattened MuJoCo state before each action
    data/demo_N/robot_states  (T, 9)   fingers (2), TCP position (3), TCP quaternion (x, y, z, w)
    data/demo_N/rewards, dones (T,)
    data/demo_N/obs/{ee_pos, ee_ori, ee_states, gripper_states, joint_states}
    data/demo_N/obs/{agentview_rgb, eye_in_hand_rgb}  (T, 128, 128, 3), with images=True

LIBERO stores no object poses; `record` returns them (per demonstration, per entity, the box
centre at each frame), so a test can hold the replay reader to them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .cells import LiberoCell, bddl_path, initial_states
from .expert import Expert
from .world import IDLE, LiberoWorld, quat_to_axis_angle

IMAGE = 128


def record(cell: LiberoCell, n: int, out: Path, max_steps: int = 400, images: bool = False,
           first_trial: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """Up to `n` successful expert demonstrations of `cell` (one clause, its first) from its
    stored states `first_trial`.., written to `out`; returns each kept demonstration's true
    entity box centres, ``{demo: {entity: (T, 3)}}``."""
    import h5py

    world = LiberoWorld(bddl_path(cell), camera_size=IMAGE, cameras=images)
    stored, seeds = initial_states(cell)
    truth: dict[str, dict[str, np.ndarray]] = {}
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with h5py.File(out, "w") as f:
            data = f.create_group("data")
            total, trial = 0, first_trial
            while len(truth) < n and trial < len(stored):
                demo = _episode(world, stored[trial], int(seeds[trial]), max_steps, images)
                trial += 1
                if demo is None:
                    continue
                name = f"demo_{len(truth)}"
                g = data.create_group(name)
                for key, value in demo["arrays"].items():
                    g.create_dataset(key, data=value, compression="gzip" if key.startswith("obs/") else None)
                g.attrs["num_samples"] = len(demo["arrays"]["actions"])
                g.attrs["init_state"] = demo["arrays"]["states"][0]
                g.attrs["model_file"] = demo["model"]
                truth[name] = demo["truth"]
                total += len(demo["arrays"]["actions"])
            data.attrs["problem_info"] = json.dumps({"problem_name": world.inner.parsed_problem["problem_name"],
                                                     "domain_name": "robosuite",
                                                     "language_instruction": world.instruction})
            data.attrs["env_args"] = json.dumps({"type": 1, "env_name": cell.anchor.split("/")[-1],
                                                 "bddl_file": str(bddl_path(cell)),
                                                 "env_kwargs": {"control_freq": 20, "camera_heights": IMAGE,
                                                                "camera_widths": IMAGE}})
            data.attrs["bddl_file_name"] = str(bddl_path(cell))
            data.attrs["macros_image_convention"] = "opengl"
            data.attrs["num_demos"] = len(truth)
            data.attrs["total"] = total
    finally:
        world.close()
    return truth


def _episode(world: LiberoWorld, state: np.ndarray, seed: int, max_steps: int, images: bool) -> dict | None:
    world.reset(state, seed)
    model = world.model_xml()
    for _ in range(10):
        world.step(IDLE)
    clause = world.clauses()[0]
    expert = Expert(dest_inside=clause["relation"] == "in")
    rows: dict[str, list] = {k: [] for k in ("actions", "states", "robot_states", "obs/ee_pos", "obs/ee_ori",
                                             "obs/ee_states", "obs/gripper_states", "obs/joint_states")}
    if images:
        rows["obs/agentview_rgb"], rows["obs/eye_in_hand_rgb"] = [], []
    truth: dict[str, list] = {n: [] for n in world.names}
    joints = world.inner.robots[0]._ref_joint_pos_indexes
    for _ in range(max_steps):
        world.inner.sim.forward()   # a step leaves the kinematics of its last substep's start
        pos, quat, fingers = world.tcp()
        xyzw = np.r_[quat[1:], quat[0]]
        action = expert.step(pos, world.box(clause["object"]), world.box(clause["destination"]))
        rows["states"].append(world.state())
        rows["actions"].append(action)
        rows["robot_states"].append(np.r_[fingers, pos, xyzw])
        rows["obs/ee_pos"].append(pos)
        rows["obs/ee_ori"].append(quat_to_axis_angle(xyzw))
        rows["obs/ee_states"].append(np.r_[pos, quat_to_axis_angle(xyzw)])
        rows["obs/gripper_states"].append(fingers)
        rows["obs/joint_states"].append(world.data.qpos[joints].copy())
        if images:
            shot = world.images()
            rows["obs/agentview_rgb"].append(shot["agentview"])
            rows["obs/eye_in_hand_rgb"].append(shot["robot0_eye_in_hand"])
        for n in world.names:
            truth[n].append(world.box(n)[0])
        world.step(action)
        if world.success():
            break
    else:
        return None
    arrays = {k: np.asarray(v) for k, v in rows.items()}
    t = len(arrays["actions"])
    arrays["rewards"] = np.r_[np.zeros(t - 1), 1.0]
    arrays["dones"] = arrays["rewards"].astype(np.uint8)
    return {"arrays": arrays, "model": model, "truth": {n: np.asarray(v) for n, v in truth.items()}}
