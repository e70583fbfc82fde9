"""Training tasks in the style of LIBERO's suites, and how their initial states are drawn.

A task fixes which objects go where (its clauses) in one host scene; the scene of the `goal`
suite is trained under several instructions, like LIBERO-Goal, and the `long` suite has two
relocations per task, like LIBERO-10. Placements are nominal positions with seeded jitter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from stats.model import Clause

from .env import InitialState, Pose
from .errors import UnknownName
from .scene import Entity, Layout


@dataclass(frozen=True)
class Placement:
    """Nominal planar pose of an entity and its jitter: position [m], yaw [rad]."""

    x: float
    y: float
    yaw: float = 0.0
    jitter: float = 0.015
    yaw_jitter: float = 0.25


@dataclass(frozen=True)
class Task:
    name: str
    suite: str
    host: str
    entities: tuple[Entity, ...]
    placements: tuple[tuple[str, Placement], ...]
    clauses: tuple[Clause, ...]
    instruction: str

    @property
    def layout(self) -> Layout:
        return Layout(self.host, self.entities)

    def placement(self, name: str) -> Placement:
        return dict(self.placements)[name]

    def sample(self, seed: int, spread: float = 1.0) -> InitialState:
        """A seeded initial state; entities whose footprints would touch are drawn again. With
        `spread`, every position jitters that many times its placement's own (yaw as is)."""
        rng = np.random.default_rng(seed)
        for _ in range(200):
            poses, boxes = {}, []
            for name, p in self.placements:
                e = self.layout.entity(name)
                x = p.x + rng.uniform(-1, 1) * p.jitter * spread
                y = p.y + rng.uniform(-1, 1) * p.jitter * spread
                yaw = p.yaw + rng.uniform(-p.yaw_jitter, p.yaw_jitter)
                r = float(max(e.spec.half_extents[:2]))
                if any(math.hypot(x - bx, y - by) < r + br + 0.01 for bx, by, br in boxes):
                    break
                boxes.append((x, y, r))
                poses[name] = Pose.planar(x, y, yaw)
            else:
                return InitialState(poses)
        raise RuntimeError(f"task {self.name}: no overlap-free placement found for seed {seed}")

    def with_changes(self, **changes) -> Task:
        return replace(self, **changes)


def _e(name: str, kind: str, type_: str) -> Entity:
    return Entity(name, kind, type_)


# -- host scenes and their entities (the `goal` scene is shared by several tasks) -------------

SPATIAL = (_e("akita_black_bowl_1", "object", "bowl"), _e("akita_black_bowl_2", "object", "bowl"),
           _e("plate_1", "fixture", "plate"), _e("flat_stove_1", "fixture", "stove"),
           _e("chocolate_pudding_1", "object", "pudding"))
SPATIAL_AT = (("akita_black_bowl_1", Placement(0.0, 0.0)), ("akita_black_bowl_2", Placement(-0.17, 0.06)),
              ("plate_1", Placement(0.19, -0.05)), ("flat_stove_1", Placement(-0.2, 0.32, yaw_jitter=0.0)),
              ("chocolate_pudding_1", Placement(0.18, 0.2)))

GOAL = (_e("akita_black_bowl_1", "object", "bowl"), _e("cream_cheese_1", "object", "cheese_box"),
        _e("wine_bottle_1", "object", "bottle"), _e("plate_1", "fixture", "plate"),
        _e("flat_stove_1", "fixture", "stove"), _e("wooden_cabinet_1", "fixture", "drawer"),
        _e("wine_rack_1", "fixture", "shelf"))
GOAL_AT = (("akita_black_bowl_1", Placement(-0.05, -0.15)), ("cream_cheese_1", Placement(0.1, -0.17)),
           ("wine_bottle_1", Placement(0.02, 0.08)), ("plate_1", Placement(0.22, -0.05)),
           ("flat_stove_1", Placement(-0.3, 0.0, yaw_jitter=0.0)),
           ("wooden_cabinet_1", Placement(-0.22, 0.3, jitter=0.01, yaw_jitter=0.0)),
           ("wine_rack_1", Placement(0.22, 0.3, jitter=0.01, yaw_jitter=0.0)))

OBJECT = (_e("alphabet_soup_1", "object", "can"), _e("ketchup_1", "object", "jar"),
          _e("milk_1", "object", "carton"), _e("salad_dressing_1", "object", "bottle"),
          _e("cereal_1", "object", "cereal_box"), _e("basket_1", "fixture", "basket"))
OBJECT_AT = (("alphabet_soup_1", Placement(-0.12, -0.1)), ("ketchup_1", Placement(0.0, -0.14)),
             ("milk_1", Placement(0.12, -0.1)), ("salad_dressing_1", Placement(-0.16, 0.08)),
             ("cereal_1", Placement(0.2, 0.06)), ("basket_1", Placement(0.0, 0.2, yaw_jitter=0.1)))

