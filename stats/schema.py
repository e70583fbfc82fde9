"""The statistics file as typed, frozen records, and the loader the proxy calls.

`load(path)` reads the JSON that ``reguide-stats mine`` writes and returns a `Stats` whose
parts are dataclasses: `MiningConfig` (the quantile levels and declared constants it was mined
with), `Globals`, a `TypeStats` per object type, a `SliceStats` per grasp slice, a `ClassStats`
per destination class and a `SceneStats` per training scene. Every field is converted and
checked when the file is loaded, so a missing, renamed or mistyped field fails there, naming the
file and the field (`StatsInputError`), never in the middle of an episode.

`Stats.slice` resolves a grasp slice in the fall-back order of App. A.5 (object type x task, then
the same destination, then the same destination class, then the class with the closest release
tilt, then the type).
"""

from __future__ import annotations

import difflib
import json
import math
import types
import typing
from dataclasses import MISSING, dataclass, field, fields, is_dataclass, replace
from pathlib import Path

from .constants import MiningConfig
from .errors import StatsError, StatsInputError, StatsValueError
from .model import Clause

SCHEMA = "reguide-stats"
VERSION = 4
"""Version 4: the close-height band of each type and pooled (`TypeStats.close_band`,
`Globals.close_band`, X1); a version 3 file still loads, without it. Version 3: the push
statistics (`PushStats`, U1, U2). Version 2: typed records, the constant `fixed_height`, and the
S7 window N measured with the run time's progress rule (`constants.Progress`)."""
POOLED_CLASS = "*"
"""The destination class pooled over every class approached from above: the reference for a
destination class no demonstration placed onto."""

Vec3 = tuple[float, float, float]
Band = tuple[float, float, float]
"""[Q.05, Q.5, Q.95] of a measure: the lower, target and upper levels of the file's config."""
READABLE = (3, VERSION)
"""The versions this ReGuide loads: a version 3 file lacks only the close-height bands."""


@dataclass(frozen=True)
class Globals:
    """Statistics mined over every demonstration."""

    kappa_p: float                 # kappa_p: realised over commanded translation (P1), Q.5 of the per-demo gains
    kappa_R: float                 # kappa_R: the same for rotation
    step_approach: float           # s [m]: Q.95 of the TCP's step per control step while approaching
    step_carry: float              # s_carry [m]: the same while carrying
    step_rot: float                # s_R [rad]: Q.95 of the rotation per control step
    envelope_approach: float       # G12 [action units]: bound of the commanded translation, approaching
    envelope_carry: float          # G12 [action units]: the same, carrying
    envelope_rot: float            # G12 [action units]: bound of the commanded rotation
    N: int                         # S7 [steps]: the failure-to-bind window, one more than the longest run
    N_after_clause: int            # S7 [steps]: the same for an instance issued after a completed clause
    longest_no_progress: int | None = None
    longest_no_progress_after_clause: int | None = None
    close_band: Band | None = None   # X1 [m]: `TypeStats.close_band` pooled over every type (an unseen one's)

    def __post_init__(self) -> None:
        _check(0 < self.kappa_p <= 1.5 and 0 < self.kappa_R <= 1.5, "kappa_p and kappa_R must lie in (0, 1.5]")
        _check(min(self.step_approach, self.step_carry, self.step_rot) > 0, "the step bounds must be positive")
        _check(min(self.envelope_approach, self.envelope_carry, self.envelope_rot) >= 0, "negative envelope")
        _check(self.N >= 1 and self.N_after_clause >= 1, "N and N_after_clause must be at least 1")


@dataclass(frozen=True)
class Shape:
    """An object's geometric descriptor (G2): height and the two widths of its box [m], and
    the filled share of its top face."""

    height: float
    widths: tuple[float, float]
    top_fill: float = 1.0


@dataclass(frozen=True)
class TypeStats:
    """Per training object type (App. A.6)."""

    demos: int                         # grasps of this type that were mined
    half_extents_local: Vec3           # of its box in its own frame [m]
    symmetric: bool                    # its footprint is round (square, not a box): its yaw is not observable (G1)
    commitment_radius: float | None    # rho_e [m]: Q.25 of the distance to its box at entry (S3)
    entry_altitude: float | None       # z_bar [m]: Q.5 of the TCP over its top at entry (G3)
    shape: Shape | None = None
    wide_axis: str = "x"
    alignment_altitude: float | None = None   # [m] Q.5 of the TCP over its top where the yaw is aligned (G3)
    gripper_band: float | None = None         # [m] Q.95 of the finger opening at carry start
    gripper_change_band: float | None = None  # [m] Q.95 of its change over the three frames before
    pushed: int = 0                           # pushes of this type that were mined (its push identity, U2)
    names: tuple[str, ...] = ()               # the names its entities had in the demonstrations (the vocabulary)
    close_band: Band | None = None            # X1 [m]: the TCP over its top at the demonstrator's close command


