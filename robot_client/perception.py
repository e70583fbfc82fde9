"""The side channel from perception on the robot: the grounding library's tracker
(`perception.track.Tracker`) on the robot's own rig, the base and wrist RealSense frames
of each observation, the arm's forward kinematics, and a calibration.

What a lab declares (the scene file, JSON):

    {"instruction": "put the red cube on the blue plate",
     "entities": [{"name": "red_cube", "kind": "object", "height": 0.044, "footprint": [0.044, 0.044],
                   "colour": [0.85, 0.15, 0.15], "phrase": "red cube"},
                  {"name": "blue_plate", "kind": "fixture", "height": 0.008, "footprint": [0.15, 0.15],
                   "colour": [0.3, 0.45, 0.9], "class": "plate"}],
     "clauses": [{"object": "red_cube", "destination": "blue_plate", "relation": "on"}]}

heights and footprints in metres, colours RGB in [0, 1] (they tell flat fixtures on the table
apart), `phrase` what an image detector is asked for. Never a pose: the poses are measured.
A fixture's top is its destination area, the region entity ``NAME/surface``.

The calibration (JSON): ``{"base_camera": 4x4, "hand_eye": 4x4}``, the base camera's pose in the
arm's base frame and the wrist camera's pose in ReGuide's tool frame (OpenCV camera axes: x
right, y down, z forward), as a hand-eye calibration gives them. The twin's is read off its
model (`Calibration.twin`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perception import Camera, GroundingError
from perception.detect import GEOMETRIC, make
from perception.refine import carried
from perception.register import Declared
from perception.track import Tracker, box_half
from proxy.side_channel import Entity, scene_keys

from .errors import RobotInputError
from .grounding import entries, task_clauses
from .tasks import REGION_HEIGHT
from .xarm6 import tool_frame

HAND_BOX = (np.array([-0.04, -0.065, -0.01]), np.array([0.04, 0.065, 0.2]))
"""[m] The xArm gripper (fingers open or closed, its body to the flange) and the wrist camera's
mount as a box in the tool frame: cut out of every view before segmentation."""


def _matrix(value, what: str, path) -> np.ndarray:
    m = np.asarray(value, dtype=float)
    if m.shape != (4, 4):
        raise RobotInputError(f"{path}: {what} must be a 4x4 matrix, got shape {m.shape}")
    Camera(1.0, 1.0, 0.0, 0.0, 1, 1, m)   # a rigid transform, or GroundingError names why not
    return m


@dataclass(frozen=True)
class Calibration:
    base_camera: np.ndarray   # world (arm base) from the base camera
    hand_eye: np.ndarray      # tool from the wrist camera

    @staticmethod
    def load(path: str | Path) -> Calibration:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
            return Calibration(_matrix(data["base_camera"], "base_camera", path),
                               _matrix(data["hand_eye"], "hand_eye", path))
        except FileNotFoundError:
            raise RobotInputError(f"calibration {path}: no such file") from None
        except (json.JSONDecodeError, KeyError, TypeError, GroundingError) as exc:
            raise RobotInputError(f"calibration {path}: {type(exc).__name__}: {exc} (want base_camera and hand_eye, "
                             "4x4 each)") from None

    @staticmethod
    def twin(arm) -> Calibration:
        """The twin's cameras as its model places them."""
        from .camera import HEIGHT, WIDTH

        with arm.lock:
            base = Camera.from_mujoco(arm.model, arm.data, "base", WIDTH, HEIGHT).world_from_camera
            wrist = Camera.from_mujoco(arm.model, arm.data, "wrist", WIDTH, HEIGHT).world_from_camera
            q = arm.data.qpos[arm._q_adr].copy()
        return Calibration(base, np.linalg.inv(tool_frame(q)) @ wrist)


@dataclass(frozen=True)
class SceneFile:
    instruction: str
    declared: tuple[Declared, ...]
    clauses: tuple[dict, ...]

    @staticmethod
    def load(path: str | Path) -> SceneFile:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise RobotInputError(f"scene file {path}: no such file") from None
        except json.JSONDecodeError as exc:
            raise RobotInputError(f"scene file {path}: not JSON ({exc})") from None
        declared = []
        for k, e in enumerate(data.get("entities", [])):
            try:
                declared.append(Declared(e["name"], e["kind"], float(e["height"]), tuple(map(float, e["footprint"])),
                                         tuple(e["colour"]) if e.get("colour") else None, e.get("class"),
                                         e.get("long_axis", "x"), e.get("phrase")))
            except KeyError as exc:
                raise RobotInputError(f"scene file {path}: entity {k} has no field {exc}") from None
            except GroundingError as exc:
                raise RobotInputError(f"scene file {path}: {exc}") from None
        names = {d.name for d in declared}
        clauses = tuple(data.get("clauses", ()))
        for c in clauses:
            for field in ("object", "destination"):
                if c.get(field) not in names:
                    raise RobotInputError(f"scene file {path}: clause {field} {c.get(field)!r} is not a declared "
                                          "entity")
        if not clauses or "instruction" not in data:
            raise RobotInputError(f"scene file {path}: needs an instruction and at least one clause")
        return SceneFile(str(data["instruction"]), tuple(declared), clauses)


