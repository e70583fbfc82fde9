"""What a stand-in backbone sees, as one vector: both images at low resolution, the openpi
LIBERO state, and the prompt as a bag of words over the training prompts' vocabulary."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

GRID = 8
"""Images are averaged down to GRID x GRID cells per channel."""


def _tiny(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image, dtype=np.float32) / 255.0
    h, w = (img.shape[0] // GRID) * GRID, (img.shape[1] // GRID) * GRID
    return img[:h, :w].reshape(GRID, h // GRID, GRID, w // GRID, 3).mean(axis=(1, 3)).ravel()


def words(prompt: str) -> list[str]:
    return re.findall(r"[a-z]+", prompt.lower())


@dataclass(frozen=True)
class Featurizer:
    """Weights of the parts; `vocabulary` from the training prompts."""

    vocabulary: tuple[str, ...]
    w_image: float = 1.0
    w_wrist: float = 1.0
    w_state: float = 2.0
    w_prompt: float = 4.0

    @staticmethod
    def from_prompts(prompts) -> Featurizer:
        return Featurizer(tuple(sorted({w for p in prompts for w in words(p)})))

    @staticmethod
    def from_saved(vocabulary: np.ndarray) -> Featurizer:
        """The featurizer of a checkpoint, from the vocabulary array it stored."""
        return Featurizer(tuple(str(v) for v in vocabulary))

    def observe(self, obs: dict) -> np.ndarray:
        """The features of an openpi LIBERO observation (its two images, state and prompt)."""
        return self(obs["observation/image"], obs["observation/wrist_image"], obs["observation/state"],
                    str(obs.get("prompt", "")))

    def __call__(self, image: np.ndarray, wrist: np.ndarray, state: np.ndarray, prompt: str) -> np.ndarray:
        bag = np.zeros(len(self.vocabulary), dtype=np.float32)
        index = {w: i for i, w in enumerate(self.vocabulary)}
        for w in words(prompt):
            if w in index:
                bag[index[w]] += 1.0
        bag /= np.linalg.norm(bag) or 1.0
        return np.concatenate([self.w_image * _tiny(image) / GRID, self.w_wrist * _tiny(wrist) / GRID,
                               self.w_state * np.asarray(state, dtype=np.float32)[:8], self.w_prompt * bag])
