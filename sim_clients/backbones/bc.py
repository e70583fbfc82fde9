"""A learned chunking policy (behaviour cloning): a small MLP from what the backbone sees (the
same features as `vinn`) to the next H actions, trained with scikit-learn on the training
demonstrations only. The checkpoint is the network's weights in an ``.npz`` (no pickle); the
forward pass (ReLU layers, identity output) is evaluated with numpy."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SimInputError
from .features import Featurizer


@dataclass
class BcModel:
    weights: list[np.ndarray]
    biases: list[np.ndarray]
    mean: np.ndarray        # feature standardisation
    scale: np.ndarray
    horizon: int
    featurizer: Featurizer

    @staticmethod
    def train(features: np.ndarray, chunks: np.ndarray, featurizer: Featurizer, hidden: tuple[int, ...] = (256, 256),
              epochs: int = 60, seed: int = 0) -> BcModel:
        from sklearn.neural_network import MLPRegressor

        mean, scale = features.mean(axis=0), features.std(axis=0) + 1e-6
        net = MLPRegressor(hidden_layer_sizes=hidden, max_iter=epochs, random_state=seed,
                           early_stopping=len(features) > 2000,  # a held-out tenth only when there is enough
                           batch_size=min(256, len(features)), learning_rate_init=1e-3)
        net.fit((features - mean) / scale, chunks.reshape(len(chunks), -1))
        return BcModel([w.astype(np.float32) for w in net.coefs_], [b.astype(np.float32) for b in net.intercepts_],
                       mean.astype(np.float32), scale.astype(np.float32), chunks.shape[1], featurizer)

    def predict(self, feature: np.ndarray) -> np.ndarray:
        x = (feature - self.mean) / self.scale
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = x @ w + b
            if k < len(self.weights) - 1:
                x = np.maximum(x, 0.0)
        return x.reshape(self.horizon, -1)

    def save(self, path: Path) -> None:
        arrays = {f"w{k}": w for k, w in enumerate(self.weights)} | {f"b{k}": b for k, b in enumerate(self.biases)}
        np.savez_compressed(path, mean=self.mean, scale=self.scale, horizon=self.horizon,
                            vocabulary=np.asarray(self.featurizer.vocabulary), layers=len(self.weights), **arrays)

    @staticmethod
    def load(path: Path) -> BcModel:
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(
                f"no BC checkpoint at {path}: make one with `reguide-sim train-backbone --backbone bc`"
            )
        with np.load(path) as z:
            n = int(z["layers"])
            return BcModel(
                [z[f"w{k}"] for k in range(n)],
                [z[f"b{k}"] for k in range(n)],
                z["mean"],
                z["scale"],
                int(z["horizon"]),
                Featurizer.from_saved(z["vocabulary"]),
            )


class BcPolicy:
    """openpi policy: ``infer(obs) -> {"actions": (H, 7)}`` from openpi's LIBERO keys."""

    def __init__(self, model: BcModel, chunk: int) -> None:
        if chunk > model.horizon:
            raise SimInputError(f"chunk {chunk} is longer than the model's horizon {model.horizon}")
        self.model, self.chunk = model, chunk

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        start = time.monotonic()
        f = self.model.featurizer.observe(obs)
        actions = np.clip(self.model.predict(f)[: self.chunk], -1.0, 1.0).astype(np.float64)
        return {"actions": actions, "policy_timing": {"infer_ms": (time.monotonic() - start) * 1e3}}

    def reset(self) -> None:
        pass
