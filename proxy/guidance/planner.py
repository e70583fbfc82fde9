"""The chunks the engine answers with when it does not relay the policy's: bounded transports
to a pre-contact configuration (G6) and to a placement along the height profile (G7), the
release, and the policy's own chunk within the demonstrated envelope (G12)."""

from __future__ import annotations

import numpy as np

from ..side_channel import Entity, SideChannel
from . import carry
from .ablations import Ablations
from .decision import Transport
from .margins import EXIT
from .monitors import Gains
from .profiles import DeltaEef
from .transport import clamp_to_envelope, plan, plan_carry, plan_line, plan_unbounded


class Planner:
    def __init__(self, profile: DeltaEef, gains: Gains, ablations: Ablations,
                 envelopes: tuple[float, float, float]) -> None:
        self.profile, self.gains, self.ab = profile, gains, ablations
        self.envelopes = envelopes   # G12: translation approaching, translation carrying, rotation

    def approach(self, g: SideChannel, t: Transport, rows: int) -> np.ndarray:
        """G6 toward the pre-contact target (A5: the clipped residual)."""
        p, k = self.profile, self.gains
        if self.ab.bounded:
            return plan(g.ee_pos, g.ee_rot, t.target, rows, p.grip_open, k.s, k.s_r, k.kappa_p, k.kappa_r, p)
        return plan_unbounded(g.ee_pos, g.ee_rot, t.target.pos, t.target.rot, rows, p.grip_open, p)

    def carry(self, g: SideChannel, obj: Entity, t: Transport, escort: bool, rows: int) -> tuple[np.ndarray, str]:
        """G6/G7 with the held object toward `t.place`, and what it did worth a trace line: out
        of the fixture it is in first (the shortest way, not through its walls), then along the
        class height profile and over the fixtures in the way (A5: the clipped residual)."""
        p, k = self.profile, self.gains
        held = g.ee_pos - np.array([obj.pos[0], obj.pos[1], obj.pos[2] - obj.half[2]])
        destination = t.place.name.split("/")[0]
        others = [e for e in g.entities.values() if e.kind == "fixture" and e.name != destination]
        out = None if escort or not self.ab.bounded else carry.way_out(obj, others, EXIT)
        if out is not None:
            chunk = plan_line(g.ee_pos, g.ee_pos + out[1], rows, p.grip_close, k.s_carry, k.kappa_p, p)
            return chunk, f"carry transport: out of {out[0]} first"
        if self.ab.bounded:
            return plan_carry(g.ee_pos, held, t.place, rows, p.grip_close, k.s_carry, k.kappa_p, p,
                              carry.obstacles(obj, others, EXIT / 2), EXIT), ""
        goal = np.r_[t.place.object_target[:2], t.place.surface + t.place.release_height] + held
        return plan_unbounded(g.ee_pos, g.ee_rot, goal, g.ee_rot, rows, p.grip_close, p), ""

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
