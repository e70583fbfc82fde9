"""The benchmark's embodiment: a floating parallel-jaw gripper driven like LIBERO's Franka.

The hand hangs from the world on three slide joints (x, y, z) and three hinges (yaw, pitch,
roll, in that order), all servoed by position actuators with joint damping and gravity
compensation, so that its motion lags the command as an arm under operational-space control
does (the demonstrations' tracking gains come out below 1). Its frame origin is the tool
centre point (TCP) between the fingertips; at zero rotation the fingers point down (-z) and
close along the world y axis.

Action (7,), in [-1, 1], at 20 Hz: delta position scaled by `POS_SCALE` [m], delta rotation
vector (world frame) scaled by `ROT_SCALE` [rad], gripper (-1 open, +1 close). As in
robosuite's OSC with delta input, each step's goal is the *current* pose plus the delta.
Grasping is by contact and friction alone.
"""

from __future__ import annotations

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

TIMESTEP = 0.002
"""Physics step [s]."""
CONTROL_HZ = 20
SUBSTEPS = int(round(1 / (CONTROL_HZ * TIMESTEP)))
POS_SCALE = 0.05
"""Metres per unit of the translation action (LIBERO's OSC scale)."""
ROT_SCALE = 0.5
"""Radians per unit of the rotation action (LIBERO's OSC scale)."""
FINGER_OPEN = 0.04
"""Travel of each finger from closed [m]; the opening is twice this."""
FINGER_SQUEEZE = 0.025
"""How far past closed the finger goal lies when the gripper closes [m]: the grip force on an
object then hardly depends on its width (the joint stops the fingers at 0 on nothing)."""
PALM_HEIGHT = 0.055
"""Height of the palm's underside above the TCP [m]."""
HOME = np.array([0.0, -0.1, 0.3])
"""Where episodes start the TCP [m]."""
WORKSPACE = (np.array([-0.45, -0.45, 0.0]), np.array([0.45, 0.45, 0.6]))
"""Slide-joint limits of the TCP [m]."""

SLIDES = ("hand/x", "hand/y", "hand/z")
HINGES = ("hand/yaw", "hand/pitch", "hand/roll")
FINGERS = ("hand/finger_l", "hand/finger_r")
DOWN = Rotation.from_euler("x", np.pi)  # maps the hand's local frame (fingers along +z) to the world


def add_to(spec: mujoco.MjSpec) -> None:
    """Add the hand, its actuators, the TCP site and the wrist camera to `spec`."""
    base = spec.worldbody.add_body(name="hand/base", pos=[0, 0, 0])
    lo, hi = WORKSPACE
    for name, axis, rng in zip(SLIDES, np.eye(3), zip(lo, hi)):
        j = base.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=list(axis), range=list(rng), damping=60.0)
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        j.armature = 0.5
    for name, axis in zip(HINGES, ((0, 0, 1), (0, 1, 0), (1, 0, 0))):
        j = base.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(axis), range=[-3.2, 3.2], damping=1.5)
        j.armature = 0.02
    base.gravcomp = 1.0
    base.mass = 1.0
    base.inertia = [0.005, 0.005, 0.005]
    base.explicitinertial = True

    palm = base.add_body(name="hand/palm")
    palm.gravcomp = 1.0
    # In the hand frame the fingers point down: the palm sits above the TCP.
    g = palm.add_geom(name="hand/palm_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.05, 0.015],
                      pos=[0, 0, PALM_HEIGHT + 0.015], rgba=[0.25, 0.25, 0.28, 1])
    g.mass = 0.3
    g = palm.add_geom(name="hand/wrist_geom", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.025, 0.03, 0],
                      pos=[0, 0, PALM_HEIGHT + 0.06], rgba=[0.85, 0.85, 0.85, 1])
    g.mass = 0.2
    g.contype = g.conaffinity = 0
    palm.add_site(name="hand/tcp", pos=[0, 0, 0], size=[0.004, 0, 0], rgba=[1, 0, 0, 0.6])
    cam = palm.add_camera(name="wrist", pos=[0.05, 0, PALM_HEIGHT + 0.02], fovy=75)
    cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    cam.alt.xyaxes = [0, 1, 0, -0.95, 0, 0.3]  # looks down past the fingers

    for name, side in zip(FINGERS, (1, -1)):
        finger = palm.add_body(name=name, pos=[0, side * 0.006, 0])
        finger.gravcomp = 1.0
        j = finger.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, side, 0], range=[0, FINGER_OPEN],
                             damping=100.0)  # about 0.15 m/s: closing takes a few control steps
        j.armature = 0.01
        g = finger.add_geom(name=f"{name}_pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.011, 0.005, 0.028],
                            pos=[0, side * 0.005, PALM_HEIGHT - 0.028], rgba=[0.15, 0.15, 0.15, 1])
        g.mass = 0.05
        g.friction = [1.6, 0.1, 0.002]  # soft pads: a wide patch resists twisting
        g.condim = 4
        g.priority = 1

    kp_lin, kp_rot, kp_finger = 1500.0, 30.0, 400.0
    for name in SLIDES:
        a = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=kp_lin)
        a.forcerange = [-150, 150]
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    for name in HINGES:
        a = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=kp_rot)
    for name in FINGERS:
        a = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=kp_finger)
        a.forcerange = [-25, 25]
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE


