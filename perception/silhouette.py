"""Registration from one calibrated RGB image (no depth): an instance standing on a known
support plane is placed where a box (or an upright cylinder) of its declared size, standing on
the plane, projects onto its image segment.

A segment's footprint is first placed from its lowest pixels (where it meets the plane: their
rays cut the plane) pushed back by half its declared depth; then the pose (x, y and, for a
footprint that is not round, the yaw) is refined by maximising the overlap of the projected
silhouette with the segment (`fit`). The height and footprint of an instance no known type
explains are measured from the segment itself (`measure`): its width from the plane points of
its lowest pixels, its height and depth from the edge between its lit top face and the face
below it where the image shows one, else its height from where its top pixels' rays pass over
the footprint.

Units: metres, radians; the camera is `camera.Camera` (OpenCV axes); the plane is
`segment.Plane`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .camera import Camera
from .segment import Plane

ROUND_SIDES = 16
"""Points on each circle of an upright cylinder's silhouette."""
STEPS = (0.012, 0.004, 0.0015)
"""[m] The search steps of `fit`, coarse to fine: at each, the 5 x 5 grid around the best."""
YAW_STEPS = (math.radians(15), math.radians(5), math.radians(1.5))
MIN_PIXELS = 12
"""A segment of fewer pixels is too small to place."""
HIDDEN_FOOT = 0.5
"""A segment whose lowest pixels have hidden ones below them in more than this share of its
columns has its foot hidden: `fit` starts from its top as well, and keeps that fit where its
overlap is more than `TOP_MARGIN` better."""
TOP_MARGIN = 0.05
GRID_PIXELS = 2500
"""A search window of more pixels than this is scored on every other row and column."""


@dataclass(frozen=True)
class Solid:
    """What is declared of an instance's size: half-extents in its own frame [m] (x the wider
    horizontal side unless `round_`), and whether its footprint is round (its yaw is free)."""

    half: tuple[float, float, float]
    round_: bool = False

    @property
    def height(self) -> float:
        return 2 * self.half[2]


@dataclass(frozen=True)
class Placed:
    """A registered pose: the centre of the instance's box, world [m] (its bottom on the
    plane), its yaw about the vertical [rad] (0 for a round footprint), and the overlap of its
    silhouette with the segment (intersection over union)."""

    pos: np.ndarray
    yaw: float
    iou: float


def plane_points(camera: Camera, uv: np.ndarray, plane: Plane, height: float = 0.0) -> np.ndarray:
    """World points (N, 3) where the rays of pixel centres `uv` (N, 2) cut the plane raised by
    `height` [m]; NaN for a ray that does not come down to it."""
    d = _rays(camera, uv)
    o = camera.position
    # n . (o + t d) = c + height, with n = (-a, -b, 1)
    n = np.array([-plane.a, -plane.b, 1.0])
    denom = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (plane.c + height - o @ n) / denom
    t = np.where(t > 0, t, np.nan)
    return o + t[:, None] * d


def _rays(camera: Camera, uv: np.ndarray) -> np.ndarray:
    """World directions (N, 3) of the rays through pixel coordinates `uv` (N, 2)."""
    local = np.c_[(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy, np.ones(len(uv))]
    return local @ camera.rotation.T


def _outline(pos: np.ndarray, yaw: float, solid: Solid) -> np.ndarray:
    """World points whose projection's convex hull is the silhouette of the solid whose box is
    centred at `pos`, turned by `yaw` about the vertical."""
    hx, hy, hz = solid.half
    if solid.round_:
        ring = max(hx, hy) * _CIRCLE
    else:
        c, s = math.cos(yaw), math.sin(yaw)
        ring = _CORNERS * (hx, hy) @ np.array([[c, s], [-s, c]])
    k = len(ring)
    out = np.empty((2 * k, 3))
    out[:k, :2] = out[k:, :2] = pos[:2] + ring
    out[:k, 2], out[k:, 2] = pos[2] - hz, pos[2] + hz
    return out


_ANGLES = np.linspace(0, 2 * math.pi, ROUND_SIDES, endpoint=False)
_CIRCLE = np.c_[np.cos(_ANGLES), np.sin(_ANGLES)]
_CORNERS = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])


def _hull(points: np.ndarray) -> np.ndarray:
    """The convex hull (counter-clockwise, image axes) of 2-D points: Andrew's monotone chain."""
    pts = sorted(map(tuple, points))
    if len(pts) < 3:
        return np.asarray(pts)

    def half(seq):
        out: list = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(reversed(pts))
    return np.asarray(lower[:-1] + upper[:-1])