@dataclass(frozen=True)
class SliceStats:
    """A grasp reference (G3, G4) of one object type at one level of the fall-back order."""

    level: str                         # task, destination, class or type
    type: str
    demos: int
    grasp_offset: Vec3                 # o_bar [m]: Q.5 offset of the TCP from the top-face centre, canonical frame
    grasp_rotation: tuple[float, float, float, float]  # R_bar (w, x, y, z): medoid TCP rotation, canonical frame
    posture_tolerance: float | None    # tau_R [rad]: Q.95 of the posture residual at entry
    yaw_free: bool                     # a symmetric object held near its axis: only the approach axis counts
    lateral_tolerance: float | None    # r_e [m] (Eq. 5)
    task: str | None = None
    destination: str | None = None
    cls: str | None = field(default=None, metadata={"key": "class"})
    yaw_tolerance: float | None = None   # [rad] Q.95 of the yaw residual at entry
    closing_scatter: float | None = None  # [m] Q.95 scatter of the grasp along the closing axis
    release_tilt: float | None = None     # [rad] Q.5 tilt of the object at release

    def __post_init__(self) -> None:
        _check(self.level in ("task", "destination", "class", "type"), f"unknown slice level {self.level!r}")


@dataclass(frozen=True)
class Profile:
    """The height profile of a destination class (G7): per distance bin [m], the median m_f and
    the lower envelope (Q.05) of the held object's bottom over the destination surface [m]."""

    bin_width: float
    distance: tuple[float, ...]
    median: tuple[float, ...]
    lower: tuple[float, ...]
    samples: tuple[int, ...]

    def __post_init__(self) -> None:
        _check(len(self.distance) == len(self.median) == len(self.lower) == len(self.samples) > 0,
               "profile columns of unequal or zero length")


@dataclass(frozen=True)
class ClassStats:
    """Per destination class (App. A.7)."""

    demos: int
    carry_radius: float | None        # [m] Q.25 distance of the held object to the destination while carrying (S5)
    release_offset: Vec3              # [m] Q.5 of the object's release point in the fixture frame (G5)
    release_tolerance: float | None   # [m] Q.95 radius of the release scatter: Omega_d (G5)
    masked: bool                      # reached from the side: the height profile does not apply (G7)
    profile: Profile | None
    release_height: float | None = None   # [m] Q.5 height of the object's bottom at release
    release_tilt: float | None = None     # [rad] Q.5 tilt of the object at release
    dwell_steps: float | None = None      # [steps] Q.95 of the steps spent within the carry radius (G11)
    release_steps: float | None = None    # [steps] Q.95 of the steps the object takes to settle


@dataclass(frozen=True)
class RegionGeometry:
    """A destination area of a fixture, in the fixture's own frame, from its box's centre [m]."""

    centre: Vec3
    half_extents: Vec3


@dataclass(frozen=True)
class FixtureStats:
    """A fixture type as the demonstrations show it: what the grounding declares of it (its
    descriptor and box, its destination areas) and the names it had (the vocabulary)."""

    shape: Shape | None
    half_extents_local: Vec3
    regions: dict[str, RegionGeometry]
    names: tuple[str, ...] = ()


@dataclass(frozen=True)
class PushStats:
    """The demonstrated pushes (App. "Pushing"), in the push frame of each (U1): longitudinal
    along the line from the object's centre at rest to its destination's centre, vertical up,
    lateral completing them."""

    demos: int
    gap: float                 # [m] Q.5 of the TCP behind the object's rear face along the line, at pre-contact
    lateral: float             # [m] Q.5 of the TCP's lateral offset from the line at pre-contact
    height: float              # [m] Q.5 of the TCP over the object's bottom at pre-contact
    tolerance: float           # [m] Q.95 distance of a pre-contact TCP from that median configuration
    yaw: float                 # [rad] Q.5 of the TCP yaw relative to the line's direction (mod a half turn)
    posture: float             # [rad] Q.95 of the pre-contact posture's angle from that yaw's: tau_R of the push
    hover: float               # [m] Q.5 of the TCP over the object's top as it came over the pre-contact point
    band: float                # [m] Q.95 of the TCP's lateral offset from the line while pushing
    step: float                # [m] Q.95 of the TCP's step per control step while pushing
    grip: float                # [action units] Q.5 of the gripper command while pushing
    displacement: tuple[float, float, float]   # [m] Q.05, Q.5, Q.95 of the object's travel along the line
    end_offset: tuple[float, float, float]     # [m] Q.05, Q.5, Q.95 of where it stopped along the line,
    #                                            from the destination's centre (negative: short of it)

    def __post_init__(self) -> None:
        _check(self.demos >= 1 and self.tolerance > 0 and self.step > 0 and self.posture >= 0,
               "a push needs demos, a positive tolerance and step, a non-negative posture tolerance")


