"""Training the visuomotor backbone: AdamW with a cosine schedule, a weighted L1 on standardised
action chunks (`loss_weights`), an auxiliary target that makes the cameras' features locate the
object being worked on (`ReferentHead`), random shifts and brightness/contrast jitter of the
images, a validation loss per epoch, and a checkpoint after every epoch that `--resume` continues
from.

The checkpoint folder holds ``config.json`` and ``model.pt`` (what `serve-backbone` loads),
``train_state.pt`` (optimiser, schedule, random state, epoch), ``history.json`` and
``loss.png`` (the loss curves), and the cached training set ``dataset.npz``.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from ...errors import SimInputError
from ...progress import bar
from ..features import words
from . import model as M
from .data import FrameSet
from .recipe import NEUTRAL, TrainConfig  # noqa: F401  (the recipe is part of this module's interface)

STATE, HISTORY, CURVE = "train_state.pt", "history.json", "loss.png"


def loss_weights(cfg: TrainConfig, horizon: int, action_dim: int) -> torch.Tensor:
    """Weights (horizon, action_dim) of the training L1, mean 1 (the learning rate keeps its
    meaning). Only a chunk's first `cfg.executed` steps are ever executed, and the demonstrator's
    roll and pitch are its wrist's wobble, noise to the network; an L1's gradient is as large on
    what cannot be predicted as on what can, so these weigh less. On O7's task alone (12 epochs),
    steps 6-16 and the roll and pitch at 0.25 took bare success from 0 of 10 to 10 of 10."""
    if cfg.executed < 1 or cfg.tail_weight < 0:
        raise SimInputError(f"executed {cfg.executed} must be at least 1 and tail weight {cfg.tail_weight} at least 0")
    steps = torch.full((horizon,), float(cfg.tail_weight))
    steps[: cfg.executed] = 1.0
    dims = torch.ones(action_dim) if cfg.dim_weights is None else torch.tensor(cfg.dim_weights, dtype=torch.float32)
    if dims.shape != (action_dim,) or bool((dims < 0).any()) or not bool((dims > 0).any()):
        raise SimInputError(f"dim weights {cfg.dim_weights}: wanted {action_dim} values at least 0, one above")
    w = steps[:, None] * dims[None]
    return w / w.mean()


class ReferentHead(torch.nn.Module):
    """The auxiliary, training-only head: from the two cameras' features alone, where the object
    being worked on is relative to the hand (`data.referent_offsets`, standardised), with an L1
    weighted `TrainConfig.referent_weight` beside the actions' loss. It is dropped after training
    (the served model is the network alone), so the policy's inputs stay what a VLA sees; what it
    changes is what the encoder learns. The action loss alone leaves the hand replaying the
    habitual approach (the probes' follow near 0): in these demonstrations the object's position
    explains little of the L1 next to each demonstration's style. On O4's task alone (12 epochs,
    weighted loss; this head as a scratch patch, standardised over all frames) it took bare
    success from 0 to 5 of 10 and follow from 0.03 / 0.01 to 0.17 / 0.30; on the full training
    set (v10), bare Orig from 72.2% to 90.5%."""

    def __init__(self, width: int, offsets: np.ndarray) -> None:
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(width, 128), torch.nn.ReLU(), torch.nn.Linear(128, 3))
        offsets = torch.as_tensor(offsets, dtype=torch.float32)
        self.register_buffer("mean", offsets.mean(0))
        self.register_buffer("std", offsets.std(0) + 1e-3)

    def errors(self, camera_features: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """|prediction - offset| (N, 3), standardised."""
        return (self.net(camera_features) - (offsets - self.mean) / self.std).abs()


def augment(images: torch.Tensor, cfg: TrainConfig, gen: torch.Generator) -> torch.Tensor:
    """Random shift (by whole pixels, borders replicated) and brightness / contrast jitter of
    (N, 2, 3, S, S) images in [0, 1], independently per image."""
    n, c, _, s, _ = images.shape
    x = images.reshape(n * c, 3, s, s)
    if cfg.shift:
        pad = F.pad(x, (cfg.shift,) * 4, mode="replicate")
        dx, dy = (torch.randint(0, 2 * cfg.shift + 1, (2, n * c), generator=gen)).to(x.device)
        rows = (dy[:, None] + torch.arange(s, device=x.device))[:, None, :, None].expand(-1, 3, -1, s + 2 * cfg.shift)
        x = pad.gather(2, rows)
        cols = (dx[:, None] + torch.arange(s, device=x.device))[:, None, None, :].expand(-1, 3, s, -1)
        x = x.gather(3, cols)
    if cfg.jitter:
        r = (torch.rand(2, n * c, 1, 1, 1, generator=gen) * 2 - 1).to(x.device) * cfg.jitter
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        x = ((x - mean) * (1 + r[1]) + mean) * (1 + r[0])
    return x.clamp(0, 1).reshape(n, c, 3, s, s)


def model_config(frames: FrameSet, cfg: TrainConfig, **overrides) -> M.ModelConfig:
    """The network's configuration: vocabulary and standardisation from the training split."""
    train = ~frames.val
    targets = M.relative_targets(frames.chunks, frames.states, overrides.get("relative_actions", 0))
    actions = targets[train].reshape(-1, frames.chunks.shape[-1])
    states = frames.states[train]
    return M.ModelConfig(
        vocabulary=tuple(sorted({w for p in frames.prompts for w in words(p)})),
        image_size=frames.images.shape[2], horizon=frames.chunks.shape[1],
        action_dim=frames.chunks.shape[2], state_dim=frames.states.shape[1],
        state_mean=tuple(states.mean(0).tolist()), state_std=tuple((states.std(0) + 1e-3).tolist()),
        action_mean=tuple(actions.mean(0).tolist()), action_std=tuple((actions.std(0) + 1e-3).tolist()),
        extra={"train": cfg.__dict__, "data": frames.manifest}, **overrides)


def warm_config(start: M.ModelConfig, fresh: M.ModelConfig) -> M.ModelConfig:
    """The configuration of a run that starts from a model configured `start` on frames that
    would configure a fresh one as `fresh`: the start's network, vocabulary and standardisation,
    the fresh run's record of its training (and where it started from). Refused where the start
    cannot read these frames (another resolution, horizon or layout, or words it never saw)."""
    for name in ("image_size", "horizon", "action_dim", "state_dim", "state_layout", "relative_actions"):
        if getattr(start, name) != getattr(fresh, name):
            raise SimInputError(f"--init: the model has {name} {getattr(start, name)!r}, these frames need "
                             f"{getattr(fresh, name)!r}")
    unseen = sorted(set(fresh.vocabulary) - set(start.vocabulary))
    if unseen:
        raise SimInputError(f"--init: the model's vocabulary lacks {', '.join(unseen)}")
    return replace(start, extra=fresh.extra | {"init": start.extra})


def _comparable(config: dict) -> dict:
    """What must agree for --resume: the network and its training set (not the epoch count)."""
    return {k: v for k, v in config.items() if k != "extra"} | {"data": config["extra"].get("data")}


class Trainer:
    """One training run into `directory`; `run()` trains the remaining epochs."""

    def __init__(self, frames: FrameSet, directory: Path, cfg: TrainConfig, resume: bool = False,
                 init: Path | None = None, **model_overrides) -> None:
        """`init`: a saved model to start from (fine-tuning: its network, vocabulary and
        standardisation, a fresh optimiser and schedule); it must read these frames as they are."""
        self.frames, self.dir, self.cfg = frames, Path(directory), cfg
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        config = model_config(frames, cfg, **model_overrides)
        start = None
        if init is not None:
            start = M.load(init)
            config = warm_config(start.config, config)
        state_path = self.dir / STATE
        self.epoch, self.history = 0, []
        if resume and state_path.exists():
            saved = torch.load(state_path, map_location="cpu", weights_only=False)
            if _comparable(saved["config"]) != _comparable(config.to_json()):
                raise SimInputError(f"--resume: {self.dir} was trained with another configuration or training set; "
                                 "use another --out, or leave out --resume to start afresh")
            config = M.ModelConfig.from_json(saved["config"])
        self.net = M.VisuomotorNet(config).to(cfg.device)
        if start is not None:
            self.net.load_state_dict(start.state_dict())
        self.referent = None
        if cfg.referent_weight < 0:
            raise SimInputError(f"referent weight {cfg.referent_weight} must be at least 0")
        if cfg.referent_weight:
            if frames.referents is None:
                raise SimInputError("--referent-weight: this training set has no referent offsets (built before they "
                                 "were recorded); build it afresh in another --out")
            self.referent = ReferentHead(self.net.camera_width, frames.referents[~frames.val]).to(cfg.device)
            self.offsets = torch.from_numpy(frames.referents)
        params = [*self.net.parameters(), *([] if self.referent is None else self.referent.parameters())]
        self.opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        steps = cfg.epochs * math.ceil(int((~frames.val).sum()) / cfg.batch_size)
        self.sched = torch.optim.lr_scheduler.LambdaLR(
            self.opt, lambda k: 0.5 * (1 + math.cos(math.pi * min(k / max(steps, 1), 1.0))))
        if resume and state_path.exists():
            self.net.load_state_dict(saved["model"])
            if (self.referent is None) != (saved.get("referent") is None):
                raise SimInputError(f"--resume: {self.dir} was trained {'without' if self.referent else 'with'} the "
                                 "referent head; resume with the same --referent-weight setting")
            if self.referent is not None:
                self.referent.load_state_dict(saved["referent"])
            self.opt.load_state_dict(saved["optimizer"])
            self.sched.load_state_dict(saved["schedule"])
            self.gen.set_state(saved["generator"])
            torch.set_rng_state(saved["torch_rng"])
            self.epoch, self.history = saved["epoch"], saved["history"]
            print(f"resuming {self.dir} after epoch {self.epoch} of {cfg.epochs}", file=sys.stderr, flush=True)
        self.images = torch.from_numpy(frames.images)        # uint8, on the CPU: batches move to the device
        self.states = torch.from_numpy(frames.states)
        chunks = M.relative_targets(frames.chunks, frames.states, config.relative_actions)
        self.targets = (torch.from_numpy(chunks) - self.net.action_mean.cpu()) / self.net.action_std.cpu()
        ids = np.stack([M.tokens(p, config) for p in frames.prompts])
        self.ids = torch.from_numpy(ids[frames.prompt])
        self.train_idx = torch.from_numpy(np.flatnonzero(~frames.val))
        self.val_idx = torch.from_numpy(np.flatnonzero(frames.val))
        self.weights = loss_weights(cfg, config.horizon, config.action_dim).to(cfg.device)

    def _errors(self, idx: torch.Tensor, train: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """|prediction - target| of a batch, standardised: the actions' (N, H, action_dim) and the
        referent head's (N, 3), or None without one."""
        d = self.cfg.device
        images = M.images_tensor(self.images[idx])
        if train:
            images = augment(images, self.cfg, self.gen)
        features = self.net.features(images.to(d), self.states[idx].to(d), self.ids[idx].to(d))
        actions = (self.net.chunk(features) - self.targets[idx].to(d)).abs()
        if self.referent is None:
            return actions, None
        return actions, self.referent.errors(features[:, : self.net.camera_width], self.offsets[idx].to(d))

    def _loss(self, idx: torch.Tensor) -> torch.Tensor:
        actions, referent = self._errors(idx, train=True)
        loss = (actions * self.weights).mean()
        return loss if referent is None else loss + self.cfg.referent_weight * referent.mean()

    def _validate(self) -> dict:
        """Validation L1, overall and per action dimension, and the referent head's mean error [cm]."""
        if not len(self.val_idx):
            return {"val_loss": None, "val_loss_per_dim": None}
        self.net.eval()
        total, referent = torch.zeros(self.net.config.action_dim), torch.zeros(3)
        with torch.no_grad():
            for chunk in self.val_idx.split(256):
                actions, errors = self._errors(chunk, train=False)
                total += actions.sum(dim=(0, 1)).cpu()
                if errors is not None:
                    referent += (errors * self.referent.std).sum(0).cpu()
        self.net.train()
        per_dim = total / (len(self.val_idx) * self.net.config.horizon)
        out = {"val_loss": float(per_dim.mean()), "val_loss_per_dim": [round(float(v), 5) for v in per_dim]}
        if self.referent is not None:
            out["val_referent_cm"] = [round(100 * float(v) / len(self.val_idx), 3) for v in referent]
        return out

    def run(self, stop_after: int | None = None) -> list[dict]:
        """Train from the saved epoch to `cfg.epochs` (or to epoch `stop_after`), checkpointing
        after each; returns the history (one entry per epoch: the weighted train loss, the plain
        validation L1, samples/s, seconds)."""
        bs = self.cfg.batch_size
        n_batches = math.ceil(len(self.train_idx) / bs)
        last = self.cfg.epochs if stop_after is None else min(stop_after, self.cfg.epochs)
        self.net.train()
        while self.epoch < last:
            start, total = time.perf_counter(), 0.0
            order = self.train_idx[torch.randperm(len(self.train_idx), generator=self.gen)]
            with bar(n_batches, f"epoch {self.epoch + 1}/{self.cfg.epochs}") as shown:
                for b in range(n_batches):
                    loss = self._loss(order[b * bs:(b + 1) * bs])
                    self.opt.zero_grad(set_to_none=True)
                    loss.backward()
                    self.opt.step()
                    self.sched.step()
                    total += loss.item()
                    shown.update()
            seconds = time.perf_counter() - start
            self.epoch += 1
            entry = {"epoch": self.epoch, "train_loss": total / n_batches, **self._validate(),
                     "samples_per_s": len(self.train_idx) / seconds, "seconds": seconds}
            self.history.append(entry)
            self._checkpoint()
            val = "-" if entry["val_loss"] is None else f"{entry['val_loss']:.4f}"
            if "val_referent_cm" in entry:
                val += f" (referent off by {', '.join(f'{v:.2f}' for v in entry['val_referent_cm'])} cm in x, y, z)"
            print(
                f"epoch {self.epoch}: train loss {entry['train_loss']:.4f}, validation L1 {val}, "
                f"{entry['samples_per_s']:.0f} samples/s, {seconds:.0f} s",
                file=sys.stderr,
                flush=True,
            )
        return self.history

    def _checkpoint(self) -> None:
        self.net.eval()
        M.save(self.net, self.dir)
        self.net.train()
        state = {
            "model": self.net.state_dict(),
            "referent": None if self.referent is None else self.referent.state_dict(),
            "optimizer": self.opt.state_dict(),
            "schedule": self.sched.state_dict(),
            "generator": self.gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "epoch": self.epoch,
            "history": self.history,
            "config": self.net.config.to_json(),
        }
        tmp = self.dir / (STATE + ".tmp")
        torch.save(state, tmp)
        tmp.replace(self.dir / STATE)
        (self.dir / HISTORY).write_text(json.dumps(self.history, indent=1))
        plot_history(self.history, self.dir / CURVE)


def plot_history(history: list[dict], path: Path) -> None:
    """The loss curves (train and validation L1 per epoch) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [h["epoch"] for h in history]
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    auxiliary = ", auxiliary" if any("val_referent_cm" in h for h in history) else ""
    ax.plot(epochs, [h["train_loss"] for h in history], "o-", ms=3, label=f"train (augmented, weighted{auxiliary})")
    val = [(h["epoch"], h["val_loss"]) for h in history if h["val_loss"] is not None]
    if val:
        ax.plot(*zip(*val), "s-", ms=3, label="validation (held-out demonstrations)")
    ax.set_xlabel("epoch")
    ax.set_ylabel("L1, standardised actions")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def with_device(cfg: TrainConfig, device: str) -> TrainConfig:
    """`cfg` on `device`, refused with a clear message where it does not exist."""
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise SimInputError(f"--device {device}: no CUDA device here (torch {torch.__version__})")
    return replace(cfg, device=device)
