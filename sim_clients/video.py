"""Rollout videos of benchmark episodes (``reguide-sim bench --videos K``): both cameras side by
side, one frame a control step, with a caption strip naming the episode and what the proxy said
of the last replan (its ``reguide.mode`` and ``reguide.cause``). Written as H.264 mp4 through
imageio-ffmpeg, which ships its own ffmpeg (``pip install 'reguide[video]'``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import SimInputError

FPS = 20
"""The simulator's control rate: a video plays in real time."""
CAPTION_PX = 36
"""Height of the caption strip under the frames [px]."""


def caption_of(info: dict | None) -> str:
    """What the proxy said of a replan: its mode and cause; ``bare`` without a proxy."""
    if not info:
        return "bare: the policy's own actions"
    return f"{info.get('mode', '?')}: {info.get('cause', '')}"


class Video:
    """Frames of one episode, kept in memory until `write` (an episode is at most a few hundred
    frames of 2 x 224 px)."""

    def __init__(self, title: str) -> None:
        self.title = title
        self.frames: list[np.ndarray] = []

    def add(self, agentview: np.ndarray, wrist: np.ndarray, caption: str) -> None:
        """One control step: the two (H, W, 3) uint8 renders and the caption for it."""
        from PIL import Image, ImageDraw

        top = np.concatenate([agentview, wrist], axis=1)
        canvas = Image.new("RGB", (top.shape[1], top.shape[0] + CAPTION_PX), "black")
        canvas.paste(Image.fromarray(top), (0, 0))
        draw = ImageDraw.Draw(canvas)
        draw.text((4, top.shape[0] + 2), f"{self.title}  step {len(self.frames)}", fill=(255, 255, 255))
        draw.text((4, top.shape[0] + 18), caption[:80], fill=(255, 220, 120))
        self.frames.append(np.asarray(canvas))

    def write(self, path: Path) -> Path:
        """The episode as an mp4 at `FPS`; raises `SimInputError` if imageio-ffmpeg is missing."""
        try:
            import imageio_ffmpeg
        except ImportError:
            raise SimInputError("--videos needs imageio-ffmpeg: pip install 'reguide[video]'") from None
        if not self.frames:
            raise SimInputError(f"{path}: an episode of no frames has no video")
        path.parent.mkdir(parents=True, exist_ok=True)
        h, w = self.frames[0].shape[:2]
        writer = imageio_ffmpeg.write_frames(str(path), (w, h), fps=FPS, codec="libx264", pix_fmt_out="yuv420p",
                                             macro_block_size=4, quality=6)
        writer.send(None)   # start the encoder
        for frame in self.frames:
            writer.send(np.ascontiguousarray(frame))
        writer.close()
        return path
