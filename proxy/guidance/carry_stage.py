"""The carry stage of the engine (a mixin of `GuidanceEngine`): destination mismatch (S5),
placement transport along the height profile (G5, G7), the escorted release that ends a
transport onto a supporting surface or its hand-back where the class is approached from the
side (G8, G11), and the completion certificates after a hand-back (G11). Geometry lives in
`carry`; state in the engine."""

from __future__ import annotations

import numpy as np

from . import carry
from .ablations import FIXED_HEIGHT
from .decision import Decision, Mode, Transport
from .grounding import Grounding
from .predict import endpoint
from .transport import plan_carry, plan_line, plan_unbounded

EXIT_MARGIN = 0.02
"""How far beyond a fixture's box a carry transport takes the held object out of it first, and
how high over a fixture in its way it carries it [m]."""


class CarryStage:
    """Methods of `GuidanceEngine` for the carry stage (they use its state and helpers)."""

    def _observe_carry(self, g: Grounding, clause, obj) -> Decision:
        t = self.transport
        if t is None:
            escort = self._certify_placement(g, clause, obj)
            if escort is not None:
                return escort
            return Decision(True, info=self._info(Mode.POLICY, "policy"))
        if not t.escort and carry.landed(t.place, obj, self.s_carry):
            release_z = t.place.surface + t.place.release_height + float(g.ee_pos[2] - (obj.pos[2] - obj.half[2]))
            self._hand_back(g, release_z, after_grasp=True)
            if not (self.ab.assist and not t.place.masked):  # masked classes (side approach) and A6: the policy places
                self._end("landed")
                self.landed_place, self.dwell, self.outside, self.prev_bottom = t.place, 0, 0, None
                return Decision(True, info=self._info(Mode.POLICY, "hand-back: one step above the release height"))
            # G11: every transport onto a supporting surface ends with the escorted release
            t.escort, t.cause = True, "escort: a transport onto a supporting surface ends with the release (G11)"
            self.event = "transport landed: escort to the release height"
        if t.escort:
            if float(obj.pos[2] - obj.half[2]) - t.place.surface <= t.place.release_height + self.eps:
                self._end("escort released")
                return Decision(
                    False,
                    self._release_chunk(),
                    self._info(Mode.TRANSPORT, "escort: release at the demonstrated height (G11)"),
                )
            return Decision(False, self._carry_chunk(g, obj, t), self._info(Mode.TRANSPORT, t.cause))
        err = float(np.linalg.norm(obj.pos[:2] - t.place.object_target[:2]))
        t.errors.append(err)
        if self._stuck(t):
            self._end("dissolved: no progress")
            return Decision(True, info=self._info(Mode.POLICY, "transport dissolved: no progress"))
        return Decision(False, self._carry_chunk(g, obj, t), self._info(Mode.TRANSPORT, t.cause))

    def _certify_placement(self, g: Grounding, clause, obj) -> Decision | None:
        """G11 after a carry hand-back, or once the policy has carried the object over its
        instructed destination (an unmasked class) itself: leaving Omega_d for n observations
        certifies a second transport; dwelling outside it within the carry radius for longer
        than the Q.95 demonstrated dwell transports it again; staying inside it without
        descending for that long starts the escort: descend to the release height over the
        target, then open."""
        if not self.ab.assist or self.ab.naive:
            return None
        p = self.landed_place
        if p is None:  # the policy carried it over the instructed destination itself: the same certificates
            dest = g.entities[clause.destination]
            cls = self.stats.cls(dest.cls or "")
            if (
                not cls
                or cls.get("masked")
                or not carry.dwelling_at(dest, float(cls.get("carry_radius") or 0.0), obj.pos[:2])
            ):
                return None
            p = self.landed_place = carry.place(dest, cls, scatter_only=self.config.acceptance == "scatter")
            self.dwell = self.outside = self.dwell_outside = 0
            self.prev_bottom = None
        bottom = float(obj.pos[2] - obj.half[2])
        inside = float(np.linalg.norm(obj.pos[:2] - p.object_target[:2])) <= p.tolerance
        descending = self.prev_bottom is not None and bottom < self.prev_bottom - self.eps
        self.prev_bottom = bottom
        dest = g.entities[clause.destination]
        cls = self.stats.cls(dest.cls or "") or {}
        limit = float(cls.get("dwell_steps") or np.inf)
        if not inside:
            self.dwell = 0
            self.outside += 1
            if self.outside >= self.n:
                self.certified = True
                self.event = "certificate: the object left the acceptance region (G11)"
            near = carry.dwelling_at(dest, float(cls.get("carry_radius") or 0.0), obj.pos[:2])
            self.dwell_outside = self.dwell_outside + self.config.replan if near else 0
            if self.dwell_outside > limit and self._may_start():  # dwelling beside it: transport again
                self.certified = True
                cause = "certificate: the object dwells outside the acceptance region (G11)"
                self._spend()
                self.transport = Transport(None, cause, place=p)
                self.landed_place, self.dwell_outside = None, 0
                self.event = "carry transport started again"
                return Decision(False, self._carry_chunk(g, obj, self.transport), self._info(Mode.TRANSPORT, cause))
            return None
        self.outside = self.dwell_outside = 0
        self.dwell = 0 if descending else self.dwell + self.config.replan
        if self.dwell > limit:
            self.transport = Transport(
                None, "escort: the object dwells over its destination (G11)", place=p, escort=True
            )
            self.landed_place = None
            self.event = "escort started"
            return Decision(
                False, self._carry_chunk(g, obj, self.transport), self._info(Mode.TRANSPORT, self.transport.cause)
            )
        return None

    def _release_chunk(self) -> np.ndarray:
        rows = self.shape[0] if self.shape else self.config.replan
        chunk = np.zeros((rows, self.profile.dim))
        chunk[:, self.profile.grip] = self.profile.grip_open
        return chunk.astype(self.dtype) if self.dtype is not None else chunk

    def _carry_chunk(self, g: Grounding, obj, t: Transport) -> np.ndarray:
        rows = self.shape[0] if self.shape else self.config.replan
        held = g.ee_pos - np.array([obj.pos[0], obj.pos[1], obj.pos[2] - obj.half[2]])
        destination = t.place.name.split("/")[0]
        others = [e for e in g.entities.values() if e.kind == "fixture" and e.name != destination]
        out = None if t.escort or not self.ab.bounded else carry.way_out(obj, others, EXIT_MARGIN)
        if out is not None:  # G6: out of the fixture it is in the shortest way first, not through its walls
            self.event = (self.event + "; " if self.event else "") + f"carry transport: out of {out[0]} first"
            chunk = plan_line(
                g.ee_pos, g.ee_pos + out[1], rows, self.profile.grip_close, self.s_carry, self.kappa_p, self.profile
            )
        elif self.ab.bounded:  # G7, and over the fixtures in the way
            chunk = plan_carry(
                g.ee_pos,
                held,
                t.place,
                rows,
                self.profile.grip_close,
                self.s_carry,
                self.kappa_p,
                self.profile,
                carry.obstacles(obj, others, EXIT_MARGIN / 2),
                EXIT_MARGIN,
            )
        else:
            goal = np.r_[t.place.object_target[:2], t.place.surface + t.place.release_height] + held
            chunk = plan_unbounded(g.ee_pos, g.ee_rot, goal, g.ee_rot, rows, self.profile.grip_close, self.profile)
        return chunk.astype(self.dtype) if self.dtype is not None else chunk

    def _carry_check(self, g: Grounding, clause, obj, finite: np.ndarray, info_extra: dict) -> Decision | None:
        """S5: a carry that commits to another destination, by heading for n consecutive
        chunks or by dwelling over it, without committing to the instructed one, starts a
        transport to the instructed placement (G5), if the grasp is stable (S5 gate)."""
        q_hat, _ = endpoint(obj.pos, g.ee_rot, finite, self.profile, self.kappa_p, self.kappa_r)
        dest = g.entities[clause.destination]
        dest_cls = self.stats.cls(dest.cls or "") or {}
        radius = float(dest_cls.get("carry_radius") or 0.0)
        instructed = carry.heading_to(dest, radius, obj.pos[:2], q_hat[:2]) or carry.dwelling_at(
            dest, radius, obj.pos[:2]
        )
        rival, dwelling = None, False
        for e in g.entities.values():
            if e.kind not in ("region", "fixture") or e.name in (clause.destination, clause.destination.split("/")[0]):
                continue
            if e.kind == "fixture" and any(x.name.startswith(e.name + "/") for x in g.entities.values()):
                continue  # its regions stand for it
            if not self._habitual_destination(e, g):
                continue
            r = float((self.stats.cls(e.cls or "") or {}).get("carry_radius") or 0.0)
            if carry.dwelling_at(e, r, obj.pos[:2]):
                rival, dwelling = e.name, True
                break
            if carry.heading_to(e, r, obj.pos[:2], q_hat[:2]):
                rival = e.name
        if not self.ab.competitors:
            rival = None
        self.verdicts = self.verdicts + 1 if rival and not instructed else 0
        info_extra["destination_referent"] = rival or ""
        stable = self.prev_gripper is not None and abs(g.gripper - self.prev_gripper) < 0.002
        self.prev_gripper = g.gripper
        if self.ab.commitment:
            wrong = rival and not instructed and (dwelling or self.verdicts >= self.n) and stable
        else:  # A3: no consecutive verdicts, no grasp gate
            wrong = bool(rival) and not instructed
        cause = None
        place_ = carry.place(dest, dest_cls) if dest_cls else None
        if place_ is not None and self.ab.commitment:
            # S5 gate: inside the demonstrated height envelope (else the floor lifts it first)
            dist = float(np.linalg.norm(obj.pos[:2] - place_.object_target[:2]))
            floor = carry.floor_height(place_, dist)
            wrong = wrong and (floor is None or float(obj.pos[2] - obj.half[2]) - place_.surface >= floor - self.eps)
        if self.ab.naive and self.decisions_in_carry == 1:
            cause = "naive transport: over the destination after the grasp (A1)"
        elif wrong:
            cause = f"wrong destination: carry {'dwells at' if dwelling else 'heads to'} {rival} (S5)"
        elif place_ is not None and g.step is not None and self.ab.commitment and not self.ab.naive:
            dist = float(np.linalg.norm(obj.pos[:2] - place_.object_target[:2]))
            since = self.carry_progress.update(g.step, dist, 0.0, 0.0, self.s_carry, self.s_r)
            if since >= int(self.stats.globals["N"]) and not carry.dwelling_at(dest, radius, obj.pos[:2]):
                self.certified = True  # G11: no progress toward the destination for N steps
                cause = f"carry: no progress toward the destination for {since} steps (G11)"
        if cause is not None and self._may_start() and (dest_cls or not self.ab.precontact):
            self._spend()
            if self.ab.precontact:
                place = carry.place(dest, dest_cls, scatter_only=self.config.acceptance == "scatter")
            else:
                place = carry.fixed_place(dest, FIXED_HEIGHT, self.s_carry)
            self.transport = Transport(None, cause, place=place)
            self.event = "carry transport started: object target " + ", ".join(f"{v:.3f}" for v in place.object_target)
            return Decision(
                False, self._carry_chunk(g, obj, self.transport), self._info(Mode.TRANSPORT, cause) | info_extra
            )
        return None

    def _floored(self, g: Grounding, clause, obj, chunk: np.ndarray) -> np.ndarray:
        """G9: while carrying, the policy's rows keep the held object over the height floor of
        the destination class (not under A6, nor for masked classes)."""
        if not self.ab.assist or self.ab.naive:
            return chunk
        dest = g.entities[clause.destination]
        cls = self.stats.cls(dest.cls or "")
        if not cls:
            return chunk
        z = self.profile.pos.start + 2
        return carry.raise_to_floor(
            chunk, obj, carry.place(dest, cls), self.kappa_p, self.profile.pos_scale, z, self.profile.limit
        )
