"""Every statistic ReGuide reads, mined from the demonstrations (paper Table 'Demonstration
statistics read by ReGuide', App. A.5-A.7). Quantile levels and declared constants are
parameters (`constants.MiningConfig`), so the ablations and the sensitivity study can vary
them; they are written into the file beside what they produced.
"""

from __future__ import annotations

import datetime as _dt
import math
from collections import defaultdict
from dataclasses import asdict, dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from . import embedding
from .constants import MiningConfig, Progress
from .errors import StatsValueError
from .events import Events, demo_events
from .geometry import (
    box_offset,
    canonical_frame,
    gripper_angle,
    medoid,
    push_frame,
    rear,
    rotations,
    square,
    symmetric,
    yaw_of,
)
from .model import Demo
from .schema import POOLED_CLASS, SCHEMA, VERSION

__all__ = ["MiningConfig", "mine"]


def _q(values, level: float) -> float | None:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    return float(np.quantile(v, level)) if len(v) else None


def _r(x, nd: int = 6):
    if x is None:
        return None
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_r(v, nd) for v in x]
    return round(float(x), nd)


@dataclass
class _Grasp:
    """One clause's approach measured: what slices, types and classes pool."""

    type: str
    task: str
    destination: str
    cls: str
    offset: np.ndarray          # grasp offset from the top-face centre, canonical frame [m]
    rotation: Rotation          # TCP rotation in the canonical frame at engagement
    entry_rot: Rotation         # TCP rotation in the canonical frame at entry
    entry_distance: float       # ||delta_e|| at entry [m]
    entry_altitude: float       # TCP over the object top at entry [m]
    align_altitude: float | None
    gripper_at_onset: float
    gripper_change: float
    release_tilt: float | None
    yaw_free: bool
    close_height: float | None  # TCP over the object top at the close command (X1) [m]


def destination_area(demo: Demo, clause, t: np.ndarray | int):
    """Centre and half-extents of the clause's destination area at frame(s) t, and its surface z."""
    fixture = demo.entity(clause.destination)
    k = demo.index(clause.destination)
    moved = demo.entity_pos[t, k] - demo.entity_pos[0, k]
    if clause.region and clause.region in fixture.regions:
        c, h = fixture.regions[clause.region]
    else:
        c = demo.entity_pos[0, k]
        h = fixture.half_extents
        c = c + np.r_[0.0, 0.0, h[2]]
        h = np.r_[h[:2], 0.0]
    return c + moved, h


def _class_of(demo: Demo, clause) -> str:
    f = demo.entity(clause.destination)
    return f.cls or f.type


