"""Readers into the demonstration model: the project's HDF5 layout (robomimic/LIBERO style),
a plain per-frame CSV table with a JSON sidecar, for real-robot exports, and the readers other
packages plug in (`Reader`), such as LIBERO's own datasets, which are replayed in LIBERO's
simulator for the object poses and so are read where LIBERO lives
(``sim_clients.libero.dataset``). `stats` imports none of them: a reader is found through the
entry-point group ``reguide.stats.readers`` of the installed packages.

CSV layout (one row per frame, rows of a demonstration in order):
    demo, t, ee_x, ee_y, ee_z, ee_qw, ee_qx, ee_qy, ee_qz, gripper, a0..a6,
    and for every entity NAME: NAME.x, NAME.y, NAME.z (box centre), NAME.qw, NAME.qx, NAME.qy, NAME.qz
    (a file of several scenes has every scene's columns; a demonstration leaves the columns of
    entities not in its scene empty)
Sidecar ``FILE.meta.json``: {"demos": {DEMO: {"task", "instruction", "scene", "clauses": [...],
"entities": [...]}}}, entity and clause maps as in the HDF5 attributes.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Protocol

import numpy as np

from .errors import StatsInputError
from .model import Clause, Demo, EntityMeta

READER_GROUP = "reguide.stats.readers"
"""The entry-point group under which a package registers a `Reader` object."""


class Reader(Protocol):
    """A reader of another world's HDF5 demonstration files, plugged in by entry point."""

    name: str   # what the error messages call it ("LIBERO")

    def claims(self, f) -> bool:
        """Whether the open HDF5 file `f` (an ``h5py.File``) is in this reader's layout."""

    def read(self, path: Path) -> list[Demo]:
        """Its demonstrations; `StatsInputError` names what is wrong with the file."""


def plugins() -> list[Reader]:
    """The readers the installed packages register (``READER_GROUP``)."""
    from importlib.metadata import entry_points

    return [ep.load() for ep in entry_points(group=READER_GROUP)]


def read(path: str | Path) -> list[Demo]:
    """Demonstrations from a ``.hdf5``/``.h5`` file or a ``.csv`` table (by extension)."""
    path = Path(path)
    if not path.exists():
        raise StatsInputError(path, "no such file")
    if path.suffix in (".hdf5", ".h5"):
        return read_hdf5(path)
    if path.suffix == ".csv":
        return read_table(path)
    raise StatsInputError(path, f"unknown extension {path.suffix!r}: expected .hdf5, .h5 or .csv")


def _entities(path, demo, raw) -> tuple[EntityMeta, ...]:
    try:
        out = []
        for e in raw:
            half = np.asarray(e["half_extents"], dtype=float)
            regions = {r: (np.asarray(c, float), np.asarray(h, float)) for r, (c, h) in e.get("regions", {}).items()}
            out.append(EntityMeta(e["name"], e["kind"], e["type"], e.get("joint", "none"), half,
                                  np.asarray(e.get("half_extents_local", half), float), e.get("shape"),
                                  e.get("class"), regions))
        return tuple(out)
    except (KeyError, TypeError, ValueError) as exc:
        raise StatsInputError(path, f"bad entity metadata: {type(exc).__name__} {exc}", demo, "entities") from None


def _clauses(path, demo, raw) -> tuple[Clause, ...]:
    try:
        return tuple(Clause(c["object"], c["destination"], c.get("region"), c.get("relation", "on")) for c in raw)
    except (KeyError, TypeError) as exc:
        raise StatsInputError(path, f"bad clause: {exc}", demo, "clauses") from None


def read_hdf5(path: Path) -> list[Demo]:
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise StatsInputError(path, f"not an HDF5 file ({exc})") from None
    with f:
        reader = next((r for r in plugins() if r.claims(f)), None)
    if reader is not None:
        return reader.read(path)
    f = h5py.File(path, "r")
    demos = []
    with f:
        if "data" not in f:
            raise StatsInputError(path, "no 'data' group: not a robomimic/LIBERO-style demonstrations file")
        for key in sorted(f["data"].keys(), key=lambda k: (len(k), k)):
            g = f["data"][key]

            def get(name, group=g, demo=key):
                try:
                    return group[name][()]
                except KeyError:
                    raise StatsInputError(path, "missing", demo, name) from None

            def attr(name, demo=key, group=g):
                try:
                    return group.attrs[name]
                except KeyError:
                    raise StatsInputError(path, "missing attribute", demo, name) from None

            try:
                entities = _entities(path, key, json.loads(attr("entities")))
                clauses = _clauses(path, key, json.loads(attr("clauses")))
            except json.JSONDecodeError as exc:
                raise StatsInputError(path, f"attribute is not JSON: {exc}", key) from None
            obs = g["obs"] if "obs" in g else None
            if obs is None:
                raise StatsInputError(path, "missing", key, "obs")
            gripper = get("gripper", obs)
            demos.append(
                Demo(
                    id=key,
                    source=str(path),
                    task=str(attr("task")),
                    instruction=str(attr("instruction")),
                    clauses=clauses,
                    entities=entities,
                    time=np.asarray(get("time"), float),
                    ee_pos=np.asarray(get("ee_pos", obs), float),
                    ee_quat=np.asarray(get("ee_quat", obs), float),
                    gripper=np.asarray(gripper, float).reshape(len(gripper), -1).sum(axis=1)
                    if np.ndim(gripper) > 1
                    else np.asarray(gripper, float),
                    actions=np.asarray(get("actions"), float),
                    entity_pos=np.asarray(get("entity_pos", obs), float),
                    entity_quat=np.asarray(get("entity_quat", obs), float),
                    scene=str(g.attrs.get("host", "")),
                    first_frame=g["first_frame"][()] if "first_frame" in g else None,
                )
            )
    if not demos:
        raise StatsInputError(path, "holds no demonstrations")
    return demos


