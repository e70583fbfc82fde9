"""What the simulated world hands the perception grounding (`perception`): a calibrated
RGB-D view rendered by MuJoCo, and the declared geometry of the scene's instances (from the
catalog's categories, as a user declares them: height, footprint and colour, never a pose)."""

from __future__ import annotations

import time

import mujoco
import numpy as np

from perception import Camera
from perception.detect import GEOMETRIC, Detection, make
from perception.refine import carried
from perception.register import Declared, RegistrationError, register
from perception.scene import phrased, scene_segments
from perception.track import Tracker
from proxy.side_channel import Entity, SideChannel, shape_of

from .env import TabletopEnv
from .scene import Layout

RGBD_SIZE = 512
"""[px] The agent-view RGB-D image of the grounding appendix."""


def render_rgbd(env: TabletopEnv, camera: str = "agentview", size: int = RGBD_SIZE
                ) -> tuple[np.ndarray, np.ndarray, Camera]:
    """RGB (size, size, 3) uint8, z-depth (size, size) [m] and the camera, as rendered now."""
    renderer = env.renderer(size)
    renderer.update_scene(env.data, camera=camera)
    rgb = renderer.render()
    renderer.enable_depth_rendering()
    try:
        renderer.update_scene(env.data, camera=camera)
        depth = renderer.render()
    finally:
        renderer.disable_depth_rendering()
    return rgb, depth, Camera.from_mujoco(env.model, env.data, camera, size, size)


def declared(layout: Layout) -> list[Declared]:
    """Every instance of `layout` as its category declares it."""
    out = []
    for e in layout.entities:
        spec, half = e.spec, e.spec.half_extents
        if e.kind == "object":
            rgba = spec.rgba
        else:
            rgba = next((p.rgba for p in spec.parts if p.rgba is not None), None)
        footprint = tuple(sorted((2 * float(half[0]), 2 * float(half[1])), reverse=True))
        out.append(Declared(e.name, "object" if e.kind == "object" else "fixture", 2 * float(half[2]), footprint,
                            None if rgba is None else tuple(float(c) for c in rgba[:3]),
                            None if e.kind == "object" else e.type, "x" if half[0] >= half[1] else "y"))
    return out


HAND_BOX = (np.array([-0.03, -0.06, -0.006]), np.array([0.03, 0.06, 0.16]))
"""[m] The box of the hand (palm, fingers open or closed, wrist) in the tool frame: its pixels
are cut from every view before segmentation (`refine.without_tool`)."""
WRIST_SIZE = 256
"""[px] The wrist camera's image for refinement."""


def _tool_pose(env: TabletopEnv) -> np.ndarray:
    """The tool (TCP) pose, 4x4, as the hand's proprioception gives it."""
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = env.hand.rotation(env.data).as_matrix(), env.hand.pos(env.data)
    return out


def _hand_eye(env: TabletopEnv) -> np.ndarray:
    """The wrist camera's pose in the tool frame (what a hand-eye calibration gives), 4x4."""
    world_from_cam = Camera.from_mujoco(env.model, env.data, "wrist", WRIST_SIZE, WRIST_SIZE).world_from_camera
    return np.linalg.inv(_tool_pose(env)) @ world_from_cam


class OracleSeg:
    """The ``oracle-seg`` detector: MuJoCo's segmentation render of the current state, one
    detection (score 1, with its mask) for each declared instance whose phrase is asked for.
    What a perfect detector would see; everything after detection is then measured alone."""

    spec = "oracle-seg"

    def __init__(self, env: TabletopEnv, declared: dict[str, Declared], camera: str = "agentview") -> None:
        self.env, self.declared, self.camera = env, declared, camera

    def detect(self, rgb: np.ndarray, vocabulary) -> list[Detection]:
        renderer = self.env.renderer(rgb.shape[0])
        renderer.enable_segmentation_rendering()
        try:
            renderer.update_scene(self.env.data, camera=self.camera)
            seg = renderer.render()
        finally:
            renderer.disable_segmentation_rendering()
        m = self.env.model
        geom = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
        body = np.where(geom >= 0, m.geom_bodyid[np.maximum(geom, 0)], -1)
        out = []
        for name, d in self.declared.items():
            bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
            mask = body == bid
            if bid < 0 or d.word not in vocabulary or not mask.any():
                continue
            v, u = np.nonzero(mask)
            out.append(Detection(d.word, 1.0, (float(u.min()), float(v.min()), float(u.max() + 1), float(v.max() + 1)),
                                 mask))
        return out


