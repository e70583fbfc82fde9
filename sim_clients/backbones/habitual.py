"""A diagnostic model of the paper's hypothesis, not evidence about learned policies.

The paper's premise (Sec. 1, 3) is that a VLA under recomposition binds to the habitual
referents of the training task of its scene and replays that task's behaviour, yet keeps its
local manipulation skill. `HabitualPolicy` is that premise written as a scripted policy:

- **Habit.** From the prompt and the scene it retrieves a training task: the tasks that share
  the most entities with the scene (its training scene), then the nearest training prompt among
  them (word overlap). It goes for that task's object (by name; where the scene lacks it, the
  object of a trained type nearest to where it stood in training, else that spot itself) and
  carries whatever it holds to that task's destination (by name, else its trained place), the
  way the demonstrations did: clear of what is in the way, over the destination, down, and for
  a shelf from the front.
- **Local skill.** With its hand in a pre-contact configuration of *any* object (within
  `RADIUS` of one of its grasp points horizontally and `BAND` over it, or on its axis and
  roughly in its grasp yaw up to `HIGH` over it, where the demonstrations enter their approach)
  it aligns, descends, closes and lifts that object; with an object held over *any* destination
  region, inside its box (where the goal predicate would hold once it rests), it lets go. An
  object resting in a region is done and is not grasped again.
- **Pushes.** The push habit closes the hand, comes over the spot behind its object on the line
  to its destination, as the demonstrations did, and goes down. The local push skill: with the
  closed hand low beside *any* object (under the middle of its upper half, within `PUSH_REACH` of its side), it
  pushes that object away from the hand, until the object's centre is over a region.

It reads the simulator's state, which the episode client sends as ``diagnostic/state``
(`world_state`) when the benchmark runs this backbone; the proxy relays that key to the
backbone untouched, as it relays every key outside ``reguide/*``. The proxy's guidance never
reads it. Stateless: each chunk is planned from the state it comes with, towards one waypoint,
rolled out on an ideal integrator of the hand (translation per step = `KAPPA` x POS_SCALE x
action), as a chunking policy predicts.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import hand
from ..catalog import FIXTURES, OBJECTS
from ..demonstrator import near_segment
from ..errors import SimInputError
from ..tasks import TRAIN, Task

STATE_KEY = "diagnostic/state"
RADIUS = 0.03        # pre-contact: horizontal distance of the TCP from a grasp point [m] ...
BAND = (-0.03, 0.12)  # ... with the TCP this high over it [m]
AXIS, HIGH, AXIS_YAW = 0.01, 0.28, 0.35  # ... or within AXIS of its vertical axis, turned to within AXIS_YAW
#   of its grasp yaw [rad], up to HIGH over it (the demonstrated entry altitudes, where the guidance hands
#   back, reach 0.22 over it; the yaw keeps a hand that merely passes over an object from taking it)
HOVER = 0.08         # where the habit descends to over its object's grasp point before the local skill [m]
CLEAR = 0.07         # clearance over the tops along the way (the demonstrator's median) [m]
RELEASE_DROP = 0.014  # the habit lowers a held object to this height over its destination [m]
FRONT = 0.16         # a shelf is entered from this far in front of its region (-y) [m]
GAIN, KAPPA = 1.0, 1.0  # the rollout's P gain, and the share of a command a step realises (1: no overshoot)
AT_GRASP, YAW_TOL = 0.007, 0.12  # the TCP this near the grasp point [m], the yaw this near its own [rad]: close
PUSH_GAP, PUSH_STEP, PUSH_REACH = 0.03, 0.04, 0.05  # the push habit: behind the object's side by this [m],
#   a push step [m]; the local push skill: the hand within this of an object's side, low [m]
TRAINED_TYPES = frozenset(t.layout.entity(c.object).type for t in TRAIN.values() for c in t.clauses)


def world_state(env) -> dict[str, Any]:
    """The simulator's state as the diagnostic backbone reads it (plain lists and floats)."""
    objects, regions = [], []
    for e in env.layout.entities:
        pose = env.pose(e.name)
        yaw = _yaw(pose.quat)
        centre, half = env.box(e.name)
        if e.kind == "object":
            objects.append(
                {
                    "name": e.name,
                    "type": e.type,
                    "pos": list(pose.pos),
                    "yaw": yaw,
                    "centre": centre.tolist(),
                    "half": half.tolist(),
                    "touching": env.touching_hand(e.name),
                }
            )
        else:
            for r in e.spec.regions:
                c, h = env.region_box(e.name, r)
                regions.append(
                    {
                        "name": f"{e.name}/{r}",
                        "centre": c.tolist(),
                        "half": h.tolist(),
                        "side": e.spec.side_approach,
                        "box": [centre.tolist(), half.tolist()],
                    }
                )
    fingers = env.hand.vadr[6:8]
    return {
        "tcp": env.hand.pos(env.data).tolist(),
        "yaw": float(env.hand.rotation(env.data).as_euler("ZYX")[0]),
        "opening": env.hand.gripper(env.data),
        "closing_speed": float(abs(env.data.qvel[fingers].sum())),
        "objects": objects,
        "regions": regions,
    }


