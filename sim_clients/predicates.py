"""Goal predicates: data the methods never see, read from the simulator state only.

A clause holds when the object's box centre lies over the region's footprint, its bottom lies
within the region's height band, the hand no longer touches it, and it is at rest.
"""

from __future__ import annotations

import numpy as np

from .env import TabletopEnv
from .tasks import Clause

REST_SPEED = 0.05
"""Speed under which an object counts as at rest [m/s]."""


def clause_holds(env: TabletopEnv, clause: Clause) -> bool:
    """A relocation: the object rests on or in the region. A push: its centre is over it."""
    centre, half = env.box(clause.object)
    r_centre, r_half = env.region_box(clause.destination, clause.region)
    inside_xy = bool(np.all(np.abs(centre[:2] - r_centre[:2]) <= r_half[:2]))
    if clause.relation == "push_toward":
        return inside_xy and env.velocity(clause.object) < REST_SPEED
    bottom = centre[2] - half[2]
    in_band = r_centre[2] - r_half[2] - 0.015 <= bottom <= r_centre[2] + r_half[2]
    return inside_xy and in_band and not env.touching_hand(clause.object) and env.velocity(clause.object) < REST_SPEED


def goal_holds(env: TabletopEnv, clauses: tuple[Clause, ...]) -> bool:
    return all(clause_holds(env, c) for c in clauses)
