"""The twin's tabletop: objects and destinations of varied shape and size, the 5 training tasks
(3 pick-and-place, 2 push) and the 15 cells of the paper's robot protocol (5 training pairings,
8 recombined pairings, 2 with an unseen object), each with 10 layouts shared by every method.

A layout is drawn from the cell's seed: every entity at its scene's place, jittered by up to
3 cm and turned by up to 0.4 rad (objects only), so that bare and ReGuide see the same ten.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .errors import RobotInputError
from .twin import TwinObject

LAYOUTS = 10
REGION = "surface"
"""The destination area of a fixture: its top, the side channel's ``NAME/surface``."""
REGION_HEIGHT = 0.01
"""[m] Half the height of a fixture's destination area over its top."""
JITTER = 0.03          # [m]
YAW_JITTER = 0.4       # [rad]

OBJECTS = {
    "red_cube": TwinObject("red_cube", "box", (0.022, 0.022, 0.022), (0, 0), (0.85, 0.15, 0.15, 1), 0.08),
    "green_bar": TwinObject("green_bar", "box", (0.045, 0.017, 0.02), (0, 0), (0.2, 0.7, 0.25, 1), 0.08),
    "yellow_can": TwinObject("yellow_can", "cylinder", (0.027, 0.045), (0, 0), (0.95, 0.8, 0.15, 1), 0.1),
    "blue_puck": TwinObject("blue_puck", "cylinder", (0.035, 0.015), (0, 0), (0.15, 0.3, 0.85, 1), 0.08),
    "orange_block": TwinObject("orange_block", "box", (0.03, 0.03, 0.02), (0, 0), (0.95, 0.5, 0.1, 1), 0.08),
    # unseen in the training tasks
    "purple_prism": TwinObject("purple_prism", "box", (0.018, 0.03, 0.03), (0, 0), (0.55, 0.2, 0.7, 1), 0.08),
    "white_cup": TwinObject("white_cup", "cylinder", (0.03, 0.04), (0, 0), (0.95, 0.95, 0.95, 1), 0.08),
}

DESTINATIONS = {
    "blue_plate": TwinObject("blue_plate", "cylinder", (0.075, 0.004), (0, 0), (0.3, 0.45, 0.9, 1), fixture=True),
    "wooden_tray": TwinObject("wooden_tray", "box", (0.09, 0.065, 0.005), (0, 0), (0.6, 0.42, 0.25, 1), fixture=True),
    "grey_mat": TwinObject("grey_mat", "box", (0.07, 0.07, 0.003), (0, 0), (0.45, 0.45, 0.48, 1), fixture=True),
    "green_zone": TwinObject("green_zone", "box", (0.06, 0.06, 0.001), (0, 0), (0.3, 0.85, 0.35, 1), fixture=True),
    "white_zone": TwinObject("white_zone", "box", (0.06, 0.06, 0.001), (0, 0), (0.92, 0.92, 0.92, 1), fixture=True),
}
CLASSES = {"blue_plate": "plate", "wooden_tray": "tray", "grey_mat": "mat", "green_zone": "zone",
           "white_zone": "zone"}
"""The destination class of each fixture (the side channel's `class`)."""

SCENES = {
    "A": {"red_cube": (0.36, 0.12), "green_bar": (0.48, 0.15), "blue_plate": (0.42, -0.16), "grey_mat": (0.28, -0.03),
          "wooden_tray": (0.56, 0.0)},
    "B": {"yellow_can": (0.38, 0.14), "red_cube": (0.48, 0.06), "wooden_tray": (0.42, -0.15),
          "blue_plate": (0.30, 0.0)},
    "C": {"blue_puck": (0.36, 0.14), "orange_block": (0.46, -0.02), "green_zone": (0.36, -0.16),
          "white_zone": (0.48, 0.16)},
}
"""Each scene's entities at their places in the base frame [m] (x forward, y left)."""


@dataclass(frozen=True)
class TwinTask:
    name: str
    scene: str
    object: str
    destination: str
    relation: str             # "on" or "push_toward"
    instruction: str
    replace: tuple[tuple[str, str], ...] = ()   # (scene entity, entity put at its place)

    def entities(self) -> dict[str, tuple[float, float]]:
        places = dict(SCENES[self.scene])
        for old, new in self.replace:
            places[new] = places.pop(old)
        return places


def _put(obj: str, dest: str) -> str:
    article = {"blue_plate": "on the blue plate", "wooden_tray": "on the wooden tray", "grey_mat": "on the grey mat"}
    return f"put the {obj.replace('_', ' ')} {article[dest]}"