def mine(demos: list[Demo], config: MiningConfig | None = None) -> dict:
    """The statistics file's content (a JSON-ready dict) mined from `demos` (with the default
    `MiningConfig` unless one is given)."""
    if not demos:
        raise StatsValueError("no demonstrations to mine")
    cfg = config or MiningConfig()
    if cfg.actions == "pose":   # absolute targets: the commanded motion is the realised one, in m and rad
        cfg = replace(cfg, pos_scale=1.0, rot_scale=1.0)
    embed = embedding.encoder(cfg.scene_encoder)
    kappa_p, kappa_r = [], []
    steps_approach, steps_carry, steps_rot = [], [], []
    commands: dict[str, list[np.ndarray]] = {"approach": [], "carry": [], "rot": []}
    grasps: list[_Grasp] = []
    carries: dict[str, list[dict]] = defaultdict(list)
    no_progress, no_progress_after = [], []
    types_seen: dict[str, dict] = {}
    fixtures_seen: dict[str, dict] = {}
    scenes: dict[str, dict] = {}
    pushes: list[dict] = []
    complete = 0
    for demo in demos:
        rot = rotations(demo.ee_quat)
        step = np.linalg.norm(np.diff(demo.ee_pos, axis=0), axis=1)
        rstep = (rot[1:] * rot[:-1].inv()).magnitude()
        if cfg.actions == "pose":   # P1 with unit gains (the paper's robot appendix)
            kp, kr = 1.0, 1.0
            a_pos, a_rot = np.r_[step, 0.0], np.r_[rstep, 0.0]
        else:
            kp, kr = _gains(demo, cfg)
            a_pos, a_rot = np.linalg.norm(demo.actions[:, 0:3], axis=1), np.linalg.norm(demo.actions[:, 3:6], axis=1)
        kappa_p += [kp] if kp is not None else []
        kappa_r += [kr] if kr is not None else []
        events = demo_events(demo, cfg.engagement_window, cfg.onset_height)
        _scene(scenes, demo, embed)
        for i, e in enumerate(demo.entities):
            if e.kind == "object":
                seen = types_seen.setdefault(e.type, {"shape": e.shape, "names": set(),
                                                      "half_extents_local": e.half_extents_local.tolist()})
                seen["names"].add(e.name)
            elif e.kind == "fixture":
                _fixture(fixtures_seen, demo, i, e)
        for k, (clause, ev) in enumerate(zip(demo.clauses, events)):
            if clause.relation == "push_toward":
                pushes += [p for p in [_push(demo, clause, rot, cfg)] if p is not None]
                continue
            if not ev.complete:
                continue
            complete += 1
            steps_approach += list(step[ev.start:ev.engagement])
            steps_carry += list(step[ev.onset:ev.termination])
            steps_rot += list(rstep[ev.start:ev.termination])
            commands["approach"].append(a_pos[ev.start:ev.engagement])
            commands["carry"].append(a_pos[ev.onset:ev.termination])
            commands["rot"].append(a_rot[ev.start:ev.termination])
            grasps.append(_grasp(demo, clause, ev, rot, cfg))
            carries[_class_of(demo, clause)].append(_carry(demo, clause, ev))
            if k == 0 and len(demo.clauses) == 1:
                no_progress.append((demo, ev, rot))
            elif k > 0:
                no_progress_after.append((demo, ev, rot))
    if not grasps:
        raise StatsValueError("no demonstration had a complete grasp-and-carry (entry, engagement, lift, release)")
    s_rot = _q(steps_rot, cfg.upper)
    s_approach = _q(steps_approach, cfg.upper)
    # S7: the runs are measured with the rule the engine applies, in its units (s, s_R)
    no_progress = [_longest_no_progress(*a, s_approach, s_rot) for a in no_progress]
    no_progress_after = [_longest_no_progress(*a, s_approach, s_rot) for a in no_progress_after]
    out = {
        "schema": SCHEMA,
        "version": VERSION,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "sources": sorted({d.source for d in demos}),
        "demos": len(demos),
        "clauses_mined": complete,
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "global": {
            "kappa_p": _r(_q(kappa_p, cfg.target)), "kappa_R": _r(_q(kappa_r, cfg.target)),
            "step_approach": _r(s_approach), "step_carry": _r(_q(steps_carry, cfg.upper)),
            "step_rot": _r(s_rot),
            **{f"envelope_{k}": _r(_q(np.concatenate(v), cfg.envelope)) for k, v in commands.items()},
            "longest_no_progress": int(max(no_progress)) if no_progress else None,
            "longest_no_progress_after_clause": int(max(no_progress_after)) if no_progress_after else None,
            "close_band": _band([g.close_height for g in grasps], cfg),
        },
        "types": _types(grasps, pushes, types_seen, cfg),
        "slices": _slices(grasps, types_seen, cfg),
        "classes": _classes(carries, cfg),
        "fixtures": {k: {**v, "names": sorted(v["names"])} for k, v in sorted(fixtures_seen.items())},
        "scenes": {k: _finish_scene(v) for k, v in sorted(scenes.items())},
        "push": _pushes(pushes, cfg),
    }
    g = out["global"]
    g["N"] = g["longest_no_progress"] + 1 if g["longest_no_progress"] is not None else cfg.no_progress_steps
    g["N_after_clause"] = (
        g["longest_no_progress_after_clause"] + 1
        if g["longest_no_progress_after_clause"] is not None
        else cfg.no_progress_steps_after_clause
    )
    return out


# -- per demonstration ------------------------------------------------------------------------