@dataclass(frozen=True)
class SceneClause(Clause):
    """A clause of a training task as mining recorded it: the shared `Clause`, with the
    demonstrated object's type and the destination's class."""

    object_type: str = ""
    cls: str = field(default="", metadata={"key": "class"})


@dataclass(frozen=True)
class SceneTask:
    task: str
    clauses: tuple[SceneClause, ...]
    instruction: str = ""


@dataclass(frozen=True)
class SceneStats:
    """A training scene (S1): the unit embedding of its first frames, and its tasks."""

    embedding: tuple[float, ...] | None
    tasks: tuple[SceneTask, ...]
    embedding_frames: int = 0


@dataclass(frozen=True)
class Stats:
    """A loaded statistics file. `raw` is its JSON content, for tools that show it as is."""

    config: MiningConfig
    globals: Globals
    types: dict[str, TypeStats]
    slices: tuple[SliceStats, ...]
    classes: dict[str, ClassStats]
    scenes: dict[str, SceneStats]
    push: PushStats | None = None   # None: the demonstrations held no push
    fixtures: dict[str, FixtureStats] = field(default_factory=dict)   # absent in files mined before it
    demos: int = 0
    sources: tuple[str, ...] = ()
    path: str = ""
    raw: dict = field(default_factory=dict, repr=False, compare=False)

    @staticmethod
    def from_json(data: dict, path: str = "<memory>") -> Stats:
        """Check and convert a statistics file's content; `StatsInputError` names the first
        field that is missing, unknown or of the wrong kind."""
        if not isinstance(data, dict):
            raise StatsInputError(path, "not a statistics file (expected a JSON object)")
        if data.get("schema") != SCHEMA:
            raise StatsInputError(path, f"not a statistics file (schema is {data.get('schema')!r}, not {SCHEMA!r})")
        if data.get("version") not in READABLE:
            raise StatsInputError(
                path,
                f"statistics file version {data.get('version')!r}; this ReGuide reads version {VERSION}: "
                "mine it again with `reguide-stats mine DEMOS -o FILE`",
            )
        parts = {}
        for name, key in (("config", "config"), ("globals", "global"), ("types", "types"), ("slices", "slices"),
                          ("classes", "classes"), ("scenes", "scenes")):
            if key not in data:
                raise StatsInputError(path, "missing", field=key)
            parts[name] = _convert(_HINTS[name], data[key], key, path)
        if "push" not in data:
            raise StatsInputError(path, "missing (null where the demonstrations held no push)", field="push")
        parts["push"] = None if data["push"] is None else _convert(PushStats, data["push"], "push", path)
        if "fixtures" in data:
            parts["fixtures"] = _convert(_HINTS["fixtures"], data["fixtures"], "fixtures", path)
        return Stats(**parts, demos=int(data.get("demos") or 0), sources=tuple(data.get("sources") or ()),
                     path=str(path), raw=data)

    def floored(self, horizontal: float) -> Stats:
        """These statistics with every horizontal tolerance the demonstrations set lower than
        `horizontal` [m] raised to it: the grasp's lateral tolerance r_e (Eq. 5), a class's
        release tolerance (G5) and carry radius (S5). A grounding's measured horizontal error
        (the 90th percentile of the refined estimate, the grounding appendix) goes here, so
        that no tolerance asks for more than the perception can see."""
        if not (math.isfinite(horizontal) and horizontal >= 0):
            raise StatsError(f"a tolerance floor must be a non-negative length in metres, got {horizontal!r}")

        def up(v: float | None) -> float | None:
            return None if v is None else max(v, horizontal)

        slices = tuple(replace(s, lateral_tolerance=up(s.lateral_tolerance)) for s in self.slices)
        classes = {k: replace(c, release_tolerance=up(c.release_tolerance), carry_radius=up(c.carry_radius))
                   for k, c in self.classes.items()}
        return replace(self, slices=slices, classes=classes)

    def type(self, name: str) -> TypeStats | None:
        return self.types.get(name)

    def cls(self, name: str | None) -> ClassStats | None:
        """A destination class's statistics, or the pooled top-approached class where no
        demonstration placed onto this one (a drawer when only plates and baskets were used)."""
        return self.classes.get(name or "") or self.classes.get(POOLED_CLASS)

    def slice(self, type_: str, task: str | None = None, destination: str | None = None,
              cls: str | None = None) -> SliceStats | None:
        """The grasp reference for an object type, in the fall-back order of App. A.5."""
        rows = [s for s in self.slices if s.type == type_]
        for level, key, value in (("task", "task", task), ("destination", "destination", destination),
                                  ("class", "cls", cls)):
            for s in rows:
                if s.level == level and value is not None and getattr(s, key) == value:
                    return s
        if cls is not None:
            known = self.classes.get(cls)
            by_class = [s for s in rows if s.level == "class"]
            if by_class and known is not None and known.release_tilt is not None:
                return min(by_class, key=lambda s: abs((s.release_tilt or 0.0) - known.release_tilt))
        return next((s for s in rows if s.level == "type"), None)


