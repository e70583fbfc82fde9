"""The arm as the control loop drives it: the real xArm6 through ``xarm.wrapper.XArmAPI``, or
the twin (`twin.TwinArm`) behind the same calls.

Mode 6 (online joint planning, ``set_servo_angle(angle=..., speed=..., wait=False)``) is the
mode used: at 10 Hz each target replans the motion from wherever the arm is, at the commanded
speed, so the controller interpolates between our ticks. Mode 1 (servo) takes each target at
full speed and wants a stream at 100 Hz or more, with our own interpolation in between: not a
fit for a policy at 10 Hz.

Errors are never cleared on our own: `start` refuses an arm with a controller error and names
it with the SDK's own meaning of the code; `recover` is the operator's explicit step.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from . import xarm6
from .errors import RobotError, RobotInputError
from .safety import SafetyLayer

log = logging.getLogger("reguide.robot.arm")

MODE_ONLINE_JOINT = 6
STATE_READY, STATE_STOP = 0, 4


class ArmError(RobotError, RuntimeError):
    """The controller refused, reported an error, or cannot be reached; the text says which."""


@dataclass(frozen=True)
class ControllerStatus:
    error: int
    warn: int

    def describe(self) -> str:
        """The codes with the SDK's own meaning of them."""
        parts = []
        try:
            from xarm.core.config.x_code import ControllerError, ControllerWarn
        except ImportError:
            ControllerError = ControllerWarn = None
        for label, code, kind in (("error", self.error, ControllerError), ("warning", self.warn, ControllerWarn)):
            if code:
                meaning = kind(code).title.get("en", "") if kind is not None else ""
                parts.append(f"controller {label} {code}" + (f" ({meaning})" if meaning else ""))
        return "; ".join(parts) or "no controller error or warning"


def open_arm(robot: str, ip: str | None = None, objects=(), realtime: bool = True):
    """The SDK object for ``--robot xarm6 --ip IP`` or ``--robot twin``."""
    if robot == "twin":
        from .twin import TwinArm

        return TwinArm(objects, realtime=realtime)
    if robot != "xarm6":
        raise RobotInputError(f"--robot {robot!r}: the robots are xarm6 and twin")
    if not ip:
        raise RobotInputError("--robot xarm6 needs --ip, the controller's address")
    from xarm.wrapper import XArmAPI

    try:
        return XArmAPI(ip, is_radian=True)
    except Exception as exc:   # the SDK raises a bare Exception when the controller does not answer
        raise ArmError(f"cannot connect to the xArm controller at {ip}: {exc}") from None