def _gains(demo: Demo, cfg: MiningConfig) -> tuple[float | None, float | None]:
    """Least-squares tracking gains of one demo: realised motion against commanded (P1)."""
    dp = np.diff(demo.ee_pos, axis=0)
    cmd = cfg.pos_scale * demo.actions[:-1, :3]
    moving = np.linalg.norm(demo.actions[:-1, :3], axis=1) > 0.1
    kp = float(np.sum(dp[moving] * cmd[moving]) / np.sum(cmd[moving] ** 2)) if moving.sum() >= 3 else None
    rot = rotations(demo.ee_quat)
    dw = (rot[1:] * rot[:-1].inv()).as_rotvec()
    wcmd = cfg.rot_scale * demo.actions[:-1, 3:6]
    turning = np.linalg.norm(demo.actions[:-1, 3:6], axis=1) > 0.1
    kr = float(np.sum(dw[turning] * wcmd[turning]) / np.sum(wcmd[turning] ** 2)) if turning.sum() >= 3 else None
    return kp, kr


def _top_fill(shape: dict | None) -> float | None:
    return None if not shape else shape.get("top_fill")


def _grasp(demo: Demo, clause, ev: Events, rot: Rotation, cfg: MiningConfig) -> _Grasp:
    i = demo.index(clause.object)
    meta = demo.entities[i]
    centre = demo.entity_pos[ev.start, i]
    top = centre + np.r_[0.0, 0.0, meta.half_extents[2]]
    obj_rot = rotations(demo.entity_quat[ev.engagement, i])
    toward = demo.ee_pos[ev.engagement] - centre
    # A rotationally symmetric footprint: its yaw is not observable, so the hand's own yaw is
    # the reference (an off-axis grasp, a bowl's rim, keeps its place relative to the hand)
    # and only the approach axis is compared (G1). A square box's yaw counts modulo a quarter
    # turn: its frame is the face normal nearest the hand's heading.
    fill = _top_fill(meta.shape)
    yaw_free = symmetric(meta.half_extents_local, cfg.epsilon, fill)
    if square(meta.half_extents_local, cfg.epsilon):
        toward = rot[ev.engagement].apply([1.0, 0.0, 0.0])
    frame = canonical_frame(obj_rot, meta.half_extents_local, cfg.epsilon, toward, yaw_free)
    offset = frame.inv().apply(demo.ee_pos[ev.engagement] - top)
    if yaw_free and offset[1] < 0:  # the hand's yaw is defined up to a half turn: pick one side
        frame = frame * Rotation.from_euler("z", math.pi)
        offset = frame.inv().apply(demo.ee_pos[ev.engagement] - top)
    rel = frame.inv() * rot[ev.engagement]
    entry_rel = frame.inv() * rot[ev.entry]
    delta = np.maximum(np.abs(demo.ee_pos[ev.entry] - centre) - meta.half_extents, 0.0)
    # Altitude over the top at which the yaw is within tolerance of its value at engagement.
    yaw = yaw_of(rot[ev.start : ev.engagement + 1])
    yaw_err = np.abs((yaw - yaw[-1] + math.pi / 2) % math.pi - math.pi / 2)
    aligned = np.flatnonzero(yaw_err < 0.05)
    align = float(demo.ee_pos[ev.start + aligned[0], 2] - top[2]) if len(aligned) else None
    g0 = demo.gripper[max(ev.onset - 3, 0)]
    close = _close_frame(demo.actions[:, 6], ev.start, ev.onset)
    close_height = None
    if close is not None:
        close_height = float(demo.ee_pos[close, 2] - demo.entity_pos[close, i, 2] - meta.half_extents[2])
    tilt = None
    if ev.termination is not None:
        up = rotations(demo.entity_quat[ev.termination, i]).apply([0.0, 0.0, 1.0])
        tilt = float(np.arccos(np.clip(up[2], -1, 1)))
    return _Grasp(
        meta.type,
        demo.task,
        clause.destination,
        _class_of(demo, clause),
        offset,
        rel,
        entry_rel,
        float(np.linalg.norm(delta)),
        float(demo.ee_pos[ev.entry, 2] - top[2]),
        align,
        float(demo.gripper[ev.onset]),
        float(abs(demo.gripper[ev.onset] - g0)),
        tilt,
        bool(yaw_free),
        close_height,
    )