_EE = ["ee_x", "ee_y", "ee_z"]
_EQ = ["ee_qw", "ee_qx", "ee_qy", "ee_qz"]
_ACT = [f"a{i}" for i in range(7)]


def read_table(path: Path) -> list[Demo]:
    meta_path = path.with_suffix(".meta.json")
    if not meta_path.exists():
        raise StatsInputError(path, f"its sidecar {meta_path.name} (tasks, clauses, entities) is missing")
    try:
        meta = json.loads(meta_path.read_text())["demos"]
    except (json.JSONDecodeError, KeyError) as exc:
        raise StatsInputError(meta_path, f"not a sidecar of the expected form ({exc})") from None
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        columns = set(reader.fieldnames or ())
        for col in ["demo", "t", *_EE, *_EQ, "gripper", *_ACT]:
            if col not in columns:
                raise StatsInputError(path, "missing column", field=col)
        rows: dict[str, list[dict]] = {}
        for line, row in enumerate(reader, start=2):
            rows.setdefault(row["demo"], []).append((line, row))
    demos = []
    for demo_id, frames in rows.items():
        if demo_id not in meta:
            raise StatsInputError(meta_path, "no metadata for this demonstration", demo_id)
        m = meta[demo_id]
        entities = _entities(meta_path, demo_id, m.get("entities", []))
        clauses = _clauses(meta_path, demo_id, m.get("clauses", []))

        def column(names, frames=frames, demo_id=demo_id):
            try:
                return np.array([[float(r[c]) for c in names] for _, r in frames])
            except KeyError as exc:
                raise StatsInputError(path, "missing column", demo_id, str(exc).strip("'")) from None
            except ValueError as exc:
                bad = next(line for line, r in frames if not all(_is_float(r[c]) for c in names))
                raise StatsInputError(path, f"line {bad}: {exc}", demo_id) from None

        epos = (
            np.stack([column([f"{e.name}.x", f"{e.name}.y", f"{e.name}.z"]) for e in entities], axis=1)
            if entities
            else np.zeros((len(frames), 0, 3))
        )
        equat = (
            np.stack(
                [column([f"{e.name}.qw", f"{e.name}.qx", f"{e.name}.qy", f"{e.name}.qz"]) for e in entities], axis=1
            )
            if entities
            else np.zeros((len(frames), 0, 4))
        )
        demos.append(
            Demo(
                demo_id,
                str(path),
                str(m.get("task", "")),
                str(m.get("instruction", "")),
                clauses,
                entities,
                column(["t"])[:, 0],
                column(_EE),
                column(_EQ),
                column(["gripper"])[:, 0],
                column(_ACT),
                epos,
                equat,
                scene=str(m.get("scene", "")),
            )
        )
    if not demos:
        raise StatsInputError(path, "holds no frames")
    return demos


def _is_float(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def write_table(path: Path, demos: list[Demo]) -> None:
    """Write demonstrations as a CSV table with its sidecar (the real-robot export format)."""
    path = Path(path)
    names = list(dict.fromkeys(e.name for d in demos for e in d.entities))   # every scene's, first seen first
    header = ["demo", "t", *_EE, *_EQ, "gripper", *_ACT] + [
        f"{n}.{c}" for n in names for c in ("x", "y", "z", "qw", "qx", "qy", "qz")
    ]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for d in demos:
            index = {e.name: i for i, e in enumerate(d.entities)}
            for t in range(len(d.time)):
                ents = [v for n in names for v in ((*d.entity_pos[t, index[n]], *d.entity_quat[t, index[n]])
                                                   if n in index else ("",) * 7)]
                w.writerow([d.id, d.time[t], *d.ee_pos[t], *d.ee_quat[t], d.gripper[t], *d.actions[t], *ents])
    meta = {
        "demos": {
            d.id: {
                "task": d.task,
                "instruction": d.instruction,
                "scene": d.scene,
                "clauses": [c.__dict__ for c in d.clauses],
                "entities": [
                    {
                        "name": e.name,
                        "kind": e.kind,
                        "type": e.type,
                        "joint": e.joint,
                        "half_extents": e.half_extents.tolist(),
                        "half_extents_local": e.half_extents_local.tolist(),
                        "shape": e.shape,
                        **({"class": e.cls} if e.cls else {}),
                        "regions": {r: [c.tolist(), h.tolist()] for r, (c, h) in e.regions.items()},
                    }
                    for e in d.entities
                ],
            }
            for d in demos
        }
    }
    path.with_suffix(".meta.json").write_text(json.dumps(meta))
