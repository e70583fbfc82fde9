"""The statistics every mechanism steps with, read once from the statistics file."""

from __future__ import annotations

from dataclasses import dataclass

from stats.schema import Stats


@dataclass(frozen=True)
class Gains:
    kappa_p: float      # tracking gain of translation (P1)
    kappa_r: float      # ... of rotation
    s: float            # approach step bound [m] (Eq. 6)
    s_r: float          # rotation step bound [rad]
    s_carry: float      # carry step bound [m]
    eps: float          # epsilon [m]
    n: int              # consecutive replans of a verdict (n)

    @staticmethod
    def of(stats: Stats) -> Gains:
        g, c = stats.globals, stats.config
        return Gains(g.kappa_p, g.kappa_R, g.step_approach, g.step_rot, g.step_carry, c.epsilon, c.n_consecutive)
