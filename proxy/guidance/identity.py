"""G2 geometric identity: which training type an entity is, decided by geometry, never by name.

An object is of a training type when its sorted extents (height and two widths) agree with the
type's within epsilon; else it is unseen and inherits the type with the smallest
||log phi - log phi'|| over (height, wider width, narrower width, top fill) (App. A.6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stats.schema import Shape, TypeStats

FILL_FLOOR = 0.02
"""Top fill below this counts as this, so that the log stays finite."""


@dataclass(frozen=True)
class Identity:
    type: str
    seen: bool
    distance: float


def _phi(shape: Shape) -> np.ndarray:
    w = sorted(shape.widths, reverse=True)
    return np.array([shape.height, w[0], w[1], max(shape.top_fill, FILL_FLOOR)], dtype=float)


class TypeTable:
    """The descriptors of the training types that have demonstrations (grasps; with `pushed`,
    pushes), for fast lookups."""

    def __init__(self, types: dict[str, TypeStats], eps: float, pushed: bool = False) -> None:
        rows = [(k, _phi(v.shape)) for k, v in types.items() if v.shape and (v.pushed if pushed else v.demos)]
        self.names = [k for k, _ in rows]
        self.phi = np.array([p for _, p in rows]).reshape(-1, 4)
        self.log_phi = np.log(np.maximum(self.phi, 1e-6))
        self.eps = eps

    def identify(self, shape: Shape | None, half: np.ndarray) -> Identity | None:
        """The training type of an entity with descriptor `shape` (or, lacking one, box `half`)."""
        out = self.identify_many([(shape, half)])
        return out[0] if out else None

    def identify_many(self, items: list[tuple[Shape | None, np.ndarray]]) -> list[Identity]:
        """`identify` for several entities at once (one array operation for all)."""
        if not self.names or not items:
            return []
        phi = np.array([_phi(shape if shape is not None else Shape(2 * half[2], (2 * half[0], 2 * half[1])))
                        for shape, half in items])
        close = np.all(np.abs(phi[:, None, :3] - self.phi[None, :, :3]) <= self.eps, axis=2)  # (items, types)
        dist = np.linalg.norm(np.log(np.maximum(phi, 1e-6))[:, None, :] - self.log_phi[None], axis=2)
        seen = close.any(axis=1)
        pick = np.where(seen, np.argmax(close, axis=1), np.argmin(dist, axis=1))  # the first hit, else the nearest
        gap = dist[np.arange(len(items)), pick]
        return [
            Identity(self.names[k], bool(ok), 0.0 if ok else float(d)) for k, ok, d in zip(pick.tolist(), seen, gap)
        ]