def silhouette(camera: Camera, pos: np.ndarray, yaw: float, solid: Solid,
               grid: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Which pixels of `grid` (their centres' u and v, flat) the projection of the solid whose
    box is centred at `pos` [m] and turned by `yaw` [rad] covers."""
    uv, z = camera.project(_outline(pos, yaw, solid))
    hull = _hull(uv) if np.all(z > 0) else np.zeros((0, 2))
    if len(hull) < 3:
        return np.zeros(len(grid[0]), bool)
    return _inside(hull, *grid)


def silhouette_rows(camera: Camera, pos: np.ndarray, yaw: float, solid: Solid, cols: np.ndarray,
                    rows: np.ndarray) -> np.ndarray:
    """`silhouette` on the regular grid of pixel centres `cols` (C,) by `rows` (R,): (R, C)
    bool. The solid's projection is convex and its boundary is made of projected edges of the
    solid, so each row's span runs from the leftmost to the rightmost point where the row's line
    cuts a projected edge: one test per row and edge, and no hull to build."""
    uv, z = camera.project(_outline(pos, yaw, solid))
    if np.any(z <= 0):
        return np.zeros((len(rows), len(cols)), bool)
    a, b = _edges(len(uv) // 2)
    x0, y0, x1, y1 = uv[a, 0], uv[a, 1], uv[b, 0], uv[b, 1]
    dy = y1 - y0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (rows[:, None] - y0) / dy   # where each row's line cuts each edge, along the edge
    cuts = (t >= 0) & (t <= 1)
    u = x0 + t * (x1 - x0)
    left = np.where(cuts, u, np.inf).min(axis=1)
    right = np.where(cuts, u, -np.inf).max(axis=1)
    return (cols >= left[:, None]) & (cols <= right[:, None])


def covered(camera: Camera, pos: np.ndarray, yaw: float, solid: Solid, mask: np.ndarray) -> float:
    """The share of the silhouette of the solid centred at `pos`, turned by `yaw`, that the
    segment `mask` (H, W bool) covers. `fit` scores a pose within the segment's window and where
    nothing may hide the solid, so a small segment can be explained by a solid that sticks out of
    the window or is mostly hidden (a label's solid refitted to a speck, or to one printed panel of
    a carton); the segment that covers more of the solid is the likelier instance of it."""
    shared, drawn = _shared(camera, pos, yaw, solid, mask)
    return shared / drawn if drawn else 0.0


def within(camera: Camera, pos: np.ndarray, yaw: float, solid: Solid, mask: np.ndarray) -> float:
    """The share of the segment `mask`'s pixels that lie inside the silhouette of the solid
    centred at `pos`, turned by `yaw` (`covered` the other way round)."""
    pixels = int(mask.sum())
    return _shared(camera, pos, yaw, solid, mask)[0] / pixels if pixels else 0.0


def _shared(camera: Camera, pos: np.ndarray, yaw: float, solid: Solid, mask: np.ndarray) -> tuple[int, int]:
    """The pixels the solid's silhouette and `mask` share, and the silhouette's own (in the
    image or out of it)."""
    uv, z = camera.project(_outline(pos, yaw, solid))
    if np.any(z <= 0):
        return 0, 0
    (u0, v0), (u1, v1) = np.floor(uv.min(axis=0)).astype(int), np.ceil(uv.max(axis=0)).astype(int)
    drawn = silhouette_rows(camera, pos, yaw, solid, np.arange(u0, u1) + 0.5, np.arange(v0, v1) + 0.5)
    h, w = mask.shape
    r0, r1, c0, c1 = max(v0, 0), min(v1, h), max(u0, 0), min(u1, w)
    if r0 >= r1 or c0 >= c1:
        return 0, int(drawn.sum())
    return int((drawn[r0 - v0:r1 - v0, c0 - u0:c1 - u0] & mask[r0:r1, c0:c1]).sum()), int(drawn.sum())


@functools.cache
def _edges(k: int) -> tuple[np.ndarray, np.ndarray]:
    """The edges of a prism over a `k`-gon whose `_outline` lists the base ring, then the top
    ring: as (first vertex, second vertex) index arrays."""
    ring = np.arange(k)
    a = np.r_[ring, k + ring, ring]
    b = np.r_[(ring + 1) % k, k + (ring + 1) % k, k + ring]
    return a, b


def _inside(hull: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Which points (u, v) the convex polygon `hull` holds (its edges included)."""
    inside = np.ones(len(u), bool)
    for (x0, y0), (x1, y1) in zip(hull, np.roll(hull, -1, axis=0)):
        inside &= (x1 - x0) * (v - y0) - (y1 - y0) * (u - x0) >= 0
    return inside


def hull_mask(camera: Camera, points: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The pixels (H, W bool) inside the convex hull of the projections of world `points`
    (N, 3) (none if a point is behind the camera)."""
    h, w = shape
    uv, z = camera.project(np.asarray(points, float))
    hull = _hull(uv) if np.all(z > 0) else np.zeros((0, 2))
    if len(hull) < 3:
        return np.zeros(shape, bool)
    vv, uu = np.mgrid[0:h, 0:w]
    return _inside(hull, uu.ravel() + 0.5, vv.ravel() + 0.5).reshape(h, w)


def tool_box_mask(camera: Camera, world_from_tool: np.ndarray, box: tuple[np.ndarray, np.ndarray],
                  shape: tuple[int, int]) -> np.ndarray:
    """The pixels the hand's box (its min and max corners in the tool frame [m]) covers."""
    lo, hi = (np.asarray(b, float) for b in box)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    world = corners @ np.asarray(world_from_tool)[:3, :3].T + np.asarray(world_from_tool)[:3, 3]
    return hull_mask(camera, world, shape)


def _window(mask: np.ndarray, pad: int) -> tuple[slice, slice]:
    v, u = np.nonzero(mask)
    h, w = mask.shape
    return (slice(max(v.min() - pad, 0), min(v.max() + pad + 1, h)),
            slice(max(u.min() - pad, 0), min(u.max() + pad + 1, w)))


def _contact(camera: Camera, mask: np.ndarray, plane: Plane, level: float) -> np.ndarray | None:
    """The plane points of the segment's pixels below the `level` quantile of its rows (where it
    meets the plane), or None for a segment too small."""
    v, u = np.nonzero(mask)
    if len(v) < MIN_PIXELS:
        return None
    low = v >= np.quantile(v, level)
    ground = plane_points(camera, np.c_[u[low] + 0.5, v[low] + 0.5], plane)
    return ground[np.isfinite(ground).all(axis=1)]


def first_guess(camera: Camera, mask: np.ndarray, solid: Solid, plane: Plane) -> np.ndarray | None:
    """The footprint centre (x, y) from the segment's lowest pixels: where they meet the plane,
    pushed away from the camera by half the declared depth."""
    ground = _contact(camera, mask, plane, 0.9)
    if ground is None or not len(ground):
        return None
    contact = np.median(ground, axis=0)
    away = contact[:2] - camera.position[:2]
    away /= np.linalg.norm(away) or 1.0
    return contact[:2] + away * _depth(solid)


def top_guess(camera: Camera, mask: np.ndarray, solid: Solid, plane: Plane) -> np.ndarray | None:
    """The footprint centre (x, y) from the segment's highest pixels, for a segment whose lowest
    ones are hidden: where they meet the plane of the solid's top (its far top edge), pulled
    toward the camera by half the declared depth."""
    v, u = np.nonzero(mask)
    if len(v) < MIN_PIXELS:
        return None
    high = v <= np.quantile(v, 0.1)
    edge = plane_points(camera, np.c_[u[high] + 0.5, v[high] + 0.5], plane, 2 * solid.half[2])
    edge = edge[np.isfinite(edge).all(axis=1)]
    if not len(edge):
        return None
    far = np.median(edge, axis=0)
    toward = camera.position[:2] - far[:2]
    toward /= np.linalg.norm(toward) or 1.0
    return far[:2] + toward * _depth(solid)


def _depth(solid: Solid) -> float:
    """Half the footprint's depth as the camera sees it: a round one's radius, else its narrower
    side (a box is seen from its wider face)."""
    return max(solid.half[0], solid.half[1]) if solid.round_ else min(solid.half[0], solid.half[1])


def bottom_hidden(mask: np.ndarray, hidden: np.ndarray) -> float:
    """The share of the segment's columns whose lowest pixel has a hidden pixel just below it
    (a nearer instance stands in front of its foot)."""
    cols = np.nonzero(mask.any(axis=0))[0]
    if not len(cols):
        return 0.0
    low = mask.shape[0] - 1 - np.argmax(mask[::-1, cols], axis=0)   # the lowest mask row of each column
    below = np.minimum(low + 1, mask.shape[0] - 1)
    return float(np.mean(hidden[below, cols] & (low + 1 < mask.shape[0])))


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return np.count_nonzero(a & b) / union if union else 0.0


def fit(camera: Camera, mask: np.ndarray, solid: Solid, plane: Plane, yaw0: float = 0.0,
        start: np.ndarray | None = None, hidden: np.ndarray | None = None, from_top: bool = True) -> Placed | None:
    """The pose of `solid` on `plane` whose silhouette best overlaps `mask` (H, W bool): a
    coarse-to-fine search over x, y (and the yaw, for a footprint that is not round) from
    `start` (x, y) or `first_guess` (and `top_guess` where its foot is hidden, `HIDDEN_FOOT`,
    where that fits clearly better). `hidden` (H, W bool): pixels where something else (the hand, a
    nearer instance) may hide the solid, which count neither way; `from_top` False: never from
    the top (an object of no known type: its height, measured or another type's, is a guess). None for a
    segment too small to place."""
    if from_top and start is None and hidden is not None and bottom_hidden(mask, hidden) > HIDDEN_FOOT:
        # its foot is behind a nearer instance: the lowest pixels are no contact; start from its top too
        low, high = (fit(camera, mask, solid, plane, yaw0, g, hidden) if g is not None else None
                     for g in (first_guess(camera, mask, solid, plane), top_guess(camera, mask, solid, plane)))
        if high is not None and (low is None or high.iou > low.iou + TOP_MARGIN):
            return high
        return low
    xy = first_guess(camera, mask, solid, plane) if start is None else np.asarray(start, float)[:2]
    if xy is None:
        return None
    rows, cols = _window(mask, 6)
    stride = 2 if (rows.stop - rows.start) * (cols.stop - cols.start) > GRID_PIXELS else 1
    us = np.arange(cols.start, cols.stop, stride) + 0.5
    vs = np.arange(rows.start, rows.stop, stride) + 0.5
    target = mask[rows, cols][::stride, ::stride]
    seen = ~hidden[rows, cols][::stride, ::stride] | target if hidden is not None else None
    z = float(plane.a * xy[0] + plane.b * xy[1] + plane.c + solid.half[2])   # standing on the plane

    def score(x: float, y: float, yaw: float) -> float:
        drawn = silhouette_rows(camera, np.array([x, y, z]), yaw, solid, us, vs)
        return iou(drawn if seen is None else drawn & seen, target)

    best = (score(xy[0], xy[1], yaw0), xy, yaw0)
    for step, ystep in zip(STEPS, YAW_STEPS):   # the position on a grid, then the yaw at the best position
        _, centre, yaw_c = best
        for dx in (-2, -1, 0, 1, 2):
            for dy in (-2, -1, 0, 1, 2):
                s = score(centre[0] + dx * step, centre[1] + dy * step, yaw_c)
                if s > best[0]:
                    best = (s, centre + [dx * step, dy * step], yaw_c)
        if not solid.round_:
            _, centre, yaw_c = best
            for k in (-2, -1, 1, 2):
                s = score(centre[0], centre[1], yaw_c + k * ystep)
                if s > best[0]:
                    best = (s, centre, yaw_c + k * ystep)
    score, centre, yaw = best
    yaw = 0.0 if solid.round_ else (yaw + math.pi / 2) % math.pi - math.pi / 2
    return Placed(np.array([centre[0], centre[1], plane.a * centre[0] + plane.b * centre[1] + plane.c
                            + solid.half[2]]), float(yaw), float(score))


def measure(camera: Camera, mask: np.ndarray, plane: Plane, rgb: np.ndarray | None = None) -> Solid | None:
    """The size of a segment no declared size explains: its width across the view from the
    plane points of its lowest pixels; with the image `rgb`, where its columns show the edge
    between a lit top face and the face below it (`_face_edges`), its height where the rays of
    those edges pass over the column's foot and its depth from where its highest pixels' rays cut
    the plane of that height; else its depth taken equal to its width and its height from where
    its highest pixels' rays pass over the footprint's far side."""
    ground = _contact(camera, mask, plane, 0.85)
    if ground is None or len(ground) < 2:
        return None
    side = camera.rotation[:, 0][:2]
    side /= np.linalg.norm(side) or 1.0
    across = ground[:, :2] @ side
    width = float(np.ptp(across)) + 0.004
    centre = np.median(ground, axis=0)
    away = centre[:2] - camera.position[:2]
    away /= np.linalg.norm(away) or 1.0
    faces = _faces(camera, mask, plane, rgb, away) if rgb is not None else None
    if faces is not None:
        height, depth = faces
        wide, narrow = max(width, depth), min(width, depth)
        return Solid((wide / 2, narrow / 2, height / 2))
    v, u = np.nonzero(mask)
    far = centre[:2] + away * width
    top = np.c_[u[v <= np.quantile(v, 0.05)] + 0.5, v[v <= np.quantile(v, 0.05)] + 0.5]
    # the height of each top ray where it passes over the far edge (its horizontal distance)
    height = float(np.clip(np.median(_height_over(camera, top, far[None, :], plane)), 0.005, 1.0))
    return Solid((width / 2, width / 2, height / 2))


FACE_CONTRAST, FACE_EXPLAINED, FACE_COLUMNS = 0.015, 0.7, 0.4
"""`_face_edges`: a column shows a face edge where splitting its brightness into an upper and a
lower run leaves the runs' means at least `FACE_CONTRAST` apart (brightness in [0, 1]) and
explains at least `FACE_EXPLAINED` of its variance; the measure uses the edges where at least
`FACE_COLUMNS` of the segment's columns show one."""


def _face_edges(mask: np.ndarray, rgb: np.ndarray) -> list[tuple[int, int, int, int | None]]:
    """Per column of the mask: the column, its lowest and highest rows, and the first row of the
    lower face where the column's brightness steps between two faces (a box's lit top over its
    front face), else None."""
    lum = rgb.astype(float).mean(axis=2) / 255.0
    out = []
    for c in np.flatnonzero(mask.any(axis=0)):
        rows = np.flatnonzero(mask[:, c])
        hi, lo = int(rows.min()), int(rows.max())
        profile = lum[hi:lo + 1, c]
        edge = None
        n = len(profile)
        if n >= 4:   # the upper run profile[:k] and the lower profile[k:], for k = 2 .. n - 2
            k = np.arange(2, n - 1)
            s, q = np.cumsum(profile), np.cumsum(profile ** 2)
            upper, lower = s[k - 1], s[-1] - s[k - 1]
            cost = q[-1] - upper ** 2 / k - lower ** 2 / (n - k)   # the two runs' summed squared deviations
            best = int(np.argmin(cost))
            contrast = abs(upper[best] / k[best] - lower[best] / (n - k[best]))
            if contrast >= FACE_CONTRAST and cost[best] <= (1 - FACE_EXPLAINED) * (q[-1] - s[-1] ** 2 / n):
                edge = hi + int(k[best])
        out.append((int(c), lo, hi, edge))
    return out


def _faces(camera: Camera, mask: np.ndarray, plane: Plane, rgb: np.ndarray, away: np.ndarray
           ) -> tuple[float, float] | None:
    """(height, depth) [m] of a box-like segment from the edge between its faces, or None where
    too few columns show one (`FACE_COLUMNS`)."""
    columns = _face_edges(mask, rgb)
    edged = [(c, lo, hi, e) for c, lo, hi, e in columns if e is not None]
    if len(edged) < max(2, FACE_COLUMNS * len(columns)):
        return None
    c, lo, hi, e = (np.array(x, float) for x in zip(*edged))
    foot = plane_points(camera, np.c_[c + 0.5, lo + 1.0], plane)   # the lower border of the lowest pixel
    ok = np.isfinite(foot).all(axis=1)
    if ok.sum() < 2:
        return None
    c, hi, e, foot = c[ok], hi[ok], e[ok], foot[ok]
    height = float(np.median(_height_over(camera, np.c_[c + 0.5, e], foot[:, :2], plane)))
    if height <= 0:
        return None
    far = plane_points(camera, np.c_[c + 0.5, hi], plane, height)   # the upper border of the highest pixel
    depth = float(np.median((far[:, :2] - foot[:, :2]) @ away))
    return (height, depth) if depth > 0 else None


def _height_over(camera: Camera, uv: np.ndarray, points: np.ndarray, plane: Plane) -> np.ndarray:
    """[m] The height over the plane at which the ray of each pixel `uv` (N, 2) passes over the
    horizontal point `points` (N, 2 or 1, 2): at that point's horizontal distance from the camera."""
    d = _rays(camera, uv)
    o = camera.position
    reach = np.linalg.norm(points - o[:2], axis=1)
    flat = np.linalg.norm(d[:, :2], axis=1)
    xy = np.broadcast_to(points, (len(uv), 2))
    return o[2] + d[:, 2] * reach / np.maximum(flat, 1e-9) - (plane.a * xy[:, 0] + plane.b * xy[:, 1] + plane.c)
