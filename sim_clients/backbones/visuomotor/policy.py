"""The visuomotor backbone as an openpi policy: ``infer(obs) -> {"actions": (chunk, 7)}`` from
openpi's LIBERO keys, the first `chunk` actions of the network's H-step prediction."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from ...errors import SimInputError
from . import model as M


class VisuomotorPolicy:
    def __init__(self, net: M.VisuomotorNet, chunk: int, device: str = "cpu") -> None:
        if chunk > net.config.horizon:
            raise SimInputError(f"chunk {chunk} is longer than the model's horizon {net.config.horizon}")
        self.net, self.chunk, self.device = net.to(device).eval(), chunk, device

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        start = time.monotonic()
        cfg = self.net.config
        try:
            images = np.stack([M.resize(obs[k], cfg.image_size) for k in M.CAMERAS])[None]
            state = np.asarray(obs[M.STATE_KEY], dtype=np.float32).reshape(-1)[: cfg.state_dim]
        except KeyError as exc:
            raise SimInputError(
                f"observation lacks {exc.args[0]!r} (wanted {', '.join(M.CAMERAS)}, {M.STATE_KEY})"
            ) from None
        ids = M.tokens(str(obs.get("prompt", "")), cfg)[None]
        with torch.inference_mode():
            s = torch.from_numpy(state)[None].to(self.device)
            out = self.net(M.images_tensor(images).to(self.device), s, torch.from_numpy(ids).to(self.device))
            actions = self.net.actions(out, s)[0, : self.chunk].cpu().numpy()
        if cfg.clip_actions:
            actions = np.clip(actions, -1.0, 1.0)
        return {
            "actions": actions.astype(np.float64),
            "policy_timing": {"infer_ms": (time.monotonic() - start) * 1e3},
        }

    def reset(self) -> None:
        pass