def _close_frame(grip: np.ndarray, start: int, onset: int) -> int | None:
    """X1: the frame of the demonstrator's close command for a grasp lifted at `onset`: the
    first frame after the last one, since the approach began at `start`, whose command lies
    nearer the open end of the demonstration's command range than the command at `onset`
    (convention-free: the command's sign and scale are the world's own). None where the
    command did not change during the approach."""
    span = float(grip.max() - grip.min())
    if span <= 0.0:
        return None
    away = np.flatnonzero(np.abs(grip[start:onset + 1] - grip[onset]) > span / 2)
    return start + int(away[-1]) + 1 if len(away) else None


def _band(values, cfg: MiningConfig) -> list[float] | None:
    """[Q.05, Q.5, Q.95] of `values` (the lower, target and upper levels), None without any."""
    qs = [_q(values, level) for level in (cfg.lower, cfg.target, cfg.upper)]
    return None if qs[0] is None else _r(qs)


def _carry(demo: Demo, clause, ev: Events) -> dict:
    i = demo.index(clause.object)
    half = demo.entities[i].half_extents
    frames = np.arange(ev.onset, ev.termination + 1)
    centre, dhalf = destination_area(demo, clause, frames)
    obj = demo.entity_pos[frames, i]
    dist = np.linalg.norm(obj[:, :2] - centre[:, :2], axis=1)
    # the proxy's test of being near it (carry.dwelling_at): from the area's footprint, not its centre
    beside = np.linalg.norm(box_offset(obj[:, :2], centre[:, :2], dhalf[:2]), axis=1)
    surface = centre[:, 2] - dhalf[2]
    height = obj[:, 2] - half[2] - surface
    fixture = demo.entity(clause.destination)
    k = demo.index(clause.destination)
    fixture_top = demo.entity_pos[frames, k, 2] + fixture.half_extents[2] - surface
    fyaw = float(yaw_of(rotations(demo.entity_quat[ev.termination, k])))
    release = obj[-1] - np.r_[centre[-1, :2], surface[-1]]
    release_local = Rotation.from_euler("z", -fyaw).apply(release - np.r_[0, 0, half[2]])
    after = demo.entity_pos[ev.termination :, i]
    speed = np.linalg.norm(np.diff(after, axis=0), axis=1)
    settled = np.flatnonzero(speed < 0.0005)
    up = rotations(demo.entity_quat[ev.termination, i]).apply([0.0, 0.0, 1.0])
    return {
        "distance": dist,
        "beside": beside,
        "height": height,
        "fixture_top": fixture_top,
        "release": release_local,
        "tilt": float(np.arccos(np.clip(up[2], -1.0, 1.0))),
        "release_steps": int(settled[0]) + 1 if len(settled) else len(speed),
        "demo": demo.id + demo.source,
    }


def _push(demo: Demo, clause, rot: Rotation, cfg: MiningConfig) -> dict | None:
    """One demonstrated push in its frame (U1): contact is the first frame the object has moved
    more than epsilon from rest; the pre-contact configuration is the first frame of the run
    before it with the TCP within epsilon of the push height (the end of the descent); the push
    ends where the object travelled furthest along the line. None where the object never moved."""
    i = demo.index(clause.object)
    half = demo.entities[i].half_extents
    obj = demo.entity_pos[:, i]
    rest = obj[0]
    goal = destination_area(demo, clause, 0)[0]
    axes = push_frame(rest, goal)
    moved = np.flatnonzero(np.linalg.norm(obj[:, :2] - rest[:2], axis=1) > cfg.epsilon)
    if not len(moved) or moved[0] == 0:
        return None
    contact = int(moved[0])
    travel = (obj - rest) @ axes[0]
    end = int(np.argmax(travel))
    if end <= contact:
        return None
    tcp = (demo.ee_pos - rest) @ axes.T   # (T, 3): longitudinal, lateral, vertical from the centre
    push_z = float(np.median(tcp[contact:end + 1, 2]))
    pre = contact
    while pre > 0 and tcp[pre - 1, 2] <= push_z + cfg.epsilon:
        pre -= 1
    near = pre
    while near > 0 and np.hypot(*(demo.ee_pos[near - 1, :2] - demo.ee_pos[pre, :2])) <= cfg.hover_radius:
        near -= 1
    line_yaw = math.atan2(axes[0, 1], axes[0, 0])
    yaw = (float(yaw_of(rot[pre])) - line_yaw + math.pi / 2) % math.pi - math.pi / 2
    steps = np.linalg.norm(np.diff(demo.ee_pos[contact:end + 1], axis=0), axis=1)
    return {
        "type": demo.entities[i].type,
        "gap": -tcp[pre, 0] - rear(half, axes),
        "lateral": tcp[pre, 1],
        "height": tcp[pre, 2] + half[2],
        "yaw": yaw,
        "rot": Rotation.from_euler("z", -line_yaw) * rot[pre],   # the TCP's rotation in the push frame
        "hover": float(np.max(tcp[near:pre + 1, 2])) - half[2],
        "band": np.abs(tcp[pre:end + 1, 1]),
        "steps": steps,
        "grip": demo.actions[pre:end, 6],
        "displacement": travel[end],
        "end_offset": float((obj[end] - goal) @ axes[0]),
    }


