"""Demonstrations in LIBERO's scenes, written in LIBERO's own HDF5 layout.

No LIBERO dataset is reachable here, so the statistics' LIBERO reader is tested on files made
by `record`: the scripted policy (`scripted.ScriptedPolicy`, the expert in chunks of 5, exactly
as it is served) runs a task from its stored initial states, and each successful episode is
written as LIBERO's datasets are. Each demonstration first turns the hand by a random small
rotation (`POSTURE_SPREAD`, which the expert then keeps): scripted demonstrations from the same
posture would all be alike, and the statistics' tolerances, quantiles of their spread, would be
near zero where people's are not::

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
from .client import scripted_view
from .scripted import KEY, ScriptedPolicy
from .world import IDLE, LiberoWorld, quat_to_axis_angle

IMAGE = 128
POSTURE_SPREAD = 0.4   # std of each rotation command (LIBERO's unit, 0.5 rad) over the first 4 steps


def record(cell: LiberoCell, n: int, out: Path, max_steps: int = 400, images: bool = False,
           first_trial: int = 0, max_tries: int = 50) -> dict[str, dict[str, np.ndarray]]:
    """Up to `n` successful expert demonstrations of `cell` (its placements in their order)
    from its stored states `first_trial`.., written to `out`; returns each kept demonstration's true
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
            rng = np.random.default_rng(first_trial)
            while len(truth) < n and trial < min(len(stored), first_trial + max_tries):
                demo = _episode(world, cell, stored[trial], int(seeds[trial]), max_steps, images, rng)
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


def _episode(world: LiberoWorld, cell: LiberoCell, state: np.ndarray, seed: int, max_steps: int, images: bool,
             rng: np.random.Generator) -> dict | None:
    world.reset(state, seed)
    model = world.model_xml()
    for _ in range(10):
        world.step(IDLE)
    policy = ScriptedPolicy(chunk=5)
    turn = [np.r_[np.zeros(3), np.clip(rng.normal(0.0, POSTURE_SPREAD, 3), -1, 1), -1.0] for _ in range(4)]
    pending = list(turn)
    rows: dict[str, list] = {k: [] for k in ("actions", "states", "robot_states", "obs/ee_pos", "obs/ee_ori",
                                             "obs/ee_states", "obs/gripper_states", "obs/joint_states")}
    if images:
        rows["obs/agentview_rgb"], rows["obs/eye_in_hand_rgb"] = [], []
    truth: dict[str, list] = {n: [] for n in world.names}
    joints = world.inner.robots[0]._ref_joint_pos_indexes
    for step in range(max_steps):
        world.inner.sim.forward()   # a step leaves the kinematics of its last substep's start
        pos, quat, fingers = world.tcp()
        xyzw = np.r_[quat[1:], quat[0]]
        if not pending:
            pending = list(policy.infer({KEY: scripted_view(world, cell, "record", "instructed", step)})["actions"])
        action = pending.pop(0)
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
