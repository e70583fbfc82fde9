"""The MuJoCo twin of the robot cell: an xArm6 with the xArm gripper on a table, two D435i
cameras, objects and destinations, written with `mujoco.MjSpec` from the published kinematics
(`xarm6`), and driven in real time behind the same interface as the SDK (`TwinArm`, a subset
of ``xarm.wrapper.XArmAPI`` with its signatures and return codes) and the cameras
(`TwinCamera`, the `camera.Camera` protocol).

What is faithful and what is not:
- the kinematic chain is xarm_description's joint origins exactly (the tests hold the twin's
  flange to `xarm6.fk_urdf` and `xarm6.fk_dh` to 1e-9); joint limits are the SDK's for the
  model number, masses the description's; links are capsules, not meshes;
- the controller's mode 6 (online joint planning) is modelled as a target that the setpoint
  follows at the commanded speed, replanned at every command; position actuators with gravity
  compensation track it, as the servo loop of the real controller does;
- the gripper is two slide fingers whose opening follows the SDK's pulses (850 = 86 mm open,
  0 = closed), not the real four-bar linkage;
- the controller's backstops (reduced joint range and speed, the TCP fence) raise the
  controller errors the real one raises (23, 24, 35), and the arm then stops until the operator
  clears them (`clean_error`, `motion_enable`, `set_state(0)`), as on the real arm;
- the wrist camera sits where `WRIST_MOUNT` puts it on the flange (UFACTORY publishes no
  D435i mount in xarm_description): a real cell measures its own by hand-eye calibration.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from . import xarm6
from .xarm6 import GRIPPER_STROKE

TIMESTEP = 0.002
"""[s] Physics step."""
GRIPPER_SPEED = 0.15
"""[m/s] How fast the twin's fingers move."""
D435I = {"width": 640, "height": 480, "fx": 615.0, "fy": 615.0}
"""The D435i colour stream at 640 x 480 (about 69 x 42 degrees); depth is aligned to it."""
BASE_CAMERA = ((1.15, 0.0, 0.8), (0.38, 0.0, 0.08))
"""[m] The base camera's position and the point it looks at, in the arm's base frame."""
WRIST_MOUNT = ((0.0, -0.1, 0.05), (0.0, -0.01, 0.3))
"""[m] The wrist camera's position and the point it looks at, in the flange's frame (z along
the tool): beside the gripper, looking past the fingers."""
TABLE_TOP = 0.0
"""[m] The table's surface is the base's mounting plane."""


def _quat(rpy) -> list[float]:
    x, y, z, w = Rotation.from_euler("xyz", rpy).as_quat()
    return [w, x, y, z]


def _look_at(spec_camera, pos, target) -> None:
    """Point a camera at `pos` towards `target` (MuJoCo cameras look along their -z)."""
    forward = np.subtract(target, pos, dtype=float)
    forward /= np.linalg.norm(forward)
    up_hint = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.95 else np.array([1.0, 0.0, 0.0])
    right = np.cross(forward, up_hint)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    spec_camera.pos = list(pos)
    spec_camera.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    spec_camera.alt.xyaxes = [*right, *up]


@dataclass(frozen=True)
class TwinObject:
    """A box or cylinder on the table: `size` is the box's half extents, or (radius, half height)."""

    name: str
    shape: str            # "box" or "cylinder"
    size: tuple[float, ...]
    pos: tuple[float, float]
    rgba: tuple[float, float, float, float]
    mass: float = 0.1
    fixture: bool = False  # a destination (a mat, a tray): it stays put
    yaw: float = 0.0       # [rad] about the vertical