LONG = (_e("white_mug_1", "object", "mug"), _e("alphabet_soup_1", "object", "can"),
        _e("plate_1", "fixture", "plate"), _e("tray_1", "fixture", "tray"), _e("basket_1", "fixture", "basket"))
LONG_AT = (("white_mug_1", Placement(-0.1, -0.1)), ("alphabet_soup_1", Placement(0.1, -0.12)),
           ("plate_1", Placement(-0.2, 0.12)), ("tray_1", Placement(0.0, 0.24, yaw_jitter=0.1)),
           ("basket_1", Placement(0.26, 0.04, yaw_jitter=0.1)))


PUSH = (_e("wooden_block_1", "object", "block"), _e("target_zone_1", "fixture", "zone"),
        _e("ketchup_1", "object", "jar"))
PUSH_AT = (("wooden_block_1", Placement(0.0, -0.1)), ("target_zone_1", Placement(0.0, 0.12, yaw_jitter=0.0)),
           ("ketchup_1", Placement(-0.2, 0.05)))


def _task(name, suite, host, entities, at, clauses, instruction) -> Task:
    return Task(name, suite, host, entities, at, tuple(clauses), instruction)


TRAIN: dict[str, Task] = {
    t.name: t
    for t in (
        _task(
            "spatial_center_bowl_plate",
            "spatial",
            "kitchen_table",
            SPATIAL,
            SPATIAL_AT,
            [Clause("akita_black_bowl_1", "plate_1", "plate")],
            "pick up the black bowl from table center and place it on the plate",
        ),
        _task(
            "spatial_side_bowl_plate",
            "spatial",
            "kitchen_table",
            SPATIAL,
            SPATIAL_AT,
            [Clause("akita_black_bowl_2", "plate_1", "plate")],
            "pick up the black bowl next to the stove and place it on the plate",
        ),
        _task(
            "goal_bowl_plate",
            "goal",
            "kitchen_counter",
            GOAL,
            GOAL_AT,
            [Clause("akita_black_bowl_1", "plate_1", "plate")],
            "put the bowl on the plate",
        ),
        _task(
            "goal_cheese_stove",
            "goal",
            "kitchen_counter",
            GOAL,
            GOAL_AT,
            [Clause("cream_cheese_1", "flat_stove_1", "burner")],
            "put the cream cheese on the stove",
        ),
        _task(
            "goal_bottle_rack",
            "goal",
            "kitchen_counter",
            GOAL,
            GOAL_AT,
            [Clause("wine_bottle_1", "wine_rack_1", "shelf_board")],
            "put the wine bottle on top of the wine rack",
        ),
        _task(
            "goal_bowl_stove",
            "goal",
            "kitchen_counter",
            GOAL,
            GOAL_AT,
            [Clause("akita_black_bowl_1", "flat_stove_1", "burner")],
            "put the bowl on the stove",
        ),
        _task(
            "object_soup_basket",
            "object",
            "living_room_table",
            OBJECT,
            OBJECT_AT,
            [Clause("alphabet_soup_1", "basket_1", "basket", "in")],
            "pick up the alphabet soup and place it in the basket",
        ),
        _task(
            "object_ketchup_basket",
            "object",
            "living_room_table",
            OBJECT,
            OBJECT_AT,
            [Clause("ketchup_1", "basket_1", "basket", "in")],
            "pick up the ketchup and place it in the basket",
        ),
        _task(
            "object_milk_basket",
            "object",
            "living_room_table",
            OBJECT,
            OBJECT_AT,
            [Clause("milk_1", "basket_1", "basket", "in")],
            "pick up the milk and place it in the basket",
        ),
        _task(
            "object_dressing_basket",
            "object",
            "living_room_table",
            OBJECT,
            OBJECT_AT,
            [Clause("salad_dressing_1", "basket_1", "basket", "in")],
            "pick up the salad dressing and place it in the basket",
        ),
        _task(
            "long_mug_plate_soup_basket",
            "long",
            "kitchen_table",
            LONG,
            LONG_AT,
            [Clause("white_mug_1", "plate_1", "plate"), Clause("alphabet_soup_1", "basket_1", "basket", "in")],
            "put the white mug on the plate and put the alphabet soup in the basket",
        ),
        _task(
            "long_soup_tray_mug_basket",
            "long",
            "kitchen_table",
            LONG,
            LONG_AT,
            [Clause("alphabet_soup_1", "tray_1", "tray"), Clause("white_mug_1", "basket_1", "basket", "in")],
            "put the alphabet soup on the tray and put the white mug in the basket",
        ),
        _task(
            "push_block_zone",
            "push",
            "living_room_table",
            PUSH,
            PUSH_AT,
            [Clause("wooden_block_1", "target_zone_1", "zone", "push_toward")],
            "push the wooden block into the yellow zone",
        ),
    )
}
"""Training tasks (13) in five suites; every demonstration comes from one of these."""


def get_task(name: str) -> Task:
    try:
        return TRAIN[name]
    except KeyError:
        raise UnknownName(f"unknown task {name!r}; training tasks: {', '.join(TRAIN)}") from None
