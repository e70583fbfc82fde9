"""The proxy's fitted segmenter for this repository's world (``reguide-sim fit-detector``): the
demonstrations of a statistics file's recording replayed frame by frame in the simulator (every
entity at its recorded pose, the hand at its recorded pose and opening), each frame rendered as
the client sends it, and its pixels labelled by the recorded poses projected through the client
profile's calibrated camera (`proxy.derive.fitting`): no segmentation render, no simulator
state but what the demonstrations recorded.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from proxy.derive.fitting import Frame, declared, fit, frame
from stats.model import Demo
from stats.readers import read

from .env import InitialState, Pose, TabletopEnv
from .progress import bar
from .tasks import get_task


def _pose(env: TabletopEnv, demo: Demo, t: int) -> None:
    """The simulator at frame `t` of `demo` as recorded: every entity turned as recorded and moved
    so that the centre of its box is the recorded one (`entity_pos` is the box's centre, which
    `record` reads as `TabletopEnv.box`; a body's origin is elsewhere, an object's at the bottom
    of its footprint), the hand at its recorded pose and opening."""
    import mujoco

    poses = {e.name: Pose(tuple(demo.entity_pos[t, i]), tuple(demo.entity_quat[t, i]))
             for i, e in enumerate(demo.entities)}
    env.reset(InitialState(poses, tuple(demo.ee_pos[t])), settle=False)
    # the origins now stand at the recorded centres: move each by its box's offset from its origin
    moved = {e.name: Pose(tuple(2 * demo.entity_pos[t, i] - env.box(e.name)[0]), tuple(demo.entity_quat[t, i]))
             for i, e in enumerate(demo.entities)}
    env.reset(InitialState(moved, tuple(demo.ee_pos[t])), settle=False)
    q = demo.ee_quat[t]
    env.hand.set_pose(env.data, demo.ee_pos[t], Rotation.from_quat(np.r_[q[1:], q[0]]), float(demo.gripper[t]))
    mujoco.mj_forward(env.model, env.data)


def frames(demos: list[Demo], profile, labels, per_demo: int = 3) -> Iterator[Frame]:
    """`per_demo` frames of each demonstration, the first included, as the profile's base camera
    sends them."""
    camera = profile.camera("base")
    envs: dict[str, TabletopEnv] = {}
    for demo in demos:
        task = get_task(demo.task)
        env = envs.get(demo.task) or envs.setdefault(demo.task, TabletopEnv(task.layout))
        for k, t in enumerate(np.linspace(0, len(demo.time) - 1, per_demo).astype(int)):
            _pose(env, demo, int(t))
            yield frame(demo, int(t), env.render("agentview"), camera, profile.support_height, demo.ee_pos[t],
                        demo.ee_quat[t], profile.hand_box, labels, first=k == 0)


def fit_detector(demos_path: str | Path, out: str | Path, profile, per_task: int = 50, per_demo: int = 4,
                 epochs: int = 12) -> dict:
    """Fit the segmenter on `per_task` demonstrations of each task of the file (`per_demo`
    frames each) and write it to the folder `out`; returns a summary (labels, frames, the
    median residual per label)."""
    by_task: dict[str, list[Demo]] = defaultdict(list)
    for d in read(demos_path):
        if len(by_task[d.task]) < per_task:
            by_task[d.task].append(d)
    chosen = [d for ds in by_task.values() for d in ds]
    labels = declared(chosen)
    samples = []
    with bar(len(chosen) * per_demo, "rendering the demonstrations") as progress:
        for sample in frames(chosen, profile, labels, per_demo):
            samples.append(sample)
            progress.update()
    return {**fit(samples, labels, out, epochs, log=lambda line: print(line, flush=True)), "demos": len(chosen)}
