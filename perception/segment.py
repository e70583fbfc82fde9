"""Point-cloud segments over the table, clustered on the image grid (the `geometric` detector's
first half; the grounding appendix).

`table_plane` finds the supporting plane as the densest height band of the back-projected
points and refines it by least squares. `segments` keeps the pixels standing above it and joins
4-neighbours whose points are close in space: clustering on the image grid, breaking at depth
jumps, keeps a bowl's top surface in one piece where a fixed-radius DBSCAN in space loses it at
shallow viewing angles. Each segment carries what registration gates and scores on: its top
height over the table, its footprint (the sides of its minimum-area rectangle, from the
principal axes of its points seen from above), its box, and its mean colour.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from .errors import GroundingError

BAND = 0.004
"""[m] The height band around the table's mode height that the plane is fitted to."""
ABOVE = 0.006
"""[m] A point this far over the table plane belongs to something standing on it."""
JUMP = 0.012
"""[m] Two neighbouring pixels whose points are farther apart than this are on different
surfaces (a depth jump)."""
MIN_PIXELS = 30
"""Segments of fewer pixels are noise (an edge's stray pixels)."""


@dataclass(frozen=True)
class Plane:
    """z = a x + b y + c, world [m]."""

    a: float
    b: float
    c: float

    def height(self, points: np.ndarray) -> np.ndarray:
        """Heights of `points` (..., 3) over the plane [m]."""
        return points[..., 2] - (self.a * points[..., 0] + self.b * points[..., 1] + self.c)


@dataclass(frozen=True)
class Segment:
    pixels: np.ndarray       # (n,) flat indices into the image
    top: float               # [m] Q.95 of its heights over the table
    footprint: tuple[float, float]   # [m] the sides of its rectangle seen from above, longer first
    centre: np.ndarray       # (3,) [m] the centre of its world box
    half: np.ndarray         # (3,) [m] the half-extents of that box
    colour: np.ndarray       # (3,) mean RGB in [0, 1]
    points: np.ndarray       # (n, 3) [m]
    label: str | None = None   # the phrase of the image detection it came from (None: depth alone)
    score: float = 1.0         # that detection's confidence in [0, 1]
    bottom: float = 0.0        # [m] Q.05 of its heights over the table (near 0 for what rests on it)


def table_plane(points: np.ndarray) -> Plane:
    """The supporting plane of a scene's points (H, W, 3) with NaN where invalid."""
    p = points.reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < MIN_PIXELS:
        raise GroundingError("the depth image holds too few valid points to find the table")
    hist, edges = np.histogram(p[:, 2], bins=np.arange(p[:, 2].min(), p[:, 2].max() + 2 * BAND, BAND))
    mode = edges[int(np.argmax(hist))] + BAND / 2
    band = p[np.abs(p[:, 2] - mode) <= BAND]
    design = np.c_[band[:, 0], band[:, 1], np.ones(len(band))]
    (a, b, c), *_ = np.linalg.lstsq(design, band[:, 2], rcond=None)
    return Plane(float(a), float(b), float(c))


