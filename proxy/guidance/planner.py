"""The chunks the engine answers with when it does not relay the policy's: bounded transports
to a pre-contact configuration (G6; a push's over its hover altitude, U2) and to a placement
along the height profile (G7), the release, and the policy's own chunk within the demonstrated
envelope (G12). Under A5 the engine is built with `Clipped` instead: clipped residual commands,
no step bounds, gains or height profile."""

from __future__ import annotations

import numpy as np

from ..side_channel import Entity, SideChannel
from . import carry, push
from .decision import Transport
from .gains import Gains
from .margins import EXIT
from .profiles import DeltaEef
from .transport import clamp_to_envelope, plan, plan_carry, plan_line, plan_unbounded


class Planner:
    def __init__(self, profile: DeltaEef, gains: Gains, envelopes: tuple[float, float, float],
                 push_grip: float | None) -> None:
        self.profile, self.gains = profile, gains
        self.envelopes = envelopes   # G12: translation approaching, translation carrying, rotation
        self.push_grip = push_grip   # the gripper command of a push (U1; None: no push demonstrated)

    def approach(self, g: SideChannel, t: Transport, rows: int) -> np.ndarray:
        """G6 toward the pre-contact target; a push's over its hover altitude (U2)."""
        p, k = self.profile, self.gains
        if t.push:
            return push.plan_approach(g.ee_pos, g.ee_rot, t.target, rows, self.push_grip, k, p)
        return plan(g.ee_pos, g.ee_rot, t.target, rows, p.grip_open, k.s, k.s_r, k.kappa_p, k.kappa_r, p)

    def carry(self, g: SideChannel, obj: Entity, t: Transport, escort: bool, rows: int) -> tuple[np.ndarray, str]:
        """G6/G7 with the held object toward `t.place`, and what it did worth a trace line: out
        of the fixture it is in first (the shortest way, not through its walls), then along the
        class height profile and over the fixtures in the way."""
        p, k = self.profile, self.gains
        held = _held(g, obj)
        destination = t.place.name.split("/")[0]
        others = [e for e in g.entities.values() if e.kind == "fixture" and e.name != destination]
        out = None if escort else carry.way_out(obj, others, EXIT)
        if out is not None:
            chunk = plan_line(g.ee_pos, g.ee_pos + out[1], rows, p.grip_close, k.s_carry, k.kappa_p, p)
            return chunk, f"carry transport: out of {out[0]} first"
        return plan_carry(g.ee_pos, held, t.place, rows, p.grip_close, k.s_carry, k.kappa_p, p,
                          carry.obstacles(obj, others, EXIT / 2), EXIT), ""

    def release(self, rows: int) -> np.ndarray:
        chunk = np.zeros((rows, self.profile.dim))
        chunk[:, self.profile.grip] = self.profile.grip_open
        return chunk

    def clamped(self, chunk: np.ndarray, carrying: bool, clamp: bool) -> np.ndarray:
        """G12: the policy's commands within the envelope of the demonstrated commands."""
        if not clamp:
            return chunk
        approach, carry_, rot = self.envelopes
        return clamp_to_envelope(chunk, carry_ if carrying else approach, rot, self.profile)


class Clipped(Planner):
    """A5: the transports as clipped residual commands toward their goal."""

    def approach(self, g: SideChannel, t: Transport, rows: int) -> np.ndarray:
        return plan_unbounded(g.ee_pos, g.ee_rot, t.target.pos, t.target.rot, rows, self.profile.grip_open,
                              self.profile)

    def carry(self, g: SideChannel, obj: Entity, t: Transport, escort: bool, rows: int) -> tuple[np.ndarray, str]:
        goal = np.r_[t.place.object_target[:2], t.place.surface + t.place.release_height] + _held(g, obj)
        return plan_unbounded(g.ee_pos, g.ee_rot, goal, g.ee_rot, rows, self.profile.grip_close, self.profile), ""


def _held(g: SideChannel, obj: Entity) -> np.ndarray:
    """The TCP's offset from the bottom centre of the held object."""
    return g.ee_pos - np.array([obj.pos[0], obj.pos[1], obj.pos[2] - obj.half[2]])
