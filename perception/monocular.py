"""Registration of a scene from one calibrated RGB image (no depth), and the instruction's
referents among what it found.

`register_image`: the fitted segmenter's segments (`segmenter`), each placed on the support
plane by the silhouette of its label's declared solid (`silhouette.fit`): an object fitted to
its own pixels (`segmenter.colour_mask`: its colour's, or a pale one's told from what surrounds
it), a fixture, or a pale object that does not stand out from the table, to the network's
painting and corrected by the residual the demonstrations show for that label. A
segment its label's solid does not explain (the silhouette overlaps it by less than `FIT_IOU`),
or of a colour no label explains, is an object of no known type: the candidates for an unseen
object. It is placed at a size of its own, measured from its colour's pixels and its faces
(`silhouette.measure`), or with the solid of the type the network guessed for it where that
explains its segment better.

`resolve`: the parsed clauses (`language`) to the registered instances: an object phrase of a
known type takes an instance of that type that its solid explains, else the unexplained
instance that best matches its colour words (and size words), else any unexplained one; a
destination phrase takes an instance of its class (with a spatial phrase, also one taken for a
type the instruction does not name that its class explains as well); among several, the
spatial phrase decides (`phrases.pick`), else the one the silhouette explains best. Last, the
instances whose segments lie inside an instructed object's silhouette are parts of it the
segmenter painted apart, and leave the registration (`Registration.parts`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage

from .camera import Camera
from .errors import GroundingError
from .language import COLOURS, ParsedClause, Phrase
from .phrases import pick
from .segment import Plane
from .segmenter import UNKNOWN, Segment, Segmenter, colour_mask
from .silhouette import Placed, Solid, covered, first_guess, fit, measure, silhouette_rows, within

SPLIT_AREA, SPLIT_REST = 1.6, 0.4
"""A segment of an object label more than `SPLIT_AREA` times one instance's silhouette is two
instances where what one leaves is at least `SPLIT_REST` of one (`_split`)."""
FIT_IOU = 0.55
"""A label's solid explains a segment when their silhouettes overlap by at least this."""
MIN_COVER = 0.25
"""An object's segment fitted again as a type (`Registration.refit`) stands for an instance of it
only where it covers at least this share of the type's silhouette (`silhouette.covered`): a
speck, or one printed panel of a carton, fits a solid that is mostly hidden (LIBERO's D cells: the
soup can's fit to a 46 px speck scored 1.0, to the can's own 422 px segment 0.87)."""
PART_OF = 0.3
"""An object instance with at least this share of its segment's pixels inside the silhouette of
an instructed object, as fitted, is a part of it (`Registration.parts`): LIBERO's milk carton
paints its printed panels as segments of their own, registered 2-3 cm from it, and S4 read the
chunk that approached the carton as committing to one of them. Over the first states of this
repository's 27 cells x 20 and of LIBERO's scripted check, the fragments of the instructed object
lie 0.21-1.0 inside it (a carton panel 0.45-0.56, as the fit moves by 4 mm), any other object at
most 0.10."""
MIN_UNKNOWN = 40
"""[px] An unexplained segment smaller than this is not an object candidate (an edge, a shadow)."""
OBJECT_HEIGHT = (0.004, 0.35)
"""[m] The heights an unseen object may have."""
HAND_MARGIN = 3
"""[px] A segment of no label this near the hand's box is taken for the hand."""
MAX_SEGMENTS = 32
"""The largest segments an image is registered from; the rest, the smallest, are left out. The
shipped segmenter finds at most 12 in any cell's first states; a segmenter that has not learned
the scene finds hundreds of specks, and registering each of them would take seconds."""


class ReferentError(GroundingError):
    """An instructed object or destination that nothing registered matches."""


@dataclass(frozen=True)
class Found:
    """A registered instance: a name unique in the scene (``LABEL-K``, a form no simulator or
    recording gives an entity, so that S1 never takes it for a training task's destination and
    finds the habitual destinations among these instances by class), its label (an appearance label, or
    ``unknown``), kind, pose and solid, how well the solid explains its segment, and the
    segment's colour and size."""

    name: str
    label: str
    kind: str
    pos: np.ndarray       # centre of its box, world [m]
    yaw: float            # [rad]
    solid: Solid
    iou: float
    explained: bool       # its label's declared solid explains its segment
    colour: np.ndarray    # (3,) RGB in [0, 1]
    pixels: int


