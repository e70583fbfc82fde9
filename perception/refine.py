"""Refinement during motion (the grounding appendix, the robot's protocol): the base camera's
registration is the base estimate of every instance; a view from the wrist camera, paired with
the tool pose at its capture time, refines an instance in view that the hand does not reach
into (`hand_overlaps`), and a fix is accepted only within `GATES` of the base estimate; when a
transport arrives the target is measured once more and moved toward the measurement by at
most `ARRIVAL_STEP`. Every update is logged, for the figures of how far the targets moved.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera, Intrinsics

GATES = {"object": 0.10, "fixture": 0.25}
"""[m] How far (horizontally) a wrist fix may lie from the base estimate and be accepted: an
object, a destination."""
ARRIVAL_STEP = 0.06
"""[m] The most a measurement at a transport's arrival moves its target."""
IN_VIEW_MARGIN = 2
"""[px] An instance is in view when every corner of its box projects this far inside the image."""


def tool_camera(fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                world_from_tool: np.ndarray, tool_from_camera: np.ndarray) -> Camera:
    """A camera carried by the tool (the wrist camera): its pose is the tool pose at the image's
    capture time composed with the hand-eye calibration."""
    return carried(Intrinsics(fx, fy, cx, cy, width, height), world_from_tool, tool_from_camera)


def carried(k: Intrinsics, world_from_tool: np.ndarray, tool_from_camera: np.ndarray) -> Camera:
    """`tool_camera` of intrinsics `k`."""
    return Camera.posed(k, np.asarray(world_from_tool) @ np.asarray(tool_from_camera))


def in_view(camera: Camera, centre: np.ndarray, half: np.ndarray, near: float = 0.03) -> bool:
    """Whether a box (centre, half-extents; world axes) lies wholly in the image, in front of
    the camera by at least `near`."""
    corners = np.asarray(centre) + np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                                             for sz in (-1, 1)]) * np.asarray(half)
    uv, z = camera.project(corners)
    m = IN_VIEW_MARGIN
    return bool(np.all(z > near) and np.all((uv >= m) & (uv <= [camera.width - m, camera.height - m])))


@dataclass(frozen=True)
class Update:
    """One change of an estimate: by what (``wrist`` or ``arrival``), how far [m, horizontal],
    and whether it was taken (a wrist fix beyond its gate is not)."""

    name: str
    source: str
    shift: float
    accepted: bool


class Estimates:
    """The pose (position, yaw) of every registered instance: the base estimate and the current
    (refined) one. `kinds` names each instance's kind (``object`` or ``fixture``)."""

    def __init__(self, kinds: dict[str, str]) -> None:
        self.kinds = kinds
        self.base: dict[str, tuple[np.ndarray, float]] = {}
        self.now: dict[str, tuple[np.ndarray, float]] = {}
        self.updates: list[Update] = []

    def set_base(self, name: str, pos: np.ndarray, yaw: float) -> None:
        """A new base estimate (from the base camera, or carried with the hand), which is also
        the current one."""
        self.base[name] = self.now[name] = (np.asarray(pos, dtype=float), float(yaw))

    def fix(self, name: str, pos: np.ndarray, yaw: float) -> bool:
        """A wrist fix: taken where it lies within the gate of the instance's kind of its base
        estimate."""
        if name not in self.base:
            return False
        shift = float(np.linalg.norm(np.asarray(pos)[:2] - self.now[name][0][:2]))
        ok = float(np.linalg.norm(np.asarray(pos)[:2] - self.base[name][0][:2])) <= GATES[self.kinds[name]]
        self.updates.append(Update(name, "wrist", shift, ok))
        if ok:
            self.now[name] = (np.asarray(pos, dtype=float), float(yaw))
        return ok

    def arrive(self, name: str, pos: np.ndarray) -> float:
        """The measurement at a transport's arrival: the estimate moves toward `pos` by at most
        `ARRIVAL_STEP`; returns how far it moved [m]."""
        if name not in self.now:
            return 0.0
        cur, yaw = self.now[name]
        step = np.asarray(pos, dtype=float) - cur
        length = float(np.linalg.norm(step))
        if length > ARRIVAL_STEP:
            step *= ARRIVAL_STEP / length
        self.now[name] = (cur + step, yaw)
        moved = float(np.linalg.norm(step[:2]))
        self.updates.append(Update(name, "arrival", moved, True))
        return moved


def hand_overlaps(world_from_tool: np.ndarray, lo: np.ndarray, hi: np.ndarray, centre: np.ndarray,
                  half: np.ndarray) -> bool:
    """Whether the hand's box [lo, hi] (tool frame) overlaps a box (centre, half-extents; world
    axes), both taken as boxes of the world axes (the hand's the hull of its turned corners): a
    view cuts the hand's pixels out (`without_tool`), so what it then sees of an instance the
    hand reaches into is only its rim, off its centre."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    t = np.asarray(world_from_tool, dtype=float)
    world = corners @ t[:3, :3].T + t[:3, 3]
    c, h = np.asarray(centre), np.asarray(half)
    return bool(np.all(world.min(axis=0) <= c + h) and np.all(world.max(axis=0) >= c - h))


def without_tool(depth: np.ndarray, camera: Camera, world_from_tool: np.ndarray, lo: np.ndarray,
                 hi: np.ndarray) -> np.ndarray:
    """`depth` with the robot's own hand cut out (self-filtering): every pixel whose point lies
    in the box [lo, hi] of the tool frame (the gripper and what it holds) becomes invalid, so
    that the fingers do not join the segment of an object they touch or push."""
    points = camera.back_project(depth)
    inv = np.linalg.inv(np.asarray(world_from_tool, dtype=float))
    local = points @ inv[:3, :3].T + inv[:3, 3]
    with np.errstate(invalid="ignore"):
        inside = np.all((local >= lo) & (local <= hi), axis=-1)
    return np.where(inside, np.nan, depth)
