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

from . import rot as R

DAMPING = 0.01
"""[m] lambda of the damped least squares: under it the step of a near-singular arm is bounded
rather than thrown across the joint range."""
MAX_STEP = 0.2
"""[rad or m] The largest change of any joint in one iteration, so that an iteration cannot
leap over the basin of the configuration it starts from."""
TOL_POS, TOL_ROT = 1e-4, 1e-3
"""[m], [rad] The pose errors at which the inverse kinematics stops as converged."""
ITERATIONS = 100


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
        limited = np.array([bool(m.jnt_limited[j]) for j in ids])
        ranges = np.array([m.jnt_range[j] for j in ids], dtype=float)
        self.lower = np.where(limited, ranges[:, 0], -np.inf)
        self.upper = np.where(limited, ranges[:, 1], np.inf)
        self.data = mujoco.MjData(m)
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))

    @property
    def dof(self) -> int:
        return len(self.joints)

    def within_limits(self, q: np.ndarray) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.lower) and np.all(q <= self.upper))

    def _set(self, q: np.ndarray) -> None:
        self.data.qpos[self.qadr] = q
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
        the limits."""
        q = np.clip(np.asarray(q0, dtype=float), self.lower, self.upper)
        pos, rot = np.asarray(pos, dtype=float), np.asarray(rot, dtype=float)
        e_pos = e_rot = math.inf
        for k in range(ITERATIONS + 1):
            here, turn = self.fk(q)
            err = np.r_[pos - here, R.log(rot @ turn.T)]
            e_pos, e_rot = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
            if e_pos <= TOL_POS and e_rot <= TOL_ROT:
                return IkResult(q, True, e_pos, e_rot, k)
            if k == ITERATIONS:
                break
            mujoco.mj_comPos(self.model, self.data)
            mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site)
            jac = np.vstack([self._jacp[:, self.dadr], self._jacr[:, self.dadr]])
            step = jac.T @ np.linalg.solve(jac @ jac.T + DAMPING**2 * np.eye(len(err)), err)
            biggest = float(np.max(np.abs(step)))
            if biggest > MAX_STEP:
                step *= MAX_STEP / biggest
            q = np.clip(q + step, self.lower, self.upper)
        return IkResult(q, False, e_pos, e_rot, ITERATIONS)
