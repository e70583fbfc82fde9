"""What the oracle side channel reports of a MuJoCo body, in any world (ours, LIBERO's): the
world axis-aligned box of its geoms and its geometric identity descriptor (G2).

Plain functions of a `mujoco.MjModel` and `mujoco.MjData`, so that they run with LIBERO's MuJoCo
as well as with ours.
"""

from __future__ import annotations

from collections.abc import Collection

import mujoco
import numpy as np


def aabb(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half-extents [m] of the world axis-aligned box around the geoms `geoms`."""
    local = model.geom_aabb[geoms]  # (n, 6): centre, half-size in the geom frame
    xmat = data.geom_xmat[geoms].reshape(-1, 3, 3)
    centre = data.geom_xpos[geoms] + np.einsum("nij,nj->ni", xmat, local[:, :3])
    half = np.einsum("nij,nj->ni", np.abs(xmat), local[:, 3:])
    lo, hi = (centre - half).min(axis=0), (centre + half).max(axis=0)
    return (lo + hi) / 2, (hi - lo) / 2


def shape(model: mujoco.MjModel, data: mujoco.MjData, bodies: Collection[int], centre: np.ndarray,
          half: np.ndarray, grid: int = 24) -> dict:
    """Geometric identity descriptor (paper App. A.6) of the entity made of `bodies`, whose box
    is (`centre`, `half`): its height, its two horizontal widths (wider first) and its top fill,
    the share of a grid x grid lattice of downward rays over the footprint whose first hit lies
    on the entity, in its top quarter."""
    xs = np.linspace(centre[0] - half[0], centre[0] + half[0], grid + 2)[1:-1]
    ys = np.linspace(centre[1] - half[1], centre[1] + half[1], grid + 2)[1:-1]
    top, height = centre[2] + half[2], 2 * half[2]
    start_z = top + 0.05
    geomid = np.zeros(1, dtype=np.int32)
    down = np.array([0.0, 0.0, -1.0])
    hits = 0
    for x in xs:
        for y in ys:
            dist = mujoco.mj_ray(model, data, np.array([x, y, start_z]), down, None, 1, -1, geomid)
            if dist >= 0 and int(model.geom_bodyid[geomid[0]]) in bodies and start_z - dist >= top - height / 4:
                hits += 1
    widths = sorted((2 * half[0], 2 * half[1]), reverse=True)
    return {"height": float(height), "widths": [float(w) for w in widths], "top_fill": hits / grid**2}
