"""Client profiles (``reguide-proxy serve --client FILE|PRESET``): what a client that sends only
openpi's keys sends, and the calibration that turns it into the side channel.

A profile is a JSON file (docs/client-profiles.md has the schema and a worked example):

    {"format": "reguide-client", "version": 1, "name": "...",
     "prompt": "prompt",
     "state": {"key": "observation/state",
               "position": [0, 1, 2],
               "rotation": {"columns": [3, 4, 5], "convention": "axis_angle",
                            "left": [w, x, y, z], "right": [w, x, y, z]},
               "gripper": {"columns": [6, 7], "weights": [1.0, -1.0], "offset": 0.0}},
     "cameras": {"base": {"key": "observation/image",
                          "intrinsics": {"fx": .., "fy": .., "cx": .., "cy": .., "width": W, "height": H},
                          "world_from_camera": 4x4,
                          "transform": {"flip": "columns", "resize_with_pad": 224}},
                 "wrist": {"key": "observation/wrist_image", "intrinsics": {...},
                           "tool_from_camera": 4x4, "transform": {...}}},
     "support": {"height": 0.0},
     "hand_box": {"min": [x, y, z], "max": [x, y, z]}}

The state gives the tool pose in the world: position from its `position` columns; orientation
``left * R(state) * right`` with R(state) read from the `rotation` columns by its convention
(``axis_angle``, ``quat_wxyz``, ``quat_xyzw`` or ``euler_xyz``, radians); the finger opening
[m] as ``offset + weights . state[columns]``. Instead of a pose, ``"joints": [columns]`` reads
joint positions, which the proxy's ``--robot-model`` turns into the tool pose (forward
kinematics). A camera's intrinsics and pose are those of its pinhole (OpenCV's axes: x right,
y down, z along the optical axis; rows top-down); its `transform` says what stands between that
pinhole image and the image sent: its rows, its columns or both reversed (``flip``: ``rows``,
``columns``, ``both`` = a half turn), then openpi's ``resize_with_pad`` to a square of that side.
The proxy undoes the flip (`Profile.image`) and folds the resize into the intrinsics
(`Profile.camera`), so that a world point projects onto its pixel of the image as sent, unflipped.
A wrist camera is posed by the tool pose and its hand-eye transform (`tool_from_camera`).
Camera frames are OpenCV's (x right, y down, z along the optical axis). `hand_box` is the
hand's box in the tool frame, cut out of every view.

A malformed file is refused when the proxy starts (`ConfigError`), naming the field.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from perception.camera import Camera, Intrinsics, not_rigid, quat_matrix

from ..errors import ConfigError

FORMAT, VERSION = "reguide-client", 1
CONVENTIONS = ("axis_angle", "quat_wxyz", "quat_xyzw", "euler_xyz")
SEGMENTERS = {"libero-openpi": "libero-openpi", "libero-openpi-object": "libero-openpi",
              "libero-openpi-living": "libero-openpi", "reguide-sim": "reguide-sim"}
"""The profiles shipped with the proxy (``proxy/derive/presets/NAME.json``) and each one's fitted
segmenter (``presets/NAME-segmenter/``): LIBERO's kitchen-table, living-room and floor scenes share
one, fitted on frames of all three, each labelled through its own scene's camera."""
PRESETS = tuple(SEGMENTERS)


FLIPS = {"none": (False, False), "rows": (True, False), "columns": (False, True), "both": (True, True)}


@dataclass(frozen=True)
class Transform:
    """What stands between a camera's pinhole image and the image sent: `flip` (`FLIPS`),
    then `resize_with_pad` to a square of that side [px] (None: not resized)."""

    flip: str = "none"
    resize_with_pad: int | None = None


@dataclass(frozen=True)
class CameraSpec:
    key: str
    intrinsics: Intrinsics            # of the image as rendered or captured
    transform: Transform
    world_from_camera: np.ndarray | None = None   # (4, 4), a fixed camera
    tool_from_camera: np.ndarray | None = None    # (4, 4), a camera carried by the tool


