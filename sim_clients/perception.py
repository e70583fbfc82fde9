"""What the simulated world hands the perception grounding (`proxy.grounding`): a calibrated
RGB-D view rendered by MuJoCo, and the declared geometry of the scene's instances (from the
catalog's categories, as a user declares them: height, footprint and colour, never a pose)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np

from proxy.grounding import Camera, GroundingError
from proxy.grounding.detect import GEOMETRIC, Detection, make
from proxy.grounding.refine import GATES, Estimates, in_view, tool_camera, without_tool
from proxy.grounding.register import HEIGHT_GATE, Declared, Registered, RegistrationError, half_extents, register
from proxy.grounding.scene import phrased, scene_segments
from proxy.grounding.segment import MIN_PIXELS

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


GRASP_MARGIN = 0.015
"""[m] The hand holds an object when its fingers have closed by this from the widest they opened
(not merely open around it, which would take the offset in the hand too early), are this near
its declared width, and its TCP is this near the object's box; it has let go once its fingers opened this far beyond the
narrowest they were since the grasp (a rim grasp of a wide bowl never opens past its width)."""
NEAR = 0.06
"""[m] With the TCP this near an object it does not hold (and this low over its top), the hand
may be moving it: the scene is registered again."""
OVER = 0.02
"""[m] A hand whose TCP is over an object's footprint grown by this occludes it from the agent
view: a new registration of that object is not taken."""
HAND_BOX = (np.array([-0.03, -0.06, -0.006]), np.array([0.03, 0.06, 0.16]))
"""[m] The box of the hand (palm, fingers open or closed, wrist) in the tool frame: its pixels
are cut from every view before segmentation (`refine.without_tool`)."""
LIFT_CHECK = 0.04
"""[m] When the hand holding an object has risen this far over its grasp height (and farther
than the registration's height gate allows for it), the agent view checks that the object left
the table with it (a grasp that missed leaves it there)."""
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


def _box_half(d: Declared, yaw: float) -> np.ndarray:
    """The world half-extents of a declared instance's box turned by `yaw`."""
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    return np.array([[c, s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ half_extents(d)


@dataclass
class Hold:
    """An object the hand has closed on: its offset in the hand frame and its yaw offset, the
    narrowest finger opening since the grasp, and, until the lift check (`PerceivedScene._missed`)
    has run, where it rested and the TCP height at the grasp."""

    name: str
    offset: np.ndarray
    dyaw: float
    narrowest: float
    rest: np.ndarray | None
    grasp_z: float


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


class PerceivedScene:
    """The side channel of one episode from perception (`EpisodeConfig(grounding="perception:SPEC")`,
    the benchmark method ``reguide:perception``), reading no simulator state but the images:

    - the scene is registered from the agent-view RGB-D at the episode's first observation with
      the detector `detector` (`RegistrationError` if the instructed object or destination is
      not): the base estimates;
    - an object the closed hand holds moves with the hand (its offset at the grasp, from
      proprioception); while the hand is near an object it does not hold, or just let one go,
      the scene is registered again from a fresh agent view (the hand cut out, each instance
      taking the segment nearest its estimate); an instance the hand is over (occluding it),
      or one registered farther from its last pose than the refinement's gate (another segment
      taken for it), keeps its last pose, and an object no segment registers (resting on a
      fixture) has its height measured from the depth over it;
    - with `wrist`, the robot's protocol (`proxy.grounding.refine`): at every observation the
      wrist camera, posed by the tool pose at capture and the hand-eye transform, refines the
      instances wholly in its view (gated against the base estimates), and when the proxy
      reports a transport landed the stage's target is measured once more (corrected by at
      most 60 mm)."""

    def __init__(self, env: TabletopEnv, cell, detector: str = GEOMETRIC, wrist: bool = True) -> None:
        self.cell, self.declared = cell, {d.name: d for d in declared(cell.task.layout)}
        self.required = tuple(n for c in cell.task.clauses for n in (c.object, c.destination))
        self.pushed = {c.object for c in cell.task.clauses if c.relation == "push_toward"}   # never held
        self.spec, self.wrist = detector, wrist
        self.detector = make(detector, oracle_seg=lambda: OracleSeg(env, self.declared))
        # one model for both views; only the simulator's segmentation is rendered per camera
        self.wrist_detector = OracleSeg(env, self.declared, "wrist") if detector == "oracle-seg" else self.detector
        self.estimates = Estimates({n: d.kind for n, d in self.declared.items()})
        self.held: Hold | None = None
        self.registrations = 0
        self.plane = None
        self._widest = 0.0   # the widest finger opening seen: a grasp is taken once they closed from it
        self._hand_eye = _hand_eye(env)
        self._register(env, strict=True)

    @property
    def poses(self) -> dict[str, tuple[np.ndarray, float]]:
        return self.estimates.now

    def _register(self, env: TabletopEnv, strict: bool = False) -> None:
        """A registration from the agent view: at the start (`strict`: the instructed referents
        must register), or again in motion, where a view that cannot be used (no table seen)
        changes nothing."""
        try:
            reg, points = self._agent_view(env, strict)
        except GroundingError:
            if strict:
                raise
            return
        self.registrations += 1
        tcp = env.hand.pos(env.data)
        held = self.held.name if self.held is not None else None
        for name, d in self.declared.items():
            old, r = self.poses.get(name), reg.get(name)
            at = r.pos if r is not None else old[0] if old is not None else None   # where it is now
            if name == held or (old is not None and bool(np.all(np.abs(tcp[:2] - at[:2])
                                                                 <= np.asarray(d.footprint) / 2 + OVER))):
                continue   # in the hand, or under it (occluded)
            if r is not None and (old is None or float(np.linalg.norm(r.pos[:2] - old[0][:2])) <= GATES[d.kind]):
                self.estimates.set_base(name, r.pos, r.yaw)
            elif old is not None and d.kind == "object":
                self._settle(name, points)

    def _agent_view(self, env: TabletopEnv, strict: bool = False) -> tuple[dict[str, Registered], np.ndarray]:
        """The instances a fresh agent view registers (the hand cut out; `strict`: the instructed
        referents must be among them), and the view's world points."""
        rgb, depth, cam = render_rgbd(env)
        depth = without_tool(depth, cam, _tool_pose(env), *HAND_BOX)
        decl = list(self.declared.values())
        plane, segs, _ = scene_segments(rgb, depth, cam, decl, self.detector, self.plane)
        self.plane = self.plane or plane
        if strict:   # the registration when the instruction is issued: spatial phrases, no priors
            reg = phrased(register(segs, plane, decl, self.required), decl, self.required, self.cell.instruction)
        else:        # in motion: each instance keeps the segment nearest its estimate
            reg = register(segs, plane, decl, prior={n: p for n, (p, _) in self.poses.items()})
        return reg, cam.back_project(depth)

    def _settle(self, name: str, points: np.ndarray) -> None:
        """An object no segment on the table registers (it rests on a fixture: a shelf, a
        basket, a plate) keeps its position, and its height is measured: the top of the points
        over its footprint (their Q.95) less half its declared height."""
        pos, yaw = self.poses[name]
        d = self.declared[name]
        column = points[np.all(np.abs(points[..., :2] - pos[:2]) <= _box_half(d, yaw)[:2], axis=-1)]
        column = column[np.isfinite(column[:, 2])]
        if len(column) >= MIN_PIXELS:
            top = float(np.quantile(column[:, 2], 0.95))
            self.estimates.set_base(name, np.array([pos[0], pos[1], top - d.height / 2]), yaw)

    def _wrist_view(self, env: TabletopEnv, names=None) -> dict[str, Registered]:
        """The instances (of `names`, or all) wholly in the wrist camera's view and not held,
        registered from its RGB-D on the base registration's table plane."""
        world_from_tool = _tool_pose(env)   # the tool pose at the image's capture
        rgb, depth, cam = render_rgbd(env, "wrist", WRIST_SIZE)
        cam = tool_camera(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, world_from_tool, self._hand_eye)
        depth = without_tool(depth, cam, world_from_tool, *HAND_BOX)
        held = self.held.name if self.held is not None else None
        view = [d for n, d in self.declared.items() if n in self.poses and n != held and (names is None or n in names)
                and in_view(cam, self.poses[n][0], _box_half(d, self.poses[n][1]))]
        if not view:
            return {}
        try:
            plane, segs, _ = scene_segments(rgb, depth, cam, view, self.wrist_detector, self.plane)
        except GroundingError:   # a view that cannot be used refines nothing
            return {}
        return register(segs, plane, view, prior={d.name: self.poses[d.name][0] for d in view})

    def _refine(self, env: TabletopEnv) -> None:
        for name, r in self._wrist_view(env).items():
            self.estimates.fix(name, r.pos, r.yaw)

    def reply(self, env: TabletopEnv, info: dict | None) -> None:
        """What the proxy answered: when a transport landed, its target (the stage's instructed
        referent) is measured once more, from the wrist if it is in view, else from a fresh
        agent view, and the estimate corrected by at most 60 mm."""
        if not self.wrist or not info or "transport landed" not in str(info.get("event", "")):
            return
        target = str(info.get("instructed", "")).split("/")[0]
        if target not in self.poses:
            return
        seen = self._wrist_view(env, {target}).get(target)
        if seen is None:
            try:
                seen = self._agent_view(env)[0].get(target)
            except GroundingError:
                return
        if seen is not None:
            self.estimates.arrive(target, seen.pos)

    def _missed(self, env: TabletopEnv, hold: Hold, tcp: np.ndarray) -> bool:
        """Once, when the hand has lifted `LIFT_CHECK` over its grasp height: whether a fresh
        agent view still registers the object where it was grasped (the fingers closed beside
        it, or it slipped out). Then it keeps that registered pose."""
        share = HEIGHT_GATE[1]   # lifted beyond what the height gate could take for resting on the table
        lift = max(LIFT_CHECK, share * self.declared[hold.name].height) + LIFT_CHECK / 2
        if hold.rest is None or tcp[2] < hold.grasp_z + lift:
            return False
        rest, hold.rest = hold.rest, None   # checked once
        try:
            r = self._agent_view(env)[0].get(hold.name)
        except GroundingError:
            return False
        if r is None or float(np.linalg.norm(r.pos[:2] - rest[:2])) > GATES["object"] / 2:
            return False
        self.estimates.set_base(hold.name, r.pos, r.yaw)
        return True

    def _track(self, env: TabletopEnv) -> None:
        tcp, rot = env.hand.pos(env.data), env.hand.rotation(env.data).as_matrix()
        hand_yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
        opening = env.hand.gripper(env.data)
        self._widest = max(self._widest, opening)
        closed = opening <= self._widest - GRASP_MARGIN
        hold = self.held
        if hold is not None:
            if opening > hold.narrowest + GRASP_MARGIN:   # the fingers opened: let go
                self.held = None
                self._register(env)
            elif self._missed(env, hold, tcp):   # lifted, yet seen where it was grasped: the grasp missed
                self.held = None
            else:
                hold.narrowest = min(hold.narrowest, opening)
                self.estimates.set_base(hold.name, tcp + rot @ hold.offset, hand_yaw + hold.dyaw)
            return
        near = False
        for name, (pos, yaw) in self.poses.items():
            d = self.declared[name]
            if d.kind != "object":
                continue
            half = np.array([*d.footprint, d.height]) / 2
            inside = np.all(np.abs(tcp - pos) <= half.max() + GRASP_MARGIN)
            if inside and closed and opening <= d.footprint[1] + GRASP_MARGIN and name not in self.pushed:
                self.held = Hold(name, rot.T @ (pos - tcp), yaw - hand_yaw, opening, pos, float(tcp[2]))
                return
            near |= bool(np.hypot(*(tcp[:2] - pos[:2])) <= half[:2].max() + NEAR and tcp[2] <= pos[2] + half[2] + NEAR)
        if near:
            self._register(env)
        if self.wrist:
            self._refine(env)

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