class HandIO:
    """Index bookkeeping for the hand in one compiled model: reads its pose, writes its goals."""

    def __init__(self, model: mujoco.MjModel) -> None:
        jid = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in SLIDES + HINGES + FINGERS]
        self.qadr = np.array([model.jnt_qposadr[j] for j in jid])
        self.vadr = np.array([model.jnt_dofadr[j] for j in jid])
        self.act = np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in SLIDES + HINGES + FINGERS]
        )
        self.tcp = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "hand/tcp")
        self.pads = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{n}_pad") for n in FINGERS}

    def pos(self, data: mujoco.MjData) -> np.ndarray:
        """TCP position, world frame [m], shape (3,)."""
        return data.qpos[self.qadr[:3]].copy()

    def rotation(self, data: mujoco.MjData) -> Rotation:
        """Tool orientation in the world (identity = fingers down, closing along y)."""
        yaw, pitch, roll = data.qpos[self.qadr[3:6]]
        return Rotation.from_euler("ZYX", [yaw, pitch, roll])

    def gripper(self, data: mujoco.MjData) -> float:
        """Finger opening [m] (0 = closed)."""
        return float(data.qpos[self.qadr[6]] + data.qpos[self.qadr[7]])

    def set_pose(self, data: mujoco.MjData, pos: np.ndarray, rot: Rotation, opening: float = 2 * FINGER_OPEN) -> None:
        """Put the hand at a pose at rest, with its goals there too (for resets)."""
        q = np.concatenate([pos, rot.as_euler("ZYX"), [opening / 2, opening / 2]])
        data.qpos[self.qadr] = q
        data.qvel[self.vadr] = 0
        data.ctrl[self.act] = q

    def apply(self, data: mujoco.MjData, action: np.ndarray) -> None:
        """Set the goals for one control step from a 7-D action (clipped to [-1, 1])."""
        a = np.clip(np.nan_to_num(np.asarray(action, dtype=np.float64)[:7]), -1.0, 1.0)
        goal_pos = np.clip(self.pos(data) + POS_SCALE * a[:3], *WORKSPACE)
        goal_rot = Rotation.from_rotvec(ROT_SCALE * a[3:6]) * self.rotation(data)
        euler = goal_rot.as_euler("ZYX")
        current = data.qpos[self.qadr[3:6]]
        euler = current + (euler - current + np.pi) % (2 * np.pi) - np.pi  # no wrap-around jumps
        finger = (FINGER_OPEN + FINGER_SQUEEZE) * (1 - a[6]) / 2 - FINGER_SQUEEZE
        data.ctrl[self.act] = np.concatenate([goal_pos, euler, [finger, finger]])
