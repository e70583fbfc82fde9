"""Demonstration events (paper App. A.4), from relative motion, never from gripper width.

- engagement: the first frame from which the entity moves with the end-effector over a window
  of `window` frames (its offset to the TCP stays put while it travels);
- effect onset: the first frame from engagement on with the entity `onset_height` above rest;
- termination (= release): the last frame of that co-motion;
- entry: the first frame before engagement with the TCP inside the entity's rest box along at
  least two of the three world axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import Demo

CO_MOTION_TOL = 0.006
"""Largest change of the entity-TCP offset over a window that still counts as moving together [m]."""
MIN_TRAVEL = 0.01
"""Least travel of the entity over the window for it to count as moved [m]."""
SEPARATION = 0.015
"""Change of the carried offset that ends the co-motion [m]."""


@dataclass(frozen=True)
class Events:
    """Frame indices of one clause's events in one demonstration (None: did not happen)."""

    start: int          # first frame of this clause's approach (the previous termination, or 0)
    entry: int | None
    engagement: int | None
    onset: int | None
    termination: int | None

    @property
    def complete(self) -> bool:
        return None not in (self.entry, self.engagement, self.onset, self.termination)


def clause_events(demo: Demo, obj: str, start: int, window: int = 8, onset_height: float = 0.03) -> Events:
    i = demo.index(obj)
    pos = demo.entity_pos[:, i]
    rel = pos - demo.ee_pos
    n = len(pos)
    engagement = None
    if n > window:
        drift = np.linalg.norm(rel[window:] - rel[:-window], axis=1)
        travel = np.linalg.norm(pos[window:] - pos[:-window], axis=1)
        ok = (drift < CO_MOTION_TOL) & (travel > MIN_TRAVEL)
        ok[: max(start - 0, 0)] = False
        hits = np.flatnonzero(ok)
        engagement = int(hits[0]) if len(hits) else None
    onset = termination = entry = None
    if engagement is not None:
        rest_z = pos[start:engagement + 1, 2].min()
        above = np.flatnonzero(pos[engagement:, 2] > rest_z + onset_height)
        if len(above):
            onset = engagement + int(above[0])
            carried = rel[onset]
            apart = np.flatnonzero(np.linalg.norm(rel[onset:] - carried, axis=1) > SEPARATION)
            termination = onset + int(apart[0]) - 1 if len(apart) else n - 1
        entity = demo.entities[i]
        centre = pos[start]
        inside = np.abs(demo.ee_pos[start:engagement + 1] - centre) <= entity.half_extents
        two = np.flatnonzero(inside.sum(axis=1) >= 2)
        entry = start + int(two[0]) if len(two) else None
    return Events(start, entry, engagement, onset, termination)


def demo_events(demo: Demo, window: int = 8, onset_height: float = 0.03) -> list[Events]:
    """Events of every clause in order; each clause's approach starts at the previous termination."""
    out, start = [], 0
    for clause in demo.clauses:
        ev = clause_events(demo, clause.object, start, window, onset_height)
        out.append(ev)
        if ev.termination is not None:
            start = ev.termination
    return out
