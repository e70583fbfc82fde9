"""Does a backbone look where the object is? Two closed-loop probes of any openpi-style policy
(``infer(obs) -> {"actions": ...}``) on a cell's stored initial states, in the simulator.

- **follow**: the instructed object is displaced by +-`shift` along x and along y before the
  first query; the policy runs `steps` control steps from the home pose. The slope of the hand's
  resulting horizontal position on the displacement is 1 for a policy that goes where the object
  is and 0 for one that replays where it habitually was.
- **residual**: the hand is first driven (by a scripted controller, gripper open) to the hover
  height over the object, offset by +-`shift` along x and along y; the policy then runs `steps`
  steps. The slope of the remaining hand-object offset on the initial one is 0 for a policy that
  corrects its own approach error and 1 for one that ignores it.

Each slope is fitted on the displaced runs of every trial, per axis; a policy with a ``reset()``
is reset before each run. `Reference` probes the demonstrator itself (it reads 0.96-1.05 and
0.00-0.04 on O2, O4 and O7), the behaviour a backbone imitates. Nothing of this is sent to
or measured by the proxy: it is a diagnostic of stand-in backbones (a learned network's failures
to localise show here before they show as failed grasps).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .. import hand
from ..cells import Cell, initial_state
from ..demonstrator import Demonstrator
from ..env import Pose, TabletopEnv
from ..episode import IDLE_ACTION, observation
from ..loop import IDLE_STEPS

HOVER = 0.07
"""Height of the residual probe's start over the object's top [m] (the demonstrator hovers 6-11 cm)."""


@dataclass(frozen=True)
class Probe:
    cell: str
    follow: tuple[float, float]     # slope of the hand's position on the object's displacement, x and y
    residual: tuple[float, float]   # slope of the remaining offset on the initial one, x and y

    def row(self) -> str:
        return (f"| {self.cell} | {self.follow[0]:+.2f} | {self.follow[1]:+.2f} | "
                f"{self.residual[0]:+.2f} | {self.residual[1]:+.2f} |")


HEADER = "| cell | follow x | follow y | residual x | residual y |\n|---|---|---|---|---|"


def _run(env: TabletopEnv, cell: Cell, policy, steps: int, replan: int) -> None:
    if hasattr(policy, "reset"):
        policy.reset()
    pending: list = []
    for k in range(steps):
        if not pending:
            pending = list(np.asarray(policy.infer(observation(env, cell, "probe", k, grounding=False))["actions"])
                           [:replan])
        env.step(pending.pop(0))


class Reference:
    """The demonstrator itself as the probed policy, one action a query: what the probes read
    for the behaviour the backbone was trained to imitate (near 1 and 0 where the probe is sound)."""

    def __init__(self, env: TabletopEnv, cell: Cell, seed: int = 0) -> None:
        self.env, self.task, self.seed, self.actions = env, cell.task, seed, None

    def reset(self) -> None:
        self.actions = Demonstrator(self.env, self.task, np.random.default_rng(self.seed)).actions()

    def infer(self, obs: dict) -> dict:
        return {"actions": np.asarray([next(self.actions)])}


def _drive(env: TabletopEnv, goal: np.ndarray, steps: int = 40) -> None:
    """The hand to `goal` by a proportional controller on the same delta actions, gripper open."""
    for _ in range(steps):
        a = np.r_[np.zeros(6), -1.0]
        a[:3] = np.clip(1.3 * (goal - env.hand.pos(env.data)) / hand.POS_SCALE, -1, 1)
        env.step(a)


def _slope(x: list[float], y: list[float]) -> float:
    return float(np.polyfit(x, y, 1)[0])


def probe(policy, cell: Cell, trials: int = 3, shift: float = 0.02, steps: int = 10, replan: int = 5,
          env: TabletopEnv | None = None) -> Probe:
    """Both probes of `policy` on `cell`'s first `trials` stored initial states (module doc), in
    `env` (a new one of the cell's layout by default)."""
    env = env or TabletopEnv(cell.task.layout)
    name = cell.task.clauses[0].object
    moves = [np.array(d) * shift for d in ((1, 0), (-1, 0), (0, 1), (0, -1))]
    follow: dict[int, tuple[list, list]] = {0: ([], []), 1: ([], [])}
    residual: dict[int, tuple[list, list]] = {0: ([], []), 1: ([], [])}
    for trial in range(trials):
        start = initial_state(cell, trial)
        for d in moves:
            axis = int(np.flatnonzero(d)[0])
            pose = start.poses[name]
            moved = Pose((pose.pos[0] + d[0], pose.pos[1] + d[1], pose.pos[2]), pose.quat)
            env.reset(replace(start, poses=start.poses | {name: moved}))
            for _ in range(IDLE_STEPS):
                env.step(IDLE_ACTION)
            _run(env, cell, policy, steps, replan)
            follow[axis][0].append(d[axis])
            follow[axis][1].append(env.hand.pos(env.data)[axis])

            env.reset(start)
            centre, half = env.box(name)
            _drive(env, np.r_[centre[:2] + d, centre[2] + half[2] + HOVER])
            before = env.hand.pos(env.data)[axis] - env.box(name)[0][axis]
            _run(env, cell, policy, steps, replan)
            residual[axis][0].append(before)
            residual[axis][1].append(env.hand.pos(env.data)[axis] - env.box(name)[0][axis])
    return Probe(cell.name, tuple(_slope(*follow[a]) for a in (0, 1)), tuple(_slope(*residual[a]) for a in (0, 1)))