def arm_spec(limits=None, fingers: bool = True) -> mujoco.MjSpec:
    """The xArm6 and the xArm gripper alone, as MjSpec: links ``link1..link6``, hinges
    ``joint1..joint6`` with the given limits (default: the SDK's for the X4 model), position
    actuators, the ``tcp`` site 0.172 m past the flange, the ``wrist`` camera. Without
    `fingers` the gripper has no joints: the arm the proxy's joint profile loads."""
    limits = limits or xarm6.joint_limits()
    spec = mujoco.MjSpec()
    spec.modelname = "xarm6_twin"
    spec.compiler.degree = False
    spec.option.timestep = TIMESTEP
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10
    spec.visual.global_.offwidth = D435I["width"]
    spec.visual.global_.offheight = D435I["height"]
    spec.visual.quality.shadowsize = 0
    parent = spec.worldbody.add_body(name="link_base")
    g = parent.add_geom(name="link_base/g", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.06, 0.06, 0],
                        pos=[0, 0, 0.06], rgba=[0.9, 0.9, 0.9, 1])
    g.mass = xarm6.LINK_MASSES[0]
    for k, ((xyz, rpy), (lo, hi)) in enumerate(zip(xarm6.JOINT_ORIGINS, limits), start=1):
        body = parent.add_body(name=f"link{k}", pos=list(xyz), quat=_quat(rpy))
        body.gravcomp = 1.0
        j = body.add_joint(name=f"joint{k}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], range=[lo, hi],
                           damping=8.0, armature=0.1)
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        if k < len(xarm6.JOINT_ORIGINS):   # a capsule from this joint to the next one's origin
            nxt = np.asarray(xarm6.JOINT_ORIGINS[k][0])
            length = float(np.linalg.norm(nxt))
            if length > 1e-6:
                g = body.add_geom(name=f"link{k}/g", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.045, 0, 0],
                                  fromto=[0, 0, 0, *nxt], rgba=[0.92, 0.92, 0.92, 1])
            else:
                g = body.add_geom(name=f"link{k}/g", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.05, 0, 0],
                                  rgba=[0.92, 0.92, 0.92, 1])
        else:
            g = body.add_geom(name=f"link{k}/g", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.04, 0.01, 0],
                              pos=[0, 0, -0.01], rgba=[0.3, 0.3, 0.3, 1])
        g.mass = xarm6.LINK_MASSES[k]
        g.contype, g.conaffinity = 0, 0   # links do not collide with the scene; the fingers do
        a = spec.add_actuator(name=f"joint{k}", target=f"joint{k}", trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=2000.0 if k <= 3 else 500.0, kv=0.0)
        a.ctrlrange = [lo, hi]
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        parent = body
    _add_gripper(spec, parent, fingers)
    return spec


def _add_gripper(spec: mujoco.MjSpec, flange: mujoco.MjsBody, fingers: bool = True) -> None:
    palm = flange.add_body(name="gripper")
    palm.gravcomp = 1.0
    g = palm.add_geom(name="gripper/palm", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.045, 0.055],
                      pos=[0, 0, 0.055], rgba=[0.2, 0.2, 0.2, 1])
    g.mass = xarm6.GRIPPER_MASS - 0.1
    g.contype, g.conaffinity = 0, 0
    # The site's frame is ReGuide's tool convention (identity: fingers down, closing along the
    # world y axis): the flange turned half round its x axis, so that it is the identity at HOME.
    tcp = palm.add_site(name="tcp", pos=[0, 0, xarm6.TCP_OFFSET], quat=[0, 1, 0, 0], size=[0.004, 0, 0],
                        rgba=[1, 0, 0, 0.6])
    tcp.group = 5   # never in the cameras' images
    cam = palm.add_camera(name="wrist", fovy=_fovy())
    _look_at(cam, *WRIST_MOUNT)
    if not fingers:
        return
    for name, side in (("finger_left", 1), ("finger_right", -1)):
        finger = palm.add_body(name=name)
        finger.gravcomp = 1.0
        j = finger.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, side, 0],
                             range=[0, GRIPPER_STROKE / 2], damping=60.0, armature=0.01)
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        g = finger.add_geom(name=f"{name}/pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.012, 0.006, 0.025],
                            pos=[0, side * 0.006, xarm6.TCP_OFFSET - 0.01], rgba=[0.15, 0.15, 0.15, 1])
        g.mass = 0.05
        g.friction = [1.6, 0.1, 0.002]
        g.condim = 4
        g.priority = 1
        a = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=300.0)
        a.forcerange = [-20, 20]
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE


def _fovy() -> float:
    return math.degrees(2 * math.atan(D435I["height"] / 2 / D435I["fy"]))


