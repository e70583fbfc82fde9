"""G2 geometric identity: which training type an entity is, decided by geometry, never by name.

An object is of a training type when its sorted extents (height and two widths) agree with the
type's within epsilon; else it is unseen and inherits the type with the smallest
||log phi - log phi'|| over (height, wider width, narrower width, top fill) (App. A.6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FILL_FLOOR = 0.02
"""Top fill below this counts as this, so that the log stays finite."""


@dataclass(frozen=True)
class Identity:
    type: str
    seen: bool
    distance: float


def _phi(shape: dict) -> np.ndarray:
    w = sorted(shape["widths"], reverse=True)
    return np.array([shape["height"], w[0], w[1], max(shape.get("top_fill", 1.0), FILL_FLOOR)], dtype=float)


def identify(shape: dict | None, half: np.ndarray, types: dict[str, dict], eps: float) -> Identity | None:
    """The training type of an entity with descriptor `shape` (or, lacking one, box `half`)."""
    candidates = {k: v for k, v in types.items() if v.get("shape") and v.get("demos")}
    if not candidates:
        return None
    if shape is None:
        shape = {"height": 2 * half[2], "widths": [2 * half[0], 2 * half[1]], "top_fill": 1.0}
    phi = _phi(shape)
    best, best_d = None, np.inf
    for name, t in candidates.items():
        other = _phi(t["shape"])
        if np.all(np.abs(phi[:3] - other[:3]) <= eps):
            return Identity(name, True, 0.0)
        d = float(np.linalg.norm(np.log(phi) - np.log(other)))
        if d < best_d:
            best, best_d = name, d
    return Identity(best, False, best_d)
