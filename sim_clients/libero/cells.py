"""The paper's LIBERO cells (its table of composition cells) and the ten original tasks.

Every composition cell is one LIBERO training task (its anchor) with one factor changed, and is
written as a BDDL problem of its own from the anchor's, by the edits of `Edit`:

* Target Region (A): the goal's destination changes (the stove, the open top drawer);
* Target Object (B): the goal's object is another object of the scene, or one put in place of
  the anchor's object (B1's moka pot takes the white mug's init region);
* Unseen Object (C): an object of no training suite takes the anchor object's init region;
* Task Scene (D): the anchor's object and destination are moved to another scene's table, at
  init regions that the arm manipulated in that scene's demonstrations, and that scene's
  movable objects that would conflict with them are removed.

The regions keep LIBERO's official names. The ten original tasks are LIBERO's own problems and
initial states. `reguide-libero make-cells` writes each cell's BDDL file and its 50 initial
states (``cells/NAME.bddl``, ``cells/NAME.npz``: the states and the seed each is replayed
under), each validated (`validate`; a drawn state that fails is left out, as LIBERO prunes its
own); the files are stored in the repository, so every run replays the same states.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from ..axes import AXES
from ..errors import SimInputError

CELL_DIR = Path(__file__).parent / "cells"
TRIALS = 50

SPATIAL_CENTRE = "libero_spatial/pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate"
GOAL_CHEESE = "libero_goal/put_the_cream_cheese_in_the_bowl"
GOAL_BOWL = "libero_goal/put_the_bowl_on_the_plate"
GOAL_WINE = "libero_goal/put_the_wine_bottle_on_the_rack"
LIVING6 = ("libero_10/LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right"
           "_of_the_plate")
OBJ_SOUP = "libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket"
OBJ_KETCHUP = "libero_object/pick_up_the_ketchup_and_place_it_in_the_basket"
OBJ_DRESSING = "libero_object/pick_up_the_salad_dressing_and_place_it_in_the_basket"
OBJ_MILK = "libero_object/pick_up_the_milk_and_place_it_in_the_basket"
KITCHEN8 = "libero_10/KITCHEN_SCENE8_put_both_moka_pots_on_the_stove"


@dataclass(frozen=True)
class Edit:
    """How a cell's problem is made from its anchor's.

    `replace`: an object put in place of another, ``{old: (new_name, category)}``; `goal`: the
    new goal, ``(relation, object, target)`` with a target an object or a region of the
    problem; `open`: regions opened at the start (a drawer); `host`: the scene the anchor's task
    moves to (a LIBERO problem), with `place` the host region each moved object starts in and
    `remove` the host's movable objects taken out."""

    goal: tuple[str, str, str]
    replace: dict[str, tuple[str, str]] = field(default_factory=dict)
    open: tuple[str, ...] = ()
    host: str | None = None
    place: dict[str, str] = field(default_factory=dict)
    remove: tuple[str, ...] = ()


@dataclass(frozen=True)
class LiberoCell:
    name: str
    axis: str
    anchor: str          # the LIBERO problem it is made from: "suite/problem"
    instruction: str
    edit: Edit | None = None   # None: the anchor itself (an original task)

    @property
    def original(self) -> bool:
        return self.edit is None