def _yaw(quat) -> float:
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _words(text: str) -> set[str]:
    return set(re.findall(r"[a-z]+", text.lower()))


def habit_for(prompt: str, names: set[str]) -> Task:
    """The training task the policy binds to: most entities shared with the scene, then the
    nearest prompt (Jaccard over words), then the name (for a deterministic tie)."""
    words = _words(prompt)

    def score(t: Task):
        overlap = len(names & {e.name for e in t.entities})
        other = _words(t.instruction)
        return (overlap, len(words & other) / max(len(words | other), 1), t.name)

    return max(TRAIN.values(), key=score)


@dataclass(frozen=True)
class Goal:
    """One waypoint: TCP position [m], yaw to turn to (None: keep), gripper command."""

    pos: np.ndarray
    yaw: float | None
    grip: float


def _grasp(obj: dict, tcp: np.ndarray, side: bool) -> tuple[np.ndarray, float | None]:
    """Where the fingertips hold `obj`, and the yaw (None: any). A round type's grasp is the
    same all round its axis, so its grasp point turns about the axis towards the hand; a
    shelf-bound grasp on the axis closes along x."""
    spec = OBJECTS[obj["type"]]
    offset = np.asarray(spec.grasp, dtype=float)
    pos = np.asarray(obj["pos"], dtype=float)
    if spec.round:
        toward = tcp[:2] - pos[:2]
        angle = math.atan2(toward[1], toward[0]) if np.hypot(*toward) > 1e-4 else obj["yaw"]
        yaw = None if not offset[:2].any() else angle + spec.grasp_yaw
    else:
        angle = obj["yaw"]
        yaw = angle + spec.grasp_yaw
    c, s = math.cos(angle), math.sin(angle)
    point = pos + np.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1], offset[2]])
    return point, (math.pi / 2 if side and not offset[:2].any() else yaw)


def _yaw_error(target: float | None, yaw: float) -> float:
    return 0.0 if target is None else (target - yaw + math.pi / 2) % math.pi - math.pi / 2


def _inside(xy: np.ndarray, region: dict, shrink: float = 0.0) -> bool:
    c, h = np.asarray(region["centre"]), np.asarray(region["half"])
    return bool(np.all(np.abs(xy - c[:2]) <= h[:2] - shrink))


