"""What the simulated world hands the perception grounding (`proxy.grounding`): a calibrated
RGB-D view rendered by MuJoCo, and the declared geometry of the scene's instances (from the
catalog's categories, as a user declares them: height, footprint and colour, never a pose)."""

from __future__ import annotations

import mujoco
import numpy as np

from proxy.grounding import Camera
from proxy.grounding.register import Declared, RegistrationError, register
from proxy.grounding.scene import phrased, register_scene, scene_segments

from .env import TabletopEnv
from .scene import Layout

RGBD_SIZE = 512
"""[px] The agent-view RGB-D image of the grounding appendix."""


def render_rgbd(env: TabletopEnv, camera: str = "agentview", size: int = RGBD_SIZE
                ) -> tuple[np.ndarray, np.ndarray, Camera]:
    """RGB (size, size, 3) uint8, z-depth (size, size) [m] and the camera, as rendered now."""
    vis = env.model.vis.global_
    vis.offwidth, vis.offheight = max(vis.offwidth, size), max(vis.offheight, size)
    renderer = mujoco.Renderer(env.model, size, size)
    try:
        renderer.update_scene(env.data, camera=camera)
        rgb = renderer.render()
        renderer.enable_depth_rendering()
        renderer.update_scene(env.data, camera=camera)
        depth = renderer.render()
    finally:
        renderer.close()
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


GRASP_MARGIN = 0.015
"""[m] The hand holds an object when its closed fingers are this near its declared width and
its TCP this near the object's box."""
NEAR = 0.06
"""[m] With the TCP this near an object it does not hold (and this low over its top), the hand
may be moving it: the scene is registered again."""
OVER = 0.02
"""[m] A hand whose TCP is over an object's footprint grown by this occludes it from the agent
view: a new registration of that object is not taken."""


