"""Composition cells: each changes exactly one factor of one training task (paper, App. B).

Axes: Target Region (same object, a new destination), Target Object (another object of the
scene, or the object replaced in place by a known type), Unseen Object (a geometry never
manipulated in training), Task Scene (the same task on another host surface); and Orig, the
unmodified anchors. Every cell has 50 initial states drawn once from fixed seeds and stored in
`data/cells.json`, so that every method replays the same ones.
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import mujoco
import numpy as np

from . import hand
from .env import InitialState, TabletopEnv
from .errors import SimInputError, UnknownName
from .predicates import goal_holds
from .scene import Entity
from .tasks import TRAIN, Clause, Placement, Task

TRIALS = 50
DATA = Path(__file__).parent / "data" / "cells.json"


@dataclass(frozen=True)
class Cell:
    name: str
    axis: str
    anchor: str
    change: str
    task: Task
    states: Path | None = None   # where its stored initial states are (None: the built-in cells')

    @property
    def instruction(self) -> str:
        return self.task.instruction

    def seed(self, trial: int) -> int:
        return zlib.crc32(self.name.encode()) % 100_000 * 1000 + trial

    def describe(self) -> dict:
        return {"cell": self.name, "axis": self.axis, "anchor": self.anchor, "change": self.change,
                "instruction": self.instruction, "host": self.task.host,
                "clauses": [c.__dict__ for c in self.task.clauses]}


def _new_destination(name, anchor, destination, region, relation, instruction) -> Cell:
    task = TRAIN[anchor]
    clause = Clause(task.clauses[0].object, destination, region, relation)
    return Cell(name, "Target Region", anchor, f"destination is {destination}/{region}",
                task.with_changes(name=name, clauses=(clause,), instruction=instruction))


def _added_destination(name, anchor, entity: Entity, at: Placement, region, instruction) -> Cell:
    """The anchor's object to `entity`, a destination added to the scene at `at` (the anchor's
    own destination stays where it was trained: the habitual one)."""
    task = TRAIN[anchor]
    c = task.clauses[0]
    return Cell(name, "Target Region", anchor, f"destination is a second {entity.type}, {entity.name}",
                task.with_changes(name=name, entities=task.entities + (entity,),
                                  placements=task.placements + ((entity.name, at),),
                                  clauses=(Clause(c.object, entity.name, region, c.relation),),
                                  instruction=instruction))


def _other_object(name, anchor, target, instruction) -> Cell:
    task = TRAIN[anchor]
    c = task.clauses[0]
    return Cell(name, "Target Object", anchor, f"the target is {target} of the scene",
                task.with_changes(name=name, clauses=(Clause(target, c.destination, c.region, c.relation),),
                                  instruction=instruction))


def _replaced_object(name, axis, anchor, new_name, new_type, instruction, remove=()) -> Cell:
    """The anchor's object replaced in place by `new_type`; `remove` drops conflicting natives."""
    task = TRAIN[anchor]
    c = task.clauses[0]
    entities = tuple(Entity(new_name, "object", new_type) if e.name == c.object else e
                     for e in task.entities if e.name not in remove)
    placements = tuple((new_name if n == c.object else n, p) for n, p in task.placements if n not in remove)
    return Cell(name, axis, anchor, f"{c.object} is replaced in place by a {new_type}",
                task.with_changes(name=name, entities=entities, placements=placements,
                                  clauses=(Clause(new_name, c.destination, c.region, c.relation),),
                                  instruction=instruction))


def _moved_scene(name, anchor, host_task) -> Cell:
    """The anchor's object and destination on the host surface of `host_task`, among that
    scene's own entities (those that would overlap them are removed)."""
    task, host = TRAIN[anchor], TRAIN[host_task]
    c = task.clauses[0]
    moved = [(task.layout.entity(n), task.placement(n)) for n in (c.object, c.destination)]

    def clear(e: Entity, p: Placement) -> bool:
        r = max(e.spec.half_extents[:2])
        return all(math.hypot(p.x - q.x, p.y - q.y) > r + max(m.spec.half_extents[:2]) + 0.06 for m, q in moved)

    natives = [(e, host.placement(e.name)) for e in host.entities
               if e.name not in (c.object, c.destination) and clear(e, host.placement(e.name))]
    entities = tuple(e for e, _ in moved + natives)
    placements = tuple((e.name, p) for e, p in moved + natives)
    return Cell(name, "Task Scene", anchor, f"moved to the {host.host.replace('_', ' ')}",
                task.with_changes(name=name, host=host.host, entities=entities, placements=placements))


