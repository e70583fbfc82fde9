"""Fitting the derivation's segmenter (`perception.segmenter`) on demonstration frames, whatever
world rendered them: this repository's (``reguide-sim fit-detector``, in one process) or LIBERO's
(``reguide-libero frames`` in LIBERO's environment writes a frames file, ``reguide-proxy
fit-detector`` fits on it here).

A `Frame` is one demonstration frame as the client sends it (its flip undone, `Profile.image`),
its pixels labelled by the recorded boxes projected through the camera that rendered it, and for
the first frame of a demonstration the recorded entities, from which each label's median
residual is measured (the registration of its instances against the recording).

A frames file (``.npz``, written by `write_frames`, read by `read_frames`) is documented array by
array in docs/client-profiles.md.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perception.camera import Camera, quat_matrix
from perception.errors import GroundingError
from perception.monocular import register_image
from perception.segment import Plane
from perception.segmenter import Box, Label, Segmenter, label_frame
from perception.silhouette import Solid, tool_box_mask
from stats.geometry import symmetric

EPSILON = 0.004
"""[m] The position resolution the statistics use: within it two sides are equal (a round footprint)."""
NEAR = 0.1
"""[m] A registered instance farther than this from its recorded entity is not counted in the residual."""
FORMAT, VERSION = "reguide-frames", 1


@dataclass(frozen=True)
class Frame:
    rgb: np.ndarray                # (H, W, 3) uint8, as sent with the flip undone
    labels: np.ndarray             # (H, W) indices into the segmenter's names
    camera: Camera                 # the camera that rendered it, at the image's size
    support: float                 # [m] the height of the plane the objects stand on
    truth: tuple[tuple[str, np.ndarray], ...] | None   # a first frame's (type, box centre) per entity


def declared(demos) -> list[Label]:
    """One label per object type and fixture type of the demonstrations (`stats.model.Demo`),
    with its solid."""
    out: dict[str, Label] = {}
    for d in demos:
        for e in d.entities:
            if e.type not in out:
                half = np.asarray(e.half_extents_local, float)
                fill = (e.shape or {}).get("top_fill")
                out[e.type] = Label(e.type, "object" if e.kind == "object" else "fixture",
                                    Solid(tuple(float(v) for v in half), bool(symmetric(half, EPSILON, fill))))
    return list(out.values())


def frame(demo, t: int, rgb: np.ndarray, camera: Camera, support: float, tool_pos, tool_quat, hand_box,
          labels: Sequence[Label], first: bool) -> Frame:
    """Frame `t` of `demo` rendered as `rgb` by `camera`, the hand at the tool pose (position,
    quaternion w, x, y, z; its box `hand_box` counts neither way), labelled by the recorded boxes."""
    names = Segmenter.label_names(labels)
    solids = {x.name: x.solid for x in labels}
    tool = np.eye(4)
    tool[:3, :3], tool[:3, 3] = quat_matrix(tool_quat), tool_pos
    hand = tool_box_mask(camera, tool, hand_box, rgb.shape[:2])
    boxes = [Box(e.type, demo.entity_pos[t, i], demo.entity_quat[t, i]) for i, e in enumerate(demo.entities)]
    truth = tuple((e.type, np.asarray(demo.entity_pos[t, i], float)) for i, e in enumerate(demo.entities))
    return Frame(np.ascontiguousarray(rgb), label_frame(camera, boxes, solids, hand, names), camera, float(support),
                 truth if first else None)


def fit(frames: Sequence[Frame], labels: list[Label], out: str | Path, epochs: int, log=print) -> dict:
    """Fit the segmenter on `frames`, measure each label's median residual on the first frames,
    write the folder `out`; returns a summary (labels, frames, the residual per label)."""
    model = Segmenter.fit(((f.rgb, f.labels) for f in frames), labels, epochs=epochs, log=log)
    model.save(out)   # the network first: the residuals below only add to its labels
    residuals: dict[str, list[np.ndarray]] = defaultdict(list)
    for f in frames:
        if f.truth is None:
            continue
        found = register_image(f.rgb, f.camera, Plane(0.0, 0.0, f.support), model).found
        for type_, pos in f.truth:
            near = [x for x in found if x.label == type_ and x.explained]
            if near:
                x = min(near, key=lambda x: float(np.linalg.norm(x.pos[:2] - pos[:2])))
                if np.linalg.norm(x.pos[:2] - pos[:2]) < NEAR:
                    residuals[type_].append(pos[:2] - x.pos[:2])
    median = {k: tuple(float(v) for v in np.median(rows, axis=0)) for k, rows in residuals.items()}
    model = model.with_residuals(median)
    model.save(out)
    return {"labels": sorted(model.labels), "frames": len(frames),
            "first_frames": sum(f.truth is not None for f in frames),
            "residual_m": {k: [round(v, 4) for v in r] for k, r in sorted(median.items())}}


def write_frames(path: str | Path, frames: Sequence[Frame], labels: Sequence[Label]) -> None:
    """The frames file (docs/client-profiles.md), for `read_frames` in another environment."""
    if not frames:
        raise GroundingError("no frames to write")
    cameras = np.array([[f.camera.fx, f.camera.fy, f.camera.cx, f.camera.cy, f.camera.width, f.camera.height,
                         *f.camera.world_from_camera.ravel()] for f in frames])
    meta = {"format": FORMAT, "version": VERSION,
            "labels": [{"name": x.name, "kind": x.kind, "half": list(x.solid.half), "round": x.solid.round_}
                       for x in labels],
            "truth": [None if f.truth is None else [[t, [float(v) for v in p]] for t, p in f.truth] for f in frames]}
    np.savez_compressed(path, rgb=np.stack([f.rgb for f in frames]),
                        labels=np.stack([f.labels for f in frames]).astype(np.int16), cameras=cameras,
                        support=np.array([f.support for f in frames]), meta=json.dumps(meta))


def read_frames(path: str | Path) -> tuple[list[Frame], list[Label]]:
    """The frames and labels of a frames file; `GroundingError` names what is wrong."""
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise GroundingError(f"{path}: not a frames file (.npz) ({exc})") from None
    with data:
        missing = [k for k in ("rgb", "labels", "cameras", "support", "meta") if k not in data]
        if missing:
            raise GroundingError(f"{path}: a frames file needs {', '.join(missing)}")
        try:
            meta = json.loads(str(data["meta"]))
        except json.JSONDecodeError as exc:
            raise GroundingError(f"{path}: meta is not JSON ({exc})") from None
        if meta.get("format") != FORMAT or meta.get("version") != VERSION:
            raise GroundingError(f"{path}: meta is not a {FORMAT} file of version {VERSION}")
        rgb, lab, cams, support = data["rgb"], data["labels"], data["cameras"], data["support"]
    n = len(rgb)
    if rgb.ndim != 4 or rgb.shape[3] != 3 or rgb.dtype != np.uint8:
        raise GroundingError(f"{path}: rgb is {rgb.dtype} {rgb.shape}, not uint8 (N, H, W, 3)")
    if lab.shape != rgb.shape[:3] or cams.shape != (n, 22) or support.shape != (n,) or len(meta.get("truth", [])) != n:
        raise GroundingError(f"{path}: labels {lab.shape}, cameras {cams.shape}, support {support.shape} and "
                             f"{len(meta.get('truth', []))} truths do not pair with {n} images")
    try:
        labels = [Label(x["name"], x["kind"], Solid(tuple(float(v) for v in x["half"]), bool(x["round"])))
                  for x in meta["labels"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise GroundingError(f"{path}: meta.labels: {exc!r}") from None
    frames = []
    for i in range(n):
        c = cams[i]
        camera = Camera(*(float(v) for v in c[:4]), int(c[4]), int(c[5]), c[6:].reshape(4, 4))
        truth = meta["truth"][i]
        frames.append(Frame(rgb[i], lab[i].astype(np.int64), camera, float(support[i]),
                            None if truth is None else tuple((t, np.asarray(p, float)) for t, p in truth)))
    return frames, labels



def read_all(paths: Sequence[str | Path]) -> tuple[list[Frame], list[Label], dict[str, float]]:
    """The frames of several frames files, their labels joined and each file's label indices
    mapped onto the joined labels. A type keeps the first file's solid; where another file
    declares it otherwise by more than `EPSILON` (a fixture measured with a drawer open, a scene
    of its own), the largest difference [m] per label is returned beside them (its pixels keep
    the labels their own file painted)."""
    pending = []
    joined: dict[str, Label] = {}
    spread: dict[str, float] = {}
    for path in paths:
        part, labels = read_frames(path)
        for x in labels:
            first = joined.setdefault(x.name, x).solid
            gap = float(np.abs(np.subtract(first.half, x.solid.half)).max())
            if gap > EPSILON:
                spread[x.name] = max(spread.get(x.name, 0.0), round(gap, 4))
        pending.extend((f, labels) for f in part)
    names = Segmenter.label_names(list(joined.values()))
    out = []
    for f, labels in pending:
        lookup = np.array([names.index(n) for n in Segmenter.label_names(labels)])
        lab = np.where(f.labels >= 0, lookup[np.clip(f.labels, 0, None)], f.labels)
        out.append(Frame(f.rgb, lab, f.camera, f.support, f.truth))
    return out, list(joined.values()), spread