class PerceivedScene:
    """The side channel of one episode from perception (`EpisodeConfig(grounding="perception")`,
    the benchmark method ``reguide:perception``), reading no simulator state: the scene is registered
    from the agent-view RGB-D at the episode's first observation (`RegistrationError` if the
    instructed object or destination is not); an object the closed hand holds moves with the
    hand (its offset at the grasp, from proprioception); while the hand is near an object it
    does not hold, or just let one go, the scene is registered again from a fresh view; an
    instance that a view does not register, or that the hand is over (occluding it), keeps its
    last pose."""

    def __init__(self, env: TabletopEnv, cell) -> None:
        self.cell, self.declared = cell, {d.name: d for d in declared(cell.task.layout)}
        self.required = tuple(n for c in cell.task.clauses for n in (c.object, c.destination))
        self.poses: dict[str, tuple[np.ndarray, float]] = {}
        self.held: tuple[str, np.ndarray, float] | None = None   # name, offset in the hand frame, yaw offset
        self.registrations = 0
        self._register(env, strict=True)

    def _register(self, env: TabletopEnv, strict: bool = False) -> None:
        rgb, depth, cam = render_rgbd(env)
        reg = register_scene(rgb, depth, cam, list(self.declared.values()), self.required, self.cell.instruction,
                             strict)
        self.registrations += 1
        tcp = env.hand.pos(env.data)
        for name, r in reg.items():
            held = self.held is not None and name == self.held[0]
            old = self.poses.get(name)
            over = old is not None and bool(np.all(np.abs(tcp[:2] - old[0][:2])
                                                   <= np.asarray(self.declared[name].footprint) / 2 + OVER))
            if not held and not over:
                self.poses[name] = (r.pos, r.yaw)

    def _track(self, env: TabletopEnv) -> None:
        tcp, rot = env.hand.pos(env.data), env.hand.rotation(env.data).as_matrix()
        hand_yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
        opening = env.hand.gripper(env.data)
        if self.held is not None:
            name, offset, dyaw = self.held
            if opening > self.declared[name].footprint[1] + GRASP_MARGIN:   # let go
                self.held = None
                self._register(env)
            else:
                self.poses[name] = (tcp + rot @ offset, hand_yaw + dyaw)
            return
        near = False
        for name, (pos, yaw) in self.poses.items():
            d = self.declared[name]
            if d.kind != "object":
                continue
            half = np.array([*d.footprint, d.height]) / 2
            inside = np.all(np.abs(tcp - pos) <= half.max() + GRASP_MARGIN)
            if inside and opening <= d.footprint[1] + GRASP_MARGIN:
                self.held = (name, rot.T @ (pos - tcp), yaw - hand_yaw)
                return
            near |= bool(np.hypot(*(tcp[:2] - pos[:2])) <= half[:2].max() + NEAR and tcp[2] <= pos[2] + half[2] + NEAR)
        if near:
            self._register(env)

    def side_channel(self, env: TabletopEnv, episode: str, step: int) -> dict:
        """The ``reguide/*`` keys of this observation (as `episode.side_channel`, from perception)."""
        from .catalog import FIXTURES
        from .record import type_shape

        self._track(env)
        entities = []
        for e in self.cell.task.layout.entities:
            if e.name not in self.poses:
                continue
            pos, yaw = self.poses[e.name]
            c, s = np.cos(yaw), np.sin(yaw)
            turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            local = e.spec.half_extents
            quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
            entry = {"name": e.name, "kind": e.kind, "pos": pos, "quat": quat, "half_extents": np.abs(turn) @ local,
                     "joint": "free" if e.movable else "none", "shape": type_shape(e.kind, e.type)}
            if e.kind == "fixture":
                entry["class"] = e.type
                origin = pos - turn @ e.spec.centre
                for region, (centre, half) in FIXTURES[e.type].regions.items():
                    entities.append({"name": f"{e.name}/{region}", "kind": "region", "pos": origin + turn @ centre,
                                     "quat": quat, "half_extents": np.abs(turn) @ np.asarray(half), "joint": "none",
                                     "class": e.type})
            entities.append(entry)
        rot = env.hand.rotation(env.data).as_quat()
        clauses = [{"object": c.object, "destination": f"{c.destination}/{c.region}", "relation": c.relation}
                   for c in self.cell.task.clauses]
        return {"reguide/episode": episode, "reguide/step": step, "reguide/ee_pos": env.hand.pos(env.data),
                "reguide/ee_quat": np.r_[rot[3], rot[:3]], "reguide/gripper": np.array([env.hand.gripper(env.data)]),
                "reguide/entities": entities, "reguide/task": {"clauses": clauses}}


def picture(cell_name: str, trial: int, out) -> dict:
    """`reguide-sim grounding`: register one episode's first scene and draw it: the agent view
    with the matched segments outlined and named, and a top view of the estimated against the
    true positions. Writes ``registration.png`` and ``registration.json`` (the horizontal errors)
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
    plane, segs = scene_segments(rgb, depth, cam, decl)
    required = tuple(n for c in cell.task.clauses for n in (c.object, c.destination))
    try:
        reg = phrased(register(segs, plane, decl, required), decl, required, cell.instruction)
        failure = None
    except RegistrationError as exc:
        reg, failure = register(segs, plane, decl), str(exc)
    errors = {n: float(np.linalg.norm(r.pos[:2] - env.box(n)[0][:2])) for n, r in reg.items()}
    fig, (ax, top) = plt.subplots(1, 2, figsize=(13, 6.2))
    ax.imshow(rgb)
    for name, r in reg.items():
        s = segs[r.segment]
        v, u = np.divmod(s.pixels, rgb.shape[1])
        ax.scatter(u[::7], v[::7], s=0.3, alpha=0.35)
        ax.text(float(u.mean()), float(v.min()) - 4, name, fontsize=7, color="w",
                bbox={"facecolor": "k", "alpha": 0.5, "pad": 1})
    ax.set_title(f"{cell.name} trial {trial}: {len(reg)} of {len(decl)} instances registered", fontsize=9)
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
    result = {"cell": cell.name, "trial": trial, "instruction": cell.instruction, "failure": failure,
              "horizontal_error_m": errors}
    (out / "registration.json").write_text(json.dumps(result, indent=1) + "\n")
    return result