def _cells() -> dict[str, LiberoCell]:
    a, b, c, d = AXES[1:]
    out = [
        LiberoCell("O1", AXES[0], SPATIAL_CENTRE, "pick up the black bowl from table center and place it on the plate"),
        LiberoCell("O2", AXES[0], GOAL_CHEESE, "put the cream cheese in the bowl"),
        LiberoCell("O3", AXES[0], GOAL_BOWL, "put the bowl on the plate"),
        LiberoCell("O4", AXES[0], GOAL_WINE, "put the wine bottle on the rack"),
        LiberoCell("O5", AXES[0], LIVING6,
                   "put the white mug on the plate and put the chocolate pudding to the right of the plate"),
        LiberoCell("O6", AXES[0], OBJ_SOUP, "pick up the alphabet soup and place it in the basket"),
        LiberoCell("O7", AXES[0], OBJ_KETCHUP, "pick up the ketchup and place it in the basket"),
        LiberoCell("O8", AXES[0], OBJ_DRESSING, "pick up the salad dressing and place it in the basket"),
        LiberoCell("O9", AXES[0], OBJ_MILK, "pick up the milk and place it in the basket"),
        LiberoCell("O10", AXES[0], KITCHEN8, "put both moka pots on the stove"),
        LiberoCell("A1", a, SPATIAL_CENTRE, "pick up the black bowl from table center and place it on the stove",
                   Edit(("on", "akita_black_bowl_1", "flat_stove_1_cook_region"))),
        LiberoCell("A2", a, GOAL_CHEESE, "put the cream cheese in the top drawer of the wooden cabinet",
                   Edit(("in", "cream_cheese_1", "wooden_cabinet_1_top_region"),
                        open=("wooden_cabinet_1_top_region",))),
        LiberoCell("A3", a, GOAL_BOWL, "put the black bowl in the top drawer of the wooden cabinet",
                   Edit(("in", "akita_black_bowl_1", "wooden_cabinet_1_top_region"),
                        open=("wooden_cabinet_1_top_region",))),
        LiberoCell("A4", a, GOAL_WINE, "put the wine bottle on the stove",
                   Edit(("on", "wine_bottle_1", "flat_stove_1_cook_region"))),
        LiberoCell("B1", b, LIVING6, "put the moka pot on the plate",
                   Edit(("on", "moka_pot_1", "plate_1"), replace={"porcelain_mug_1": ("moka_pot_1", "moka_pot")})),
        LiberoCell("B2", b, LIVING6, "put the chocolate pudding on the plate",
                   Edit(("on", "chocolate_pudding_1", "plate_1"))),
        LiberoCell("B3", b, GOAL_BOWL, "put the cream cheese on the plate", Edit(("on", "cream_cheese_1", "plate_1"))),
        LiberoCell("B4", b, GOAL_BOWL, "put the wine bottle on the plate", Edit(("on", "wine_bottle_1", "plate_1"))),
        LiberoCell("C1", c, OBJ_SOUP, "pick up the macaroni and cheese box and place it in the basket",
                   Edit(("in", "macaroni_and_cheese_1", "basket_1_contain_region"),
                        replace={"alphabet_soup_1": ("macaroni_and_cheese_1", "macaroni_and_cheese")})),
        LiberoCell("C2", c, GOAL_BOWL, "put the yellow book on the plate",
                   Edit(("on", "yellow_book_1", "plate_1"),
                        replace={"akita_black_bowl_1": ("yellow_book_1", "yellow_book")})),
        LiberoCell("C3", c, OBJ_KETCHUP, "pick up the yellow book and place it in the basket",
                   Edit(("in", "yellow_book_1", "basket_1_contain_region"),
                        replace={"ketchup_1": ("yellow_book_1", "yellow_book")})),
        LiberoCell("C4", c, GOAL_BOWL, "put the white bowl on the plate",
                   Edit(("on", "white_bowl_1", "plate_1"),
                        replace={"akita_black_bowl_1": ("white_bowl_1", "white_bowl")})),
        LiberoCell("D1", d, OBJ_SOUP, "pick up the alphabet soup and place it in the basket",
                   Edit(("in", "alphabet_soup_1", "basket_1_contain_region"), host=SPATIAL_CENTRE,
                        place={"alphabet_soup_1": "main_table_table_center", "basket_1": "main_table_plate_region"},
                        remove=("akita_black_bowl_1", "akita_black_bowl_2", "plate_1"))),
        LiberoCell("D2", d, OBJ_DRESSING, "pick up the salad dressing and place it in the basket",
                   Edit(("in", "salad_dressing_1", "basket_1_contain_region"), host=LIVING6,
                        place={"salad_dressing_1": "living_room_table_porcelain_mug_init_region",
                               "basket_1": "living_room_table_plate_init_region"},
                        remove=("porcelain_mug_1", "plate_1"))),
        LiberoCell("D3", d, OBJ_SOUP, "pick up the alphabet soup and place it in the basket",
                   Edit(("in", "alphabet_soup_1", "basket_1_contain_region"), host=KITCHEN8,
                        place={"alphabet_soup_1": "kitchen_table_moka_pot_right_init_region",
                               "basket_1": "kitchen_table_moka_pot_left_init_region"},
                        remove=("moka_pot_1", "moka_pot_2"))),
        LiberoCell("D4", d, OBJ_MILK, "pick up the milk and place it in the basket",
                   Edit(("in", "milk_1", "basket_1_contain_region"), host=KITCHEN8,
                        place={"milk_1": "kitchen_table_moka_pot_right_init_region",
                               "basket_1": "kitchen_table_moka_pot_left_init_region"},
                        remove=("moka_pot_1", "moka_pot_2"))),
    ]
    return {cell.name: cell for cell in out}


