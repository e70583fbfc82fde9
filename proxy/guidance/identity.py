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


class TypeTable:
    """The descriptors of the training types that have demonstrations, for fast lookups."""

    def __init__(self, types: dict[str, dict], eps: float) -> None:
        rows = [(k, _phi(v["shape"])) for k, v in types.items() if v.get("shape") and v.get("demos")]
        self.names = [k for k, _ in rows]
        self.phi = np.array([p for _, p in rows]).reshape(-1, 4)
        self.log_phi = np.log(np.maximum(self.phi, 1e-6))
        self.eps = eps

    def identify(self, shape: dict | None, half: np.ndarray) -> Identity | None:
        """The training type of an entity with descriptor `shape` (or, lacking one, box `half`)."""
        if not self.names:
            return None
        if shape is None:
            shape = {"height": 2 * half[2], "widths": [2 * half[0], 2 * half[1]], "top_fill": 1.0}
        phi = _phi(shape)
        match = np.flatnonzero(np.all(np.abs(self.phi[:, :3] - phi[:3]) <= self.eps, axis=1))
        if len(match):
            return Identity(self.names[int(match[0])], True, 0.0)
        d = np.linalg.norm(self.log_phi - np.log(np.maximum(phi, 1e-6)), axis=1)
        k = int(np.argmin(d))
        return Identity(self.names[k], False, float(d[k]))


def identify(shape: dict | None, half: np.ndarray, types: dict[str, dict], eps: float) -> Identity | None:
    """One-off lookup (builds the table each call; the engine keeps one)."""
    return TypeTable(types, eps).identify(shape, half)
