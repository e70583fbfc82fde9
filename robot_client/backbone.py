"""The twin's stand-in backbone: the project's learned visuomotor network
(`sim_clients.backbones.visuomotor`) trained on the twin's demonstrations with joint actions.

What changes from the simulated world is only what the robot is: the state is the xArm6's
(six joints and the gripper's opening as a fraction, read as is: ``state_layout="plain"``), the
actions are absolute joint targets and the gripper (0 open, 1 closed), the six joint columns
predicted relative to the current joints (``relative_actions=6``, as openpi's delta-action
transforms train pi0 on DROID) and served absolute, unclipped (the safety layer bounds them).
Images are the policy's view of both cameras (`camera.policy_image`). The training set is the
same demonstrations `reguide-robot record` writes (the same seeds), rendered and cached.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import tasks as T

WORLD = "xarm6-twin"


def manifest(tasks: list[str], per_task: int, image_size: int, horizon: int, val_fraction: float) -> dict:
    """What a cached training set was built from (reused only for the same)."""
    from .demonstrator import VERSION

    return {"world": WORLD, "tasks": tasks, "per_task": per_task, "image_size": image_size, "horizon": horizon,
            "val_fraction": val_fraction, "demonstrator": VERSION}


def _task_frames(job: tuple) -> dict:
    """One task's demonstrations as frames (in a worker process)."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from .demonstrator import successful

    name, index, per_task, image_size, horizon = job
    out = {k: [] for k in ("images", "states", "chunks", "k")}
    for k, d in enumerate(successful(T.TRAIN[name], per_task, images=image_size)):
        actions = d.frames["actions"].astype(np.float32)
        padded = np.concatenate([actions, np.repeat(actions[-1:], horizon, axis=0)])
        out["images"].append(d.frames["images"])
        out["states"].append(d.frames["state"].astype(np.float32))
        out["chunks"].append(np.stack([padded[t:t + horizon] for t in range(len(actions))]))
        out["k"].append(np.full(len(actions), k))
    return {k: np.concatenate(v) for k, v in out.items()} | {"task": index}


def build(tasks: list[str], per_task: int, image_size: int = 96, horizon: int = 16, val_fraction: float = 0.1,
          workers: int = 2):
    """The frame set of the twin's training demonstrations (the last `val_fraction` of each
    task's held out), rendered in `workers` processes."""
    from sim_clients.backbones.visuomotor.data import assemble, render

    jobs = [(name, i, per_task, image_size, horizon) for i, name in enumerate(tasks)]
    parts = render(_task_frames, jobs, workers, "rendering the twin's demonstrations")
    return assemble(parts, per_task, 0, val_fraction, tuple(T.TRAIN[n].instruction for n in tasks),
                    manifest(tasks, per_task, image_size, horizon, val_fraction))


MODEL = {"state_layout": "plain", "relative_actions": 6, "clip_actions": False}
"""What the twin's network is told of the robot (see the module's docstring)."""


def train(out: Path, tasks: list[str], per_task: int, epochs: int, image_size: int = 96, horizon: int = 16,
          device: str = "cpu", workers: int = 2, resume: bool = False, batch_size: int = 64, lr: float = 3e-4):
    """Render (or reuse the cache in `out`) and train; returns the history."""
    from sim_clients.backbones.visuomotor import data
    from sim_clients.backbones.visuomotor.train import NEUTRAL, TrainConfig, Trainer, with_device

    frames = data.cached(Path(out) / data.CACHE, manifest(tasks, per_task, image_size, horizon, 0.1),
                         lambda: build(tasks, per_task, image_size, horizon, 0.1, workers))
    cfg = with_device(TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, **NEUTRAL), device)  # the twin's recipe
    return Trainer(frames, out, cfg, resume=resume, **MODEL).run()