CELLS = _cells()


def select(spec: str) -> list[LiberoCell]:
    """A comma list of cells and groups (``all``, ``orig``, ``comp``, an axis letter A-D), in
    its order, each cell once: ``O2,O4,A,B``."""
    groups = {"all": lambda c: True, "orig": lambda c: c.original, "comp": lambda c: not c.original}
    groups |= {a: (lambda c, a=a: c.name.startswith(a)) for a in "ABCD"}
    out: dict[str, LiberoCell] = {}
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        if part in groups:
            out |= {c.name: c for c in CELLS.values() if groups[part](c) and c.name not in out}
        elif part in CELLS:
            out.setdefault(part, CELLS[part])
        else:
            raise SimInputError(f"--cells: unknown {part!r}; the cells are {', '.join(CELLS)} "
                             "(or all, orig, comp, A, B, C, D)")
    return list(out.values())


# -- LIBERO's files --------------------------------------------------------------------------


def libero_bddl(problem: str) -> Path:
    from libero.libero import get_libero_path

    return Path(get_libero_path("bddl_files")) / f"{problem}.bddl"


def libero_states(problem: str):
    import numpy as np
    from libero.libero import get_libero_path

    return np.load(Path(get_libero_path("init_states")) / f"{problem}.pruned_init.npz")["states"]


def bddl_path(cell: LiberoCell) -> Path:
    return libero_bddl(cell.anchor) if cell.original else CELL_DIR / f"{cell.name}.bddl"


def initial_states(cell: LiberoCell):
    """The cell's stored initial states (flattened MuJoCo states, one row a trial) and the seed
    each is replayed under (`world.LiberoWorld.reset`)."""
    import numpy as np

    if cell.original:
        states = libero_states(cell.anchor)
        return states, np.arange(len(states))
    path = CELL_DIR / f"{cell.name}.npz"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the cell's states are not made; run reguide-libero make-cells")
    stored = np.load(path)
    return stored["states"], stored["seeds"]


# -- BDDL problems ---------------------------------------------------------------------------


def parse(path: Path) -> dict:
    """A BDDL problem as LIBERO's parser reads it, with its problem class's name as written."""
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    problem = robosuite_parse_problem(str(path))
    problem["header"] = re.search(r"\(problem\s+(\S+)\)", path.read_text()).group(1)
    return problem


def _region_local(name: str, target: str) -> str:
    return name[len(target) + 1:] if name.startswith(target + "_") else name


