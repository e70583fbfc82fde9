"""The side channel's grounding on the twin: what a perfect detector would report of the table
(every entity's box, its shape descriptor, the destinations' areas) and the instructed task,
read from the twin's state. On the real arm the same keys come from the perception library
(`perception`) on the RealSense frames; the twin's oracle is the reference it is measured
against.
"""

from __future__ import annotations

import numpy as np

from proxy.side_channel import Entity, scene_keys, shape_of
from stats.model import Clause

from .demonstrator import box, entity_metadata
from .errors import RobotInputError
from .tasks import REGION, TwinTask


def entries(name: str, kind: str, pos, yaw: float, half, shape: dict, cls: str | None = None,
            region: tuple | None = None) -> list[Entity]:
    """An entity of the side channel as the robot client sends it (an object free, a fixture
    fixed), and for a fixture its destination area ``NAME/surface`` (`region`: its centre and
    half extents), both turned by `yaw` about the vertical."""
    quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    fixture = kind == "fixture"
    entry = Entity(name, kind, np.asarray(pos), quat, np.asarray(half), "free" if kind == "object" else "none",
                   shape_of(shape), (cls or name) if fixture else None)
    out = [entry]
    if fixture and region is not None:
        out.append(Entity(f"{name}/{REGION}", "region", np.asarray(region[0]), quat, np.asarray(region[1]), "none",
                          None, entry.cls))
    return out


def task_clauses(clauses) -> list[Clause]:
    """The task's clauses for (object, destination fixture, relation): each destination is the
    fixture's area."""
    return [Clause(o, f"{d}/{REGION}", relation=r) for o, d, r in clauses]


def make(source: str, arm, objects=(), task: TwinTask | None = None, scene_file=None, calibration_file=None):
    """The Observer's grounding hook for ``--grounding SOURCE``: ``oracle`` (the twin's state),
    ``perception[:SPEC]`` (the twin's cell declared as a lab would, posed by the twin's own
    calibration; on the real arm `scene_file` and `calibration_file`), or ``none``."""
    kind, _, spec = source.partition(":")
    if kind == "none":
        return None
    if kind == "oracle":
        if task is None:
            raise RobotInputError("--grounding oracle reads the twin's state: give --robot twin --cell C")
        return TwinOracle(arm.sdk, objects, task)
    if kind != "perception":
        raise RobotInputError(f"--grounding {source!r}: choose oracle, perception[:SPEC] or none")
    from .perception import Calibration, RobotPerception, SceneFile, twin_scene

    if task is not None:
        scene, calibration = twin_scene(objects, task), Calibration.twin(arm.sdk)
    elif scene_file is None or calibration_file is None:
        raise RobotInputError("perception on the real arm needs --scene FILE and --calibration FILE (docs/robot.md)")
    else:
        scene, calibration = SceneFile.load(scene_file), Calibration.load(calibration_file)
    return RobotPerception(arm, scene, calibration, spec or "geometric")


class TwinOracle:
    """``reguide/entities`` and ``reguide/task`` for `task` on the twin `arm`."""

    def __init__(self, arm, objects, task: TwinTask) -> None:
        self.arm, self.task = arm, task
        self.meta = entity_metadata(arm, objects)

    def __call__(self, frames: dict, step: int, q=None) -> dict:
        entities = []
        for meta in self.meta:
            centre, half, yaw = box(self.arm, meta["name"])
            entities += entries(meta["name"], meta["kind"], centre, yaw, half, meta["shape"], meta.get("class"),
                                meta.get("regions", {}).get(REGION))
        t = self.task
        return scene_keys(entities, task_clauses([(t.object, t.destination, t.relation)]))