class Arm:
    """One arm (an ``XArmAPI`` or a `twin.TwinArm`) with the calls the client makes."""

    def __init__(self, sdk, safety: SafetyLayer | None = None) -> None:
        self.sdk = sdk
        self._own_safety = safety is None
        self.safety = safety or self._safety_for_model()
        self._gripper_target: float | None = None

    def _safety_for_model(self) -> SafetyLayer:
        """The safety layer on the limits of the arm's model number (known once connected;
        before that, the SDK's default xArm6 row)."""
        if not getattr(self.sdk, "connected", False):
            return SafetyLayer(xarm6.joint_limits())
        axis = getattr(self.sdk, "axis", xarm6.JOINTS)
        if axis != xarm6.JOINTS:
            raise ArmError(f"this client drives an xArm6; the controller reports {axis} axes")
        return SafetyLayer(xarm6.joint_limits(getattr(self.sdk, "device_type", None), getattr(self.sdk, "sn", None)))

    # -- reading -------------------------------------------------------------------------------

    def status(self) -> ControllerStatus:
        code, values = self.sdk.get_err_warn_code()
        if code != 0:
            raise ArmError(f"cannot read the controller's error codes (SDK code {code}: "
                           f"{'not connected' if code == -1 else 'see the SDK API codes'})")
        return ControllerStatus(int(values[0]), int(values[1]))

    def joints(self) -> np.ndarray:
        """[rad] The six joint positions."""
        code, q = self.sdk.get_servo_angle(is_radian=True)
        if code != 0:
            raise ArmError(f"cannot read the joint positions (SDK code {code})")
        return np.asarray(q[: xarm6.JOINTS], dtype=float)

    def gripper_opening(self) -> float:
        """[m] The fingers' opening, from the gripper's pulses (850 open, 0 closed)."""
        code, pulse = self.sdk.get_gripper_position()
        if code != 0 or pulse is None:
            raise ArmError(f"cannot read the gripper (SDK code {code})")
        return xarm6.gripper_opening(pulse)

    # -- starting, stopping, recovering ----------------------------------------------------------

    def start(self) -> None:
        """Configure the controller's backstops, enable the motors and enter mode 6. Refuses an
        arm with an error: clearing one is the operator's decision (`recover`)."""
        status = self.status()
        if self._own_safety:
            self.safety = self._safety_for_model()
        if status.error:
            raise ArmError(f"the arm reports {status.describe()}; check the arm, then run `reguide-robot recover`")
        if status.warn:
            log.warning("the arm reports %s", status.describe())
        for call, kwargs in self.safety.backstops().items():
            self._ok(getattr(self.sdk, call)(**kwargs), call)
        self._ok(self.sdk.motion_enable(True), "motion_enable")
        self._ok(self.sdk.set_mode(MODE_ONLINE_JOINT), "set_mode(6)")
        self._ok(self.sdk.set_state(STATE_READY), "set_state(0)")
        self._ok(self.sdk.set_gripper_enable(True), "set_gripper_enable")
        self._ok(self.sdk.set_gripper_mode(0), "set_gripper_mode")
        self._gripper_target = None

    def stop(self) -> None:
        """A clean stop: the motion is cut where the arm is and it holds there."""
        try:
            self.sdk.set_state(STATE_STOP)
        except Exception as exc:   # a stop must never raise past the caller's own cleanup
            log.error("stopping the arm failed: %s", exc)

    def recover(self) -> ControllerStatus:
        """The operator's step after an error: clear it, enable, mode 6, ready."""
        before = self.status()
        self.sdk.clean_error()
        self.sdk.clean_warn()
        self.sdk.motion_enable(True)
        self.sdk.set_mode(MODE_ONLINE_JOINT)
        self.sdk.set_state(STATE_READY)
        after = self.status()
        if after.error:
            raise ArmError(f"the error did not clear: {after.describe()}")
        return before

    # -- commanding ------------------------------------------------------------------------------

    def command(self, q_target, gripper: float | None = None) -> np.ndarray:
        """Send a joint target through the safety layer (its verdict decides what goes) and,
        where it changed, the gripper (a command over 0.5 closes). Returns the target sent."""
        q_now = self.joints()
        verdict = self.safety.check(q_now, q_target)
        sent = verdict.q
        speed = self.safety.max_speed
        self._ok(self.sdk.set_servo_angle(angle=[*map(float, sent)], speed=speed, mvacc=10 * speed,
                                          is_radian=True, wait=False), "set_servo_angle")
        if gripper is not None:
            pulse = xarm6.gripper_pulse(gripper)
            if pulse != self._gripper_target:
                self._ok(self.sdk.set_gripper_position(pulse, wait=False), "set_gripper_position")
                self._gripper_target = pulse
        return sent

    def move_to(self, q, seconds: float = 6.0, tick: float = 0.1) -> bool:
        """Go to `q` through the safety layer, tick by tick (home); True once within 1 mrad."""
        for _ in range(int(seconds / tick)):
            if np.max(np.abs(self.joints() - q)) < 1e-3:
                return True
            self.command(q)
            time.sleep(tick)
        return bool(np.max(np.abs(self.joints() - q)) < 1e-3)

    def _ok(self, code, call: str) -> None:
        if code in (0, None):
            return
        status = None
        try:
            status = self.status()
        except ArmError:
            pass
        why = "not connected" if code == -1 else f"SDK code {code}"
        extra = f"; {status.describe()}" if status is not None and (status.error or status.warn) else ""
        raise ArmError(f"{call} failed ({why}{extra})")