class SimRig:
    """The simulated robot as perception reads it (`perception.track.Rig`): the agent view
    at `RGBD_SIZE` as the base camera, the wrist camera at `WRIST_SIZE` posed by the tool pose
    and the hand-eye transform, proprioception, and the detector `spec` (``oracle-seg`` renders
    per camera; an image model serves both views)."""

    hand_box = HAND_BOX

    def __init__(self, env: TabletopEnv, declared: dict[str, Declared], spec: str = GEOMETRIC) -> None:
        self.env = env
        self._hand_eye = _hand_eye(env)
        base = make(spec, oracle_seg=lambda: OracleSeg(env, declared))
        self._detectors = {"base": base, "wrist": OracleSeg(env, declared, "wrist") if spec == "oracle-seg" else base}

    def view(self, camera: str):
        tool = _tool_pose(self.env)   # the tool pose at the image's capture
        if camera == "base":
            rgb, depth, cam = render_rgbd(self.env)
            return rgb, depth, cam, tool
        rgb, depth, cam = render_rgbd(self.env, "wrist", WRIST_SIZE)
        return rgb, depth, carried(cam.intrinsics, tool, self._hand_eye), tool

    def tool(self) -> np.ndarray:
        return _tool_pose(self.env)

    def opening(self) -> float:
        return self.env.hand.gripper(self.env.data)

    def detector(self, camera: str):
        return self._detectors[camera]


class PerceivedScene:
    """The side channel of one episode from perception (`EpisodeConfig(grounding="perception:SPEC")`,
    the benchmark method ``reguide:perception``), reading no simulator state but the images and
    the hand's proprioception: `perception.track.Tracker` on the simulated rig (`SimRig`),
    the scene's instances as the catalog declares them; `RegistrationError` at the start if the
    instructed object or destination does not register. With `wrist`, the robot's protocol:
    refinement from the wrist camera and at arrival."""

    def __init__(self, env: TabletopEnv, cell, detector: str = GEOMETRIC, wrist: bool = True) -> None:
        self.cell = cell
        decl = declared(cell.task.layout)
        self.rig = SimRig(env, {d.name: d for d in decl}, detector)
        self.tracker = Tracker(self.rig, decl, tuple(n for c in cell.task.clauses for n in (c.object, c.destination)),
                               cell.instruction, frozenset(c.object for c in cell.task.clauses
                                                           if c.relation == "push_toward"), wrist)

    @property
    def poses(self) -> dict[str, tuple[np.ndarray, float]]:
        return self.tracker.poses

    @property
    def estimates(self):
        return self.tracker.estimates

    @property
    def registrations(self) -> int:
        return self.tracker.registrations

    def reply(self, env: TabletopEnv, info: dict | None) -> None:
        self.tracker.reply(info)

    def side_channel(self, env: TabletopEnv, episode: str, step: int) -> SideChannel:
        """The side channel of this observation (as `episode.side_channel`, from perception)."""
        from .catalog import FIXTURES
        from .episode import task_clauses
        from .record import type_shape

        self.tracker.track()
        entities = []
        for e in self.cell.task.layout.entities:
            if e.name not in self.poses:
                continue
            pos, yaw = self.poses[e.name]
            c, s = np.cos(yaw), np.sin(yaw)
            turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
            if e.kind == "fixture":
                origin = pos - turn @ e.spec.centre
                for region, (centre, half) in FIXTURES[e.type].regions.items():
                    entities.append(Entity(f"{e.name}/{region}", "region", origin + turn @ centre, quat,
                                           np.abs(turn) @ np.asarray(half), "none", None, e.type))
            entities.append(Entity(e.name, e.kind, pos, quat, np.abs(turn) @ e.spec.half_extents,
                                   "free" if e.movable else "none", shape_of(type_shape(e.kind, e.type)),
                                   e.type if e.kind == "fixture" else None))
        rot = env.hand.rotation(env.data).as_quat()
        return SideChannel.of(env.hand.pos(env.data), np.r_[rot[3], rot[:3]], env.hand.gripper(env.data), entities,
                              task_clauses(self.cell), episode, step)