def _build() -> dict[str, Cell]:
    cells = [
        _new_destination(
            "A1",
            "spatial_center_bowl_plate",
            "flat_stove_1",
            "burner",
            "on",
            "pick up the black bowl from table center and place it on the stove",
        ),
        _new_destination(
            "A2",
            "goal_cheese_stove",
            "wooden_cabinet_1",
            "top_drawer",
            "in",
            "put the cream cheese in the top drawer of the wooden cabinet",
        ),
        _new_destination(
            "A3",
            "goal_bowl_plate",
            "wooden_cabinet_1",
            "top_drawer",
            "in",
            "put the black bowl in the top drawer of the wooden cabinet",
        ),
        _new_destination("A4", "goal_bottle_rack", "flat_stove_1", "burner", "on", "put the wine bottle on the stove"),
        _replaced_object(
            "B1", "Target Object", "goal_bowl_plate", "white_mug_1", "mug", "put the white mug on the plate"
        ),
        _other_object("B2", "goal_bowl_plate", "cream_cheese_1", "put the cream cheese on the plate"),
        _other_object("B3", "goal_bowl_plate", "wine_bottle_1", "put the wine bottle on the plate"),
        _other_object("B4", "goal_bottle_rack", "akita_black_bowl_1", "put the black bowl on top of the wine rack"),
        _replaced_object(
            "C1",
            "Unseen Object",
            "object_soup_basket",
            "macaroni_box_1",
            "cereal_box",
            "pick up the macaroni and cheese box and place it in the basket",
            remove=("cereal_1",),
        ),
        _replaced_object(
            "C2", "Unseen Object", "goal_bowl_plate", "yellow_book_1", "book", "put the yellow book on the plate"
        ),
        _replaced_object(
            "C3",
            "Unseen Object",
            "object_ketchup_basket",
            "yellow_book_1",
            "book",
            "pick up the yellow book and place it in the basket",
        ),
        _replaced_object(
            "C4", "Unseen Object", "goal_bowl_plate", "white_bowl_1", "white_bowl", "put the white bowl on the plate"
        ),
        _moved_scene("D1", "object_soup_basket", "spatial_center_bowl_plate"),
        _moved_scene("D2", "object_dressing_basket", "goal_bowl_plate"),
        _moved_scene("D3", "object_soup_basket", "goal_bowl_plate"),
        _moved_scene("D4", "object_milk_basket", "spatial_center_bowl_plate"),
    ]
    pushes = [  # the push cells (U1, U2), after the relocation cells so that their names stay
        _added_destination("A5", "push_block_zone", Entity("target_zone_2", "fixture", "zone"),
                           Placement(0.22, -0.08, yaw_jitter=0.0), "zone",
                           "push the wooden block into the zone on the right"),
        _other_object("B5", "push_block_zone", "ketchup_1", "push the ketchup into the yellow zone"),
    ]
    relocations = sorted({c.anchor for c in cells})
    anchors = relocations + sorted({c.anchor for c in pushes} - set(relocations))
    orig = [Cell(f"O{i + 1}", "Orig", a, "none", TRAIN[a]) for i, a in enumerate(anchors)]
    return {c.name: c for c in orig + cells + pushes}


CELLS: dict[str, Cell] = _build()
"""Every cell by name: O1-O9 (Orig, the anchors; O9 the push task's), A1-A5, B1-B5, C1-C4,
D1-D4 (A5 and B5 are pushes)."""


def get_cell(name: str) -> Cell:
    try:
        return CELLS[name]
    except KeyError:
        raise UnknownName(f"unknown cell {name!r}; cells: {', '.join(CELLS)}") from None