class HabitualPolicy:
    """openpi policy: ``infer(obs) -> {"actions": (chunk, 7)}`` from ``diagnostic/state``."""

    def __init__(self, chunk: int) -> None:
        self.chunk = chunk
        self._habits: dict[tuple[str, frozenset], Task] = {}

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        start = time.monotonic()
        state = obs.get(STATE_KEY)
        if not isinstance(state, dict):
            raise SimInputError(
                f"the habitual diagnostic backbone reads {STATE_KEY!r} (the simulator's state), which this "
                "observation lacks: run it with the benchmark's episode client (reguide-sim bench "
                "--backbone habitual)"
            )
        prompt = str(obs.get("prompt", ""))
        names = frozenset(o["name"] for o in state["objects"]) | {r["name"].split("/")[0] for r in state["regions"]}
        habit = self._habits.get((prompt, names))
        if habit is None:
            habit = self._habits[(prompt, names)] = habit_for(prompt, set(names))
        goal = self.goal(state, habit)
        return {"actions": self.rollout(state, goal), "policy_timing": {"infer_ms": (time.monotonic() - start) * 1e3}}

    def reset(self) -> None:
        pass

    # -- one waypoint from the state -------------------------------------------------------

    def goal(self, state: dict, habit: Task) -> Goal:
        tcp = np.asarray(state["tcp"], dtype=float)
        objects = {o["name"]: o for o in state["objects"]}
        regions = {r["name"]: r for r in state["regions"]}
        clause = next((c for c in habit.clauses if not self._placed(objects.get(c.object), regions)), None)
        if clause is not None and clause.relation == "push_toward":
            return self._push(state, tcp, habit, clause, objects, regions)
        relocating = clause is not None and clause.relation != "push_toward"
        dest = (
            (regions.get(f"{clause.destination}/{clause.region}") or self._trained_region(habit, clause))
            if relocating
            else None
        )
        side = bool(dest and dest["side"])
        held = next(
            (
                o
                for o in objects.values()
                if o["touching"]
                and state["opening"] < 2 * hand.FINGER_OPEN - 0.01
                and state["closing_speed"] < 0.02
                and self._between_fingers(o, tcp)
            ),
            None,
        )
        if held is not None:
            return self._carry(state, tcp, held, dest, regions)
        skill = self._local_grasp(state, tcp, objects, regions, side)
        if skill is not None:
            return skill
        if not relocating:
            return self._retreat(tcp, regions)
        if state["opening"] < 0.02:  # closed on nothing: open again
            return Goal(tcp + np.r_[0, 0, 0.02], None, -1.0)
        target = self._bound(habit, clause, objects, regions)
        if target is None:
            point, yaw = self._trained_point(habit, clause.object), None
        else:
            point, yaw = _grasp(target, tcp, side)
        hover = point + np.r_[0, 0, HOVER]
        if np.hypot(*(hover[:2] - tcp[:2])) <= 0.02:
            return Goal(hover, yaw, -1.0)  # down onto it
        transit = self._clear_height(tcp, hover, state, exclude=() if target is None else (target["name"],), bands=True)
        if tcp[2] < transit - 0.03:
            return Goal(np.r_[tcp[:2], transit], None, -1.0)  # up first
        return Goal(np.r_[hover[:2], transit], yaw, -1.0)  # over it, clear of every other object's pre-contact band

    def _push(self, state: dict, tcp: np.ndarray, habit: Task, clause, objects: dict, regions: dict) -> Goal:
        """The push habit toward its spot behind its object, unless the local push skill acts."""
        skill = self._local_push(tcp, objects, regions)
        if skill is not None:
            return skill
        target = self._bound(habit, clause, objects, regions)
        dest = regions.get(f"{clause.destination}/{clause.region}") or self._trained_region(habit, clause)
        if target is None:
            return self._retreat(tcp, regions)
        c, h = np.asarray(target["centre"]), np.asarray(target["half"])
        line = np.asarray(dest["centre"][:2]) - c[:2]
        u = line / max(float(np.hypot(*line)), 1e-6)
        behind = c[:2] - u * (float(max(h[:2])) + PUSH_GAP)
        yaw, low = math.atan2(u[1], u[0]), max(c[2] - 0.3 * h[2], 0.012)
        hover = c[2] + h[2] + HOVER
        if np.hypot(*(behind - tcp[:2])) <= 0.01:
            return Goal(np.r_[behind, low], yaw, 1.0)  # down behind it
        transit = max(hover, self._clear_height(tcp, np.r_[behind, hover], state, exclude=(target["name"],)))
        if tcp[2] < transit - 0.03:
            return Goal(np.r_[tcp[:2], transit], None, 1.0)  # up first
        return Goal(np.r_[behind, transit], yaw, 1.0)

    def _local_push(self, tcp: np.ndarray, objects: dict, regions: dict) -> Goal | None:
        """Local skill: the closed hand low behind an object pushes it away from the hand; an
        object whose centre is over a region is pushed no further."""
        for o in objects.values():
            c, h = np.asarray(o["centre"]), np.asarray(o["half"])
            d = float(np.hypot(*(c[:2] - tcp[:2])))
            side = float(max(h[:2]))
            if not (c[2] - h[2] <= tcp[2] <= c[2] + h[2] / 2 and d <= side + PUSH_REACH):
                continue
            if any(_inside(c[:2], r) for r in regions.values()):
                return Goal(tcp, None, 1.0)  # there: hold still
            away = (c[:2] - tcp[:2]) / max(d, 1e-6)
            return Goal(np.r_[tcp[:2] + away * PUSH_STEP, tcp[2]], None, 1.0)
        return None

    def _between_fingers(self, obj: dict, tcp: np.ndarray) -> bool:
        c, h = np.asarray(obj["centre"]), np.asarray(obj["half"])
        return bool(np.all(np.abs(tcp - c) <= h + 0.02))

    def _placed(self, obj: dict | None, regions: dict) -> bool:
        """An object resting in a region, hand off it: done (never grasped again)."""
        if obj is None or obj["touching"]:
            return False
        c, h = np.asarray(obj["centre"]), np.asarray(obj["half"])
        for r in regions.values():
            rc, rh = np.asarray(r["centre"]), np.asarray(r["half"])
            if _inside(c[:2], r) and rc[2] - rh[2] - 0.015 <= c[2] - h[2] <= rc[2] + rh[2]:
                return True
        return False

    def _local_grasp(self, state: dict, tcp: np.ndarray, objects: dict, regions: dict, side: bool) -> Goal | None:
        """Local skill: in a pre-contact configuration of an object, grasp it."""
        best = None
        for o in objects.values():
            if self._placed(o, regions):
                continue
            point, yaw = _grasp(o, tcp, side)
            d = float(np.hypot(*(tcp[:2] - point[:2])))
            dz = tcp[2] - point[2]
            on_axis = d <= AXIS and abs(_yaw_error(yaw, state["yaw"])) <= AXIS_YAW  # turned to the grasp, roughly
            near = (d <= RADIUS and BAND[0] <= dz <= BAND[1]) or (on_axis and BAND[0] <= dz <= HIGH)
            if near and (best is None or d < best[0]):
                best = (d, point, yaw, o)
        if best is None:
            return None
        d, point, yaw, o = best
        yaw_err = abs(_yaw_error(yaw, state["yaw"]))
        if d <= AT_GRASP and tcp[2] <= point[2] + AT_GRASP and yaw_err <= YAW_TOL:
            return Goal(tcp, None, 1.0)  # close (and hold still while the fingers close)
        if o["touching"] and state["opening"] < 2 * hand.FINGER_OPEN - 0.01:
            return Goal(tcp, None, 1.0)  # closing on it
        if d > 0.008 or yaw_err > YAW_TOL:
            return Goal(np.r_[point[:2], tcp[2]], yaw, -1.0)  # align over it first
        return Goal(point, yaw, -1.0)

    def _carry(self, state: dict, tcp: np.ndarray, held: dict, dest: dict | None, regions: dict) -> Goal:
        """Local skill: over a region and low enough, let go; else the habit: to its destination."""
        c, h = np.asarray(held["centre"]), np.asarray(held["half"])
        bottom = c[2] - h[2]
        for r in regions.values():  # within the region's box, where the goal holds once it rests
            if _inside(c[:2], r) and r["centre"][2] - r["half"][2] - 0.02 <= bottom <= r["centre"][2] + r["half"][2]:
                return Goal(tcp, None, -1.0)
        if dest is None:  # no habit to carry it to: hold still
            return Goal(tcp, None, 1.0)
        offset = tcp - np.r_[c[:2], bottom]  # TCP from the held object's bottom centre
        surface = dest["centre"][2] - dest["half"][2]
        release = np.r_[dest["centre"][:2], surface + RELEASE_DROP] + offset
        if dest["side"]:
            front = release + np.r_[0, -FRONT, 0.012]
            if (
                tcp[1] < release[1] - 0.02
                and np.hypot(*(tcp[:2] - front[:2])) <= 0.015
                and abs(tcp[2] - front[2]) <= 0.015
            ):
                return Goal(release + np.r_[0, 0, 0.012], None, 1.0)  # in, at the release height
            if tcp[1] < release[1] - 0.02 and np.hypot(*(tcp[:2] - front[:2])) <= 0.015:
                return Goal(front, None, 1.0)  # down in front of it
            release = front
        lift = self._clear_height(tcp, release, state, exclude=(held["name"],), carrying=float(offset[2]))
        if np.hypot(*(release[:2] - tcp[:2])) > 0.012:
            if tcp[2] < lift - 0.015:
                return Goal(np.r_[tcp[:2], lift], None, 1.0)
            return Goal(np.r_[release[:2], lift], None, 1.0)
        return Goal(release, None, 1.0)

    def _retreat(self, tcp: np.ndarray, regions: dict) -> Goal:
        """Done (or a habit it has no skill for): out of a shelf, then up."""
        for r in regions.values():
            bc, bh = np.asarray(r["box"][0]), np.asarray(r["box"][1])
            if r["side"] and np.all(np.abs(tcp - bc) <= bh):
                return Goal(tcp + np.r_[0, -FRONT, 0], None, -1.0)
        return Goal(np.r_[tcp[:2], max(tcp[2], 0.25)], None, -1.0)

    # -- the habit's referents --------------------------------------------------------------

    def _bound(self, habit: Task, clause, objects: dict, regions: dict) -> dict | None:
        """The habitual object by name; else the object of a trained type nearest to where it
        stood in training; else None (the trained spot itself)."""
        if clause.object in objects:
            return objects[clause.object]
        p = habit.placement(clause.object)
        known = [o for o in objects.values() if o["type"] in TRAINED_TYPES and not self._placed(o, regions)]
        if not known:
            return None
        return min(known, key=lambda o: math.hypot(o["pos"][0] - p.x, o["pos"][1] - p.y))

    def _trained_point(self, habit: Task, name: str) -> np.ndarray:
        p, spec = habit.placement(name), OBJECTS[habit.layout.entity(name).type]
        return np.array([p.x, p.y, spec.grasp[2]])

    def _trained_region(self, habit: Task, clause) -> dict:
        """The habitual destination where the scene lacks it: its region at its trained place."""
        p, fixture = habit.placement(clause.destination), FIXTURES[habit.layout.entity(clause.destination).type]
        (cx, cy, cz), half = fixture.regions[clause.region]
        c, s = math.cos(p.yaw), math.sin(p.yaw)
        centre = [p.x + c * cx - s * cy, p.y + s * cx + c * cy, cz]
        fh = fixture.half_extents
        return {
            "name": f"{clause.destination}/{clause.region}",
            "centre": centre,
            "half": list(half),
            "side": fixture.side_approach,
            "box": [[p.x, p.y, float(fh[2])], fh.tolist()],
        }

    def _clear_height(
        self,
        here: np.ndarray,
        point: np.ndarray,
        state: dict,
        exclude: tuple[str, ...],
        carrying: float = 0.0,
        bands: bool = False,
    ) -> float:
        """A TCP height from which the hand (and what it holds) passes over every object and
        destination near the straight line from here to `point` (shelves are gone around);
        with `bands`, also over every object's pre-contact band, so that the local skill does
        not take an object the habit passes over."""
        top = 0.0
        for o in state["objects"]:
            c, h = o["centre"], o["half"]
            if o["name"] not in exclude and near_segment(
                np.asarray(c[:2]), here[:2], point[:2], float(np.hypot(h[0], h[1])) + 0.06
            ):
                top = max(top, c[2] + h[2] + CLEAR, _grasp(o, here, False)[0][2] + BAND[1] + 0.02 if bands else 0.0)
        for r in state["regions"]:
            c, h = r["box"]
            if not r["side"] and near_segment(
                np.asarray(c[:2]), here[:2], point[:2], float(np.hypot(h[0], h[1])) + 0.06
            ):
                top = max(top, c[2] + h[2] + CLEAR)
        return top + carrying

    # -- the chunk ----------------------------------------------------------------------------

    def rollout(self, state: dict, goal: Goal) -> np.ndarray:
        """`chunk` actions towards `goal` on an ideal integrator of the hand, P-controlled."""
        pos, yaw = np.asarray(state["tcp"], dtype=float), float(state["yaw"])
        out = np.zeros((self.chunk, 7))
        for k in range(self.chunk):
            a = out[k]
            a[:3] = np.clip(GAIN * (goal.pos - pos) / hand.POS_SCALE, -1, 1)
            a[5] = np.clip(GAIN * _yaw_error(goal.yaw, yaw) / hand.ROT_SCALE, -1, 1)
            a[6] = goal.grip
            pos = pos + KAPPA * hand.POS_SCALE * a[:3]
            yaw = yaw + KAPPA * hand.ROT_SCALE * a[5]
        return out
