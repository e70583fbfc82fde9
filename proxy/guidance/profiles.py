"""Action profiles (P1): how the engine reads a backbone's chunk and writes its own.

The core reasons in one layout, a delta end-effector layout (`DeltaEef`): per row a translation
command, a rotation-vector command and a gripper command, which the tracking gains kappa_p,
kappa_R and the command scales sigma_p, sigma_R turn into the realised step of Eq. 2. A profile
is what stands between that layout and the backbone's own actions:

* ``to_delta(chunk, g)``: the backbone's chunk as rows of the core's layout (what each row is
  predicted to do);
* ``from_delta(rows, g)``: rows the core planned (a transport, or the policy's chunk after the
  corridor, the floor or the envelope), as the backbone's actions;
* ``endpoint(chunk, g, origin)``: S2 (Eq. 2), where the chunk leaves the moving point `origin`
  and the tool's orientation;
* ``safe(chunk)``: the last word on anything sent (the joint limits of a joint profile).

Profiles:

* ``delta-eef`` (`DeltaEef`): LIBERO's 7-D deltas under OSC, with the gains fitted on the
  demonstrations. It is its own layout: both conversions are the identity.
* ``abs-eef`` (`AbsEef`): absolute TCP pose targets as DROID-style policies emit them,
  ``[x, y, z, rx, ry, rz, gripper]`` with the rotation as a rotation vector, world frame.
* ``joint`` (`Joint`): absolute joint targets plus the gripper, as on the xArm6:
  ``[q_1 .. q_n, gripper]``. Forward kinematics of the user's MJCF (`kinematics.Chain`) gives
  the predicted poses; planned rows become joint targets by inverse kinematics, row by row,
  continuous from the current joint state (``reguide/joints``), inside the joint limits.

The pose-target profiles present themselves to the core through `UNIT`, a delta layout of 1 m
and 1 rad per unit with no command limit, and unit gains (the paper's appendix: on the robot
the commanded pose is where the hand goes). Where a profile cannot express a plan (no joint
state, no inverse kinematics within the limits) it raises `ProfileError`, and the engine passes
the policy through, naming the cause.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import mujoco
import numpy as np

from ..errors import ProxyError
from . import rot as R
from .predict import endpoint

if TYPE_CHECKING:
    from stats.schema import Stats

    from ..side_channel import SideChannel


class ProfileError(ProxyError):
    """A chunk or a plan that the profile cannot convert; the reason is a sentence."""


@dataclass(frozen=True)
class DeltaEef:
    """A delta end-effector layout: a[pos] translation, a[rot] rotation vector, a[grip] gripper,
    each command scaled by its sigma [m or rad per unit] and clipped to `limit`; kappa_p and
    kappa_r are the tracking gains the core predicts with (P1, Eq. 2)."""

    name: str
    dim: int
    pos: slice
    rot: slice
    grip: int
    pos_scale: float
    rot_scale: float
    grip_open: float
    grip_close: float
    limit: float = 1.0
    kappa_p: float = 1.0
    kappa_r: float = 1.0

    def core(self, stats: Stats) -> Core:
        """This layout with the fitted gains, its own profile; the statistics' envelopes are in
        its units."""
        g = stats.globals
        bound = replace(self, kappa_p=g.kappa_p, kappa_r=g.kappa_R)
        return Core(bound, bound, (g.envelope_approach, g.envelope_carry, g.envelope_rot))

    def to_delta(self, chunk: np.ndarray, g: SideChannel) -> np.ndarray:
        return chunk

    def from_delta(self, rows: np.ndarray, g: SideChannel) -> np.ndarray:
        return rows

    def endpoint(self, chunk: np.ndarray, g: SideChannel, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return endpoint(origin, g.ee_rot, chunk, self, self.kappa_p, self.kappa_r)

    def safe(self, chunk: np.ndarray) -> np.ndarray:
        return chunk


@dataclass(frozen=True)
class Core:
    """What the engine works with: the profile it converts through, the delta layout it plans
    in (gains bound) and the G12 envelopes of translation approaching, translation carrying and
    rotation, in that layout's units."""

    profile: Profile
    layout: DeltaEef
    envelopes: tuple[float, float, float]