def _pushes(pushes: list[dict], cfg: MiningConfig) -> dict | None:
    """The push statistics (`schema.PushStats`) pooled over the demonstrated pushes."""
    if not pushes:
        return None
    med = {k: _q([p[k] for p in pushes], cfg.target) for k in ("gap", "lateral", "height", "yaw", "hover")}
    spread = [math.dist((p["gap"], p["lateral"], p["height"]), (med["gap"], med["lateral"], med["height"]))
              for p in pushes]
    levels = (cfg.lower, cfg.target, cfg.upper)
    return {
        "demos": len(pushes),
        **{k: _r(v) for k, v in med.items() if k != "hover"},
        "tolerance": _r(max(_q(spread, cfg.upper), cfg.epsilon)),
        "posture": _r(_q([gripper_angle(Rotation.from_euler("z", med["yaw"]), p["rot"]) for p in pushes],
                         cfg.upper)),
        "hover": _r(med["hover"]),
        "band": _r(_q(np.concatenate([p["band"] for p in pushes]), cfg.upper)),
        "step": _r(_q(np.concatenate([p["steps"] for p in pushes]), cfg.upper)),
        "grip": _r(_q(np.concatenate([p["grip"] for p in pushes]), cfg.target)),
        "displacement": [_r(_q([p["displacement"] for p in pushes], q)) for q in levels],
        "end_offset": [_r(_q([p["end_offset"] for p in pushes], q)) for q in levels],
    }


def _longest_no_progress(demo: Demo, ev: Events, rot: Rotation, s: float, s_r: float) -> int:
    """S7: the longest run of approach frames without a step of progress, by the engine's own
    rule (`constants.Progress` in units of s and s_R) on its three channels: the position
    residual to the grasp point, the posture residual, the gripper closing."""
    seg = slice(ev.start, ev.engagement + 1)
    goal_p, goal_r = demo.ee_pos[ev.engagement], rot[ev.engagement]
    pos_res = np.linalg.norm(demo.ee_pos[seg] - goal_p, axis=1)
    rot_res = gripper_angle(goal_r, rot[seg])
    progress = Progress(s, s_r)
    return max(progress.update(t, p, r, g) for t, (p, r, g) in enumerate(zip(pos_res, rot_res, demo.gripper[seg])))


def _scene(scenes: dict, demo: Demo, embed) -> None:
    s = scenes.setdefault(demo.scene or "unknown", {"frames": [], "tasks": {}})
    if demo.first_frame is not None:
        s["frames"].append(embed(demo.first_frame))
    if demo.task not in s["tasks"]:
        s["tasks"][demo.task] = {
            "task": demo.task,
            "instruction": demo.instruction,
            "clauses": [
                {
                    "object": c.object,
                    "object_type": demo.entity(c.object).type,
                    "destination": c.destination,
                    "region": c.region,
                    "class": _class_of(demo, c),
                    "relation": c.relation,
                }
                for c in demo.clauses
            ],
        }