_HINTS = typing.get_type_hints(Stats)


def _check(ok: bool, what: str) -> None:
    if not ok:
        raise StatsValueError(what)


def _convert(hint, value, where: str, path: str):
    """`value` (JSON) as `hint` says, or `StatsInputError` naming `where`."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(inner, value, where, path)
    if is_dataclass(hint):
        return _record(hint, value, where, path)
    if origin is dict:
        if not isinstance(value, dict):
            raise StatsInputError(path, "expected a map", field=where)
        return {k: _convert(args[1], v, f"{where}/{k}", path) for k, v in value.items()}
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise StatsInputError(path, "expected a list", field=where)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}/{i}", path) for i, v in enumerate(value))
        if len(value) != len(args):
            raise StatsInputError(path, f"expected {len(args)} values, got {len(value)}", field=where)
        return tuple(_convert(a, v, f"{where}/{i}", path) for i, (a, v) in enumerate(zip(args, value)))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise StatsInputError(path, f"expected a number, got {value!r}", field=where)
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
            raise StatsInputError(path, f"expected an integer, got {value!r}", field=where)
        return int(value)
    if hint in (bool, str):
        if not isinstance(value, hint):
            raise StatsInputError(path, f"expected a {hint.__name__}, got {value!r}", field=where)
        return value
    raise TypeError(f"no conversion for {hint!r} ({where})")  # a field type this loader does not know


def _record(kind: type, value, where: str, path: str):
    """One dataclass from a JSON map: every field without a default is required, and a key no
    field has is refused (a renamed field fails rather than being dropped)."""
    if not isinstance(value, dict):
        raise StatsInputError(path, "expected a map", field=where)
    hints, kwargs = typing.get_type_hints(kind), {}
    keys = {f.metadata.get("key", f.name): f for f in fields(kind)}
    unknown = sorted(set(value) - set(keys))
    if unknown:
        near = difflib.get_close_matches(unknown[0], [k for k in keys if k not in value], n=1)
        hint = f"; this version has {near[0]!r}" if near else ""
        raise StatsInputError(path, f"unknown field (renamed, or from another version?{hint})",
                              field=f"{where}/{unknown[0]}")
    for key, f in keys.items():
        if key in value:
            kwargs[f.name] = _convert(hints[f.name], value[key], f"{where}/{key}", path)
        elif f.default is MISSING and f.default_factory is MISSING:
            raise StatsInputError(path, "missing", field=f"{where}/{key}")
    try:
        return kind(**kwargs)
    except ValueError as exc:
        raise StatsInputError(path, str(exc), field=where) from None


def validate(data: dict, path: str = "<memory>") -> Stats:
    """`Stats.from_json`, for callers that only want the check."""
    return Stats.from_json(data, path)


def load(path: str | Path) -> Stats:
    """Load and check a statistics file written by ``reguide-stats mine``."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise StatsInputError(path, "no such file") from None
    except json.JSONDecodeError as exc:
        raise StatsInputError(path, f"not JSON: {exc}") from None
    return Stats.from_json(data, str(path))  # MiningConfig loads the scene encoder mining used (S1)
