"""Open-vocabulary detectors from `transformers` checkpoints in a local folder
(``grounding-dino:DIR``, ``owlv2:DIR``; the optional ``reguide[detector]`` extra, with the CPU
torch). Nothing is downloaded: the folder must hold the model and its processor, as
``save_pretrained`` writes them (``local_files_only``).

The glue is pure functions, tested without weights: `caption` builds GroundingDINO's text
prompt (the vocabulary's phrases, lower case, each ending in a dot), `label_of` turns the text
span a box was grounded on back into a vocabulary phrase, and `detections` keeps the boxes over
the thresholds with phrases of the vocabulary, clipped to the image.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .detect import Detection, vocabulary
from .errors import GroundingError

BOX_THRESHOLD = 0.25
"""A box's score must reach this (the grounding appendix's GroundingDINO setting)."""
TEXT_THRESHOLD = 0.25
"""A caption token's score must reach this for the token to be part of a box's phrase."""


def caption(words: Sequence[str]) -> str:
    """GroundingDINO's prompt: ``"black bowl. plate. stove."``."""
    return " ".join(f"{w}." for w in vocabulary([w.strip().rstrip(".") if isinstance(w, str) else w for w in words]))


def label_of(text: str, words: Sequence[str]) -> str | None:
    """The vocabulary phrase a grounded text span names: itself, else the phrase sharing the
    most words with it (the longer phrase on a tie), else None."""
    span = " ".join(text.lower().replace(".", " ").split())
    if span in words:
        return span
    tokens = set(span.split())
    best = max(words, key=lambda w: (len(tokens & set(w.split())), len(w)), default=None)
    return best if best is not None and tokens & set(best.split()) else None


def detections(scores: Sequence[float], boxes: Sequence[Sequence[float]], labels: Sequence[str | None],
               size: tuple[int, int], threshold: float = BOX_THRESHOLD) -> list[Detection]:
    """The boxes (u0, v0, u1, v1 [px]) scoring at least `threshold` whose label is a vocabulary
    phrase, clipped to the image of `size` (height, width), best first; empty boxes dropped."""
    h, w = size
    out = []
    for score, box, label in zip(scores, boxes, labels):
        if label is None or not float(score) >= threshold:
            continue
        u0, v0, u1, v1 = np.clip(np.asarray(box, dtype=float), 0, [w, h, w, h])
        if u1 > u0 and v1 > v0:
            out.append(Detection(label, float(score), (float(u0), float(v0), float(u1), float(v1))))
    return sorted(out, key=lambda d: -d.score)


class _Checkpoint:
    """A model and its processor loaded from `folder`, on the CPU unless `device` says else."""

    kind = ""
    model_class = ""

    def __init__(self, folder: str | Path, device: str = "cpu", threshold: float = BOX_THRESHOLD,
                 text_threshold: float = TEXT_THRESHOLD) -> None:
        folder = Path(folder)
        self.spec = f"{self.kind}:{folder}"
        if not folder.is_dir():
            raise GroundingError(f"detector {self.spec}: no checkpoint folder {folder}")
        try:
            import torch
            import transformers
        except ImportError:
            raise GroundingError(f"detector {self.spec} needs transformers and torch: "
                                 "pip install 'reguide[detector]'") from None
        try:
            self.processor = transformers.AutoProcessor.from_pretrained(folder, local_files_only=True)
            self.model = getattr(transformers, self.model_class).from_pretrained(folder, local_files_only=True)
        except (OSError, ValueError) as exc:
            raise GroundingError(f"detector {self.spec}: the folder holds no loadable {self.model_class} and "
                                 f"processor ({exc})") from None
        self.model.to(device).eval()
        self.torch, self.device = torch, device
        self.threshold, self.text_threshold = threshold, text_threshold

    def _image(self, rgb: np.ndarray):
        from PIL import Image

        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] < 3:
            raise GroundingError(f"detector {self.spec}: an RGB image (H, W, 3) is needed, got shape {rgb.shape}")
        if rgb.dtype != np.uint8:
            rgb = (np.clip(rgb[..., :3], 0, 1) * 255).astype(np.uint8)
        return Image.fromarray(np.ascontiguousarray(rgb[..., :3]))


class GroundingDino(_Checkpoint):
    """GroundingDINO: one caption of every phrase, box and text thresholds 0.25."""

    kind, model_class = "grounding-dino", "GroundingDinoForObjectDetection"

    def detect(self, rgb: np.ndarray, vocab: Sequence[str]) -> list[Detection]:
        words = vocabulary(vocab)
        image = self._image(rgb)
        inputs = self.processor(images=image, text=caption(words), return_tensors="pt").to(self.device)
        with self.torch.no_grad():
            outputs = self.model(**inputs)
        size = (image.height, image.width)
        res = self.processor.post_process_grounded_object_detection(
            outputs, inputs["input_ids"], threshold=self.threshold, text_threshold=self.text_threshold,
            target_sizes=[size])[0]
        labels = [label_of(t, words) for t in (res["text_labels"] if "text_labels" in res else res["labels"])]
        return detections(res["scores"].tolist(), res["boxes"].tolist(), labels, size, self.threshold)


class Owlv2(_Checkpoint):
    """OWLv2: one text query per phrase, box threshold 0.25."""

    kind, model_class = "owlv2", "Owlv2ForObjectDetection"

    def detect(self, rgb: np.ndarray, vocab: Sequence[str]) -> list[Detection]:
        words = vocabulary(vocab)
        image = self._image(rgb)
        inputs = self.processor(text=[words], images=image, padding="max_length", truncation=True,
                                return_tensors="pt").to(self.device)
        with self.torch.no_grad():
            outputs = self.model(**inputs)
        # OWLv2 pads the image to a square before resizing: boxes are relative to the padded side
        side = max(image.height, image.width)
        res = self.processor.post_process_grounded_object_detection(outputs, threshold=self.threshold,
                                                                   target_sizes=[(side, side)])[0]
        labels = [words[int(i)] if 0 <= int(i) < len(words) else None for i in res["labels"].tolist()]
        return detections(res["scores"].tolist(), res["boxes"].tolist(), labels, (image.height, image.width),
                          self.threshold)