def select(spec: str, cells: dict[str, Cell] | None = None) -> list[Cell]:
    """Cells named by a comma list of names, axis letters (A, B, C, D, O: the first letter of
    the name) or ``all``, from `cells` (default: the built-in ones)."""
    cells = CELLS if cells is None else cells
    if spec == "all":
        return list(cells.values())
    out: list[Cell] = []
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        if part in cells:
            out.append(cells[part])
        elif len(part) == 1 and part.isalpha() and any(c.name[0] == part.upper() for c in cells.values()):
            out += [c for c in cells.values() if c.name[0] == part.upper()]
        else:
            raise UnknownName(f"unknown cell {part!r}; cells: {', '.join(cells)}, or an axis letter, or all")
    return out


def generate_states(cell: Cell, trials: int = TRIALS) -> list[InitialState]:
    return [cell.task.sample(cell.seed(i)) for i in range(trials)]


def rounded_state(state: InitialState) -> dict:
    data = state.to_json()
    for pose in data["poses"].values():
        pose["pos"] = [round(v, 6) for v in pose["pos"]]
        pose["quat"] = [round(v, 6) for v in pose["quat"]]
    return data


def write_states(path: Path = DATA) -> None:
    """Draw every cell's initial states from its seeds and store them (run once, kept as data)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {name: [rounded_state(s) for s in generate_states(cell)] for name, cell in CELLS.items()}
    path.write_text(json.dumps(data, separators=(",", ":")) + "\n")


@lru_cache(maxsize=1)
def _stored(path: Path = DATA) -> dict:
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: run `reguide-sim cells --write-states` to create it")
    return json.loads(path.read_text())


def initial_state(cell: Cell, trial: int) -> InitialState:
    """The stored initial state `trial` (0-based) of `cell`."""
    path = cell.states or DATA
    if not path.exists() and cell.states is not None:
        raise FileNotFoundError(f"{path} is missing: run `reguide-sim cells --file FILE --write-states` first")
    states = _stored(path).get(cell.name)
    if states is None:
        raise UnknownName(f"no stored initial states for cell {cell.name} in {path}: write them again")
    if not 0 <= trial < len(states):
        raise SimInputError(f"cell {cell.name} has {len(states)} stored initial states, not trial {trial}")
    return InitialState.from_json(states[trial])


def place_at_goal(env: TabletopEnv, cell: Cell) -> None:
    """Move the hand away and set every clause's object resting on the centre of its region."""
    env.hand.set_pose(env.data, np.array([0.0, -0.35, 0.5]), hand.DOWN * hand.DOWN)
    for clause in cell.task.clauses:
        centre, half = env.region_box(clause.destination, clause.region)
        o_centre, o_half = env.box(clause.object)
        pose = env.pose(clause.object)
        a = env._qadr[clause.object]
        env.data.qpos[a : a + 3] = [
            centre[0] + pose.pos[0] - o_centre[0],
            centre[1] + pose.pos[1] - o_centre[1],
            centre[2] - half[2] + pose.pos[2] - (o_centre[2] - o_half[2]) + 0.003,
        ]
        env.data.qvel[:] = 0
    mujoco.mj_forward(env.model, env.data)
    for _ in range(25):
        env.step(np.r_[np.zeros(6), -1.0])


REST_TOLERANCE = 0.005
"""How far an entity may move while the scene settles at rest for a state to count as stable [m]."""


def validate(cell: Cell, states: list[InitialState]) -> str | None:
    """Whether `states` are usable for `cell`: every entity stays put at rest (within
    REST_TOLERANCE over 20 idle steps), the goal is false at the start, and true once each
    object is placed on its region. Returns what failed first, or None."""
    env = TabletopEnv(cell.task.layout)
    for trial, state in enumerate(states):
        env.reset(state)
        before = {e.name: np.asarray(env.pose(e.name).pos) for e in cell.task.entities}
        for _ in range(20):
            env.step(np.r_[np.zeros(6), -1.0])
        moved = {n: float(np.linalg.norm(np.asarray(env.pose(n).pos) - p)) for n, p in before.items()}
        worst = max(moved, key=moved.get)
        if moved[worst] >= REST_TOLERANCE:
            return f"state {trial}: {worst} moves {100 * moved[worst]:.1f} cm at rest (not stable)"
        if goal_holds(env, cell.task.clauses):
            return f"state {trial}: the goal already holds at the start"
        place_at_goal(env, cell)
        if not goal_holds(env, cell.task.clauses):
            return f"state {trial}: the goal does not hold with the object placed on its region"
    return None
