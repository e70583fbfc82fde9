"""The side channel of one session derived from what the client sends (images, state, prompt)
and the client profile: the derivation stage of a session whose client sends no ``reguide/*``
key.

Per observation (`Derivation.observe`), on the event loop and in well under a millisecond once
the scene is registered:

1. the tool pose and finger opening from the state vector (`profile.Profile.tool_pose`);
2. the episode from the session itself (`episodes`): a new one resets the scene;
3. the prompt's clauses (`perception.language`, cached per prompt): a prompt that cannot be
   parsed gives a pass-through whose cause says why;
4. the scene: at an episode's first observation the base image is registered in a worker
   process (`grounding.Workers`, the observation waits for it, other sessions do not), and the
   clauses' phrases resolved to what it found (`perception.monocular.resolve`; where nothing
   matches, the observations pass through saying why, and the registration is tried again
   every `RETRY_EVERY` observations; an instance of a fixture the statistics know only as a
   destination area, with no body, is left out unless a clause names it: `_bodiless`);
   afterwards the held object moves with the tool
   (`perception.track.Reach`, `lets_go`; a close within reach of several objects, or beside an
   instructed one near the hand, takes an instructed one; what the closed fingers hold is drawn
   in until the TCP is on its side, `_drawn_in`; once the hand has lifted it, a fresh
   registration that still finds it where it rested, within `MISSED`, says the grasp missed,
   and the hand holds another object within reach at the grasp that left its place, else
   nothing: `Scene._beside`), and after the hand lets go, or while it is near an object it does
   not hold, or has closed on one and not lifted it (`RESTING`), the base image is registered
   again in the background, one view at a time, each but the one after letting go only near the
   hand (`Scene.around`), its result taken at a later observation (each instance moves to the
   nearest instance of its label found within the gate `perception.refine.GATES`, unless the
   hand was over it, standing where that one stands at its own height; a held object that
   still rests takes its offset in the hand anew);
5. the `SideChannel`: every instance an entity (its box from its solid and yaw, its shape
   descriptor; a fixture's destination areas from the statistics' fixture geometry), the
   clauses naming them, ``step`` counted in control steps.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import replace

import numpy as np

from perception.camera import matrix_quat
from perception.errors import GroundingError
from perception.language import ParsedClause, Vocabulary, parse
from perception.monocular import Around, Found
from perception.refine import GATES
from perception.segment import Plane
from perception.segmenter import UNKNOWN
from perception.track import NEAR, OVER, Hold, Reach, in_grasp_box, lets_go, lifted, pushed_along, turned_half
from stats.model import Clause
from stats.schema import Shape, Stats

from ..side_channel import Entity, SideChannel
from .episodes import Episodes
from .grounding import Workers
from .profile import Profile
from .steps import Blocked, Ready, Waiting

MISSED = 0.03
"""[m] Once the hand holding an object has lifted it (`perception.track.lifted`), a fresh
registration that still finds an instance of its label this near where it rested says the grasp
missed: the fingers closed beside it or over it. A held object seen from the base camera is
registered standing on the table, so it comes out farther from its rest than this by about its
lift, and partly cut out with the hand."""
RESTING = 0.01
"""[m] A hand that has closed on an object and whose TCP is within this of its height at the
grasp has not lifted it: the object still stands on the table, where a base view registers it
truly. Such a view gives the held object its offset in the hand anew: a rim grasp of a bowl
drags it 2-3 cm while the fingers close, and an offset taken from where it rested before would
carry that error to the destination (v10 on A3: the bowl held 3.5 cm off its estimate, hung on
the drawer's wall). Any higher, and the fingers may have lifted it with the hand: the base view
then places it on the table, about 1.2 times its lift farther along the camera's ray."""
RETRY_EVERY = 10
"""An episode whose registration found no referent tries again after this many observations
(the hand may have hidden it); in between its observations pass through, saying why."""


def _apart(a: np.ndarray, b: np.ndarray) -> float:
    """[m] The horizontal distance of two points (plain floats: on every replan)."""
    return math.hypot(float(a[0]) - float(b[0]), float(a[1]) - float(b[1]))


def _standing_as(f: Found, g: Found) -> Found:
    """`f` where a fresh registration's instance `g` stands: `g`'s place and yaw, its foot on
    the plane where `g`'s is, at `f`'s own height. An object fitted again as its type at the
    first registration comes out of later ones unlabelled, with a solid measured from its
    segment (a milk carton's, 5 mm tall where the carton is 13 cm); its centre taken at that
    solid's height sank the carton's box into the table, and the hand holding it was never at
    it (LIBERO's D4)."""
    pos = g.pos.copy()
    pos[2] += f.solid.half[2] - g.solid.half[2]
    return replace(f, pos=pos, yaw=g.yaw)


def _in_hand(f: Found, tool: np.ndarray) -> tuple[np.ndarray, float]:
    """`f`'s offset in the frame of the hand at `tool` (4 x 4) that holds it, and its yaw less
    the hand's. What closed fingers hold lies between them: where the TCP is beside `f`'s
    footprint (a rim grasp of a bowl; an estimate that lags an object the closing fingers drag),
    `f` is drawn toward it until the TCP is on its side (`_drawn_in`)."""
    rot = tool[:3, :3]
    return rot.T @ (_drawn_in(f, tool[:3, 3]) - tool[:3, 3]), f.yaw - math.atan2(rot[1, 0], rot[0, 0])


def _drawn_in(f: Found, tcp: np.ndarray) -> np.ndarray:
    """`f`'s centre moved horizontally by as much as the TCP lies outside its footprint (a disc
    of its larger half-width for a round solid, else its box turned by its yaw), toward it. v10
    closes on A3's bowl 5.5 cm from its centre, its rim between the fingers, and drags it 3 cm
    as they close; carried from the views before they closed, which lagged by 1-3 cm, the bowl
    so drawn in was 4-6 mm from the simulator's in three traced episodes."""
    hx, hy = float(f.solid.half[0]), float(f.solid.half[1])
    d = np.asarray(tcp[:2], dtype=float) - f.pos[:2]
    if f.solid.round_:
        r, length = max(hx, hy), float(np.hypot(*d))
        shift = d * (1.0 - r / length) if length > r else np.zeros(2)
    else:
        c, s = math.cos(f.yaw), math.sin(f.yaw)
        u, v = c * d[0] + s * d[1], -s * d[0] + c * d[1]   # the TCP in the box's frame
        du, dv = u - min(max(u, -hx), hx), v - min(max(v, -hy), hy)
        shift = np.array([c * du - s * dv, s * du + c * dv])
    return np.r_[f.pos[:2] + shift, f.pos[2]]


class Scene:
    """The instances of one episode and the clauses' referents among them."""

    def __init__(self, found: list[Found], clauses: tuple[ParsedClause, ...], referents: list[tuple[str, str]]
                 ) -> None:
        self.found = {f.name: f for f in found}
        self.clauses, self.referents = clauses, referents
        self.pushed = {o for (o, _), c in zip(referents, clauses) if c.relation == "push_toward"}
        self.instructed = {o for o, _ in referents} - self.pushed
        self.hold: Hold | None = None
        self.reach = Reach()
        self.look = False   # the hand has just let go: register again at once
        self.tcp: np.ndarray | None = None   # at the observation before
        self.checking: np.ndarray | None = None   # where the held object rested, while a view checks the grasp

    def carry(self, tool: np.ndarray, opening: float) -> None:
        """The held object moves with the hand; a grasp begins and ends as `perception.track`'s;
        a pushed object the hand is in contact with moves by its advance (`pushed_along`)."""
        tcp, rot = tool[:3, 3], tool[:3, :3]
        before, self.tcp = self.tcp, tcp.copy()
        if before is not None:
            for name in self.pushed:
                f = self.found[name]
                moved = pushed_along(f.pos, turned_half(np.asarray(f.solid.half), f.yaw), before, tcp)
                if moved is not None:
                    self.found[name] = replace(f, pos=moved)
        hand_yaw = math.atan2(rot[1, 0], rot[0, 0])
        if self.hold is not None:
            if lets_go(opening, self.hold.narrowest):
                self.hold, self.look = None, True
                return
            h = self.hold
            h.narrowest = min(h.narrowest, opening)
            f = self.found[h.name]
            self.found[h.name] = replace(f, pos=tcp + rot @ h.offset, yaw=hand_yaw + h.dyaw)
            return
        graspable = [f for f in self.found.values() if f.kind == "object" and f.name not in self.pushed]
        for f in graspable:
            half = np.asarray(f.solid.half)
            if self.reach.grasps(f.name, tcp, opening, f.pos, turned_half(half, f.yaw), 2 * min(half[0], half[1])):
                within = [g for g in graspable
                          if g is f or in_grasp_box(tcp, g.pos, turned_half(np.asarray(g.solid.half), g.yaw))]
                # an instructed object near the hand may be in the fingers though its estimate lags (the closing
                # fingers drag it)
                taken = {g.name for g in within}
                within += [g for g in graspable
                           if g.name in self.instructed and g.name not in taken and self._near(g, tcp)]
                # the fingers closed where they could hold either: an instructed object first (the lift check decides)
                f = next((g for g in within if g.name in self.instructed), f)
                self.hold = Hold(f.name, *_in_hand(f, tool), opening, f.pos.copy(), float(tcp[2]), tcp[:2].copy(),
                                 tuple(g.name for g in within if g is not f), tool.copy())
                return

    def wants_view(self, tcp: np.ndarray) -> bool:
        """A fresh registration is due (asked once the one before is back): the hand has just let
        go, or it has lifted what it holds (once: did the grasp miss?), or it has closed on one it
        has not lifted yet (`resting`: the drag goes on), or it is near an object it does not hold."""
        return self.look or self._lift_check(tcp) or self.resting(tcp) or (self.hold is None and self.near(tcp))

    def around(self, tcp: np.ndarray, plane: Plane) -> Around | None:
        """Where the view now due looks: after the hand let go, the whole image; else at the
        objects near the hand, and for the lift check also where the held object rested: the
        segments within `perception.track.NEAR` of the TCP's foot on the plane, or of the rest
        (`perception.monocular.touches`). Those take a third of the whole image's time, and come
        back while the hand is still about where they were taken: v10 on A3 closes on the bowl's
        rim while dragging it 3 cm, and a whole view taken as the fingers began to close came
        back 6 observations later, the bowl's estimate 2.4 cm behind it."""
        if self.look:
            return None
        points = [tcp] if self.checking is None else [tcp, self.checking]
        return np.array([[p[0], p[1], plane.a * p[0] + plane.b * p[1] + plane.c] for p in points]), NEAR

    def resting(self, tcp: np.ndarray) -> bool:
        """The held object still stands where a base view sees it: the lift check has not run and
        the TCP is within `RESTING` of its grasp height."""
        h = self.hold
        return h is not None and h.rest is not None and tcp[2] <= h.grasp_z + RESTING

    @staticmethod
    def _over(f: Found, tcp: np.ndarray) -> bool:
        """The TCP is over `f`'s footprint grown by `perception.track.OVER`: the hand hides it."""
        (x, y), (cx, cy) = tcp[:2].tolist(), f.pos[:2].tolist()
        return abs(x - cx) <= f.solid.half[0] + OVER and abs(y - cy) <= f.solid.half[1] + OVER

    def _lift_check(self, tcp: np.ndarray) -> bool:
        h = self.hold
        if h is None or h.rest is None or not lifted(h, tcp, 2 * self.found[h.name].solid.half[2]):
            return False
        self.checking, h.rest = h.rest, None   # checked once, by the view now asked for
        return True

    def near(self, tcp: np.ndarray) -> bool:
        """The hand is near an object it does not hold (it may be moving it)."""
        return any(f.kind == "object" and (self.hold is None or f.name != self.hold.name) and self._near(f, tcp)
                   for f in self.found.values())

    @staticmethod
    def _near(f: Found, tcp: np.ndarray) -> bool:
        """The TCP is within `perception.track.NEAR` of `f`'s side and no higher than that over its top."""
        half = f.solid.half
        return _apart(tcp, f.pos) <= max(half[:2]) + NEAR and tcp[2] <= f.pos[2] + half[2] + NEAR

    def update(self, found: list[Found], tool: np.ndarray) -> None:
        """A fresh registration, of a view taken with the tool at `tool` (4 x 4): each instance
        (not held, not under the hand unless pushed) moves to the nearest of its label within its
        gate (an object, where none has its label, to the nearest instance of none); a held object
        that was still `resting` takes the instance so found and its offset in the hand from it."""
        tcp = tool[:3, 3]
        held = self.hold.name if self.hold is not None else None
        if held is not None and self.resting(tcp):   # not the lift check's view: that one has cleared the rest
            f, h = self.found[held], self.hold
            g = self._match(f, found)
            if g is not None:
                f = self.found[held] = _standing_as(f, g)
                (h.offset, h.dyaw), h.rest, h.tool = _in_hand(f, tool), f.pos.copy(), tool.copy()
            beside = h.beside   # the hand may hold one of these instead: each placed as the fingers close
        else:
            beside = ()
        rest, self.checking = self.checking, None
        if held is not None and rest is not None:   # the view of the lift check
            f = self.found[held]
            g = self._still(f, rest, found)
            if g is not None:   # still where it rested: the grasp missed it
                self.found[held] = _standing_as(f, g)
                self.hold = self._beside(self.hold, found)
                held = self.hold.name if self.hold is not None else None
        for name, f in list(self.found.items()):
            # a pushed object stays in view beside the hand, the fit counting it hidden
            if name == held or (name not in self.pushed and name not in beside and self._over(f, tcp)):
                continue
            g = self._match(f, found)
            if g is not None:
                self.found[name] = _standing_as(f, g)
                if name in beside:
                    self.hold.seen[name] = tool.copy()

    @staticmethod
    def _still(f: Found, rest: np.ndarray, found: list[Found]) -> Found | None:
        """The instance of a fresh registration that shows `f` still within `MISSED` of `rest`."""
        same = [g for g in found if g.label == f.label or (g.label == UNKNOWN and f.kind == "object")]
        near = [g for g in same if _apart(g.pos, rest) <= MISSED]
        return min(near, key=lambda g: _apart(g.pos, rest)) if near else None

    def _beside(self, missed: Hold, found: list[Found]) -> Hold | None:
        """After a grasp that missed the object it was taken for: the hand holds another whose
        grasp box held the TCP at the grasp, or an instructed one near it then (`Hold.beside`),
        and that the lift check's view no longer sees where it rested (a rim grasp of a bowl
        beside a box: the fingers closed between the two, on the bowl's wall), at its offset from
        the tool of the last resting view that placed it (`Hold.seen`), else of the grasp; else
        nothing."""
        for name in missed.beside:
            g = self.found[name]
            if self._still(g, g.pos, found) is None:
                tool = missed.seen.get(name, missed.tool)
                return Hold(name, *_in_hand(g, tool), missed.narrowest, None, missed.grasp_z, missed.grasp_xy, (), tool)
        return None

    @staticmethod
    def _match(f: Found, found: list[Found]) -> Found | None:
        """The instance of a fresh registration `f` moves to: the nearest of its label within its
        gate (`GATES`); an object the resolution fitted again as its type may come out of a fresh
        registration unlabelled, so for an object where none has its label, the nearest of none."""
        same = ([g for g in found if g.label == f.label]
                or [g for g in found if g.label == UNKNOWN and f.kind == "object"])
        if not same:
            return None
        g = min(same, key=lambda g: _apart(g.pos, f.pos))
        return g if _apart(g.pos, f.pos) <= GATES[f.kind] else None


class Derivation:
    """The derivation stage of one session (see the module's docstring)."""

    def __init__(self, profile: Profile, stats: Stats, vocabulary: Vocabulary, workers: Workers, session: int,
                 replan: int) -> None:
        self.profile, self.stats, self.vocabulary, self.workers = profile, stats, vocabulary, workers
        self.replan = replan
        g = stats.globals
        self.episodes = Episodes(session, max(g.step_approach, g.step_carry), replan)
        self.plane = Plane(0.0, 0.0, profile.support_height)
        self.camera = profile.camera("base")   # a fixed camera: the same for every observation
        self._entities: dict[str, tuple[Found, list[Entity]]] = {}   # per instance, its entities while it rests
        self.scene: Scene | None = None
        self.episode = ""
        self.requests = 0          # observations of this episode
        self._parsed: dict[str, tuple[ParsedClause, ...] | GroundingError] = {}
        self._view: asyncio.Future | None = None   # a registration in the background
        self._view_tool = np.eye(4)                 # the tool pose when its image was taken
        self._failed: str | None = None             # why this episode's registration gave no scene
        self._failed_at = 0                         # at which observation of the episode
        self._last: SideChannel | None = None       # the side channel derived last

    def observe(self, obs: dict) -> Ready | Blocked | Waiting:
        p = self.profile
        prompt = obs.get(p.prompt)
        if not isinstance(prompt, str):
            return Blocked(f"no derived guidance: the observation has no {p.prompt!r} string")
        try:
            if p.state.joints is not None:
                return Blocked("no derived guidance: a joint-state profile needs the tool pose from --robot-model, "
                               "which this proxy does not derive yet")
            pos, rot, opening = p.tool_pose(obs.get(p.state.key, np.zeros(0)))
        except ValueError as exc:
            return Blocked(f"no derived guidance: {exc}")
        boundary = self.episodes.observe(prompt, pos)
        if boundary.new:
            self.scene, self.episode, self.requests, self._failed = None, boundary.episode, 0, None
            self._view, self._entities = None, {}
        self.requests += 1
        clauses = self._clauses(prompt)
        if isinstance(clauses, GroundingError):
            return Blocked(f"no derived guidance: {clauses}")
        tool = np.eye(4)
        tool[:3, :3], tool[:3, 3] = rot, pos
        if self.scene is None:
            if self._failed is not None and self.requests - self._failed_at < RETRY_EVERY:
                return Blocked(self._failed)
            image = obs.get(p.cameras["base"].key)
            if not isinstance(image, np.ndarray) or image.ndim != 3:
                return Blocked(f"no derived guidance: no {p.cameras['base'].key!r} image")
            image = p.image("base", image)
            camera = self.camera
            if image.shape[:2] != (camera.height, camera.width):
                return Blocked(f"no derived guidance: {p.cameras['base'].key!r} is {image.shape[1]} x "
                               f"{image.shape[0]} px; the profile {p.name!r} calibrates {camera.width} x "
                               f"{camera.height}")
            future = self.workers.ground(image, camera, self.plane, (tool, p.hand_box), clauses, prompt)
            return Waiting(future, lambda result: self._registered(result, clauses, pos, rot, opening))
        return self._tracked(obs, pos, rot, opening, tool)

    def describe(self) -> str:
        """The instructed referents as registered now: ``OBJECT@x,y->DESTINATION@x,y`` per clause
        [m], for the reply and the trace."""
        if self.scene is None:
            return ""
        side = self._last
        parts = []
        for c in side.clauses:
            o, d = side.entities[c.object].pos, side.entities[c.destination].pos
            parts.append(f"{c.object}@{o[0]:.3f},{o[1]:.3f}->{c.destination}@{d[0]:.3f},{d[1]:.3f}")
        return "; ".join(parts)

    def _clauses(self, prompt: str) -> tuple[ParsedClause, ...] | GroundingError:
        if prompt not in self._parsed:
            try:
                self._parsed[prompt] = parse(prompt, self.vocabulary)
            except GroundingError as exc:
                self._parsed[prompt] = exc
        return self._parsed[prompt]

    def _registered(self, result, clauses, pos, rot, opening) -> Ready | Blocked:
        if isinstance(result, str):   # the referents were not found: pass through, try again later
            self._failed, self._failed_at = f"no derived guidance: {result}", self.requests
            return Blocked(self._failed)
        found, pairs = result
        named = {n for pair in pairs for n in pair}
        found = [f for f in found if f.name in named or not self._bodiless(f)]
        kinds = {f.name: f for f in found}
        referents = []
        for c, (obj, dest) in zip(clauses, pairs):
            region = c.destination.region
            geometry = self.stats.fixtures.get(kinds[dest].label)
            referents.append((obj, f"{dest}/{region}" if geometry is not None and region in geometry.regions else dest))
        self.scene = Scene(found, clauses, referents)
        return Ready(self._side(pos, rot, opening))

    def _bodiless(self, f: Found) -> bool:
        """Whether `f` is of a fixture the demonstrations showed only as a destination area of
        the surface they stand on (its statistics hold no shape descriptor: LIBERO's
        ``living_room_table/plate_right_region``, a spot on the table). Nothing in an image shows
        such a spot; where the segmenter paints one, it paints the demonstrations' layout, and a
        habitual destination so found (S1) would read a carry past that spot as dwelling at it
        (S5), where the oracle side channel, which sends a surface's areas only where the goal
        names them, has none."""
        geometry = self.stats.fixtures.get(f.label) if f.kind == "fixture" else None
        return geometry is not None and geometry.shape is None

    def _tracked(self, obs: dict, pos, rot, opening, tool) -> Ready | Blocked:
        scene = self.scene
        if self._view is not None and self._view.done():
            view, self._view = self._view, None
            if not view.cancelled() and view.exception() is None:
                scene.update(view.result(), self._view_tool)
        scene.carry(tool, opening)
        image = obs.get(self.profile.cameras["base"].key)
        if self._view is None and isinstance(image, np.ndarray) and image.ndim == 3 and scene.wants_view(pos):
            image = self.profile.image("base", image)
            self._view = self.workers.register(image, self.camera, self.plane, (tool, self.profile.hand_box),
                                               scene.around(pos, self.plane))
            self._view_tool = tool
            scene.look = False
        return Ready(self._side(pos, rot, opening))

    def _side(self, pos, rot, opening) -> SideChannel:
        scene = self.scene
        entities: list[Entity] = []
        for f in scene.found.values():
            cached = self._entities.get(f.name)
            if cached is None or cached[0] is not f:   # built again only where the instance moved
                cached = self._entities[f.name] = (f, self._entities_of(f))
            entities += cached[1]
        out = [Clause(o, d, relation=c.relation) for (o, d), c in zip(scene.referents, scene.clauses)]
        self._last = SideChannel.of(pos, matrix_quat(rot), opening, entities, out, self.episode,
                                    (self.requests - 1) * self.replan)
        return self._last

    def _entities_of(self, f: Found) -> list[Entity]:
        """An instance's entities: itself and, for a fixture, its destination areas."""
        quat = np.array([math.cos(f.yaw / 2), 0.0, 0.0, math.sin(f.yaw / 2)])
        out = []
        if f.kind == "fixture":
            c, s = math.cos(f.yaw), math.sin(f.yaw)
            turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            geometry = self.stats.fixtures.get(f.label)
            for region, g in (geometry.regions.items() if geometry is not None else ()):
                out.append(Entity(f"{f.name}/{region}", "region", f.pos + turn @ np.asarray(g.centre), quat,
                                  turned_half(g.half_extents, f.yaw), "none", None, f.label))
        out.append(Entity(f.name, f.kind, f.pos, quat, turned_half(f.solid.half, f.yaw),
                          "free" if f.kind == "object" else "none", self._shape(f),
                          f.label if f.kind == "fixture" else None, f.kind == "object"))
        return out

    def _shape(self, f: Found) -> Shape:
        known = self.stats.types.get(f.label) if f.explained else None
        widths = sorted((2 * f.solid.half[0], 2 * f.solid.half[1]), reverse=True)
        fill = known.shape.top_fill if known is not None and known.shape is not None else 1.0
        return Shape(2 * f.solid.half[2], (widths[0], widths[1]), fill)


