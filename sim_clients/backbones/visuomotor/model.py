"""The network of the learned visuomotor backbone, and the one place that turns an openpi
observation into its input tensors.

The family is robomimic's behaviour-cloning baseline (a convolutional encoder per camera read
out by a spatial softmax, Levine et al. 2016) with language conditioning and action chunking as
VLA action heads and ACT have them: every conv block is modulated by the prompt (FiLM, Perez et
al. 2018), the 8-D state goes through a small MLP (its axis-angle read as a rotation
matrix), and an MLP head predicts a chunk of H actions at once, trained with an L1 loss on
standardised actions (weighted toward the executed steps: `train.loss_weights`).

Inputs are what a VLA sees and nothing else: the agent-view and wrist images, openpi's LIBERO
state and the prompt as word tokens over the training vocabulary (a word it never saw is one
shared unknown token).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ...errors import SimInputError
from ..features import words

PAD, UNKNOWN = 0, 1
"""Token ids before the vocabulary's own."""

CAMERAS = ("observation/image", "observation/wrist_image")
STATE_KEY = "observation/state"


@dataclass(frozen=True, kw_only=True)
class ModelConfig:
    """Everything needed to rebuild the network and its input pipeline; saved as
    ``config.json`` beside the weights."""

    vocabulary: tuple[str, ...]
    image_size: int = 96               # images are resized to (image_size, image_size) [px]
    horizon: int = 16                  # actions predicted per chunk
    action_dim: int = 7
    state_dim: int = 8
    max_tokens: int = 24               # prompt words kept
    channels: tuple[int, ...] = (32, 32, 64, 64)   # conv blocks per camera
    strides: tuple[int, ...] = (2, 2, 2, 1)         # 96 px -> a 12 x 12 keypoint map
    token_dim: int = 64
    prompt_dim: int = 128
    hidden: int = 512
    dropout: float = 0.1
    state_mean: tuple[float, ...] = (0.0,) * 8
    state_std: tuple[float, ...] = (1.0,) * 8
    action_mean: tuple[float, ...] = (0.0,) * 7
    action_std: tuple[float, ...] = (1.0,) * 7
    state_layout: str = "libero"       # "libero": openpi's LIBERO state (TCP, axis-angle, fingers); "plain": as is
    relative_actions: int = 0          # leading action columns predicted relative to the same state columns
    clip_actions: bool = True          # served actions clipped into [-1, 1] (delta commands)
    extra: dict = field(default_factory=dict)   # how it was trained (for the record)

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_json(data: dict) -> ModelConfig:
        known = set(ModelConfig.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise SimInputError(f"unknown fields in the model configuration: {', '.join(unknown)}")
        return ModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def tokens(prompt: str, config: ModelConfig) -> np.ndarray:
    """The prompt's word ids, padded with PAD to `config.max_tokens` (shape (max_tokens,) int64)."""
    index = {w: i + 2 for i, w in enumerate(config.vocabulary)}
    ids = [index.get(w, UNKNOWN) for w in words(prompt)][: config.max_tokens]
    return np.asarray(ids + [PAD] * (config.max_tokens - len(ids)), dtype=np.int64)


def resize(images: np.ndarray, size: int) -> np.ndarray:
    """uint8 images (..., h, w, 3) to (..., size, size, 3) by area averaging; training and
    serving both go through this one function, so the network sees the same pixels."""
    images = np.asarray(images)
    lead = images.shape[:-3]
    x = torch.from_numpy(np.ascontiguousarray(images.reshape(-1, *images.shape[-3:]))).permute(0, 3, 1, 2).float()
    if x.shape[-1] != size or x.shape[-2] != size:
        x = F.interpolate(x, size=(size, size), mode="area")
    return x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).reshape(*lead, size, size, 3).numpy()


class SpatialSoftmax(nn.Module):
    """Expected image coordinates in [-1, 1] of each channel's softmax (2 C features)."""

    def __init__(self) -> None:
        super().__init__()
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        p = F.softmax(x.flatten(2) / self.log_temperature.exp(), dim=-1).view(n, c, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device)
        return torch.cat([(p.sum(2) * xs).sum(-1), (p.sum(3) * ys).sum(-1)], dim=1)