def _finish_scene(s: dict) -> dict:
    emb = np.mean(s["frames"], axis=0) if s["frames"] else None
    if emb is not None:
        emb = emb / (np.linalg.norm(emb) or 1.0)
    return {"embedding": _r(emb), "embedding_frames": len(s["frames"]), "tasks": list(s["tasks"].values())}


# -- pooled ---------------------------------------------------------------------------------


def _types(grasps: list[_Grasp], pushes: list[dict], seen: dict, cfg: MiningConfig) -> dict:
    out = {}
    for t, meta in sorted(seen.items()):
        rows = [g for g in grasps if g.type == t]
        half = np.asarray(meta["half_extents_local"])
        out[t] = {
            "demos": len(rows),
            "shape": meta["shape"],
            "half_extents_local": _r(half),
            "symmetric": symmetric(half, cfg.epsilon, _top_fill(meta["shape"])),
            "wide_axis": "x" if half[0] >= half[1] else "y",
            "commitment_radius": _r(_q([g.entry_distance for g in rows], cfg.trigger)),
            "entry_altitude": _r(_q([g.entry_altitude for g in rows], cfg.target)),
            "alignment_altitude": _r(_q([g.align_altitude for g in rows], cfg.target)),
            "gripper_band": _r(_q([g.gripper_at_onset for g in rows], cfg.upper)),
            "gripper_change_band": _r(_q([g.gripper_change for g in rows], cfg.upper)),
            "close_band": _band([g.close_height for g in rows], cfg),
            "pushed": sum(p["type"] == t for p in pushes),
            "names": sorted(meta["names"]),
        }
    return out


def _fixture(seen: dict, demo: Demo, index: int, e) -> None:
    """A fixture type's geometry as the demonstrations show it (the grounding's declared sizes
    and destination areas): its descriptor, its box in its own frame, each region's centre and
    half-extents in that frame, relative to the box's centre, at the first frame; and the names
    it had."""
    entry = seen.get(e.type)
    if entry is None:
        rot = rotations(demo.entity_quat[0, index:index + 1])[0].as_matrix()
        centre = demo.entity_pos[0, index]
        regions = {r: {"centre": _r(rot.T @ (np.asarray(c) - centre)),
                       "half_extents": _r(np.abs(rot.T) @ np.asarray(h))} for r, (c, h) in sorted(e.regions.items())}
        entry = seen[e.type] = {"shape": e.shape, "half_extents_local": _r(e.half_extents_local), "regions": regions,
                                "names": set()}
    entry["names"].add(e.name)


_LEVELS = (
    ("task", ("type", "task")),
    ("destination", ("type", "destination")),
    ("class", ("type", "cls")),
    ("type", ("type",)),
)


def _slices(grasps: list[_Grasp], types: dict, cfg: MiningConfig) -> list[dict]:
    """Grasp references per slice, at every level of the fall-back order (App. A.5-A.6).

    The lateral tolerance r_e is the smaller of the Q.95 scatter of the grasp along the
    closing axis and the object's half-extent along that axis (Eq. 5)."""
    out = []
    for level, keys in _LEVELS:
        groups: dict[tuple, list[_Grasp]] = defaultdict(list)
        for g in grasps:
            groups[tuple(getattr(g, k) for k in keys)].append(g)
        for key, rows in sorted(groups.items()):
            offsets = np.array([g.offset for g in rows])
            ref = medoid(Rotation.concatenate([g.rotation for g in rows]))
            centre = np.median(offsets, axis=0)
            closing = ref.apply([0.0, 1.0, 0.0])
            scatter = np.abs((offsets - centre) @ closing)
            h = np.asarray(types[rows[0].type]["half_extents_local"])
            half_canonical = np.r_[max(h[0], h[1]), min(h[0], h[1]), h[2]]
            pick = min if cfg.lateral == "min" else max
            lateral = pick(_q(scatter, cfg.upper), float(np.abs(closing) @ half_canonical))
            entry = Rotation.concatenate([g.entry_rot for g in rows])
            yaw_free = sum(g.yaw_free for g in rows) > len(rows) / 2
            if yaw_free:  # only the approach axis counts
                z_ref, z_entry = ref.apply([0.0, 0.0, 1.0]), entry.apply([0.0, 0.0, 1.0])
                residual = np.arccos(np.clip(z_entry @ z_ref, -1.0, 1.0))
                yaw_res = None
            else:
                residual = gripper_angle(ref, entry)
                yaw_res = np.abs((yaw_of(entry) - yaw_of(ref) + math.pi / 2) % math.pi - math.pi / 2)
            q = ref.as_quat()
            entry_ = {
                "level": level,
                **{("class" if k == "cls" else k): v for k, v in zip(keys, key)},
                "demos": len(rows),
                "grasp_offset": _r(centre),
                "grasp_rotation": _r([q[3], q[0], q[1], q[2]]),
                "yaw_free": bool(yaw_free),
                "posture_tolerance": _r(_q(residual, cfg.upper)),
                "yaw_tolerance": None if yaw_res is None else _r(_q(yaw_res, cfg.upper)),
                "closing_scatter": _r(_q(scatter, cfg.upper)),
                "lateral_tolerance": _r(lateral),
                "release_tilt": _r(_q([g.release_tilt for g in rows], cfg.target)),
            }
            out.append(entry_)
    return out


