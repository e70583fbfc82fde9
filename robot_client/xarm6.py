"""The UFACTORY xArm6 as published: its kinematics, its limits and its masses, in one place.

Two published descriptions of the same arm are kept, and the tests hold them to each other and
to the MuJoCo twin (`twin.py`) to 1e-9:

- `JOINT_ORIGINS`, the joint origins of UFACTORY's ``xarm_description`` (the URDF of
  ``xarm_ros2``): each joint's translation and roll-pitch-yaw in its parent link, every axis z;
- `DH`, UFACTORY's standard Denavit-Hartenberg table of the xArm6 (d, a, alpha, theta offset).
  The offset of joints 2 and 3 is the elbow's bend, atan(284.5 / 53.5), and a2 is the length
  of the bent upper arm, hypot(284.5, 53.5) mm.

Joint limits are never guessed: `joint_limits` reads the SDK's own table
(``xarm.core.config.x_config.XCONF.Robot.JOINT_LIMITS``) for the arm's model number, as the
controller's API does, and falls back to the URDF's limits only where the SDK is not installed
(the twin, a machine without it).

Lengths are in metres and angles in radians throughout (the SDK speaks millimetres and, unless
told otherwise, degrees: `robot_client.arm` converts at that border).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import RobotInputError

JOINTS = 6

JOINT_ORIGINS: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
    ((0.0, 0.0, 0.267), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (-math.pi / 2, 0.0, 0.0)),
    ((0.0535, -0.2845, 0.0), (0.0, 0.0, 0.0)),
    ((0.0775, 0.3425, 0.0), (-math.pi / 2, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (math.pi / 2, 0.0, 0.0)),
    ((0.076, 0.097, 0.0), (-math.pi / 2, 0.0, 0.0)),
)
"""xarm_description's joint1..joint6 origins: (xyz [m], rpy [rad]) in the parent link."""

ELBOW = math.atan2(0.2845, 0.0535)
"""[rad] The bend of the upper arm (1.3849179 rad): joint 3 sits 284.5 mm down and 53.5 mm out."""

DH: tuple[tuple[float, float, float, float], ...] = (
    # d [m], a [m], alpha [rad], theta offset [rad]
    (0.267, 0.0, -math.pi / 2, 0.0),
    (0.0, math.hypot(0.2845, 0.0535), 0.0, -ELBOW),
    (0.0, 0.0775, -math.pi / 2, ELBOW),
    (0.3425, 0.0, math.pi / 2, 0.0),
    (0.0, 0.076, -math.pi / 2, 0.0),
    (0.097, 0.0, 0.0, 0.0),
)
"""UFACTORY's standard DH table of the xArm6 (flange frame at the end)."""

URDF_LIMITS: tuple[tuple[float, float], ...] = (
    (-2 * math.pi, 2 * math.pi),
    (-2.059, 2.0944),
    (-3.927, 0.19198),
    (-2 * math.pi, 2 * math.pi),
    (-1.69297, math.pi),
    (-2 * math.pi, 2 * math.pi),
)
"""[rad] xarm_description's joint limits (the SDK's table for the arm's model number wins)."""

URDF_VELOCITY = 3.14
"""[rad/s] xarm_description's joint velocity limit."""

LINK_MASSES = (2.7, 2.38, 2.27, 1.88, 1.32, 1.34, 0.17)
"""[kg] base (link 0) and links 1..6, from xarm_description's inertials."""

GRIPPER_MASS = 0.75
"""[kg] The xArm gripper, about."""

TCP_OFFSET = 0.172
"""[m] The xArm gripper's tool centre point beyond the flange, along the flange's z."""

GRIPPER_OPEN_PULSE, GRIPPER_CLOSED_PULSE = 850, 0
"""The gripper's command range in the SDK's pulses; its drive joint is (850 - pulse) / 1000 rad."""
GRIPPER_STROKE = 0.086
"""[m] The xArm gripper's opening at 850 pulses."""


