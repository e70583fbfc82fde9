"""A VINN-style retrieval policy: embed what it sees, find the nearest demonstration frames,
return the next H actions they took (distance-weighted over the k nearest).

No task logic is written here: whatever shortcut it takes comes from the data (a prompt word
that names a trained object pulls it to that object's demonstrations, as a VLA's binding
does). Trained on the training demonstrations only.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SimInputError
from .features import Featurizer


@dataclass
class VinnIndex:
    features: np.ndarray   # (N, F) float32
    chunks: np.ndarray     # (N, H_max, 7) float32: the actions from each frame on, the last repeated
    featurizer: Featurizer

    @staticmethod
    def from_frames(frames: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, str, np.ndarray]], horizon: int,
                    prompts: Iterable[str] | None = None) -> VinnIndex:
        """`frames`: per demonstration (agent images (T, h, w, 3), wrist images, states (T, 8),
        prompt, actions (T, 7)), consumed one at a time, so that a generator (`demo_frames`)
        keeps one demonstration's images in memory; `prompts`: the training prompts the
        vocabulary comes from (default: those of `frames`, which are then held in memory)."""
        if prompts is None:
            frames = list(frames)
            prompts = [f[3] for f in frames]
        featurizer = Featurizer.from_prompts(prompts)
        feats, chunks = [], []
        for images, wrists, states, prompt, actions in frames:
            T = len(actions)
            padded = np.concatenate([actions, np.repeat(actions[-1:], horizon, axis=0)])
            for t in range(T):
                feats.append(featurizer(images[t], wrists[t], states[t], prompt))
                chunks.append(padded[t:t + horizon])
        return VinnIndex(np.asarray(feats, dtype=np.float32), np.asarray(chunks, dtype=np.float32), featurizer)

    def save(self, path: Path) -> None:
        np.savez_compressed(path, features=self.features, chunks=self.chunks,
                            vocabulary=np.asarray(self.featurizer.vocabulary))

    @staticmethod
    def load(path: Path) -> VinnIndex:
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"no VINN checkpoint at {path}: make one with `reguide-sim train-backbone`")
        with np.load(path) as z:
            return VinnIndex(z["features"], z["chunks"], Featurizer.from_saved(z["vocabulary"]))


def demo_frames(demos: Iterable) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, str, np.ndarray]]:
    """What the backbone is built from, per demonstration recorded with images, lazily."""
    for d in demos:
        yield d.obs["agentview_rgb"], d.obs["eye_in_hand_rgb"], d.obs["state"], d.instruction, d.actions


class VinnPolicy:
    """openpi policy: ``infer(obs) -> {"actions": (H, 7)}`` from openpi's LIBERO keys."""

    def __init__(self, index: VinnIndex, chunk: int, k: int = 4) -> None:
        if chunk > index.chunks.shape[1]:
            raise SimInputError(f"chunk {chunk} is longer than the index's horizon {index.chunks.shape[1]}")
        self.index, self.chunk, self.k = index, chunk, k
        self._sq = (index.features.astype(np.float64) ** 2).sum(axis=1)

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        start = time.monotonic()
        f = self.index.featurizer.observe(obs)
        d2 = self._sq - 2.0 * (self.index.features @ f) + float(f @ f)
        near = np.argpartition(d2, self.k)[: self.k]
        w = 1.0 / (np.sqrt(np.maximum(d2[near], 0.0)) + 1e-6)
        actions = np.tensordot(w / w.sum(), self.index.chunks[near, : self.chunk], axes=1)
        return {"actions": actions.astype(np.float64), "policy_timing": {"infer_ms": (time.monotonic() - start) * 1e3}}

    def reset(self) -> None:
        pass