def _classes(carries: dict[str, list[dict]], cfg: MiningConfig) -> dict:
    """Per destination class, plus `POOLED_CLASS` over the classes approached from above (the
    fall-back for an undemonstrated class; side-approached ones are masked, G7)."""
    classes = {c: _class(rows, cfg) for c, rows in sorted(carries.items())}
    top = [r for c, rows in carries.items() if not classes[c]["masked"] for r in rows]
    if top and len(classes) > 1:
        classes[POOLED_CLASS] = _class(top, cfg)
    return classes


def _class(rows: list[dict], cfg: MiningConfig) -> dict:
    demos = len({r["demo"] for r in rows})
    dist = np.concatenate([r["distance"] for r in rows])
    height = np.concatenate([r["height"] for r in rows])
    top = np.concatenate([r["fixture_top"] for r in rows])
    release = np.array([r["release"] for r in rows])
    centre = np.median(release, axis=0)
    profile = None
    masked = False
    if demos >= cfg.min_class_demos:
        edges = np.arange(0.0, dist.max() + cfg.bin_width, cfg.bin_width)
        which = np.digitize(dist, edges) - 1
        bins = []
        for b in range(len(edges)):
            sel = which == b
            if sel.sum() >= cfg.min_bin_samples:
                bins.append(
                    (
                        edges[b] + cfg.bin_width / 2,
                        float(np.quantile(height[sel], cfg.target)),
                        float(np.quantile(height[sel], cfg.lower)),
                        int(sel.sum()),
                        float(np.median(top[sel])),
                    )
                )
        lo, hi = cfg.mask_band
        band = (dist >= lo) & (dist <= hi)
        # Reached from the side: over the final approach the held object stays below the
        # fixture's top (a shelf's top board, not its board) (G7).
        masked = bool(band.sum() >= cfg.min_bin_samples and np.median(height[band] - top[band]) < 0)
        if bins:
            profile = {
                "bin_width": cfg.bin_width,
                "distance": _r([b[0] for b in bins]),
                "median": _r([b[1] for b in bins]),
                "lower": _r([b[2] for b in bins]),
                "samples": [b[3] for b in bins],
            }
    carry_radius = _q(dist, cfg.trigger)
    return {
        "demos": demos,
        "carry_radius": _r(carry_radius),
        "release_offset": _r(centre),
        "release_tolerance": _r(_q(np.linalg.norm(release[:, :2] - centre[:2], axis=1), cfg.upper)),
        "release_height": _r(_q(release[:, 2], cfg.target)),
        "release_tilt": _r(_q([r["tilt"] for r in rows], cfg.target)),
        # G11's dwell: frames within the carry radius of the destination as the proxy counts them
        "dwell_steps": _r(_q([int((r["beside"] <= carry_radius).sum()) for r in rows], cfg.upper)),
        "release_steps": _r(_q([r["release_steps"] for r in rows], cfg.upper)),
        "masked": masked,
        "profile": profile,
    }