def picture(cell_name: str, trial: int, out, detector: str = GEOMETRIC) -> dict:
    """`reguide-sim grounding`: register one episode's first scene with `detector` and draw it:
    the agent view with the image detections boxed (none for ``geometric``) and the matched
    segments outlined and named, and a top view of the estimated against the true positions.
    Writes ``registration.png`` and ``registration.json`` (the detector, the horizontal errors)
    into `out`; returns what the JSON holds."""
    import json
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .cells import get_cell, initial_state

    cell = get_cell(cell_name)
    env = TabletopEnv(cell.task.layout)
    env.reset(initial_state(cell, trial))
    rgb, depth, cam = render_rgbd(env)
    decl = declared(cell.task.layout)
    started = time.perf_counter()
    plane, segs, found = scene_segments(rgb, depth, cam, decl,
                                        make(detector, oracle_seg=lambda: OracleSeg(env, {d.name: d for d in decl})))
    required = tuple(n for c in cell.task.clauses for n in (c.object, c.destination))
    try:
        reg = phrased(register(segs, plane, decl, required), decl, required, cell.instruction)
        failure = None
    except RegistrationError as exc:
        reg, failure = register(segs, plane, decl), str(exc)
    seconds = time.perf_counter() - started
    errors = {n: float(np.linalg.norm(r.pos[:2] - env.box(n)[0][:2])) for n, r in reg.items()}
    fig, (ax, top) = plt.subplots(1, 2, figsize=(13, 6.2))
    ax.imshow(rgb)
    for x in found:
        u0, v0, u1, v1 = x.box
        ax.add_patch(plt.Rectangle((u0, v0), u1 - u0, v1 - v0, fill=False, ec="y", lw=0.8))
        ax.text(u0, v1 + 8, f"{x.label} {x.score:.2f}", fontsize=6, color="y")
    for name, r in reg.items():
        s = segs[r.segment]
        v, u = np.divmod(s.pixels, rgb.shape[1])
        ax.scatter(u[::7], v[::7], s=0.3, alpha=0.35)
        ax.text(float(u.mean()), float(v.min()) - 4, name, fontsize=7, color="w",
                bbox={"facecolor": "k", "alpha": 0.5, "pad": 1})
    ax.set_title(f"{cell.name} trial {trial} ({detector}): {len(reg)} of {len(decl)} instances registered",
                 fontsize=9)
    ax.axis("off")
    for d in decl:
        true = env.box(d.name)[0]
        top.plot(true[0], true[1], "o", color="0.3", ms=5)
        if d.name in reg:
            est = reg[d.name].pos
            top.plot([true[0], est[0]], [true[1], est[1]], "r-", lw=1)
            top.plot(est[0], est[1], "rx", ms=6)
        top.text(true[0], true[1] + 0.012, f"{d.name}" + (f" {100 * errors[d.name]:.1f} cm" if d.name in errors else
                                                            " (not registered)"), fontsize=6, ha="center")
    top.set_aspect("equal")
    top.set_title("top view: true (dots) and estimated (crosses) positions [m]", fontsize=9)
    top.grid(alpha=0.3)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out / "registration.png", dpi=110)
    plt.close(fig)
    result = {"cell": cell.name, "trial": trial, "instruction": cell.instruction, "detector": detector,
              "detections": len(found), "failure": failure, "registration_s": round(seconds, 3),
              "instructed": list(required), "horizontal_error_m": errors}
    (out / "registration.json").write_text(json.dumps(result, indent=1) + "\n")
    return result
