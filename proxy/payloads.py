"""Observations shaped like those of openpi's example clients (LIBERO, DROID, ALOHA).

Used by the latency benchmark, the demo and the tests. The keys, dtypes and shapes follow the
example clients; pixel and state values are seeded noise.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

IMAGE_HW = (224, 224)


def _image(rng: np.random.Generator, chw: bool = False) -> np.ndarray:
    h, w = IMAGE_HW
    shape = (3, h, w) if chw else (h, w, 3)
    return rng.integers(0, 256, size=shape, dtype=np.uint8)


def libero(rng: np.random.Generator) -> dict[str, Any]:
    """openpi's LIBERO client: two HWC uint8 images, float64 (8,) state, a prompt (~301 KB)."""
    return {
        "observation/image": _image(rng),
        "observation/wrist_image": _image(rng),
        "observation/state": rng.normal(size=8),
        "prompt": "put the black bowl on the plate",
    }


def droid(rng: np.random.Generator) -> dict[str, Any]:
    """openpi's DROID client: exterior and wrist images, 7 joints, a gripper position, a prompt."""
    return {
        "observation/exterior_image_1_left": _image(rng),
        "observation/wrist_image_left": _image(rng),
        "observation/joint_position": rng.normal(size=7),
        "observation/gripper_position": rng.uniform(size=1),
        "prompt": "put the marker in the cup",
    }


def aloha(rng: np.random.Generator) -> dict[str, Any]:
    """openpi's ALOHA client: (14,) state and a dict of four CHW uint8 cameras, no prompt (~603 KB)."""
    cams = ("cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist")
    return {"state": rng.normal(size=14), "images": {c: _image(rng, chw=True) for c in cams}}


PAYLOADS: dict[str, Callable[[np.random.Generator], dict[str, Any]]] = {
    "libero": libero,
    "droid": droid,
    "aloha": aloha,
}


def make_observation(payload: str, seed: int = 0) -> dict[str, Any]:
    """One observation of the named client kind; `payload` is one of `PAYLOADS`."""
    try:
        build = PAYLOADS[payload]
    except KeyError:
        raise ValueError(f"unknown payload {payload!r}; choose one of {', '.join(PAYLOADS)}") from None
    return build(np.random.default_rng(seed))