def gripper_opening(pulse: float) -> float:
    """[m] The fingers' opening for the gripper's position in pulses (850 open, 0 closed)."""
    return float(pulse) / GRIPPER_OPEN_PULSE * GRIPPER_STROKE


def gripper_pulse(command: float) -> int:
    """The pulses for the joint layout's gripper command (0 open, 1 closed; over 0.5 closes)."""
    return GRIPPER_CLOSED_PULSE if command > 0.5 else GRIPPER_OPEN_PULSE

HOME = (0.0, -0.45, -0.95, 0.0, 1.4, 0.0)
"""[rad] A home pose with the tool pointing straight down, 0.351 m in front of the base and
0.296 m over its plane (at zero the tool would be under that plane)."""


def _transform(xyz, rpy) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()   # URDF rpy: fixed axes x, y, z
    t[:3, 3] = xyz
    return t


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    return t


def fk_urdf(q) -> np.ndarray:
    """The flange's pose (4 x 4, base frame) for joint positions `q` through the URDF's joint
    origins: parent-to-child is the origin, then the rotation about z by the joint's angle."""
    q = _joints(q)
    t = np.eye(4)
    for (xyz, rpy), angle in zip(JOINT_ORIGINS, q):
        t = t @ _transform(xyz, rpy) @ _rot_z(angle)
    return t


def fk_dh(q) -> np.ndarray:
    """The flange's pose (4 x 4, base frame) through the standard DH table:
    Rz(theta) Tz(d) Tx(a) Rx(alpha) per joint."""
    q = _joints(q)
    t = np.eye(4)
    for (d, a, alpha, offset), angle in zip(DH, q):
        theta = angle + offset
        ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
        t = t @ np.array([[ct, -st * ca, st * sa, a * ct],
                          [st, ct * ca, -ct * sa, a * st],
                          [0.0, sa, ca, d],
                          [0.0, 0.0, 0.0, 1.0]])
    return t


def tcp(flange: np.ndarray, offset: float = TCP_OFFSET) -> np.ndarray:
    """The tool centre point's pose from the flange's."""
    t = np.eye(4)
    t[2, 3] = offset
    return flange @ t


DOWN = np.diag([1.0, -1.0, -1.0])
"""The flange's orientation when ReGuide's tool frame is the identity (fingers down, closing
along the world y axis)."""


def tool_frame(q) -> np.ndarray:
    """The tool centre point's pose (4 x 4) in ReGuide's tool convention for joints `q`: the
    flange's frame turned half round its x axis, the identity at `HOME`."""
    t = tcp(fk_urdf(q))
    t[:3, :3] = t[:3, :3] @ DOWN
    return t


def _joints(q) -> np.ndarray:
    q = np.asarray(q, dtype=float).reshape(-1)
    if q.shape != (JOINTS,):
        raise RobotInputError(f"the xArm6 has {JOINTS} joints; got {q.shape[0]} positions")
    return q


def joint_limits(device_type: int | None = None, serial: str | None = None) -> tuple[tuple[float, float], ...]:
    """[rad] The controller's joint limits for an xArm6 of model number `device_type` (the SDK's
    ``XArmAPI.device_type``), as the SDK picks them: arms whose serial number says 1305 or later
    (below 8500) take the ``61305`` row. With no SDK installed, or no type given, the URDF's."""
    try:
        from xarm.core.config.x_config import XCONF
    except ImportError:
        return URDF_LIMITS
    table = XCONF.Robot.JOINT_LIMITS[XCONF.Robot.Axis.XARM6]
    if serial and serial[2:6].isdigit() and 1305 <= int(serial[2:6]) < 8500:
        device_type = XCONF.Robot.Type.XARM6_X4_1305
    if device_type is None:
        device_type = XCONF.Robot.Type.XARM6_X4
    if device_type not in table:
        known = ", ".join(str(k) for k in sorted(table))
        raise RobotInputError(f"xArm6 model number {device_type}: not in the SDK's joint limit table (known: {known})")
    return tuple((float(lo), float(hi)) for lo, hi in table[device_type])
