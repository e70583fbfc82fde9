"""The proxy's fitted segmenter for this repository's world (``reguide-sim fit-detector``): the
demonstrations of a statistics file's recording replayed frame by frame in the simulator (every
entity at its recorded pose, the hand at its recorded pose and opening), each frame rendered as
the client sends it, and its pixels labelled by the recorded poses projected through the client
profile's calibrated camera (`perception.segmenter`): no segmentation render, no simulator
state but what the demonstrations recorded. Then the residual of each label: the registration
of the first frames' instances against their recorded positions.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from perception.monocular import register_image
from perception.segment import Plane
from perception.segmenter import Box, Label, Segmenter, label_frame
from perception.silhouette import Solid, tool_box_mask
from stats.geometry import symmetric
from stats.model import Demo
from stats.readers import read

from .env import InitialState, Pose, TabletopEnv
from .progress import bar
from .tasks import get_task

EPSILON = 0.004
"""[m] The position resolution the statistics use: within it two sides are equal (a round footprint)."""


def labels(demos: list[Demo]) -> list[Label]:
    """One label per object type and fixture type of the demonstrations, with its solid."""
    out: dict[str, Label] = {}
    for d in demos:
        for e in d.entities:
            if e.type not in out:
                half = np.asarray(e.half_extents_local, float)
                fill = (e.shape or {}).get("top_fill")
                out[e.type] = Label(e.type, "object" if e.kind == "object" else "fixture",
                                    Solid(tuple(float(v) for v in half), bool(symmetric(half, EPSILON, fill))))
    return list(out.values())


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


def frames(demos: list[Demo], profile, names: list[str], solids: dict[str, Solid], per_demo: int = 3
           ) -> Iterator[tuple[np.ndarray, np.ndarray, dict]]:
    """(the agent view as sent, its label indices into `names`, each entity's recorded (type,
    position)) at `per_demo` frames of each demonstration, the first included."""
    camera = profile.camera("base")
    envs: dict[str, TabletopEnv] = {}
    for demo in demos:
        task = get_task(demo.task)
        env = envs.get(demo.task) or envs.setdefault(demo.task, TabletopEnv(task.layout))
        for t in np.linspace(0, len(demo.time) - 1, per_demo).astype(int):
            _pose(env, demo, int(t))
            rgb = env.render("agentview")
            tool = np.eye(4)
            tool[:3, :3] = Rotation.from_quat(np.r_[demo.ee_quat[t][1:], demo.ee_quat[t][0]]).as_matrix()
            tool[:3, 3] = demo.ee_pos[t]
            hand = tool_box_mask(camera, tool, profile.hand_box, rgb.shape[:2])
            boxes = [Box(e.type, demo.entity_pos[t, i], demo.entity_quat[t, i]) for i, e in enumerate(demo.entities)]
            truth = {e.name: (e.type, demo.entity_pos[t, i]) for i, e in enumerate(demo.entities)}
            yield rgb, label_frame(camera, boxes, solids, hand, names), truth


def fit_detector(demos_path: str | Path, out: str | Path, profile, per_task: int = 50, per_demo: int = 4,
                 epochs: int = 12) -> dict:
    """Fit the segmenter on `per_task` demonstrations of each task of the file (`per_demo`
    frames each) and write it to the folder `out`; returns a summary (labels, frames, the
    median residual per label)."""
    demos = read(demos_path)
    by_task: dict[str, list[Demo]] = defaultdict(list)
    for d in demos:
        if len(by_task[d.task]) < per_task:
            by_task[d.task].append(d)
    chosen = [d for ds in by_task.values() for d in ds]
    declared = labels(chosen)
    names = Segmenter.label_names(declared)
    solids = {x.name: x.solid for x in declared}
    samples = []
    with bar(len(chosen) * per_demo, "rendering the demonstrations") as progress:
        for sample in frames(chosen, profile, names, solids, per_demo):
            samples.append(sample)
            progress.update()
    model = Segmenter.fit(((rgb, lab) for rgb, lab, _ in samples), declared, epochs=epochs,
                          log=lambda line: print(line, flush=True))
    model.save(out)   # the network first: the residuals below only add to its labels
    plane = Plane(0.0, 0.0, profile.support_height)
    residuals: dict[str, list[np.ndarray]] = defaultdict(list)
    for rgb, _, truth in samples[::per_demo]:   # the first frames: the scenes as the instruction finds them
        found = register_image(rgb, profile.camera("base"), plane, model).found
        for type_, pos in truth.values():
            near = [f for f in found if f.label == type_ and f.explained]
            if near:
                f = min(near, key=lambda f: float(np.linalg.norm(f.pos[:2] - pos[:2])))
                if np.linalg.norm(f.pos[:2] - pos[:2]) < 0.1:
                    residuals[type_].append(pos[:2] - f.pos[:2])
    median = {k: tuple(float(v) for v in np.median(rows, axis=0)) for k, rows in residuals.items()}
    model = model.with_residuals(median)
    model.save(out)
    return {"labels": sorted(model.labels), "frames": len(samples), "demos": len(chosen),
            "residual_m": {k: [round(v, 4) for v in r] for k, r in sorted(median.items())}}