def segments(points: np.ndarray, rgb: np.ndarray, plane: Plane, within: np.ndarray | None = None) -> list[Segment]:
    """The segments standing on `plane`, largest first; with `within` (H, W) bool (a
    detection's mask or box), of those pixels only."""
    h, w, _ = points.shape
    if rgb.shape[:2] != (h, w):
        raise GroundingError(f"colour image of shape {rgb.shape} for a depth image of {h} x {w}")
    height = plane.height(points)
    standing = np.isfinite(height) & (height > ABOVE) & _over_table(points, height)
    if within is not None:
        standing &= within
    if not standing.any():
        return []
    # the graph on the smallest window that holds every standing pixel (a detection's box)
    rows, cols = np.flatnonzero(standing.any(axis=1)), np.flatnonzero(standing.any(axis=0))
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    win, pts = standing[r0:r1, c0:c1], points[r0:r1, c0:c1].reshape(-1, 3)
    index = np.arange(win.size).reshape(win.shape)
    edges = []
    for a, b in ((index[:, :-1], index[:, 1:]), (index[:-1, :], index[1:, :])):
        a, b = a.ravel(), b.ravel()
        keep = win.ravel()[a] & win.ravel()[b]
        a, b = a[keep], b[keep]
        near = np.linalg.norm(pts[a] - pts[b], axis=1) <= JUMP
        edges.append((a[near], b[near]))
    r, c = np.concatenate([e[0] for e in edges]), np.concatenate([e[1] for e in edges])
    graph = sparse.coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(win.size, win.size))
    _, labels = connected_components(graph, directed=False)
    labels = np.where(win.ravel(), labels, -1)
    to_image = ((index // win.shape[1] + r0) * w + index % win.shape[1] + c0).ravel()
    flat, colours = points.reshape(-1, 3), _colours(rgb).reshape(-1, 3)
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    out = [_segment(to_image[labels == k], flat, height, colours) for k in ids[counts >= MIN_PIXELS]]
    return sorted(out, key=lambda s: -len(s.pixels))


def _colours(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB in [0, 1], from 8-bit or float images (an alpha channel dropped)."""
    return rgb[..., :3].astype(float) / (255.0 if rgb.dtype == np.uint8 else 1.0)


def _segment(pix: np.ndarray, flat: np.ndarray, height: np.ndarray, colours: np.ndarray) -> Segment:
    """The segment of the flat pixel indices `pix`, from the image's points (N, 3), heights
    over the table (H, W) and colours (N, 3)."""
    pts = flat[pix]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    bottom, top = np.quantile(height.ravel()[pix], [0.05, 0.95])
    return Segment(pix, float(top), _footprint(pts[:, :2]), (lo + hi) / 2, (hi - lo) / 2, colours[pix].mean(axis=0),
                   pts, bottom=float(bottom))


CHROMA_MATCH, DARK = 0.05, 0.15
"""A table pixel shows a declared colour where its chromaticity (RGB over their sum) lies within
CHROMA_MATCH of the colour's (lighting scales brightness, not chromaticity), unless it is darker
than DARK in every channel (where chromaticity is noise)."""


def flat_segments(points: np.ndarray, rgb: np.ndarray, plane: Plane, colour: tuple[float, float, float] | None,
                  within: np.ndarray | None = None) -> list[Segment]:
    """Segments of a flat fixture (a marked zone of the table, no taller than `ABOVE`): the
    table pixels of its declared `colour` (any colour with `within`, a detection's mask or
    box, which then bounds them), joined as 4-neighbours on the image grid."""
    from scipy import ndimage

    height = plane.height(points)
    colours = _colours(rgb)
    match = np.isfinite(height) & (np.abs(height) <= ABOVE)
    if colour is not None:
        want = np.asarray(colour, dtype=float) / max(float(np.sum(colour)), 1e-9)
        chroma = colours / np.maximum(colours.sum(axis=-1, keepdims=True), 1e-9)
        match &= (colours.max(axis=-1) >= DARK) & (np.linalg.norm(chroma - want, axis=-1) <= CHROMA_MATCH)
    if within is not None:
        match &= within
    labels, n = ndimage.label(match)
    flat, labels = points.reshape(-1, 3), labels.ravel()
    pixels = (np.flatnonzero(labels == k) for k in range(1, n + 1))
    out = [_segment(pix, flat, height, colours.reshape(-1, 3)) for pix in pixels if len(pix) >= MIN_PIXELS]
    return sorted(out, key=lambda s: -len(s.pixels))


TABLE_EDGE = 0.005
"""The share of the table's points beyond each edge of its box that the box leaves out (stray
points at the rim)."""


def _over_table(points: np.ndarray, height: np.ndarray) -> np.ndarray:
    """Which pixels lie over the table's extent (the box of its visible points, seen from above):
    what stands behind its far edge (a wall, a backsplash) is not on it, even where it touches
    something that is."""
    table = points[np.isfinite(height) & (np.abs(height) <= BAND)]
    if len(table) < MIN_PIXELS:   # a view without the table (a close-up): its extent is unknown
        return np.ones(height.shape, dtype=bool)
    lo = np.quantile(table[:, :2], TABLE_EDGE, axis=0)
    hi = np.quantile(table[:, :2], 1 - TABLE_EDGE, axis=0)
    xy = points[..., :2]
    with np.errstate(invalid="ignore"):
        return np.all((xy >= lo) & (xy <= hi), axis=-1)


def _footprint(xy: np.ndarray) -> tuple[float, float]:
    """The sides of the rectangle along the principal axes of `xy` that holds it, longer first."""
    centred = xy - xy.mean(axis=0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    extent = np.ptp(centred @ vecs, axis=0)
    return float(extent.max()), float(extent.min())