def register_image(rgb: np.ndarray, camera: Camera, plane: Plane, model: Segmenter,
                   exclude: np.ndarray | None = None, around: Around | None = None) -> Registration:
    """Every instance the image shows on the plane (see the module's docstring); with `around`,
    only those whose segments come within its radius of one of its points (`touches`), the
    others still hiding what they stand in front of."""
    segments = model.segments(rgb, exclude)
    if exclude is not None:   # what no label explains next to the hand is the rest of the hand
        near = ndimage.binary_dilation(exclude, iterations=HAND_MARGIN)
        segments = [s for s in segments if s.label != UNKNOWN or not (s.mask & near).any()]
    segments = segments[:MAX_SEGMENTS]   # `Segmenter.segments` gives them largest first
    union = np.zeros(rgb.shape[:2], bool) if exclude is None else exclude.copy()
    for seg in segments:
        union |= seg.mask
    if around is not None:
        segments = [seg for seg in segments if touches(seg.mask, camera, around)]
    out = Registration(camera, plane, model, rgb)
    count: dict[str, int] = {}
    segments = [part for seg in segments for part in _split(seg, camera, plane, model, union & ~seg.mask)]
    for seg in segments:
        hidden = union & ~seg.mask   # the hand and the other instances may hide part of it
        placed = _place(seg, camera, plane, model, hidden, rgb)
        if placed is None:
            continue
        k = count[placed[0]] = count.get(placed[0], 0) + 1
        f = Found(f"{placed[0]}-{k}", *placed)
        out.found.append(f)
        out.segments[f.name] = (seg, hidden)
    return out


Around = tuple[np.ndarray, float]
"""World points (N, 3) and a radius [m]: where a registration looks (`touches`)."""


def touches(mask: np.ndarray, camera: Camera, around: Around) -> bool:
    """Whether the bounding box of `mask`'s pixels comes within the radius of `around` of one of
    its points, as the image shows them (the radius scaled to pixels at each point's depth)."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if not len(rows):
        return False
    points, radius = around
    uv, z = camera.project(np.asarray(points, dtype=float).reshape(-1, 3))
    for (u, v), depth in zip(uv.tolist(), z.tolist()):
        if depth <= 0.0:
            continue
        du = max(cols[0] - u, 0.0, u - cols[-1] - 1)
        dv = max(rows[0] - v, 0.0, v - rows[-1] - 1)
        if math.hypot(du, dv) <= radius * camera.fx / depth:
            return True
    return False


class Registration:
    """What `register_image` found, with each instance's segment kept (in the process that
    registered it) so that an instance can be fitted again as another label (`refit`)."""

    def __init__(self, camera: Camera, plane: Plane, model: Segmenter, rgb: np.ndarray) -> None:
        self.camera, self.plane, self.model, self.rgb = camera, plane, model, rgb
        self.found: list[Found] = []
        self.segments: dict[str, tuple[Segment, np.ndarray]] = {}

    def take(self, f: Found) -> None:
        """`f` (a refitted instance) stands for the instance of its name."""
        self.found = [f if g.name == f.name else g for g in self.found]

    def measured(self, f: Found) -> Found | None:
        """`f`'s segment as an object of no known type: its size measured from the segment."""
        if not f.explained and f.label == UNKNOWN:
            return f
        seg, hidden = self.segments[f.name]
        placed = _place(replace_label(seg, UNKNOWN), self.camera, self.plane, self.model, hidden, self.rgb)
        return None if placed is None else Found(f.name, *placed)

    def parts(self, f: Found, among: list[Found]) -> list[Found]:
        """The object instances of `among` (other than `f`) whose segments lie, by at least
        `PART_OF` of their pixels, inside `f`'s silhouette: parts of `f` the segmenter painted
        apart."""
        return [g for g in among if g.name != f.name and g.kind == "object"
                and within(self.camera, f.pos, f.yaw, f.solid, self.segments[g.name][0].mask) >= PART_OF]

    def refit(self, f: Found, label: str) -> Found | None:
        """`f`'s segment fitted with `label`'s solid: the instance as that label, if its solid
        explains the segment (and, for an object, the segment covers `MIN_COVER` of its solid)."""
        x = self.model.labels.get(label)
        seg, hidden = self.segments[f.name]
        if x is None:
            return None
        placed = fit(self.camera, seg.mask, x.solid, self.plane, hidden=hidden)
        if placed is None or placed.iou < FIT_IOU:
            return None
        if x.kind == "object" and covered(self.camera, placed.pos, placed.yaw, x.solid, seg.mask) < MIN_COVER:
            return None
        return Found(f.name, label, x.kind, placed.pos + np.r_[x.residual, 0.0], placed.yaw, x.solid, placed.iou,
                     True, f.colour, f.pixels)


def replace_label(seg: Segment, label: str) -> Segment:
    return replace(seg, label=label)