def write_bddl(problem: dict, instruction: str) -> str:
    """The BDDL text of a parsed problem (LIBERO's parser reads it back to the same problem)."""
    lines = [f"(define (problem {problem['header']})", "  (:domain robosuite)", f"  (:language {instruction})",
             "    (:regions"]
    for name, r in problem["regions"].items():
        lines += [f"      ({_region_local(name, r['target'])}", f"          (:target {r['target']})"]
        if r.get("ranges"):
            lines.append("          (:ranges (")
            lines += [f"              ({' '.join(repr(float(v)) for v in rng)})" for rng in r["ranges"]]
            lines += ["            )", "          )"]
        yaw = r.get("yaw_rotation")
        if yaw and any(v != 0 for v in yaw):
            lines += ["          (:yaw_rotation (", f"              ({' '.join(repr(float(v)) for v in yaw)})",
                      "            )", "          )"]
        lines.append("      )")
    lines.append("    )")
    for group in ("fixtures", "objects"):
        lines += ["", f"  (:{group}"]
        lines += [f"    {' '.join(names)} - {cat}" for cat, names in problem[group].items() if names]
        lines.append("  )")
    lines += ["", "  (:obj_of_interest"] + [f"    {o}" for o in problem["obj_of_interest"]] + ["  )", "", "  (:init"]
    lines += [f"    ({_predicate(p)})" for p in problem["initial_state"]]
    goal = " ".join(f"({_predicate(p)})" for p in problem["goal_state"])
    lines += ["  )", "", "  (:goal", f"    (And {goal})", "  )", "", ")", ""]
    return "\n".join(lines)


_PREDICATES = {"on": "On", "in": "In", "open": "Open", "close": "Close", "turnon": "Turnon", "turnoff": "Turnoff"}


def _predicate(p) -> str:
    return " ".join([_PREDICATES.get(p[0], p[0]), *p[1:]])


def _uncategorise(problem: dict, name: str) -> None:
    """Take an object out of the problem's object list (its category too, once empty)."""
    for cat in list(problem["objects"]):
        problem["objects"][cat] = [n for n in problem["objects"][cat] if n != name]
        if not problem["objects"][cat]:
            del problem["objects"][cat]


def _drop(problem: dict, name: str) -> None:
    _uncategorise(problem, name)
    problem["initial_state"] = [p for p in problem["initial_state"] if name not in p[1:]]
    problem["obj_of_interest"] = [o for o in problem["obj_of_interest"] if o != name]
    problem["regions"] = {k: r for k, r in problem["regions"].items() if r["target"] != name}


def _category(problem: dict, name: str) -> str:
    return next(cat for cat, names in problem["objects"].items() if name in names)


def cell_problem(cell: LiberoCell) -> dict:
    """The cell's problem: its anchor's, edited."""
    import copy

    e = cell.edit
    anchor = parse(libero_bddl(cell.anchor))
    if e.host is None:
        problem = copy.deepcopy(anchor)
    else:   # the anchor's object and destination, moved to the host's table
        problem = parse(libero_bddl(e.host))
        for name in e.remove:
            _drop(problem, name)
        for name, region in e.place.items():
            problem["objects"].setdefault(_category(anchor, name), []).append(name)
            problem["initial_state"].append(["on", name, region])
            problem["regions"] |= {k: r for k, r in anchor["regions"].items() if r["target"] == name}
    for old, (new, cat) in e.replace.items():
        _uncategorise(problem, old)
        problem["objects"].setdefault(cat, []).append(new)
        problem["initial_state"] = [[p[0], *(new if a == old else a for a in p[1:])] for p in problem["initial_state"]]
        problem["regions"] = {k: r for k, r in problem["regions"].items() if r["target"] != old}
    problem["initial_state"] += [["open", r] for r in e.open]
    relation, obj, target = e.goal
    problem["goal_state"] = [[relation, obj, target]]
    owner = next((r["target"] for k, r in problem["regions"].items() if k == target), target)
    problem["obj_of_interest"] = [obj, owner]
    problem["language_instruction"] = cell.instruction.split()
    return problem


# -- states and their validation -------------------------------------------------------------

SETTLE_STEPS = 40      # idle control steps (2 s) over which a state must stay at rest
REST_TOLERANCE = 0.005  # [m] the most any object may move over them


def draw_state(world, seed: int):
    """An initial state of the world's problem from LIBERO's own samplers: the MuJoCo state after
    a reset under `seed` (the seed its replay sets again). LIBERO's table samplers place some
    objects below the table top (a moka pot on the living-room table sinks 5 cm and is thrown
    out at the first step); an object whose bottom lies below the host surface's top is raised
    onto it (1 mm above), the only change made to a drawn state."""
    world.env.seed(seed)
    world.env.reset()
    world.reset(world.state(), seed)   # binds the world to this reset's model
    top = world.surface_top()
    for name in world.names:
        if name not in world.fixtures:
            centre, half = world.box(name)
            if centre[2] - half[2] < top:
                world.lift_to(name, top + 0.001)
    return world.state()