class CameraEncoder(nn.Module):
    """Conv blocks (GroupNorm, FiLM from the prompt, ReLU), then keypoints and a global mean."""

    def __init__(self, channels: tuple[int, ...], strides: tuple[int, ...], prompt_dim: int) -> None:
        super().__init__()
        if len(channels) != len(strides):
            raise SimInputError(f"{len(channels)} conv channels but {len(strides)} strides")
        self.convs, self.norms, self.films = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        c_in = 3
        for k, (c, stride) in enumerate(zip(channels, strides)):
            kernel = 5 if k == 0 else 3
            self.convs.append(nn.Conv2d(c_in, c, kernel, stride, kernel // 2))
            self.norms.append(nn.GroupNorm(8, c))
            film = nn.Linear(prompt_dim, 2 * c)
            nn.init.zeros_(film.weight)
            nn.init.zeros_(film.bias)   # starts as the identity modulation
            self.films.append(film)
            c_in = c
        self.keypoints = SpatialSoftmax()
        self.out_dim = 3 * channels[-1]

    def forward(self, image: torch.Tensor, prompt: torch.Tensor) -> torch.Tensor:
        x = image
        for conv, norm, film in zip(self.convs, self.norms, self.films):
            gamma, beta = film(prompt).unsqueeze(-1).unsqueeze(-1).chunk(2, dim=1)
            x = F.relu(norm(conv(x)) * (1.0 + gamma) + beta)
        return torch.cat([self.keypoints(x), x.mean(dim=(2, 3))], dim=1)


class PromptEncoder(nn.Module):
    """Word embeddings with positions, one self-attention layer, a masked mean."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.embed = nn.Embedding(len(config.vocabulary) + 2, config.token_dim, padding_idx=PAD)
        self.position = nn.Parameter(torch.zeros(config.max_tokens, config.token_dim))
        self.attend = nn.TransformerEncoderLayer(config.token_dim, 4, 2 * config.token_dim, dropout=0.0,
                                                 batch_first=True)
        self.out = nn.Sequential(nn.Linear(config.token_dim, config.prompt_dim), nn.ReLU(),
                                 nn.Linear(config.prompt_dim, config.prompt_dim))

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        pad = ids == PAD
        x = self.attend(self.embed(ids) + self.position, src_key_padding_mask=pad)
        keep = (~pad).unsqueeze(-1).float()
        return self.out((x * keep).sum(1) / keep.sum(1).clamp(min=1.0))


class VisuomotorNet(nn.Module):
    """(agent image, wrist image, state, prompt ids) -> standardised chunk (N, H, action_dim)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.prompt = PromptEncoder(config)
        self.cameras = nn.ModuleList(CameraEncoder(config.channels, config.strides, config.prompt_dim) for _ in CAMERAS)
        if config.state_layout not in ("libero", "plain"):
            raise SimInputError(f"state_layout {config.state_layout!r}: choose libero or plain")
        features = config.state_dim + 3 if config.state_layout == "libero" else config.state_dim
        self.state = nn.Sequential(nn.Linear(features, 64), nn.ReLU(), nn.Linear(64, 64))
        width = self.camera_width + 64 + config.prompt_dim
        self.head = nn.Sequential(nn.Linear(width, config.hidden), nn.ReLU(), nn.Dropout(config.dropout),
                                  nn.Linear(config.hidden, config.hidden), nn.ReLU(),
                                  nn.Linear(config.hidden, config.horizon * config.action_dim))
        for name, values in (("state_mean", config.state_mean), ("state_std", config.state_std),
                             ("action_mean", config.action_mean), ("action_std", config.action_std)):
            self.register_buffer(name, torch.tensor(values, dtype=torch.float32), persistent=False)

    def forward(self, images: torch.Tensor, state: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """`images`: (N, 2, 3, S, S) float in [0, 1]; `state`: (N, 8) raw; `ids`: (N, T)."""
        return self.chunk(self.features(images, state, ids))

    def features(self, images: torch.Tensor, state: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """The head's input (N, camera features + 64 + prompt_dim), the cameras' first."""
        p = self.prompt(ids)
        feats = [enc(images[:, k], p) for k, enc in enumerate(self.cameras)]
        return torch.cat([*feats, self.state(self.state_features(state)), p], dim=1)

    @property
    def camera_width(self) -> int:
        """How many of `features`' leading columns come from the cameras."""
        return sum(c.out_dim for c in self.cameras)

    def chunk(self, features: torch.Tensor) -> torch.Tensor:
        """`features` -> standardised chunk (N, H, action_dim)."""
        return self.head(features).view(-1, self.config.horizon, self.config.action_dim)

    def state_features(self, state: torch.Tensor) -> torch.Tensor:
        """openpi's LIBERO state (TCP position, axis-angle, fingers) as the network reads it:
        position and fingers standardised, the rotation as the first two columns of its matrix
        (Zhou et al. 2019), shape (N, state_dim + 3). A hand that points down is near a half
        turn, where the axis-angle flips sign under the smallest tilt; the matrix does not."""
        z = (state - self.state_mean) / self.state_std
        if self.config.state_layout == "plain":   # joints and the like: continuous as they come
            return z
        rotation = rotation_matrix(state[:, 3:6])
        return torch.cat([z[:, :3], rotation[:, :, 0], rotation[:, :, 1], z[:, 6:]], dim=1)

    def actions(self, normalised: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """Standardised chunk -> actions in the backbone's layout (the relative columns added to
        the state they are relative to, as openpi's delta-action transforms do)."""
        out = normalised * self.action_std + self.action_mean
        r = self.config.relative_actions
        if r:
            if state is None:
                raise SimInputError("a model with relative actions needs the state to give absolute ones")
            out = torch.cat([out[..., :r] + state[:, None, :r], out[..., r:]], dim=-1)
        return out


def relative_targets(chunks: np.ndarray, states: np.ndarray, relative: int) -> np.ndarray:
    """Training targets: the chunks with their first `relative` columns minus the state's."""
    if not relative:
        return chunks
    out = chunks.copy()
    out[..., :relative] -= states[:, None, :relative]
    return out


def rotation_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Axis-angle (N, 3) -> rotation matrices (N, 3, 3), by Rodrigues' formula."""
    angle = rotvec.norm(dim=1, keepdim=True)
    k = rotvec / angle.clamp(min=1e-8)
    zero = torch.zeros_like(k[:, 0])
    x, y, z = k.unbind(1)
    cross = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=1).view(-1, 3, 3)
    sin, cos = angle.sin().unsqueeze(-1), angle.cos().unsqueeze(-1)
    return torch.eye(3, device=rotvec.device) + sin * cross + (1 - cos) * (cross @ cross)


def images_tensor(images: np.ndarray) -> torch.Tensor:
    """uint8 (N, 2, S, S, 3) -> float (N, 2, 3, S, S) in [0, 1]."""
    return torch.as_tensor(images).permute(0, 1, 4, 2, 3).float().div_(255.0)


WEIGHTS, CONFIG = "model.pt", "config.json"


def save(net: VisuomotorNet, directory: Path) -> None:
    """Weights and configuration into `directory` (written to temporary names, then renamed,
    so an interruption never leaves a torn checkpoint)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory / (WEIGHTS + ".tmp")
    torch.save(net.state_dict(), tmp)
    tmp.replace(directory / WEIGHTS)
    (directory / (CONFIG + ".tmp")).write_text(json.dumps(net.config.to_json(), indent=1))
    (directory / (CONFIG + ".tmp")).replace(directory / CONFIG)


def load(directory: Path, device: str = "cpu") -> VisuomotorNet:
    """The network saved in `directory` by `save`, in evaluation mode."""
    directory = Path(directory)
    if not (directory / WEIGHTS).exists() or not (directory / CONFIG).exists():
        raise FileNotFoundError(f"no visuomotor checkpoint in {directory} (wanted {WEIGHTS} and {CONFIG}): "
                                "make one with `reguide-sim train-backbone --backbone visuomotor`")
    try:
        config = ModelConfig.from_json(json.loads((directory / CONFIG).read_text()))
    except (json.JSONDecodeError, TypeError, ValueError) as exc:
        raise SimInputError(f"{directory / CONFIG}: not a visuomotor model configuration ({exc})") from None
    net = VisuomotorNet(config)
    net.load_state_dict(torch.load(directory / WEIGHTS, map_location=device, weights_only=True))
    return net.to(device).eval()