def _push(obj: str, dest: str) -> str:
    return f"push the {obj.replace('_', ' ')} to the {dest.replace('_', ' ')}"


TRAIN = {t.name: t for t in (
    TwinTask("cube_plate", "A", "red_cube", "blue_plate", "on", _put("red_cube", "blue_plate")),
    TwinTask("bar_mat", "A", "green_bar", "grey_mat", "on", _put("green_bar", "grey_mat")),
    TwinTask("can_tray", "B", "yellow_can", "wooden_tray", "on", _put("yellow_can", "wooden_tray")),
    TwinTask("puck_green", "C", "blue_puck", "green_zone", "push_toward", _push("blue_puck", "green_zone")),
    TwinTask("block_white", "C", "orange_block", "white_zone", "push_toward", _push("orange_block", "white_zone")),
)}
"""The five training tasks: 3 pick-and-place, 2 push."""


@dataclass(frozen=True)
class RobotCell:
    name: str
    axis: str                 # "train", "recombined" or "unseen"
    anchor: str               # the training task whose scene hosts it
    task: TwinTask

    def seed(self, layout: int) -> int:
        return 7_000 + 97 * sum(map(ord, self.name)) + layout


def _cell(name, axis, anchor, obj, dest, relation=None, replace_=()) -> RobotCell:
    base = TRAIN[anchor]
    relation = relation or base.relation
    text = _push(obj, dest) if relation == "push_toward" else _put(obj, dest)
    return RobotCell(name, axis, anchor, replace(base, name=name, object=obj, destination=dest, relation=relation,
                                                 instruction=text, replace=tuple(replace_)))


CELLS = {c.name: c for c in (
    *(RobotCell(f"T{k}", "train", t.name, t) for k, t in enumerate(TRAIN.values(), start=1)),
    _cell("R1", "recombined", "cube_plate", "red_cube", "grey_mat"),
    _cell("R2", "recombined", "cube_plate", "red_cube", "wooden_tray"),
    _cell("R3", "recombined", "bar_mat", "green_bar", "blue_plate"),
    _cell("R4", "recombined", "bar_mat", "green_bar", "wooden_tray"),
    _cell("R5", "recombined", "can_tray", "yellow_can", "blue_plate"),
    _cell("R6", "recombined", "can_tray", "red_cube", "wooden_tray"),   # another object to the habitual tray
    _cell("R7", "recombined", "puck_green", "blue_puck", "white_zone"),
    _cell("R8", "recombined", "block_white", "orange_block", "green_zone"),
    _cell("U1", "unseen", "cube_plate", "purple_prism", "blue_plate", replace_=(("red_cube", "purple_prism"),)),
    _cell("U2", "unseen", "can_tray", "white_cup", "wooden_tray", replace_=(("yellow_can", "white_cup"),)),
)}
"""The 15 cells of the robot protocol."""


def draw(task: TwinTask, seed: int) -> tuple[TwinObject, ...]:
    """A layout of `task`'s scene from `seed`: each entity jittered by up to `JITTER`, each
    object turned by up to `YAW_JITTER`."""
    rng = np.random.default_rng(seed)
    out = []
    for name, (x, y) in sorted(task.entities().items()):
        base = OBJECTS.get(name) or DESTINATIONS[name]
        dx, dy = rng.uniform(-JITTER, JITTER, 2)
        yaw = 0.0 if base.fixture else float(rng.uniform(-YAW_JITTER, YAW_JITTER))
        out.append(replace(base, pos=(x + dx, y + dy), yaw=yaw))
    return tuple(out)


def layout(cell: RobotCell, k: int) -> tuple[TwinObject, ...]:
    """The `k`-th layout of `cell` (the same for every method)."""
    if not 0 <= k < LAYOUTS:
        raise RobotInputError(f"layout {k}: the cells have layouts 0..{LAYOUTS - 1}")
    return draw(cell.task, cell.seed(k))


def shape(o: TwinObject) -> dict:
    """The geometric identity descriptor of a primitive (height, widths wider first, top fill)."""
    if o.shape == "box":
        widths = sorted((2 * o.size[0], 2 * o.size[1]), reverse=True)
        return {"height": 2 * o.size[2], "widths": widths, "top_fill": 1.0}
    return {"height": 2 * o.size[1], "widths": [2 * o.size[0]] * 2, "top_fill": math.pi / 4}


def demo_seed(task: TwinTask, k: int) -> int:
    """The seed of the `k`-th demonstration of a training task (its own layouts, never a cell's)."""
    return 50_000 + 1_000 * list(TRAIN).index(task.name) + k
