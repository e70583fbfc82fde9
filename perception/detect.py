"""Image detectors behind one interface, chosen by a spec string (the grounding appendix).

A detector is anything with a ``spec`` string and ``detect(rgb, vocabulary) -> [Detection]``:
boxes (and, where it has them, masks) of the vocabulary's phrases in an RGB image. The
registration (`scene.register_scene`) keeps of each detection the depth segment inside it,
labelled with the phrase, and lets a declared instance take only a segment of its own phrase.

Specs:

- ``geometric`` (the default): no image detector, no weights. The depth segments themselves are
  the candidates, scored against each declared instance's colour, footprint and height.
- ``oracle-seg``: the simulator's segmentation render (what a perfect detector would see), to
  measure everything after detection on its own. Only a simulated client can supply it.
- ``grounding-dino:DIR`` and ``owlv2:DIR``: a `transformers` checkpoint in a local folder
  (`hf`, the optional ``reguide[detector]`` extra).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .errors import GroundingError

GEOMETRIC = "geometric"
SPECS = ("geometric", "oracle-seg", "grounding-dino:DIR", "owlv2:DIR")


@dataclass(frozen=True)
class Detection:
    """A phrase of the vocabulary found in the image: its confidence in [0, 1], its box
    ``(u0, v0, u1, v1)`` [px, continuous, u along columns], and optionally its mask (H, W)."""

    label: str
    score: float
    box: tuple[float, float, float, float]
    mask: np.ndarray | None = None

    def region(self, height: int, width: int) -> np.ndarray:
        """(H, W) bool: its mask, or else the pixels whose centres lie in its box."""
        if self.mask is not None:
            return np.asarray(self.mask, dtype=bool)
        u0, v0, u1, v1 = self.box
        u, v = np.arange(width) + 0.5, np.arange(height) + 0.5
        return ((v >= v0) & (v <= v1))[:, None] & ((u >= u0) & (u <= u1))[None, :]


class Detector(Protocol):
    spec: str

    def detect(self, rgb: np.ndarray, vocabulary: Sequence[str]) -> list[Detection]: ...


def vocabulary(words: Sequence[str]) -> list[str]:
    """The phrases asked for, lower case, each once, in order; `GroundingError` on none or on
    one that is not a non-empty string."""
    out: list[str] = []
    for w in words:
        if not isinstance(w, str) or not w.strip():
            raise GroundingError(f"a vocabulary phrase must be a non-empty string, got {w!r}")
        w = w.strip().lower()
        if w not in out:
            out.append(w)
    if not out:
        raise GroundingError("the detector's vocabulary is empty: declare at least one instance")
    return out


CHECKPOINTS = ("grounding-dino", "owlv2")
"""The detectors read from a checkpoint folder (``KIND:DIR``)."""


def kind(spec: str) -> str:
    """The detector a spec names (``geometric``, ``oracle-seg`` or one of `CHECKPOINTS`);
    `GroundingError` for any other."""
    name = spec.partition(":")[0]
    if spec in (GEOMETRIC, "oracle-seg") or name in CHECKPOINTS:
        return spec if spec in (GEOMETRIC, "oracle-seg") else name
    raise GroundingError(f"unknown detector {spec!r}: choose one of {', '.join(SPECS)}")


def make(spec: str, oracle_seg: Callable[[], Detector] | None = None) -> Detector | None:
    """The detector of `spec` (None for ``geometric``, which has no image detector);
    `oracle_seg` builds the simulator's, where there is one. `GroundingError` names a spec that
    cannot be had."""
    what, folder = kind(spec), spec.partition(":")[2]
    if what == GEOMETRIC:
        return None
    if what == "oracle-seg":
        if oracle_seg is None:
            raise GroundingError("detector oracle-seg reads a simulator's segmentation: only a simulated client has it")
        return oracle_seg()
    if not folder:
        raise GroundingError(f"detector {what} needs its checkpoint folder: {what}:DIR")
    from . import hf

    return (hf.GroundingDino if what == "grounding-dino" else hf.Owlv2)(folder)