def _split(seg: Segment, camera: Camera, plane: Plane, model: Segmenter, hidden: np.ndarray) -> list[Segment]:
    """`seg`, or the two instances of its label it paints where two touch (LIBERO-Spatial's two
    black bowls side by side make one component): a segment of an object label more than
    `SPLIT_AREA` times the silhouette of one instance at its foot is fitted as one, and what that
    leaves, at least `SPLIT_REST` of an instance, is a second."""
    label = model.labels.get(seg.label)
    if label is None or label.kind != "object":
        return [seg]
    start = first_guess(camera, seg.mask, label.solid, plane)
    if start is None:
        return [seg]
    cols, rows = np.arange(seg.mask.shape[1]) + 0.5, np.arange(seg.mask.shape[0]) + 0.5
    z = plane.a * start[0] + plane.b * start[1] + plane.c + label.solid.half[2]
    one = int(silhouette_rows(camera, np.r_[start, z], 0.0, label.solid, cols, rows).sum())
    if one == 0 or seg.pixels <= SPLIT_AREA * one:
        return [seg]
    placed = fit(camera, seg.mask, label.solid, plane, hidden=hidden)
    if placed is None:
        return [seg]
    drawn = silhouette_rows(camera, placed.pos, placed.yaw, label.solid, cols, rows)
    first = seg.mask & drawn
    rest = ndimage.binary_opening(seg.mask & ~ndimage.binary_dilation(drawn), iterations=1)
    if rest.sum() < SPLIT_REST * one or first.sum() < MIN_UNKNOWN:
        return [seg]
    return [replace(seg, mask=first, pixels=int(first.sum())), replace(seg, mask=rest, pixels=int(rest.sum()))]


def _place(seg: Segment, camera: Camera, plane: Plane, model: Segmenter, hidden: np.ndarray, rgb: np.ndarray):
    label = model.labels.get(seg.label)
    coloured = colour_mask(rgb, seg)   # the image's own edges where they tell it apart (else its painting)
    if label is not None:
        # an object: its solid fitted to the image's own edges (the network's painting, and so the residual its
        # painting leaves, not used); a fixture, or a pale object that does not stand out: to the painting, with
        # the residual
        mask = coloured if label.kind == "object" else seg.mask
        own = mask is not seg.mask
        placed = fit(camera, mask, label.solid, plane, hidden=hidden & ~mask)
        if placed is not None and placed.iou >= FIT_IOU:
            pos = placed.pos + (0.0 if own else np.r_[label.residual, 0.0])
            return label.name, label.kind, pos, placed.yaw, label.solid, placed.iou, True, seg.colour, seg.pixels
    if seg.pixels < MIN_UNKNOWN:
        return None
    mask = coloured   # no declared solid to fit the network's painting to
    hidden = hidden & ~mask
    fits: list[tuple[Solid, Placed]] = []   # its own measured size; the solid of the label the network guessed
    measured = measure(camera, mask, plane, rgb)
    if measured is not None and OBJECT_HEIGHT[0] <= measured.height <= OBJECT_HEIGHT[1]:
        fits.append((measured, _fit_either_way(camera, mask, measured, plane, hidden)))
    guess = model.labels.get(seg.guess)
    if guess is not None and guess.kind == "object":   # an object that looks like no type, shaped like one
        placed = _fit_either_way(camera, mask, guess.solid, plane, hidden)
        fits.append((guess.solid, placed if placed is not None and placed.iou >= FIT_IOU else None))
    fits = [(sol, placed) for sol, placed in fits if placed is not None]
    if not fits:
        return None
    solid, placed = max(fits, key=lambda sp: sp[1].iou)
    return UNKNOWN, "object", placed.pos, placed.yaw, solid, placed.iou, False, seg.colour, seg.pixels


def _fit_either_way(camera: Camera, mask: np.ndarray, solid: Solid, plane: Plane, hidden: np.ndarray
                    ) -> Placed | None:
    """`fit` of a solid whose turn nothing declares (an object of no known type), never from its
    top: searched from its wider side across the camera's view and along it, the better kept
    (the search turns a start by at most about 40 degrees; a camera need not look along a world
    axis)."""
    across = camera.rotation[:2, 0]   # the image's u axis, in the world
    yaw = math.atan2(across[1], across[0])
    starts = (yaw,) if solid.round_ else (yaw, yaw + math.pi / 2)
    placed = [p for p in (fit(camera, mask, solid, plane, yaw0=y, hidden=hidden, from_top=False) for y in starts)
              if p is not None]
    return max(placed, key=lambda p: p.iou) if placed else None


def _colour_distance(phrase: Phrase, colour: np.ndarray) -> float:
    if not phrase.colours:
        return 0.0
    return min(float(np.linalg.norm(np.asarray(COLOURS[c]) - colour)) for c in phrase.colours)


