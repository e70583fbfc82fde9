"""Registration of a scene from one calibrated RGB-D view: depth to world points (`camera`),
the table plane and the candidate segments (`segment`: standing on it or, for a flat fixture,
showing its declared colour on it; or inside an image detector's detections, `detect`), the
one-to-one assignment to the declared instances (`register`), and the instruction's spatial
phrases for the instructed instance among identical ones (`phrases`)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .camera import Camera
from .detect import Detection, Detector, vocabulary
from .phrases import pick
from .register import Declared, Registered, noun, register
from .segment import ABOVE, Plane, Segment, flat_segments, segments, table_plane


def scene_segments(rgb: np.ndarray, depth: np.ndarray, camera: Camera, declared: list[Declared],
                   detector: Detector | None = None, plane: Plane | None = None
                   ) -> tuple[Plane, list[Segment], list[Detection]]:
    """The table plane, the candidate segments and the image detections: with no `detector`
    (``geometric``) the segments standing on the table and those of the declared flat
    fixtures' colours; with one, of each detection of a declared phrase the largest segment
    inside it (standing, or for a flat fixture's phrase, on the table), labelled. `plane`: the
    table plane where it is known (from an earlier view), else it is found in this one."""
    points = camera.back_project(depth)
    plane = plane or table_plane(points)
    flat = {d.word for d in declared if d.kind == "fixture" and d.height <= ABOVE}
    if detector is None:
        segs = segments(points, rgb, plane)
        for colour in dict.fromkeys(d.colour for d in declared if d.word in flat and d.colour is not None):
            segs += flat_segments(points, rgb, plane, colour)   # once per colour: twins share the candidates
        return plane, segs, []
    words = vocabulary([d.word for d in declared])
    found = [x for x in detector.detect(rgb, words) if x.label in words]
    segs = []
    for x in found:
        region = x.region(*depth.shape)
        inside = flat_segments(points, rgb, plane, None, region) if x.label in flat else segments(points, rgb, plane,
                                                                                                    region)
        if inside:
            segs.append(replace(inside[0], label=x.label, score=float(x.score)))
    return plane, segs, found


def register_scene(rgb: np.ndarray, depth: np.ndarray, camera: Camera, declared: list[Declared],
                   instructed: tuple[str, ...], instruction: str, strict: bool = True,
                   detector: Detector | None = None) -> dict[str, Registered]:
    """Every declared instance that a segment registers, by name, the `instructed` ones (the
    instructed object and destination) placed by the instruction's spatial phrases;
    `RegistrationError` names an instructed one that none registers (`strict`), or it is left
    out. `detector`: the image detector (`detect.make`), None for ``geometric``."""
    plane, segs, _ = scene_segments(rgb, depth, camera, declared, detector)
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