def cell_spec(objects: tuple[TwinObject, ...] = (), limits=None) -> mujoco.MjSpec:
    """The robot cell: the arm, the table, the base camera and `objects`."""
    spec = arm_spec(limits)
    world = spec.worldbody
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.6, 0.6, 0.6]
    table = world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.6, 0.6, 0.02],
                           pos=[0.45, 0, TABLE_TOP - 0.02], rgba=[0.72, 0.62, 0.5, 1])
    table.friction = [1.0, 0.01, 0.001]
    world.add_light(name="key", pos=[0.5, -0.5, 1.6], dir=[0, 0.3, -1], diffuse=[0.5, 0.5, 0.5], castshadow=False)
    cam = world.add_camera(name="base", fovy=_fovy())
    _look_at(cam, *BASE_CAMERA)
    for o in objects:
        height = o.size[2] if o.shape == "box" else o.size[1]
        body = world.add_body(name=o.name, pos=[*o.pos, TABLE_TOP + height],
                              quat=[math.cos(o.yaw / 2), 0, 0, math.sin(o.yaw / 2)])
        if not o.fixture:
            body.add_freejoint(name=f"{o.name}/joint")
        g = body.add_geom(name=f"{o.name}/g", rgba=list(o.rgba))
        if o.shape == "box":
            g.type, g.size = mujoco.mjtGeom.mjGEOM_BOX, list(o.size)
        else:
            g.type, g.size = mujoco.mjtGeom.mjGEOM_CYLINDER, [o.size[0], o.size[1], 0]
        g.mass = o.mass
        g.friction = [1.0, 0.01, 0.001]
    return spec


@dataclass
class _Controller:
    """The controller's state as the SDK reports it."""

    mode: int = 0
    state: int = 4            # 4: stopped until enabled and set to ready, as after power-on
    enabled: bool = False
    error: int = 0
    warn: int = 0
    target: np.ndarray | None = None
    speed: float = 0.0        # [rad/s] of the current mode-6 motion
    gripper_target: float = GRIPPER_STROKE
    gripper_enabled: bool = False
    reduced: bool = False
    fence: bool = False
    reduced_range: list | None = None       # [lo, hi] per joint [rad]
    reduced_speed: float | None = None      # [rad/s]
    tcp_boundary: list | None = None        # [x_max, x_min, y_max, y_min, z_max, z_min] [m]
    tcp_offset: list = field(default_factory=lambda: [0.0] * 6)
    tcp_load: tuple = (0.0, (0.0, 0.0, 0.0))


