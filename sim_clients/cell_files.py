"""Composition cells defined by a user in a JSON file, without touching code.

A file holds ``{"cells": [...]}``; each cell has the fields `reguide-sim cells --json` prints
(``cell``, ``axis``, ``anchor``, ``instruction``, optional ``change``, ``host`` and ``clauses``)
and an optional ``layout`` of changes to the anchor task's scene::

    {"cells": [{
        "cell": "X1", "axis": "Target Region", "anchor": "goal_bowl_plate",
        "instruction": "put the bowl on the tray",
        "clauses": [{"object": "akita_black_bowl_1", "destination": "tray_1", "region": "tray"}],
        "layout": {
            "replace": {"cream_cheese_1": {"name": "milk_1", "type": "carton"}},
            "add": [{"name": "tray_1", "kind": "fixture", "type": "tray", "x": 0.2, "y": 0.15}],
            "remove": ["wine_bottle_1"],
            "move": {"plate_1": {"x": 0.25, "y": -0.2}}
        }}]}

``host`` moves the scene onto another host surface (kitchen_table, living_room_table,
kitchen_counter); ``clauses`` default to the anchor's; a clause's ``relation`` defaults to
``on``. ``replace`` keeps the replaced entity's placement; ``add`` and ``move`` take ``x``,
``y`` [m] and optionally ``yaw`` [rad], ``jitter`` [m] and ``yaw_jitter`` [rad]. A malformed
file is refused with one line naming the cell and the field.

`write_states` validates every cell (at rest it stays put, the goal is false at the start and
true once the object is placed) and stores 50 initial states beside the file
(``F.states.json``), which `run` and `bench` replay with ``--cells-file F``.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

from .axes import AXES
from .catalog import FIXTURES, OBJECTS
from .cells import TRIALS, Cell, generate_states, rounded_state, validate
from .errors import SimInputError
from .progress import bar
from .scene import HOSTS, Entity
from .tasks import TRAIN, Clause, Placement


class CellFileError(SimInputError):
    """A cells file that cannot be used; the message names the file, the cell and the field."""


def states_path(path: Path) -> Path:
    path = Path(path)
    return path.with_name(path.stem + ".states.json")


def _need(d: dict, key: str, kind: type, where: str):
    if key not in d:
        raise CellFileError(f"{where}: field {key!r} is missing")
    if not isinstance(d[key], kind) or (kind is float and isinstance(d[key], bool)):
        raise CellFileError(f"{where}: field {key!r} must be {kind.__name__ if kind is not float else 'a number'}, "
                            f"not {d[key]!r}")
    return d[key]


def _placement(d: dict, where: str) -> Placement:
    num = (int, float)
    for key in ("x", "y"):
        _need(d, key, num, where)
    extra = {k: d[k] for k in ("yaw", "jitter", "yaw_jitter") if k in d}
    for k, v in extra.items():
        if not isinstance(v, num):
            raise CellFileError(f"{where}: field {k!r} must be a number, not {v!r}")
    return Placement(float(d["x"]), float(d["y"]), **{k: float(v) for k, v in extra.items()})


def _entity(d: dict, where: str, kind: str | None = None) -> Entity:
    name = _need(d, "name", str, where)
    kind = kind or _need(d, "kind", str, where)
    type_ = _need(d, "type", str, where)
    catalogue = {"object": OBJECTS, "fixture": FIXTURES}.get(kind)
    if catalogue is None:
        raise CellFileError(f"{where}: field 'kind' must be object or fixture, not {kind!r}")
    if type_ not in catalogue:
        raise CellFileError(f"{where}: field 'type': unknown {kind} type {type_!r}; known: {', '.join(catalogue)}")
    return Entity(name, kind, type_)


def parse_cell(d: dict, index: int) -> Cell:
    """One cell of a file; raises `CellFileError` naming the cell and the field."""
    where = f"cell {index}"
    if not isinstance(d, dict):
        raise CellFileError(f"{where}: not an object")
    name = _need(d, "cell", str, where)
    where = f"cell {name}"
    unknown = sorted(set(d) - {"cell", "axis", "anchor", "change", "instruction", "host", "clauses", "layout"})
    if unknown:
        raise CellFileError(f"{where}: unknown field {unknown[0]!r}")
    axis = _need(d, "axis", str, where)
    if axis not in AXES:
        raise CellFileError(f"{where}: field 'axis' must be one of {', '.join(AXES)}, not {axis!r}")
    anchor = _need(d, "anchor", str, where)
    if anchor not in TRAIN:
        raise CellFileError(f"{where}: field 'anchor': unknown training task {anchor!r}; tasks: {', '.join(TRAIN)}")
    task = TRAIN[anchor]
    instruction = _need(d, "instruction", str, where)
    host = d.get("host", task.host)
    if host not in HOSTS:
        raise CellFileError(f"{where}: field 'host' must be one of {', '.join(HOSTS)}, not {host!r}")
    entities, placements = list(task.entities), dict(task.placements)
    layout = d.get("layout", {})
    if not isinstance(layout, dict):
        raise CellFileError(f"{where}: field 'layout' must be an object")
    bad = sorted(set(layout) - {"replace", "add", "remove", "move"})
    if bad:
        raise CellFileError(f"{where}: field 'layout.{bad[0]}' is unknown (replace, add, remove, move)")
    names = lambda: [e.name for e in entities]  # noqa: E731
    for old in layout.get("remove", []):
        if old not in names():
            raise CellFileError(f"{where}: field 'layout.remove': no entity {old!r} in {anchor}")
        entities = [e for e in entities if e.name != old]
        placements.pop(old)
    for old, new in layout.get("replace", {}).items():
        f = f"{where}: field 'layout.replace.{old}'"
        if old not in names():
            raise CellFileError(f"{f}: no entity {old!r} in {anchor}")
        if not isinstance(new, dict):
            raise CellFileError(f"{f}: must be an object with name and type")
        kind = next(e.kind for e in entities if e.name == old)
        entity = _entity(new, f, kind)
        entities = [entity if e.name == old else e for e in entities]
        placements[entity.name] = placements.pop(old)
    for k, new in enumerate(layout.get("add", [])):
        f = f"{where}: field 'layout.add[{k}]'"
        if not isinstance(new, dict):
            raise CellFileError(f"{f}: must be an object")
        entity = _entity(new, f)
        if entity.name in names():
            raise CellFileError(f"{f}: an entity {entity.name!r} is already in the scene")
        entities.append(entity)
        placements[entity.name] = _placement(new, f)
    for old, at in layout.get("move", {}).items():
        f = f"{where}: field 'layout.move.{old}'"
        if old not in names():
            raise CellFileError(f"{f}: no entity {old!r} in the scene")
        if not isinstance(at, dict):
            raise CellFileError(f"{f}: must be an object with x and y")
        placements[old] = _placement(at, f)
    clauses = []
    for k, c in enumerate(d.get("clauses", [c.__dict__ for c in task.clauses])):
        f = f"{where}: field 'clauses[{k}]'"
        if not isinstance(c, dict):
            raise CellFileError(f"{f}: must be an object")
        obj, dest, region = (_need(c, key, str, f) for key in ("object", "destination", "region"))
        by_name = {e.name: e for e in entities}
        if by_name.get(obj) is None or by_name[obj].kind != "object":
            raise CellFileError(f"{f}: field 'object': no object {obj!r} in the scene")
        if by_name.get(dest) is None or by_name[dest].kind != "fixture":
            raise CellFileError(f"{f}: field 'destination': no fixture {dest!r} in the scene")
        if region not in by_name[dest].spec.regions:
            raise CellFileError(f"{f}: field 'region': {dest} has no region {region!r} "
                                f"(it has {', '.join(by_name[dest].spec.regions)})")
        clauses.append(Clause(obj, dest, region, c.get("relation", "on")))
    if not clauses:
        raise CellFileError(f"{where}: field 'clauses' is empty")
    changed = task.with_changes(name=name, host=host, entities=tuple(entities),
                                placements=tuple((e.name, placements[e.name]) for e in entities),
                                clauses=tuple(clauses), instruction=instruction)
    return Cell(name, axis, anchor, str(d.get("change", "defined in a cells file")), changed)


@lru_cache(maxsize=8)
def load(path: Path) -> dict[str, Cell]:
    """The cells of a file by name, each replaying the states stored beside it."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no cells file at {path}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise CellFileError(f"{path}: not JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("cells"), list) or not data["cells"]:
        raise CellFileError(f"{path}: wanted {{\"cells\": [...]}} with at least one cell")
    cells: dict[str, Cell] = {}
    for k, d in enumerate(data["cells"]):
        try:
            cell = parse_cell(d, k)
        except CellFileError as exc:
            raise CellFileError(f"{path}: {exc}") from None
        if cell.name in cells:
            raise CellFileError(f"{path}: cell {cell.name}: field 'cell': the name is used twice")
        cells[cell.name] = Cell(cell.name, cell.axis, cell.anchor, cell.change, cell.task, states_path(path))
    return cells


def write_states(path: Path, trials: int = TRIALS, progress: bool = False) -> Path:
    """Draw, validate and store every cell's initial states beside the file; a cell that does
    not validate is refused by name with what failed. `progress`: show a progress bar."""
    out: dict[str, list] = {}
    cells = load(Path(path))
    shown = bar(len(cells), "validating cells") if progress else None
    for cell in cells.values():
        try:
            states = generate_states(cell, trials)
        except RuntimeError as exc:
            raise CellFileError(f"{path}: cell {cell.name}: cannot draw initial states: {exc}") from None
        problem = validate(cell, states)
        if problem:
            raise CellFileError(f"{path}: cell {cell.name}: does not validate: {problem}")
        out[cell.name] = [rounded_state(s) for s in states]
        if shown is not None:
            shown.update()
    if shown is not None:
        shown.close()
    target = states_path(path)
    target.write_text(json.dumps(out, separators=(",", ":")) + "\n")
    return target
