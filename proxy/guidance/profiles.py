"""Action profiles (P1): where translation, rotation and gripper sit in an action, and the
controller's command scales sigma. Profiles are data; nothing else branches on the robot."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ActionProfile:
    """A delta end-effector action layout: a[pos] translation, a[rot] rotation vector, a[grip]
    gripper, each command scaled by its sigma [m or rad per unit] and clipped to `limit`."""

    name: str
    dim: int
    pos: slice
    rot: slice
    grip: int
    pos_scale: float
    rot_scale: float
    grip_open: float
    grip_close: float
    limit: float = 1.0


PROFILES: dict[str, ActionProfile] = {
    "delta-eef": ActionProfile("delta-eef", 7, slice(0, 3), slice(3, 6), 6, 0.05, 0.5, -1.0, 1.0),
}
"""LIBERO-style 7-D delta actions under OSC: 0.05 m and 0.5 rad per unit, gripper -1 open."""