def validate(world, state, seed: int, placed: bool = True) -> list[str]:
    """What is wrong with one stored state of the world's problem (nothing: an empty list).
    The paper's checks: the scene is at rest, the goal is false at the start, and (`placed`) it
    holds once each goal object is put at its destination (moved there upright and let fall,
    the arm still). The last does not fit every LIBERO task: the wine rack takes a bottle lying
    in its slot."""
    import numpy as np

    from .world import IDLE

    problems = []
    world.reset(state, seed)
    if world.success():
        problems.append("the goal already holds at the start")
    for _ in range(10):   # the client's idle steps
        world.step(IDLE)
    before = {n: world.box(n)[0] for n in world.names}
    for _ in range(SETTLE_STEPS):
        world.step(IDLE)
    moved = {n: float(np.linalg.norm(world.box(n)[0] - p)) for n, p in before.items()}
    restless = {n: round(d, 4) for n, d in moved.items() if d > REST_TOLERANCE}
    if restless:
        problems.append(f"not at rest: {restless} m over {SETTLE_STEPS} steps")
    if not placed:
        return problems
    for clause in world.clauses():
        world.put(clause["object"], clause["destination"])
    for _ in range(SETTLE_STEPS):
        world.step(IDLE)
    unmet = world.unmet()
    if unmet:
        problems.append(f"with the objects put at their destinations, ({'), ('.join(unmet)}) does not hold")
    return problems


def make_cells(cells: list[LiberoCell], trials: int = TRIALS, out: Path = CELL_DIR,
               tries: int = 3) -> dict[str, list[str]]:
    """Write each composition cell's BDDL file and `trials` validated initial states into `out`.
    As LIBERO prunes its own initial states, a drawn state that fails validation is left out
    and the next seed drawn, up to `tries` x `trials` seeds; returns, per cell, what was wrong
    with the states left out (a cell that ends short of `trials` is not written, and says so)."""
    import numpy as np

    from ..progress import bar
    from .world import LiberoWorld

    out.mkdir(parents=True, exist_ok=True)
    report = {}
    made = [c for c in cells if not c.original]
    with bar(len(made) * trials, "LIBERO cells (valid states)") as shown:
        for cell in made:
            bddl = out / f"{cell.name}.bddl"
            bddl.write_text(write_bddl(cell_problem(cell), cell.instruction))
            world = LiberoWorld(bddl, cameras=False)
            kept, seeds, problems = [], [], []
            try:
                for seed in range(tries * trials):
                    if len(kept) == trials:
                        break
                    state = draw_state(world, seed)
                    wrong = validate(world, state, seed)
                    problems += [f"seed {seed}: {p}" for p in wrong]
                    if not wrong:
                        kept.append(state)
                        seeds.append(seed)
                        shown.update()
            finally:
                world.close()
            if len(kept) < trials:
                problems.append(f"only {len(kept)} of {trials} states valid in {tries * trials} draws: not written")
                bddl.unlink()
            else:
                np.savez_compressed(out / f"{cell.name}.npz", states=np.stack(kept), seeds=np.asarray(seeds))
            report[cell.name] = problems
    return report


def habitual_goal(cell: LiberoCell) -> list[tuple]:
    """The anchor task's goal as it reads in the cell's scene, for the scripted check of the
    paper's hypothesis (`scripted.py`): the anchor's placements, an object put in place of the
    anchor's standing for it. In a Task Scene cell it is the instructed goal (the task moved)."""
    anchor = [tuple(p) for p in parse(libero_bddl(cell.anchor))["goal_state"]]
    if cell.original or cell.edit.host is not None:
        return anchor if cell.original else [tuple(cell.edit.goal)]
    swap = {old: new for old, (new, _) in cell.edit.replace.items()}
    return [(p[0], *(swap.get(a, a) for a in p[1:])) for p in anchor]
