"""The scripted demonstrator: hover, align, descend, close, lift, carry, place, release.

It reads the simulator's state (privileged, as a human teleoperator sees the scene) and emits
the same 7-D delta actions a policy does, through the same lagging controller, so recorded
demonstrations carry realistic tracking. Each demonstration draws its own noise (hover and
carry heights, approach gain, grasp and release offsets, pauses), so that the statistics mined
from them have spread. A push variant moves an object along the table with the closed hand.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from . import hand
from .catalog import FIXTURES, OBJECTS
from .env import TabletopEnv
from .tasks import Clause, Task

VERSION = 2
"""Bumped whenever what the demonstrator does changes: caches of rendered demonstrations (the
visuomotor training set) are rebuilt for another version. 2: round objects in the table's frame,
one turning sense near a quarter turn."""


@dataclass(frozen=True)
class Style:
    """One demonstration's draw of the demonstrator's habits."""

    hover: float        # height of the hover above the grasp point [m]
    carry_clear: float  # clearance of the held object over obstacles while carrying [m]
    gain: float         # proportional gain of the approach (action per step-scale of error)
    grasp_jitter: np.ndarray  # offset of the grasp point, object frame [m]
    release_jitter: np.ndarray  # offset of the release point, world xy [m]
    release_drop: float  # height of the object's bottom over the surface at release [m]
    pause: int          # steps of stillness after closing and opening
    tilt: float         # std of the operator's wrist wobble, rotation action units
    hesitation: float   # chance per step of stopping to look, while moving

    @staticmethod
    def draw(rng: np.random.Generator) -> Style:
        return Style(hover=rng.uniform(0.06, 0.11), carry_clear=rng.uniform(0.05, 0.09), gain=rng.uniform(1.1, 1.6),
                     grasp_jitter=np.r_[rng.normal(0, 0.003, 2), rng.normal(0, 0.002)],
                     release_jitter=rng.normal(0, 0.01, 2), release_drop=rng.uniform(0.008, 0.02),
                     pause=int(rng.integers(2, 5)), tilt=rng.uniform(0.02, 0.08), hesitation=rng.uniform(0.0, 0.02))


class Demonstrator:
    """Yields actions for a task's clauses in order, given the live environment."""

    MAX_STEPS_PER_PHASE = 90

    def __init__(self, env: TabletopEnv, task: Task, rng: np.random.Generator) -> None:
        self.env, self.task, self.rng = env, task, rng
        self.style = Style.draw(rng)
        self.noise = 0.03  # action noise, std in action units

    def actions(self) -> Iterator[np.ndarray]:
        for clause in self.task.clauses:
            yield from self._push(clause) if clause.relation == "push_toward" else self._relocate(clause)
        yield from self._move(self._tcp() + np.r_[0, 0, 0.08], grip=-1.0, tol=0.02)

    # -- one relocation ----------------------------------------------------------------------

    def _relocate(self, clause: Clause) -> Iterator[np.ndarray]:
        env, s = self.env, self.style
        side_approach = FIXTURES[env.layout.entity(clause.destination).type].side_approach
        grasp, yaw = self._grasp_target(clause.object, side_approach)
        clear = self._clear_height(grasp)
        yield from self._move(np.r_[self._tcp()[:2], max(self._tcp()[2], clear)], grip=-1.0, tol=0.02)
        yield from self._move(grasp + np.r_[0, 0, s.hover], grip=-1.0, yaw=yaw, tol=0.008)
        grasp, yaw = self._grasp_target(clause.object, side_approach)  # it may have been nudged
        yield from self._move(grasp, grip=-1.0, yaw=yaw, tol=0.004)
        yield from self._hold(grip=1.0, steps=6 + s.pause)
        # Carry: lift clear of everything between here and the destination, then go over it.
        centre, half = env.box(clause.object)
        held = self._tcp() - np.r_[centre[:2], centre[2] - half[2]]  # TCP from the object's bottom centre
        target, side = self._release_target(clause, held)
        lift = max(self._clear_height(target, carrying=held[2]), self._tcp()[2] + 0.05)
        yield from self._move(np.r_[self._tcp()[:2], lift], grip=1.0, tol=0.015)
        if side:  # in front of the compartment at the release height, then in
            front = target + np.r_[0, -0.16, 0.012]
            yield from self._move(np.r_[front[:2], lift], grip=1.0, tol=0.015)
            yield from self._move(front, grip=1.0, tol=0.01)
            yield from self._move(target + np.r_[0, 0, 0.012], grip=1.0, tol=0.008)
        else:
            yield from self._move(np.r_[target[:2], lift], grip=1.0, tol=0.012)
            yield from self._move(target, grip=1.0, tol=0.006)
        yield from self._hold(grip=-1.0, steps=6 + s.pause)
        if side:
            yield from self._move(self._tcp() + np.r_[0, -0.16, 0.0], grip=-1.0, tol=0.015)
        yield from self._move(self._tcp() + np.r_[0, 0, 0.06], grip=-1.0, tol=0.015)

    # -- one push ------------------------------------------------------------------------------

    def _push(self, clause: Clause) -> Iterator[np.ndarray]:
        """Close the hand, set it down behind the object on the object-destination line, and
        push along that line until the object's centre is over the destination."""
        env, s = self.env, self.style
        centre, half = env.box(clause.object)
        goal, _ = env.region_box(clause.destination, clause.region)
        line = goal[:2] - centre[:2]
        u = line / max(float(np.linalg.norm(line)), 1e-6)
        behind = centre[:2] - u * (float(np.max(half[:2])) + 0.03)
        height = max(centre[2] - 0.3 * half[2], 0.012)
        yaw = math.atan2(u[1], u[0])  # the fingers' closing axis across the line: the pads' flat faces push
        yield from self._hold(grip=1.0, steps=4)
        yield from self._move(
            np.r_[self._tcp()[:2], max(self._tcp()[2], centre[2] + half[2] + s.hover)], grip=1.0, tol=0.02
        )
        yield from self._move(np.r_[behind, centre[2] + half[2] + s.hover], grip=1.0, yaw=yaw, tol=0.008)
        yield from self._move(np.r_[behind, height], grip=1.0, yaw=yaw, tol=0.006)
        for _ in range(self.MAX_STEPS_PER_PHASE):
            centre, half = env.box(clause.object)
            remaining = float(np.dot(goal[:2] - centre[:2], u))
            if remaining < 0.01:
                break
            ahead = centre[:2] - u * (float(np.max(half[:2])) + 0.012) + u * min(remaining, 0.04)
            yield from self._move(np.r_[ahead, height], grip=1.0, yaw=yaw, tol=0.01)
        yield from self._move(self._tcp() - np.r_[0.04 * u, 0.0], grip=1.0, tol=0.01)

    def _grasp_target(self, name: str, side_approach: bool = False) -> tuple[np.ndarray, float]:
        """TCP position and yaw that hold the object. For a compartment entered from the front
        (along y), the fingers close along x, so that they can leave it the way they came."""
        spec = OBJECTS[self.env.layout.entity(name).type]
        pose = self.env.pose(name)
        # A round object's yaw cannot be seen: it is held in the table's frame, not its own.
        rot = Rotation.identity() if spec.round else Rotation.from_quat(np.r_[pose.quat[1:], pose.quat[0]])
        point = np.asarray(pose.pos) + rot.apply(np.asarray(spec.grasp) + self.style.grasp_jitter)
        yaw = math.pi / 2 if side_approach else rot.as_euler("ZYX")[0] + spec.grasp_yaw
        return point, yaw

    def _release_target(self, clause: Clause, held: np.ndarray) -> tuple[np.ndarray, bool]:
        """Where the TCP lets go: the object's bottom centre over the region (with this
        demonstration's offset), `release_drop` above its surface."""
        centre, half = self.env.region_box(clause.destination, clause.region)
        surface = centre[2] - half[2]
        xy = centre[:2] + np.clip(self.style.release_jitter, -0.5 * half[:2], 0.5 * half[:2])
        side = FIXTURES[self.env.layout.entity(clause.destination).type].side_approach
        return np.r_[xy, surface + self.style.release_drop] + held, side

    def _clear_height(self, point: np.ndarray, carrying: float = 0.0) -> float:
        """A TCP height from which the hand (and what it holds) passes over every entity
        between here and `point`."""
        here = self._tcp()
        top = 0.0
        for e in self.env.layout.entities:
            spec = e.spec
            if getattr(spec, "side_approach", False):
                continue  # a shelf is gone around, not over
            c, h = self.env.box(e.name)
            if near_segment(c[:2], here[:2], point[:2], float(np.hypot(*h[:2])) + 0.06):
                top = max(top, c[2] + h[2])
        return top + carrying + self.style.carry_clear

    # -- motion primitives -------------------------------------------------------------------

    def _tcp(self) -> np.ndarray:
        return self.env.hand.pos(self.env.data)

    def _yaw(self) -> float:
        return float(self.env.hand.rotation(self.env.data).as_euler("ZYX")[0])

    def _move(self, goal: np.ndarray, grip: float, yaw: float | None = None, tol: float = 0.01) -> Iterator[np.ndarray]:
        for _ in range(self.MAX_STEPS_PER_PHASE):
            err = goal - self._tcp()
            a = np.zeros(7)
            a[:3] = np.clip(self.style.gain * err / hand.POS_SCALE, -1, 1)
            yaw_err = 0.0
            if yaw is not None:
                yaw_err = turn(yaw, self._yaw())
                a[5] = np.clip(self.style.gain * yaw_err / hand.ROT_SCALE, -1, 1)
            a[:6] += self.rng.normal(0, self.noise, 6) * (np.abs(a[:6]) > 0.05)
            # A teleoperator's wrist wobbles and is brought back upright: tilt noise with a
            # restoring term, so that demonstrated postures have the spread human ones have.
            tilt = self.env.hand.rotation(self.env.data).as_rotvec()[:2]
            a[3:5] += -self.style.gain * tilt / hand.ROT_SCALE + self.rng.normal(0, self.style.tilt, 2)
            a[6] = grip
            if np.linalg.norm(err) < tol and abs(yaw_err) < 0.05:
                return
            if self.rng.random() < self.style.hesitation:  # a pause to look, as operators do
                yield from self._hold(grip, int(self.rng.integers(3, 16)))
            yield np.clip(a, -1, 1)

    def _hold(self, grip: float, steps: int) -> Iterator[np.ndarray]:
        for _ in range(steps):
            yield np.r_[np.zeros(6), grip]


TURN_HABIT = 0.4
"""How far past a quarter turn [rad] the demonstrator still turns clockwise (see `turn`)."""


def turn(target: float, yaw: float) -> float:
    """The yaw error [rad] from `yaw` to `target` for a hand that is the same after a half turn,
    in [-pi/2 - TURN_HABIT, pi/2 - TURN_HABIT). Near a quarter turn, where the two ways round are
    about equal, an operator keeps one habit (clockwise) instead of letting noise in the hand's
    yaw pick the sense: demonstrations whose sense flipped on what cannot be seen would teach a
    policy the mean of two turns, none."""
    return (target - yaw + math.pi / 2 + TURN_HABIT) % math.pi - math.pi / 2 - TURN_HABIT


def near_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float) -> bool:
    """Whether `p` lies within `radius` of the segment from `a` to `b`."""
    ab = b - a
    t = 0.0 if not ab.any() else float(np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0, 1))
    return float(np.linalg.norm(a + t * ab - p)) <= radius