def _size_score(phrase: Phrase, f: Found) -> float:
    """Lower for an instance that fits the phrase's size words (small: smaller volume)."""
    volume = 8 * f.solid.half[0] * f.solid.half[1] * f.solid.half[2]
    if any(s in ("small", "little", "short") for s in phrase.sizes):
        return volume
    if any(s in ("big", "large", "tall", "long", "wide") for s in phrase.sizes):
        return -volume
    return 0.0


def _choose(phrase: Phrase, candidates: list[Found], found: list[Found], instruction: str) -> Found | None:
    if not candidates:
        return None
    if len(candidates) > 1:
        landmarks = {w: f.pos for f in found if f not in candidates for w in f.label.split("_")}
        name = pick(instruction, phrase.noun.split()[-1], {f.name: f.pos for f in candidates}, landmarks)
        if name is not None:
            return next(f for f in candidates if f.name == name)
    return min(candidates, key=lambda f: (_colour_distance(phrase, f.colour), _size_score(phrase, f), -f.iou))


def resolve(clauses: tuple[ParsedClause, ...], registration: Registration, instruction: str
            ) -> list[tuple[Found, Found]]:
    """For each clause, the (object, destination) instances it names; `ReferentError` names
    the phrase nothing matches. Destinations first: a fixture of the phrase's class, else an
    object of it (a movable destination); where the segmenter labelled none, an instance its
    solid explains once fitted again as that class. Then objects: an instance of the phrase's
    type; where there is none, or where a spatial phrase picks among them, also one fitted
    again as that type (`Registration.refit`); and for a phrase of no known type (or a familiar
    noun no instance of its type answers), what no type explains: the unexplained instances,
    and the instances of types the instruction does not name, that match its colour words,
    fitted again as an object of their own measured size (`Registration.measured`). The other
    objects that are parts of an instructed one (`Registration.parts`) leave `registration`."""
    taken: set[str] = set()
    named = {c.object.target for c in clauses} | {c.destination.target for c in clauses}
    dests = []
    for c in clauses:
        found = registration.found
        candidates = [f for f in found if f.kind == "fixture" and f.label == c.destination.target]
        if not candidates:   # a movable destination (LIBERO's plates, bowls and baskets are objects)
            candidates = [f for f in found if f.label == c.destination.target and f.name not in taken]
        if not candidates or c.destination.spatial:
            # a destination the segmenter did not label (a fixture on a host it never saw it on); where a
            # spatial phrase says there are several, also one it took for a type the instruction does not name
            # that the destination's class explains as well
            for f in found:
                if f.name in taken or f.label == c.destination.target:
                    continue
                if f.explained and not (c.destination.spatial and f.label not in named):
                    continue
                g = registration.refit(f, c.destination.target)
                if g is not None and (not f.explained or g.iou >= f.iou):
                    candidates.append(g)
        dest = _choose(c.destination, candidates, found, instruction)
        if dest is None:
            raise ReferentError(f"no registered instance matches the destination {c.destination.text!r}")
        registration.take(dest)
        taken.add(dest.name)
        dests.append(dest)
    out = []
    for c, dest in zip(clauses, dests):
        found = registration.found
        free = [f for f in found if f.name not in taken]
        candidates = [f for f in free if f.kind == "object" and f.explained and f.label == c.object.target]
        if (not candidates or c.object.spatial) and c.object.target is not None:
            # a familiar object the segmenter did not label; where a spatial phrase picks one of several, also
            # one it did not label beside those it did
            candidates += [g for g in (registration.refit(f, c.object.target) for f in free if not f.explained)
                           if g is not None]
        if not candidates:   # an unseen object, or a familiar name over a new geometry: what no type explains
            others = [f for f in free if not f.explained or f.label not in named or f.kind == "fixture"]
            coloured = [f for f in others if c.object.colours and _colour_distance(c.object, f.colour) < COLOUR_MATCH]
            pool = coloured or [f for f in free if not f.explained]
            candidates = [g for g in (registration.measured(f) for f in pool) if g is not None]
        obj = _choose(c.object, candidates, found, instruction)
        if obj is None:
            raise ReferentError(f"no registered instance matches the object {c.object.text!r}")
        registration.take(obj)
        taken.add(obj.name)
        out.append((obj, dest))
    free = [f for f in registration.found if f.name not in taken]
    parts = {g.name for obj, _ in out for g in registration.parts(obj, free)}
    registration.found = [f for f in registration.found if f.name not in parts]
    return out


COLOUR_MATCH = 0.45
"""A segment's colour is the phrase's colour word within this distance in RGB [0, 1]."""


def footprint_yaw(yaw: float) -> float:
    """A yaw in (-pi/2, pi/2] (a box is the same turned by a half turn)."""
    return (yaw + math.pi / 2) % math.pi - math.pi / 2
