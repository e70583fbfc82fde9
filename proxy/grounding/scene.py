"""Registration of a scene from one calibrated RGB-D view (the `geometric` detector): depth to
world points (`camera`), the table plane and the segments standing on it or, for a flat
fixture, showing its declared colour on it (`segment`), the one-to-one assignment to the
declared instances (`register`), and the instruction's spatial phrases for the instructed
instance among identical ones (`phrases`)."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np

from .camera import Camera
from .phrases import pick
from .register import Declared, Registered, register
from .segment import ABOVE, Plane, Segment, flat_segments, segments, table_plane


def noun(name: str) -> str:
    """The category word of an instance name: ``akita_black_bowl_1`` -> ``bowl``."""
    words = [w for w in re.split(r"[_\W]+", name.lower()) if w and not w.isdigit()]
    return words[-1] if words else name


def scene_segments(rgb: np.ndarray, depth: np.ndarray, camera: Camera,
                   declared: list[Declared]) -> tuple[Plane, list[Segment]]:
    """The table plane, and the segments standing on it and those of the declared flat
    fixtures' colours."""
    points = camera.back_project(depth)
    plane = table_plane(points)
    segs = segments(points, rgb, plane)
    for d in declared:
        if d.kind == "fixture" and d.height <= ABOVE and d.colour is not None:
            segs += flat_segments(points, rgb, plane, d.colour)
    return plane, segs


def register_scene(rgb: np.ndarray, depth: np.ndarray, camera: Camera, declared: list[Declared],
                   instructed: tuple[str, ...], instruction: str, strict: bool = True) -> dict[str, Registered]:
    """Every declared instance that a segment registers, by name, the `instructed` ones (the
    instructed object and destination) placed by the instruction's spatial phrases;
    `RegistrationError` names an instructed one that none registers (`strict`), or it is left
    out."""
    plane, segs = scene_segments(rgb, depth, camera, declared)
    out = register(segs, plane, declared, instructed if strict else ())
    return phrased(out, declared, instructed, instruction)


def phrased(out: dict[str, Registered], declared: list[Declared], required: tuple[str, ...],
             instruction: str) -> dict[str, Registered]:
    """Among instances of identical declared geometry, the instructed one is where the
    instruction's spatial phrase says: its registration and the picked one's swap places."""
    shape = {d.name: (d.kind, d.height, d.footprint, d.colour) for d in declared}
    landmarks = {noun(n): r.pos for n, r in out.items()}
    for name in required:
        twins = {n: r.pos for n, r in out.items() if shape[n] == shape.get(name)}
        if name not in twins or len(twins) < 2:
            continue
        chosen = pick(instruction, noun(name), twins, {k: v for k, v in landmarks.items() if k != noun(name)})
        if chosen is not None and chosen != name:
            a, b = out[name], out[chosen]
            out[name], out[chosen] = replace(b, name=name), replace(a, name=chosen)
    return out