class RobotRig:
    """The robot as perception reads it (`perception.track.Rig`): the frames of the
    current observation (`use`), posed by the calibration and the tool pose at capture."""

    hand_box = HAND_BOX

    def __init__(self, arm, calibration: Calibration, detector: str = GEOMETRIC) -> None:
        self.arm, self.calibration = arm, calibration
        self._detector = make(detector) if detector != GEOMETRIC else None
        self._frames, self._tool = None, None

    def use(self, frames: dict, q) -> None:
        """The frames of this observation and the joints read with them."""
        self._frames, self._tool = frames, tool_frame(q)

    def view(self, camera: str):
        if self._frames is None:
            raise GroundingError("no frames yet: the rig is given each observation's frames first")
        f = self._frames[camera]
        if camera == "base":
            cam = Camera.posed(f.intrinsics, self.calibration.base_camera)
        else:
            cam = carried(f.intrinsics, self._tool, self.calibration.hand_eye)
        return f.rgb, f.depth, cam, self._tool

    def tool(self) -> np.ndarray:
        return self._tool

    def opening(self) -> float:
        return self.arm.gripper_opening()

    def detector(self, camera: str):
        return self._detector


class RobotPerception:
    """The Observer's grounding hook: ``reguide/entities`` and ``reguide/task`` of each
    observation from the tracker, which registers the scene at the first observation (a
    `RegistrationError` there names the instructed instance not found: the episode does not
    start). The proxy's reply info (`reply`) is applied at the next observation, on its frames."""

    def __init__(self, arm, scene: SceneFile, calibration: Calibration, detector: str = GEOMETRIC,
                 wrist: bool = True) -> None:
        self.arm, self.scene, self.wrist = arm, scene, wrist
        self.rig = RobotRig(arm, calibration, detector)
        self.tracker: Tracker | None = None
        self._reply = None

    def reply(self, info: dict | None) -> None:
        self._reply = info

    def __call__(self, frames: dict, step: int, q) -> dict:
        self.rig.use(frames, q)
        if self.tracker is None:
            required = tuple(n for c in self.scene.clauses for n in (c["object"], c["destination"]))
            pushed = frozenset(c["object"] for c in self.scene.clauses if c.get("relation") == "push_toward")
            self.tracker = Tracker(self.rig, list(self.scene.declared), required, self.scene.instruction, pushed,
                                   self.wrist)
        else:
            if self._reply is not None:
                self.tracker.reply(self._reply)
                self._reply = None
            self.tracker.track()
        clauses = [(c["object"], c["destination"], c.get("relation", "on")) for c in self.scene.clauses]
        return scene_keys(self.entities(), task_clauses(clauses))

    def entities(self) -> list[Entity]:
        out = []
        for d in self.scene.declared:
            if d.name not in self.tracker.poses:
                continue
            pos, yaw = self.tracker.poses[d.name]
            half = box_half(d, yaw)
            top = (np.r_[pos[:2], pos[2] + half[2] + REGION_HEIGHT], np.r_[half[:2], REGION_HEIGHT])
            out += entries(d.name, d.kind, pos, yaw, half, {"height": d.height, "widths": list(d.footprint)}, d.cls,
                           top)
        return out


def twin_scene(objects, task) -> SceneFile:
    """The scene file a lab would write for a twin layout: each entity's declared geometry and
    colour, the cell's instruction and clause."""
    from . import tasks as T

    declared = []
    for o in objects:
        shape = T.shape(o)
        long_axis = "x" if o.shape != "box" or o.size[0] >= o.size[1] else "y"
        declared.append(Declared(o.name, "fixture" if o.fixture else "object", shape["height"],
                                 tuple(shape["widths"]), tuple(o.rgba[:3]),
                                 T.CLASSES.get(o.name), long_axis, o.name.replace("_", " ")))
    clause = {"object": task.object, "destination": task.destination, "relation": task.relation}
    return SceneFile(task.instruction, tuple(declared), (clause,))
