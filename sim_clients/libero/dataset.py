"""LIBERO's demonstration datasets (``*_demo.hdf5``) read into the demonstration model: the
statistics' reader for them (`READER`, registered under the entry-point group
``reguide.stats.readers``, so that ``reguide-stats mine FILE`` reads them where it runs in
LIBERO's environment).

LIBERO stores per frame the flattened MuJoCo state (``states``), the actions and the robot's
state, but no object poses, which the statistics need (the paper's Sec. 3). The reader replays
every frame's state in LIBERO's simulator (`world.LiberoWorld`, so it runs in
LIBERO's environment: ``make env-libero``) and reads there what the side channel reports at run
time: each entity's box centre and orientation, the TCP and the fingers, the boxes of the regions
at the first frame, the shape descriptors at rest, and the first frame as the policy sees it
(for scene retrieval, S1).

The problem is the file's BDDL (``data.attrs["bddl_file_name"]``); where that path is not on
this machine (LIBERO's datasets name the authors' paths), the same ``suite/file.bddl`` of the
installed LIBERO is used. A scene is the BDDL's scene (``LIVING_ROOM_SCENE6``) or, in the
suites of one scene each, the suite (``libero_goal``).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from stats.errors import StatsInputError
from stats.model import Clause, Demo, EntityMeta

DT = 0.05  # LIBERO's control period: 20 Hz


def is_libero(f) -> bool:
    """Whether an open HDF5 file is in LIBERO's layout (a ``data`` group that names its BDDL)."""
    return "data" in f and "bddl_file_name" in f["data"].attrs


def problem_file(path: Path, named: str) -> Path:
    """The BDDL file a dataset names, or the installed LIBERO's file of the same suite and name."""
    if Path(named).is_file():
        return Path(named)
    try:
        from libero.libero import get_libero_path
    except ImportError:
        raise StatsInputError(path, "is a LIBERO dataset: its object poses are recovered by replaying its states "
                              "in LIBERO's simulator; run reguide-stats in LIBERO's environment (make env-libero)"
                              ) from None
    parts = Path(named).parts
    local = Path(get_libero_path("bddl_files")).joinpath(*parts[-2:])
    if not local.is_file():
        raise StatsInputError(path, f"names the BDDL file {named!r}, which is neither here nor in the installed "
                              f"LIBERO ({local})")
    return local


def scene_of(bddl: Path) -> str:
    m = re.match(r"([A-Z_]+_SCENE\d+)_", bddl.stem)
    return m.group(1) if m else bddl.parent.name


def read_libero(path: Path) -> list[Demo]:
    import h5py

    from .world import LiberoWorld

    with h5py.File(path, "r") as f:
        data = f["data"]
        bddl = problem_file(path, str(data.attrs["bddl_file_name"]))
        try:
            instruction = json.loads(data.attrs["problem_info"])["language_instruction"]
        except (KeyError, json.JSONDecodeError):
            raise StatsInputError(path, "data.attrs['problem_info'] is not LIBERO's JSON with a language_instruction"
                                  ) from None
        names = sorted((k for k in data if k.startswith("demo")), key=lambda k: (len(k), k))
        if not names:
            raise StatsInputError(path, "holds no demonstrations")
        raw = {}
        for k in names:
            for field in ("states", "actions"):
                if field not in data[k]:
                    raise StatsInputError(path, "missing", k, field)
            model = data[k].attrs.get("model_file")
            raw[k] = (data[k]["states"][()], data[k]["actions"][()], model if isinstance(model, str) else None)
    world = LiberoWorld(bddl)
    try:
        return [_replay(world, path, k, states, actions, model, instruction, scene_of(bddl), bddl.stem)
                for k, (states, actions, model) in raw.items()]
    finally:
        world.close()


def _replay(world, path: Path, key: str, states: np.ndarray, actions: np.ndarray, model: str | None,
            instruction: str, scene: str, task: str) -> Demo:
    from .client import policy_image

    if states.ndim != 2 or actions.ndim != 2 or actions.shape[1] != 7 or len(states) != len(actions):
        raise StatsInputError(path, f"states {states.shape} and actions {actions.shape} do not pair as (T, S) "
                              "and (T, 7)", key)
    expected = len(world.state())
    if states.shape[1] != expected:
        raise StatsInputError(path, f"states hold {states.shape[1]} values a frame; this problem's simulator has "
                              f"{expected}: the file is not of this BDDL problem", key, "states")
    if model is not None:   # the demonstration's own model: its fixtures where they were
        world.reset_from_xml(model, states[0])
    else:
        world.reset(states[0], 0)
    first = policy_image(world.images()["agentview"])
    entities = world.entities()
    names = {e.name for e in entities if e.kind != "region"}
    # A region of the host surface (the goal's `living_room_table/plate_right_region`) has no
    # entity to hang on: it is a flat fixture of its own, as the side channel's region entity is.
    objects = [e for e in entities if e.kind != "region" or e.name.split("/", 1)[0] not in names]
    regions: dict[str, dict] = {}
    for e in entities:
        parent, _, region = e.name.partition("/")
        if e.kind == "region" and parent in names:
            regions.setdefault(parent, {})[region] = (np.asarray(e.pos), np.asarray(e.half))
    meta = tuple(EntityMeta(e.name, "fixture" if e.joint == "none" else "object", e.cls, e.joint, np.asarray(e.half),
                            np.asarray(e.half), e.to_wire().get("shape"), e.cls, regions.get(e.name, {}))
                 for e in objects)
    clauses = []
    for c in world.clauses():
        dest, _, region = c["destination"].partition("/")
        if dest not in names:          # a host-surface region: the entity itself
            dest, region = c["destination"], ""
        clauses.append(Clause(c["object"], dest, region or None, c["relation"]))
    n = len(states)
    ee_pos, ee_quat, gripper = np.zeros((n, 3)), np.zeros((n, 4)), np.zeros(n)
    pos, quat = np.zeros((n, len(meta), 3)), np.zeros((n, len(meta), 4))
    for t, state in enumerate(states):
        world.set_state(state)
        p, q, fingers = world.tcp()
        ee_pos[t], ee_quat[t], gripper[t] = p, q, fingers[0] - fingers[1]
        for i, e in enumerate(meta):
            pos[t, i] = world.box(e.name)[0]
            quat[t, i] = world.orientation(e.name)
    return Demo(id=key, source=str(path), task=task, instruction=instruction, clauses=tuple(clauses), entities=meta,
                time=np.arange(n) * DT, ee_pos=ee_pos, ee_quat=ee_quat, gripper=gripper,
                actions=np.asarray(actions, float), entity_pos=pos, entity_quat=quat, scene=scene, first_frame=first)


class _LiberoReader:
    name = "LIBERO"

    def claims(self, f) -> bool:
        return is_libero(f)

    def read(self, path: Path) -> list[Demo]:
        return read_libero(path)


READER = _LiberoReader()
"""The `stats.readers.Reader` of LIBERO's datasets."""