class TwinArm:
    """The twin's arm behind the SDK's interface. Physics runs in real time in a thread once
    `connect()` is called (the constructor connects unless `do_not_open`); angles are radians
    when `is_radian` (as ``XArmAPI(..., is_radian=True)``), lengths millimetres, as the SDK's.

    `model`/`data` are the twin's MuJoCo state, shared under `lock` with the cameras."""

    device_type = 6
    axis = xarm6.JOINTS
    sn = "TWIN0000000000"
    version = "twin"

    def __init__(self, objects: tuple[TwinObject, ...] = (), home=xarm6.HOME, is_radian: bool = True,
                 do_not_open: bool = False, realtime: bool = True) -> None:
        self.limits = xarm6.joint_limits(self.device_type)
        self.model = cell_spec(objects, self.limits).compile()
        self.data = mujoco.MjData(self.model)
        self.lock = threading.RLock()
        self.is_radian, self.realtime = is_radian, realtime
        self._ctl = _Controller()
        self._q_adr = np.array([self.model.jnt_qposadr[self._jid(f"joint{k}")] for k in range(1, 7)])
        self._fingers = np.array([self.model.jnt_qposadr[self._jid(n)] for n in ("finger_left", "finger_right")])
        self._tcp = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self._setpoint = np.asarray(home, dtype=float).copy()
        self.data.qpos[self._q_adr] = self._setpoint
        self.data.qpos[self._fingers] = GRIPPER_STROKE / 2
        self.data.ctrl[:6] = self._setpoint
        self.data.ctrl[6:8] = GRIPPER_STROKE / 2
        mujoco.mj_forward(self.model, self.data)
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self.connected = False
        if not do_not_open:
            self.connect()

    def _jid(self, name: str) -> int:
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)

    # -- connection and the physics thread ---------------------------------------------------

    def connect(self, *_, **__) -> None:
        self.connected = True
        if self.realtime and self._thread is None:
            self._running.set()
            self._thread = threading.Thread(target=self._run, name="twin-physics", daemon=True)
            self._thread.start()

    def disconnect(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2)
            self._thread = None
        self.connected = False

    def _run(self) -> None:
        start, steps = time.monotonic(), 0
        while self._running.is_set():
            self.advance(0.01)
            steps += 1
            lag = start + steps * 0.01 - time.monotonic()
            if lag > 0:
                time.sleep(lag)
            elif lag < -0.5:   # fell behind (a loaded machine): keep real time, not catch up
                start, steps = time.monotonic(), 0

    def advance(self, seconds: float) -> None:
        """Run the controller and the physics for `seconds` (the thread calls this in real time;
        a test without the thread may call it itself)."""
        with self.lock:
            for _ in range(max(1, int(round(seconds / TIMESTEP)))):
                self._servo(TIMESTEP)
                mujoco.mj_step(self.model, self.data)

    def _servo(self, dt: float) -> None:
        c = self._ctl
        if c.target is not None and c.state == 0 and not c.error:
            step = c.target - self._setpoint
            limit = c.speed * dt
            scale = min(1.0, limit / max(float(np.max(np.abs(step))), 1e-12))
            self._setpoint = self._setpoint + step * scale
        self.data.ctrl[:6] = self._setpoint
        half = c.gripper_target / 2 if c.gripper_enabled else self.data.ctrl[6]
        self.data.ctrl[6:8] += np.clip(half - self.data.ctrl[6:8], -GRIPPER_SPEED * dt / 2, GRIPPER_SPEED * dt / 2)
        if c.reduced and c.fence and c.tcp_boundary is not None and not c.error:
            x, y, z = self.data.site_xpos[self._tcp]
            x_max, x_min, y_max, y_min, z_max, z_min = c.tcp_boundary
            if not (x_min <= x <= x_max and y_min <= y <= y_max and z_min <= z <= z_max):
                self._fault(35)

    def _halt(self) -> None:
        """Stop where the arm is (state 4): the motion's target dropped, the setpoint held."""
        self._ctl.state, self._ctl.target = 4, None
        self._setpoint = self.data.qpos[self._q_adr].copy()

    def _fault(self, code: int) -> None:
        """A controller error: the arm stops where it is and waits for the operator."""
        self._ctl.error = code
        self._halt()

    def _radians(self, values, is_radian: bool | None) -> np.ndarray:
        """Angles of a call in radians (the call's `is_radian`, else the API's default)."""
        v = np.asarray(values, dtype=float)
        return v if (self.is_radian if is_radian is None else is_radian) else np.radians(v)

    # -- the SDK's interface -------------------------------------------------------------------

    def motion_enable(self, enable: bool = True, servo_id=None) -> int:
        with self.lock:
            self._ctl.enabled = bool(enable)
            if not enable:
                self._halt()
        return 0

    def set_mode(self, mode: int = 0, **_) -> int:
        with self.lock:
            self._ctl.mode, self._ctl.target = int(mode), None
        return 0

    def set_state(self, state: int = 0) -> int:
        with self.lock:
            c = self._ctl
            if state == 0 and (c.error or not c.enabled):
                return 1 if c.error else 0   # the SDK's code 1: the controller has an error
            if state in (3, 4):
                self._halt()
            c.state = int(state)
        return 0

    def get_state(self) -> tuple[int, int]:
        return 0, self._ctl.state

    @property
    def mode(self) -> int:
        return self._ctl.mode

    @property
    def state(self) -> int:
        return self._ctl.state

    @property
    def error_code(self) -> int:
        return self._ctl.error

    @property
    def warn_code(self) -> int:
        return self._ctl.warn

    @property
    def has_error(self) -> bool:
        return self._ctl.error != 0

    def set_servo_angle(self, servo_id=None, angle=None, speed=None, mvacc=None, mvtime=None, relative=False,
                        is_radian=None, wait=False, timeout=None, radius=None, **_) -> int:
        """Mode 6: replan towards `angle` at `speed` from wherever the arm is."""
        with self.lock:
            c = self._ctl
            if not self.connected:
                return -1
            if c.error:
                return 1
            if c.state != 0 or c.mode not in (0, 6):
                return 9   # the SDK's code 9: not ready to move
            q = self._radians(angle, is_radian).reshape(-1)[: self.axis]
            if not np.all(np.isfinite(q)):
                self._ctl.warn = 12
                return 12
            limits = c.reduced_range if c.reduced and c.reduced_range else self.limits
            if any(v < lo - 1e-3 or v > hi + 1e-3 for v, (lo, hi) in zip(q, limits)):
                self._fault(23)
                return 1
            v = float(self._radians(1.0 if speed is None else speed, is_radian))
            if c.reduced and c.reduced_speed is not None and v > c.reduced_speed + 1e-9:
                self._fault(24)
                return 1
            c.target, c.speed = q, v
        return 0

    def get_servo_angle(self, servo_id=None, is_radian=None, is_real=False) -> tuple[int, list[float]]:
        radian = self.is_radian if is_radian is None else is_radian
        with self.lock:
            q = self.data.qpos[self._q_adr].copy()
        q = q if radian else np.degrees(q)
        return 0, [*map(float, q), 0.0]   # the SDK reports 7 values; the xArm6's 7th is 0

    def get_position(self, is_radian=None) -> tuple[int, list[float]]:
        """The TCP pose: x, y, z [mm], roll, pitch, yaw (the SDK's convention)."""
        radian = self.is_radian if is_radian is None else is_radian
        with self.lock:
            pos = self.data.site_xpos[self._tcp] * 1000.0
            rpy = Rotation.from_matrix(self.data.site_xmat[self._tcp].reshape(3, 3)).as_euler("xyz")
        return 0, [*map(float, pos), *map(float, rpy if radian else np.degrees(rpy))]

    def set_gripper_enable(self, enable: bool, **_) -> int:
        self._ctl.gripper_enabled = bool(enable)
        return 0

    def set_gripper_mode(self, mode: int, **_) -> int:
        return 0

    def set_gripper_speed(self, speed, **_) -> int:
        return 0

    def set_gripper_position(self, pos, wait=False, speed=None, auto_enable=False, timeout=None, **_) -> int:
        if auto_enable:
            self._ctl.gripper_enabled = True
        if not self._ctl.gripper_enabled:
            return 0
        with self.lock:
            self._ctl.gripper_target = xarm6.gripper_opening(np.clip(pos, 0, xarm6.GRIPPER_OPEN_PULSE))
        return 0

    def get_gripper_position(self, **_) -> tuple[int, float]:
        with self.lock:
            opening = float(np.sum(self.data.qpos[self._fingers]))
        return 0, opening / GRIPPER_STROKE * xarm6.GRIPPER_OPEN_PULSE

    def get_err_warn_code(self, show=False, lang="en") -> tuple[int, list[int]]:
        return 0, [self._ctl.error, self._ctl.warn]

    def clean_error(self) -> int:
        with self.lock:
            self._ctl.error = 0
        return 0

    def clean_warn(self) -> int:
        self._ctl.warn = 0
        return 0

    def emergency_stop(self) -> int:
        with self.lock:
            self._halt()
        return 0

    def set_reduced_joint_range(self, joint_range, is_radian=None) -> int:
        r = self._radians(joint_range, is_radian)
        self._ctl.reduced_range = [tuple(r[2 * k:2 * k + 2]) for k in range(self.axis)]
        return 0

    def set_reduced_max_joint_speed(self, speed, is_radian=None) -> int:
        self._ctl.reduced_speed = float(self._radians(speed, is_radian))
        return 0

    def set_reduced_tcp_boundary(self, boundary) -> int:
        self._ctl.tcp_boundary = [float(b) / 1000.0 for b in boundary]
        return 0

    def set_fence_mode(self, on) -> int:
        self._ctl.fence = bool(on)
        return 0

    def set_reduced_mode(self, on) -> int:
        self._ctl.reduced = bool(on)
        return 0

    def set_tcp_offset(self, offset, is_radian=None, wait=True, **_) -> int:
        self._ctl.tcp_offset = [float(v) for v in offset]
        return 0

    def set_tcp_load(self, weight, center_of_gravity, wait=False, **_) -> int:
        self._ctl.tcp_load = (float(weight), tuple(float(v) for v in center_of_gravity))
        return 0

    def set_collision_sensitivity(self, value, wait=True) -> int:
        return 0

    # -- what only the twin can tell ---------------------------------------------------------

    def flange(self) -> np.ndarray:
        """The flange's pose (4 x 4, base frame) in the simulation."""
        with self.lock:
            bid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "link6")
            t = np.eye(4)
            t[:3, :3] = self.data.xmat[bid].reshape(3, 3)
            t[:3, 3] = self.data.xpos[bid]
        return t
