"""The kinematics a joint-space action profile needs: forward kinematics of an arm described by
an MJCF file, and inverse kinematics that stays inside the joint limits, both on MuJoCo's own
model of the arm (its joint axes and origins, its Jacobians).

`Chain` takes the arm's joints (every hinge or slide joint of the model unless named) and a
tool site. `fk(q)` is the site's pose for joint positions `q` (in the chain's joint order);
`ik(pos, rot, q0)` is damped least squares from `q0` on the site's Jacobian, projected onto the
joint limits at every iteration, so that no answer ever leaves them; where it cannot reach the
pose within tolerance it says so (`IkResult.ok` false) with the remaining errors, and the caller
decides (the joint profile passes the policy's chunk through, naming the cause).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

DAMPING = 0.01
"""[m] lambda of the damped least squares: under it the step of a near-singular arm is bounded
rather than thrown across the joint range."""
MAX_STEP = 0.2
"""[rad or m] The largest change of any joint in one iteration, so that an iteration cannot
leap over the basin of the configuration it starts from."""
TOL_POS, TOL_ROT = 5e-4, 5e-3
"""[m], [rad] The pose errors at which the inverse kinematics stops as converged: half a
millimetre and a third of a degree, well under what a grasp of the demonstrations resolves, so
that a row planned a step from the previous one converges in one iteration."""
ITERATIONS = 100
TWIST = 6
"""The size of a pose error: three of translation [m], three of rotation [rad]."""


@dataclass(frozen=True)
class IkResult:
    q: np.ndarray            # joint positions, inside the limits [rad or m]
    ok: bool                 # the pose was reached within the tolerances
    pos_error: float         # [m]
    rot_error: float         # [rad]
    iterations: int


class Chain:
    """An arm of the model in `source` (an MJCF path, or a compiled `mujoco.MjModel`) whose tool
    is the site `site`; `joints`: the arm's joint names in action order (default: every hinge
    and slide joint, in the model's order)."""

    def __init__(self, source: str | Path | mujoco.MjModel, site: str, joints: list[str] | None = None) -> None:
        if isinstance(source, mujoco.MjModel):
            self.model = source
        else:
            path = Path(source)
            if not path.is_file():
                raise FileNotFoundError(f"robot model {path}: no such file")
            try:
                self.model = mujoco.MjModel.from_xml_path(str(path))
            except ValueError as exc:
                raise ValueError(f"robot model {path}: {exc}") from None
        m = self.model
        self.site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
        if self.site < 0:
            raise ValueError(f"robot model has no site {site!r}")
        arm = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        if joints is None:
            ids = [j for j in range(m.njnt) if int(m.jnt_type[j]) in arm]
        else:
            ids = []
            for name in joints:
                j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
                if j < 0 or int(m.jnt_type[j]) not in arm:
                    raise ValueError(f"robot model has no hinge or slide joint {name!r}")
                ids.append(j)
        if not ids:
            raise ValueError("robot model has no hinge or slide joints")
        self.joints = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in ids]
        self.qadr = np.array([m.jnt_qposadr[j] for j in ids])
        self.dadr = np.array([m.jnt_dofadr[j] for j in ids])
        self._q, self._d = _run(self.qadr), _run(self.dadr)
        limited = np.array([bool(m.jnt_limited[j]) for j in ids])
        ranges = np.array([m.jnt_range[j] for j in ids], dtype=float)
        self.lower = np.where(limited, ranges[:, 0], -np.inf)
        self.upper = np.where(limited, ranges[:, 1], np.inf)
        self.data = mujoco.MjData(m)
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._jac = np.zeros((TWIST, self.dof))
        self._damp = DAMPING**2 * np.eye(TWIST)
        self._at: np.ndarray | None = None   # the last answer of `ik`: `data` holds its kinematics

    @property
    def dof(self) -> int:
        return len(self.joints)

    def within_limits(self, q: np.ndarray) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.lower) and np.all(q <= self.upper))

    def _set(self, q: np.ndarray) -> None:
        self._at = None
        self.data.qpos[self._q] = q
        mujoco.mj_kinematics(self.model, self.data)

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The tool site's position [m] and orientation (3x3), world frame, at joints `q`."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.dof,):
            raise ValueError(f"{q.shape[0] if q.ndim else 0} joint positions for a chain of {self.dof}")
        self._set(q)
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(3, 3).copy()

    def ik(self, pos: np.ndarray, rot: np.ndarray, q0: np.ndarray) -> IkResult:
        """Joint positions that put the tool site at (`pos`, `rot`), from `q0` (clipped into the
        limits first): damped least squares on the site's Jacobian, each iterate projected onto
        the limits. The orientation error is MuJoCo's quaternion difference, in the world frame.
        Solving a row of a plan from the previous row's answer (`q0` the array `ik` returned
        last) reuses its kinematics."""
        m, d, site = self.model, self.data, self.site
        warm = q0 is self._at and q0 is not None
        q = q0 if warm else np.clip(np.asarray(q0, dtype=float), self.lower, self.upper)
        pos = np.asarray(pos, dtype=float)
        want, have, local = np.empty(4), np.empty(4), np.empty(3)
        mujoco.mju_mat2Quat(want, np.asarray(rot, dtype=float).ravel())
        err, x, jac = np.empty(TWIST), np.empty(TWIST), self._jac
        e_pos = e_rot = math.inf
        for k in range(ITERATIONS + 1):
            if not (warm and k == 0):
                self._set(q)
            err[:3] = pos - d.site_xpos[site]
            mujoco.mju_mat2Quat(have, d.site_xmat[site])
            mujoco.mju_subQuat(local, want, have)          # have * exp(local) = want
            err[3:] = d.site_xmat[site].reshape(3, 3) @ local
            e_pos = math.sqrt(err[0] * err[0] + err[1] * err[1] + err[2] * err[2])
            e_rot = math.sqrt(local[0] * local[0] + local[1] * local[1] + local[2] * local[2])
            if e_pos <= TOL_POS and e_rot <= TOL_ROT:
                self._at = q
                return IkResult(q, True, e_pos, e_rot, k)
            if k == ITERATIONS:
                break
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, self._jacp, self._jacr, site)
            jac[:3], jac[3:] = self._jacp[:, self._d], self._jacr[:, self._d]
            gram = jac @ jac.T + self._damp                # (J J^T + lambda^2 I) x = e, by Cholesky
            mujoco.mju_cholFactor(gram, 0.0)
            mujoco.mju_cholSolve(x, gram, err)
            step = jac.T @ x
            biggest = float(np.abs(step).max())
            if biggest > MAX_STEP:
                step *= MAX_STEP / biggest
            q = np.clip(q + step, self.lower, self.upper)
        return IkResult(q, False, e_pos, e_rot, ITERATIONS)


def _run(index: np.ndarray) -> np.ndarray | slice:
    """An index array as a slice where it is a run of consecutive indices (a view, not a copy)."""
    if len(index) and np.array_equal(index, np.arange(index[0], index[0] + len(index))):
        return slice(int(index[0]), int(index[0]) + len(index))
    return index