@dataclass(frozen=True)
class StateLayout:
    key: str
    position: tuple[int, ...] | None
    rotation: tuple[int, ...] | None
    convention: str
    left: np.ndarray                  # (3, 3)
    right: np.ndarray                 # (3, 3)
    gripper: tuple[int, ...]
    weights: tuple[float, ...]
    offset: float
    joints: tuple[int, ...] | None = None


@dataclass(frozen=True)
class Profile:
    name: str
    prompt: str
    state: StateLayout
    cameras: dict[str, CameraSpec]
    support_height: float
    hand_box: tuple[np.ndarray, np.ndarray]

    def camera(self, name: str, world_from_tool: np.ndarray | None = None) -> Camera:
        """The camera `name` of the sent image, unflipped (`image`): its pose (a wrist
        camera's from `world_from_tool`, 4x4) and its intrinsics with the resize folded in."""
        spec = self.cameras[name]
        if spec.world_from_camera is not None:
            pose = spec.world_from_camera
        else:
            if world_from_tool is None:
                raise ConfigError(f"camera {name!r} is carried by the tool: its pose needs the tool pose")
            pose = np.asarray(world_from_tool) @ spec.tool_from_camera
        k, side = spec.intrinsics, spec.transform.resize_with_pad
        if side is None:
            return Camera.posed(k, pose)
        scale = min(side / k.width, side / k.height)   # openpi's resize_with_pad: fit, then pad evenly
        nw, nh = int(k.width * scale), int(k.height * scale)
        pad_x, pad_y = (side - nw) // 2, (side - nh) // 2
        sx, sy = nw / k.width, nh / k.height
        return Camera(k.fx * sx, k.fy * sy, k.cx * sx + pad_x, k.cy * sy + pad_y, side, side, pose)

    def image(self, name: str, sent: np.ndarray) -> np.ndarray:
        """The image `sent` for camera `name` with its flip undone (a view, no copy)."""
        rows, cols = FLIPS[self.cameras[name].transform.flip]
        return sent[::-1 if rows else 1, ::-1 if cols else 1]

    def tool_pose(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """(TCP position [m], tool rotation 3x3, finger opening [m]) of a pose-layout state (on
        every replan: a few Python floats rather than numpy calls)."""
        s = self.state
        v = np.asarray(state, dtype=float).ravel()
        need = max((*s.position, *s.rotation, *s.gripper)) + 1
        if v.shape[0] < need or not np.isfinite(v[:need]).all():
            raise ValueError(f"{s.key} holds {v.shape[0]} finite values; the profile {self.name!r} reads {need}")
        values = v[:need].tolist()
        pos = np.array([values[i] for i in s.position])
        rot = s.left @ rotation(np.array([values[i] for i in s.rotation]), s.convention) @ s.right
        opening = s.offset + sum(values[i] * w for i, w in zip(s.gripper, s.weights))
        return pos, rot, opening


def rotation(values: np.ndarray, convention: str) -> np.ndarray:
    """A 3x3 rotation from state values in `convention`."""
    if convention == "axis_angle":
        x, y, z = (float(a) for a in values)
        theta = math.sqrt(x * x + y * y + z * z)
        if theta < 1e-12:
            return np.eye(3)
        x, y, z = x / theta, y / theta, z / theta
        c, s = math.cos(theta), math.sin(theta)
        t = 1 - c   # Rodrigues: I + sin(theta) K + (1 - cos(theta)) K^2, K the cross-product matrix of the axis
        return np.array([[c + t * x * x, t * x * y - s * z, t * x * z + s * y],
                         [t * x * y + s * z, c + t * y * y, t * y * z - s * x],
                         [t * x * z - s * y, t * y * z + s * x, c + t * z * z]])
    if convention == "quat_wxyz":
        return quat_matrix(values)
    if convention == "quat_xyzw":
        return quat_matrix(np.r_[values[3], values[:3]])
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", values).as_matrix()


# -- reading a profile ----------------------------------------------------------------------


def _get(data: dict, key: str, where: str, kind=None):
    if not isinstance(data, dict) or key not in data:
        raise ConfigError(f"client profile: missing {where}{key}")
    value = data[key]
    if kind is not None and not isinstance(value, kind):
        raise ConfigError(f"client profile: {where}{key} must be a {getattr(kind, '__name__', kind)}")
    return value


def _columns(value, where: str, n: int | None = None) -> tuple[int, ...]:
    if (not isinstance(value, list) or not value or not all(isinstance(c, int) and c >= 0 for c in value)
            or (n is not None and len(value) != n)):
        raise ConfigError(f"client profile: {where} must be a list of {n or 'some'} column indices")
    return tuple(value)


def _matrix(value, where: str) -> np.ndarray:
    m = np.asarray(value, dtype=float) if isinstance(value, list) else np.zeros(0)
    why = not_rigid(m)
    if why:
        raise ConfigError(f"client profile: {where} {why}")
    return m


def _quat(value, where: str) -> np.ndarray:
    q = np.asarray(value, dtype=float) if isinstance(value, list) else np.zeros(0)
    if q.shape != (4,) or not abs(float(np.linalg.norm(q)) - 1.0) < 1e-3:
        raise ConfigError(f"client profile: {where} must be a unit quaternion [w, x, y, z]")
    return quat_matrix(q)


def _camera(name: str, data: dict) -> CameraSpec:
    where = f"cameras.{name}."
    key = _get(data, "key", where, str)
    k = _get(data, "intrinsics", where, dict)
    try:
        intr = Intrinsics(*(float(k[f]) for f in ("fx", "fy", "cx", "cy")), int(k["width"]), int(k["height"]))
    except (KeyError, TypeError, ValueError):
        raise ConfigError(f"client profile: {where}intrinsics needs numbers fx, fy, cx, cy, width, height") from None
    if not (intr.fx > 0 and intr.fy > 0 and intr.width > 0 and intr.height > 0):
        raise ConfigError(f"client profile: {where}intrinsics needs positive focal lengths and image size")
    t = data.get("transform", {})
    if not isinstance(t, dict) or t.get("flip", "none") not in FLIPS:
        raise ConfigError(f"client profile: {where}transform.flip must be one of {', '.join(FLIPS)}")
    side = t.get("resize_with_pad")
    if side is not None and not (isinstance(side, int) and side > 0):
        raise ConfigError(f"client profile: {where}transform.resize_with_pad must be a positive size in pixels")
    fixed, carried = data.get("world_from_camera"), data.get("tool_from_camera")
    if (fixed is None) == (carried is None):
        raise ConfigError(f"client profile: {where} needs one of world_from_camera (a fixed camera) or "
                          "tool_from_camera (a wrist camera)")
    return CameraSpec(key, intr, Transform(t.get("flip", "none"), side),
                      None if fixed is None else _matrix(fixed, where + "world_from_camera"),
                      None if carried is None else _matrix(carried, where + "tool_from_camera"))


def _state(data: dict) -> StateLayout:
    where = "state."
    key = _get(data, "key", where, str)
    g = _get(data, "gripper", where, dict)
    gripper = _columns(g.get("columns"), "state.gripper.columns")
    weights = g.get("weights", [1.0] * len(gripper))
    if not (isinstance(weights, list) and len(weights) == len(gripper) and all(isinstance(w, (int, float))
                                                                              for w in weights)):
        raise ConfigError("client profile: state.gripper.weights must be one number per column")
    offset = g.get("offset", 0.0)
    if not isinstance(offset, (int, float)):
        raise ConfigError("client profile: state.gripper.offset must be a number")
    if "joints" in data:
        return StateLayout(key, None, None, "axis_angle", np.eye(3), np.eye(3), gripper,
                           tuple(float(w) for w in weights), float(offset), _columns(data["joints"], "state.joints"))
    position = _columns(_get(data, "position", where), "state.position", 3)
    r = _get(data, "rotation", where, dict)
    convention = r.get("convention")
    if convention not in CONVENTIONS:
        raise ConfigError(f"client profile: state.rotation.convention must be one of {', '.join(CONVENTIONS)}")
    cols = _columns(r.get("columns"), "state.rotation.columns", 4 if convention.startswith("quat") else 3)
    left = _quat(r.get("left", [1, 0, 0, 0]), "state.rotation.left")
    right = _quat(r.get("right", [1, 0, 0, 0]), "state.rotation.right")
    return StateLayout(key, position, cols, convention, left, right, gripper, tuple(float(w) for w in weights),
                       float(offset))


def parse_profile(data: Any, source: str = "<memory>") -> Profile:
    """A profile from a file's JSON content; `ConfigError` names the first wrong field."""
    try:
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise ConfigError(f"client profile: not a {FORMAT} file (its 'format' must be {FORMAT!r})")
        if data.get("version") != VERSION:
            raise ConfigError(f"client profile: version {data.get('version')!r}; this proxy reads version {VERSION}")
        cams = _get(data, "cameras", "", dict)
        if "base" not in cams:
            raise ConfigError("client profile: missing cameras.base (the fixed camera the scene is registered from)")
        cameras = {n: _camera(n, c) for n, c in cams.items()}
        support = _get(data, "support", "", dict)
        height = support.get("height")
        if not isinstance(height, (int, float)) or not math.isfinite(height):
            raise ConfigError("client profile: support.height must be the support plane's height in metres")
        box = data.get("hand_box", {"min": [0, 0, 0], "max": [0, 0, 0]})
        lo, hi = (np.asarray(box.get(k), float) if isinstance(box, dict) and isinstance(box.get(k), list)
                  else np.zeros(0) for k in ("min", "max"))
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo > hi):
            raise ConfigError("client profile: hand_box needs min and max, three numbers each, min <= max")
        return Profile(str(data.get("name", source)), _get(data, "prompt", "", str), _state(_get(data, "state", "",
                                                                                              dict)),
                       cameras, float(height), (lo, hi))
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def segmenter_folder(detector: str | None, client: str) -> str:
    """The fitted segmenter's folder: `detector` (``fitted:DIR``), else the preset's own
    (``presets/NAME-segmenter``); `ConfigError` where there is none."""
    if detector is not None:
        return detector.split(":", 1)[1]
    if client in PRESETS:
        folder = resources.files("proxy.derive").joinpath("presets", f"{SEGMENTERS[client]}-segmenter")
        if folder.joinpath("segmenter.json").is_file():
            return str(folder)
        raise ConfigError(f"--client {client}: this preset ships no fitted segmenter; fit one "
                          "(docs/client-profiles.md) and give --detector fitted:DIR")
    raise ConfigError(f"--client {client}: a profile file needs --detector fitted:DIR (a segmenter fitted on the "
                      "demonstrations the statistics are mined from: docs/client-profiles.md)")


def load_profile(spec: str | Path) -> Profile:
    """A preset by name (`PRESETS`) or a profile file."""
    if str(spec) in PRESETS:
        text = resources.files("proxy.derive").joinpath("presets", f"{spec}.json").read_text()
        return parse_profile(json.loads(text), str(spec))
    if not Path(spec).is_file():
        raise ConfigError(f"--client {spec}: neither a preset ({', '.join(PRESETS)}) nor a file")
    return parse_profile(read_json(spec, "--client"), str(spec))


def read_json(path: str | Path, flag: str) -> Any:
    """A JSON file's content; `ConfigError` names the option and what is wrong."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"{flag} {path}: no such file") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{flag} {path}: not JSON ({exc})") from None
