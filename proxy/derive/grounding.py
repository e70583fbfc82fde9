"""The registration from a client's camera image, run in worker processes so that the relay of
other sessions never waits for it (and never for the GIL).

`Workers` owns a process pool whose every process loads the fitted segmenter once
(`perception.segmenter.Segmenter`, one torch thread each: a registration costs one core);
`Workers.register` submits a registration of one image and returns its future, to be awaited
from the event loop. The segmenter is also loaded once in the proxy's own process when the
pool is made, so that a segmenter that cannot load refuses the proxy at start.
"""

from __future__ import annotations

import asyncio
import multiprocessing
from concurrent.futures import Future, ProcessPoolExecutor

import numpy as np

from perception.camera import Camera
from perception.errors import GroundingError
from perception.language import ParsedClause
from perception.monocular import Around, Found, register_image, resolve
from perception.segment import Plane
from perception.segmenter import Segmenter
from perception.silhouette import tool_box_mask

from ..errors import ConfigError

_SEGMENTER: Segmenter | None = None
Hand = tuple[np.ndarray, tuple[np.ndarray, np.ndarray]] | None
"""The tool pose (4x4) and the hand's box (min and max corners in the tool frame [m])."""


def _init(folder: str) -> None:
    global _SEGMENTER
    import torch

    torch.set_num_threads(1)
    _SEGMENTER = Segmenter.load(folder)


def _register(rgb: np.ndarray, camera: Camera, plane: Plane, hand: Hand, around: Around | None) -> list[Found]:
    return register_image(rgb, camera, plane, _SEGMENTER, _hand_mask(camera, hand, rgb.shape[:2]), around).found


def _hand_mask(camera: Camera, hand: Hand, shape: tuple[int, int]) -> np.ndarray | None:
    return None if hand is None else tool_box_mask(camera, hand[0], hand[1], shape)


def _ground(rgb: np.ndarray, camera: Camera, plane: Plane, hand: Hand, clauses: tuple[ParsedClause, ...],
            instruction: str) -> tuple[list[Found], list[tuple[str, str]]] | str:
    """The registration and each clause's (object, destination) names, or why there are none."""
    registration = register_image(rgb, camera, plane, _SEGMENTER, _hand_mask(camera, hand, rgb.shape[:2]))
    try:
        pairs = resolve(clauses, registration, instruction)
    except GroundingError as exc:
        return str(exc)
    return registration.found, [(o.name, d.name) for o, d in pairs]


def _ready() -> bool:
    return _SEGMENTER is not None


class Workers:
    """`processes` worker processes, each with the segmenter of `folder` loaded."""

    def __init__(self, folder: str, processes: int = 1) -> None:
        try:
            self.segmenter = Segmenter.load(folder)   # refuses the proxy at start if it cannot load
        except GroundingError as exc:
            raise ConfigError(f"--detector fitted:{folder}: {exc}") from None
        self.folder = folder
        self.pool = ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn"),
                                        initializer=_init, initargs=(folder,))

    def warm(self) -> None:
        """Start the workers and load the segmenter in them (a few seconds, once)."""
        self.pool.submit(_ready).result()

    def register(self, rgb: np.ndarray, camera: Camera, plane: Plane, hand: Hand, around: Around | None = None
                 ) -> asyncio.Future:
        """The registration of `rgb` (a future of `Found`s, on the running event loop); `hand`:
        the tool pose (4x4) and the hand's box in the tool frame, whose pixels are cut out;
        `around`: only the instances there (`perception.monocular.touches`)."""
        future: Future = self.pool.submit(_register, rgb, camera, plane, hand, around)
        return asyncio.wrap_future(future)

    def ground(self, rgb: np.ndarray, camera: Camera, plane: Plane, hand: Hand, clauses: tuple[ParsedClause, ...],
               instruction: str) -> asyncio.Future:
        """The registration of `rgb` and the clauses' referents in it (a future of `_ground`'s)."""
        future: Future = self.pool.submit(_ground, rgb, camera, plane, hand, clauses, instruction)
        return asyncio.wrap_future(future)

    def close(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)