class Profile(Protocol):
    name: str
    dim: int

    def core(self, stats: Stats) -> Core: ...
    def to_delta(self, chunk: np.ndarray, g: SideChannel) -> np.ndarray: ...
    def from_delta(self, rows: np.ndarray, g: SideChannel) -> np.ndarray: ...
    def endpoint(self, chunk: np.ndarray, g: SideChannel,
                 origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...
    def safe(self, chunk: np.ndarray) -> np.ndarray: ...


POS, ROT, GRIP, DIM = slice(0, 3), slice(3, 6), 6, 7
"""The columns of the core's layout: translation, rotation vector, gripper; and its width."""

DELTA_EEF = DeltaEef("delta-eef", DIM, POS, ROT, GRIP, 0.05, 0.5, -1.0, 1.0)
"""LIBERO-style 7-D delta actions under OSC: 0.05 m and 0.5 rad per unit, gripper -1 open."""


def unit(grip_open: float, grip_close: float) -> DeltaEef:
    """The core's layout for pose-target profiles: metres and radians, no command limit, unit gains."""
    return DeltaEef("unit", DIM, POS, ROT, GRIP, 1.0, 1.0, grip_open, grip_close, math.inf)


class _PoseTargets:
    """What the pose-target profiles share: rows are absolute poses; `_poses` reads them and
    `_start` is the pose the rows continue from."""

    name: str
    dim: int
    grip: int
    grip_open: float
    grip_close: float

    def core(self, stats: Stats) -> Core:
        """The unit layout; the envelopes, mined as delta commands of the demonstrations, in
        metres and radians per row through the mined gains and command scales."""
        g, c = stats.globals, stats.config
        p, r = g.kappa_p * c.pos_scale, g.kappa_R * c.rot_scale
        return Core(self, unit(self.grip_open, self.grip_close),
                    (g.envelope_approach * p, g.envelope_carry * p, g.envelope_rot * r))

    def _start(self, g: SideChannel) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _pose(self, row: np.ndarray, g: SideChannel) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def to_delta(self, chunk: np.ndarray, g: SideChannel) -> np.ndarray:
        """Row k: the step from row k-1's pose (row 0: from the start pose), its rotation as the
        world-frame rotation vector log(R_k R_{k-1}^T) (MuJoCo's quaternion difference)."""
        pos, rot = self._start(g)
        out = np.zeros((len(chunk), DIM))
        prev, here, local = np.empty(4), np.empty(4), np.empty(3)
        mujoco.mju_mat2Quat(prev, rot.ravel())
        for k, row in enumerate(chunk):
            p, r = self._pose(row, g)
            mujoco.mju_mat2Quat(here, r.ravel())
            mujoco.mju_subQuat(local, here, prev)     # prev * exp(local) = here
            out[k, POS], out[k, ROT] = p - pos, rot @ local
            pos, rot, prev, here = p, r, here, prev
        out[:, GRIP] = chunk[:, self.grip]
        return out

    def endpoint(self, chunk: np.ndarray, g: SideChannel, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """S2 with unit gains: the last row's pose, the moving point displaced with the TCP."""
        if len(chunk) == 0:
            return origin.copy(), g.ee_rot
        start, _ = self._start(g)
        p, r = self._pose(chunk[-1], g)
        return origin + (p - start), r

    def safe(self, chunk: np.ndarray) -> np.ndarray:
        return chunk

    def _poses(self, rows: np.ndarray, g: SideChannel):
        """The TCP poses the planned `rows` (unit layout) step through, from the start pose."""
        pos, rot = self._start(g)
        for row in rows:
            pos, rot = pos + row[POS], R.exp(row[ROT]) @ rot
            yield pos, rot


@dataclass(frozen=True)
class AbsEef(_PoseTargets):
    """Absolute TCP targets ``[x, y, z, rx, ry, rz, gripper]`` (world frame, rotation vector)."""

    name: str = "abs-eef"
    dim: int = DIM
    grip: int = GRIP
    grip_open: float = 0.0
    grip_close: float = 1.0

    def _start(self, g: SideChannel) -> tuple[np.ndarray, np.ndarray]:
        return g.ee_pos, g.ee_rot

    def _pose(self, row: np.ndarray, g: SideChannel) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(row[POS], dtype=float), R.exp(row[ROT])

    def from_delta(self, rows: np.ndarray, g: SideChannel) -> np.ndarray:
        out = np.zeros((len(rows), self.dim))
        for k, (pos, rot) in enumerate(self._poses(rows, g)):
            out[k, POS], out[k, ROT] = pos, R.log(rot)
        out[:, self.grip] = rows[:, GRIP]
        return out


class Joint(_PoseTargets):
    """Absolute joint targets ``[q_1 .. q_n, gripper]`` of the arm `chain` (`kinematics.Chain`).
    Poses are the chain's forward kinematics, the current one that of ``reguide/joints`` (so a
    plan of zero steps holds the arm where it is, whatever the calibration between the model's
    tool site and ``reguide/ee_pos``). One instance serves one thread."""

    name = "joint"

    def __init__(self, chain, grip_open: float = 0.0, grip_close: float = 1.0) -> None:
        self.chain = chain
        self.dim, self.grip = chain.dof + 1, chain.dof
        self.grip_open, self.grip_close = grip_open, grip_close

    @staticmethod
    def load(path: str | Path, site: str, joints: list[str] | None = None, **grips: float) -> Joint:
        from .kinematics import Chain

        return Joint(Chain(path, site, joints), **grips)

    def joints(self, g: SideChannel) -> np.ndarray:
        q = g.joints
        if q is None:
            raise ProfileError("the joint profile needs reguide/joints in the side channel")
        if q.shape != (self.chain.dof,):
            raise ProfileError(f"reguide/joints holds {q.shape[0]} positions for an arm of {self.chain.dof} "
                               f"joints ({', '.join(self.chain.joints)})")
        return q

    def _start(self, g: SideChannel) -> tuple[np.ndarray, np.ndarray]:
        return self.chain.fk(self.joints(g))

    def _pose(self, row: np.ndarray, g: SideChannel) -> tuple[np.ndarray, np.ndarray]:
        return self.chain.fk(row[:self.chain.dof])

    def from_delta(self, rows: np.ndarray, g: SideChannel) -> np.ndarray:
        """Joint targets by inverse kinematics, each row from the previous row's solution
        (the first from the current joint state), inside the limits; raises `ProfileError`
        naming the row that no solution reaches."""
        out = np.zeros((len(rows), self.dim))
        q = self.joints(g)
        for k, (pos, rot) in enumerate(self._poses(rows, g)):
            res = self.chain.ik(pos, rot, q)
            if not res.ok:
                raise ProfileError(f"no joint solution within the limits for row {k} of the plan "
                                   f"({res.pos_error:.4f} m, {res.rot_error:.3f} rad short)")
            q = out[k, :self.chain.dof] = res.q
        out[:, self.grip] = rows[:, GRIP]
        return out

    def safe(self, chunk: np.ndarray) -> np.ndarray:
        """Joint targets clipped into the joint limits (the policy's own included)."""
        q = chunk[:, :self.chain.dof]
        if np.all(q >= self.chain.lower) and np.all(q <= self.chain.upper):
            return chunk
        out = chunk.copy()
        out[:, :self.chain.dof] = np.clip(q, self.chain.lower, self.chain.upper)
        return out


PROFILES: dict[str, DeltaEef | AbsEef] = {"delta-eef": DELTA_EEF, "abs-eef": AbsEef()}
"""The profiles that need nothing but their name; ``joint`` needs the arm (`make`)."""
NAMES = (*PROFILES, "joint")


def make(name: str, robot_model: str | Path | None = None, robot_site: str = "tcp",
         robot_joints: list[str] | None = None) -> Profile:
    """The profile `name`; ``joint`` loads the arm from the MJCF `robot_model` (its tool site
    `robot_site`, its joints `robot_joints` in action order, default all hinge and slide
    joints). Raises ValueError naming what is wrong."""
    if name == "joint":
        if robot_model is None:
            raise ValueError("the joint profile needs --robot-model, an MJCF of the arm")
        try:
            return Joint.load(robot_model, robot_site, robot_joints)
        except FileNotFoundError as exc:
            raise ValueError(str(exc)) from None
    if name not in PROFILES:
        raise ValueError(f"profile {name!r} is unknown; profiles: {', '.join(NAMES)}")
    return PROFILES[name]
