"""The scene-retrieval embedding of a first frame (S1): fixed and training-free.

The paper embeds the first settled frame with an ImageNet ResNet-50; its weights cannot be
fetched here, so the default is a colour-layout descriptor: the image averaged over an 8x8
grid (the layout of colours) joined with a 4x4x4 colour histogram (the palette), each part
normalised to unit length. Host scenes differ in surface, walls and fixtures, which both parts
see; the objects on the table, which recomposition changes, are a small share of either.

Where a pretrained image encoder is on disk as an ONNX model (a ResNet-50 exported from
torchvision, say), `encoder("onnx:PATH")` embeds with it instead: the frame resized to the
model's input, ImageNet-normalised, its output pooled to a vector of unit length (needs
`onnxruntime`: `pip install 'reguide[encoder]'`).

Mining and the proxy must embed the same way: the statistics file names its encoder
(`config.scene_encoder`) and the proxy loads the same one. This module is that contract.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

import numpy as np

from .errors import StatsValueError

DEFAULT = "colour-layout"
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)

GRID = 8
BINS = 4
DIM = GRID * GRID * 3 + BINS**3


def embed(image: np.ndarray) -> np.ndarray:
    """Embedding (DIM,) float64 of an RGB uint8 image (H, W, 3), H and W at least `GRID`."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or min(img.shape[:2]) < GRID:
        raise StatsValueError(f"expected an RGB image of at least {GRID}x{GRID}, got shape {img.shape}")
    h, w = (img.shape[0] // GRID) * GRID, (img.shape[1] // GRID) * GRID
    x = img[:h, :w].astype(np.float64) / 255.0
    layout = x.reshape(GRID, h // GRID, GRID, w // GRID, 3).mean(axis=(1, 3)).ravel()
    q = np.minimum((x * BINS).astype(int), BINS - 1)
    hist = np.bincount(((q[..., 0] * BINS + q[..., 1]) * BINS + q[..., 2]).ravel(), minlength=BINS**3).astype(
        np.float64
    )
    parts = [layout - layout.mean(), np.sqrt(hist)]
    return np.concatenate([p / (np.linalg.norm(p) or 1.0) for p in parts]) / np.sqrt(2)


def nearest(embedding: np.ndarray, library: dict[str, np.ndarray]) -> tuple[str, float]:
    """The library entry with the highest cosine similarity, and that similarity."""
    names = list(library)
    sims = np.array([float(np.dot(embedding, library[n])) for n in names])
    k = int(np.argmax(sims))
    return names[k], float(sims[k])


def encoder(spec: str = DEFAULT) -> Callable[[np.ndarray], np.ndarray]:
    """The embedding function named by `spec`: ``colour-layout`` (`embed`) or ``onnx:PATH``.
    Raises ValueError naming what is wrong (an unknown name, a missing file, no onnxruntime)."""
    if spec == DEFAULT:
        return embed
    if not spec.startswith("onnx:"):
        raise StatsValueError(f"unknown scene encoder {spec!r}: use {DEFAULT!r} or 'onnx:PATH'")
    path = Path(spec[len("onnx:") :])
    if not path.is_file():
        raise StatsValueError(f"scene encoder {path}: cannot load the ONNX model (no such file)")
    return _onnx(str(path.resolve()), path.stat().st_mtime_ns)


@lru_cache(maxsize=4)
def _onnx(path: str, _version: int) -> Callable[[np.ndarray], np.ndarray]:
    """An ONNX image encoder (loaded once per file version)."""
    try:
        import onnxruntime
    except ImportError:
        raise StatsValueError(f"scene encoder onnx:{path} needs onnxruntime: pip install 'reguide[encoder]'") from None
    try:
        session = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types for a bad file
        raise StatsValueError(f"scene encoder {path}: cannot load the ONNX model ({exc})") from None
    inp = session.get_inputs()[0]
    if len(inp.shape) != 4:
        raise StatsValueError(f"scene encoder {path}: expected an image input (N, 3, H, W), got {inp.shape}")
    size = [d if isinstance(d, int) else 224 for d in inp.shape[2:4]]

    def run(image: np.ndarray) -> np.ndarray:
        from PIL import Image

        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3:
            raise StatsValueError(f"expected an RGB image, got shape {img.shape}")
        resized = np.asarray(Image.fromarray(img.astype(np.uint8)).resize((size[1], size[0]), Image.BILINEAR))
        x = ((resized.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1)[None]
        out = np.asarray(session.run(None, {inp.name: x})[0], dtype=np.float64)
        v = out.reshape(out.shape[0], out.shape[1], -1).mean(axis=2)[0] if out.ndim > 2 else out.reshape(-1)
        return v / (np.linalg.norm(v) or 1.0)

    return run
