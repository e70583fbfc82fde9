"""The scene-retrieval embedding of a first frame (S1): fixed and training-free.

The paper embeds the first settled frame with an ImageNet ResNet-50; its weights cannot be
fetched here, so the default is a colour-layout descriptor: the image averaged over an 8x8
grid (the layout of colours) joined with a 4x4x4 colour histogram (the palette), each part
normalised to unit length. Host scenes differ in surface, walls and fixtures, which both parts
see; the objects on the table, which recomposition changes, are a small share of either.
Mining and the proxy must embed the same way: this module is that contract.
"""

from __future__ import annotations

import numpy as np

GRID = 8
BINS = 4
DIM = GRID * GRID * 3 + BINS**3


def embed(image: np.ndarray) -> np.ndarray:
    """Embedding (DIM,) float64 of an RGB uint8 image (H, W, 3), H and W at least `GRID`."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or min(img.shape[:2]) < GRID:
        raise ValueError(f"expected an RGB image of at least {GRID}x{GRID}, got shape {img.shape}")
    h, w = (img.shape[0] // GRID) * GRID, (img.shape[1] // GRID) * GRID
    x = img[:h, :w].astype(np.float64) / 255.0
    layout = x.reshape(GRID, h // GRID, GRID, w // GRID, 3).mean(axis=(1, 3)).ravel()
    q = np.minimum((x * BINS).astype(int), BINS - 1)
    hist = np.bincount(((q[..., 0] * BINS + q[..., 1]) * BINS + q[..., 2]).ravel(), minlength=BINS**3).astype(np.float64)
    parts = [layout - layout.mean(), np.sqrt(hist)]
    return np.concatenate([p / (np.linalg.norm(p) or 1.0) for p in parts]) / np.sqrt(2)


def nearest(embedding: np.ndarray, library: dict[str, np.ndarray]) -> tuple[str, float]:
    """The library entry with the highest cosine similarity, and that similarity."""
    names = list(library)
    sims = np.array([float(np.dot(embedding, library[n])) for n in names])
    k = int(np.argmax(sims))
    return names[k], float(sims[k])
