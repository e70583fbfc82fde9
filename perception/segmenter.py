"""A segmenter fitted on demonstrations (the ``fitted:DIR`` detector of the proxy's grounding):
a small fully convolutional network that labels every pixel of a calibrated camera's image as
``background``, an ``unknown`` object, or one of the object and fixture types of the
demonstrations, trained on demonstration frames whose pixels are labelled by the recorded poses
alone: each entity's declared solid (`silhouette.Solid`) projected at its recorded pose through
the camera, nearest first; the hand's pixels (its box at the recorded tool pose) count neither
way. No segmentation render, no downloaded weights: what it knows is what the demonstrations
the statistics are mined from show.

Two augmentations keep it from learning the demonstrations' layouts instead of the objects:
instances cut from one frame and pasted, shifted, into another (copy-paste: an object on a host
it was never demonstrated on), and random flat-coloured solids painted in and labelled
``unknown`` (what an object no type explains looks like: the unseen objects of the C axis).

It learns to paint each instance's projected solid, which is what `silhouette.fit` matches, so
the registration of a segment is unbiased where the solid is declared right; the median
residual left over the demonstrations is kept per label (`Label.residual`) and added back.

A pixel is foreground where the background is less probable than `FOREGROUND`; its label is the
most probable one; a segment whose mean probability of its label is under `UNSURE` is
``unknown`` too: an object no type explains (an unseen object).

The network needs PyTorch (the ``learned`` extra, the CPU build). A fitted segmenter is a
folder: ``segmenter.json`` (labels, their solids and residuals, the input size) beside
``segmenter.pt`` (the weights, loaded with ``weights_only``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from .camera import Camera, quat_matrix
from .errors import GroundingError
from .silhouette import Solid, silhouette

BACKGROUND, UNKNOWN = "background", "unknown"
IGNORE = -100
"""The training label of a pixel that counts neither way (the hand's)."""
FOREGROUND = 0.5
"""A pixel is foreground where the background is less probable than this."""
PASTE, DISTRACT = 0.5, 0.5
"""Per training image, the chance of a pasted instance and of a painted unknown solid."""
UNSURE = 0.6
"""A segment whose mean probability of its label is under this is of no known label."""
SAME_COLOUR, SHADE = 0.12, 0.7
"""Two touching components whose median colours (RGB in [0, 1]) are this near are one object,
also where, both of a colour (`MIN_SATURATION`), one is the other under another shading: scaled
by a factor of at least `SHADE` (an unseen box's lit top face and its darker front face)."""
COLOUR_GROW, COLOUR_PART, COLOUR_KEEP, MIN_SATURATION = 3, 0.2, 0.5, 0.25
"""`colour_mask`: [px] how far past the network's segment its colour is looked for; a part of the
colour's pixels is kept where it holds at least this share of the segment's pixels that the
largest part holds; the colour's mask is kept where it overlaps the segment by at least this;
a colour less saturated than this is told from what surrounds it by its chromaticity instead
(`PALE_RING`, `PALE_CONTRAST`)."""
PALE_RING, PALE_CONTRAST = 6, 0.3
"""`colour_mask`: [px] the width of the ring around a segment (past `COLOUR_GROW`) whose median
colour is what surrounds it (a coloured object of that colour keeps the network's mask); for a
pale object (white, grey, black), the least distance (RGB in [0, 1]) between its colour and that
one for its pixels to be told apart from it, else it keeps the network's mask (a white mug on a
pale table)."""
MIN_SEGMENT = 12
"""[px] A segment smaller than this (at the image's size) is dropped."""
SIZE = 112
"""[px] The network's input side: images are resized to it; it labels a grid of half that side,
scaled back to the image's size."""
FORMAT, VERSION = "reguide-segmenter", 2


@dataclass(frozen=True)
class Label:
    """What the registration knows of a label: its kind (``object`` or ``fixture``), its
    declared solid, and the median residual (recorded minus registered position, world x and y
    [m]) the demonstrations show for it."""

    name: str
    kind: str
    solid: Solid
    residual: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class Segment:
    label: str
    mask: np.ndarray      # (H, W) bool, at the image's size
    pixels: int
    colour: np.ndarray    # (3,) median RGB in [0, 1]
    confidence: float     # mean probability of its label over its pixels
    guess: str = UNKNOWN  # the most probable label, also where it is under `UNSURE`


@dataclass(frozen=True)
class Box:
    """A labelled instance of a demonstration frame: its box's centre [m], its orientation
    (w, x, y, z)."""

    label: str
    centre: np.ndarray
    quat: np.ndarray


def label_frame(camera: Camera, boxes: Sequence[Box], solids: dict[str, Solid], hand: np.ndarray | None,
                names: Sequence[str]) -> np.ndarray:
    """Per pixel the index in `names` of the nearest solid whose projection covers it (0:
    background); `hand` (H, W bool) the hand's pixels, `IGNORE` over everything."""
    h, w = camera.height, camera.width
    vv, uu = np.mgrid[0:h, 0:w]
    grid = (uu.ravel() + 0.5, vv.ravel() + 0.5)
    out = np.zeros(h * w, np.int64)
    depth = np.full(h * w, np.inf)
    index = {n: i for i, n in enumerate(names)}
    for box in boxes:
        solid = solids.get(box.label)
        if solid is None:
            continue
        rot = quat_matrix(box.quat)
        covered = silhouette(camera, np.asarray(box.centre, float), math.atan2(rot[1, 0], rot[0, 0]), solid, grid)
        dist = float(np.linalg.norm(np.asarray(box.centre) - camera.position))
        near = covered & (dist < depth)
        out[near], depth[near] = index[box.label], dist
    out = out.reshape(h, w)
    if hand is not None:
        out[hand] = IGNORE
    return out


def _resize(rgb: np.ndarray, side: int) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(np.ascontiguousarray(rgb)).resize((side, side), Image.Resampling.BOX))


def _network(classes: int):
    import torch
    from torch import nn

    def block(a: int, b: int, stride: int = 1) -> nn.Sequential:
        return nn.Sequential(nn.Conv2d(a, b, 3, stride, 1), nn.GroupNorm(4, b), nn.ReLU(),
                             nn.Conv2d(b, b, 3, 1, 1), nn.GroupNorm(4, b), nn.ReLU())

    class Net(nn.Module):
        """An encoder of four downsamplings and a decoder with skips back to half the input's
        resolution (a small U-Net); its labels are scaled to the image's size."""

        def __init__(self) -> None:
            super().__init__()
            self.e1, self.e2 = block(3, 24, 2), block(24, 32, 2)
            self.e3, self.e4 = block(32, 48, 2), block(48, 64, 2)
            self.d3, self.d2, self.d1 = block(64 + 48, 48), block(48 + 32, 32), block(32 + 24, 24)
            self.head = nn.Conv2d(24, classes, 1)

        def forward(self, x):
            up = nn.functional.interpolate
            e1 = self.e1(x)
            e2 = self.e2(e1)
            e3 = self.e3(e2)
            e4 = self.e4(e3)
            d3 = self.d3(torch.cat([up(e4, size=e3.shape[-2:]), e3], 1))
            d2 = self.d2(torch.cat([up(d3, size=e2.shape[-2:]), e2], 1))
            d1 = self.d1(torch.cat([up(d2, size=e1.shape[-2:]), e1], 1))
            return self.head(d1)

    return Net()


def _augment(images: np.ndarray, targets: np.ndarray, pool_x, pool_y, rng: np.random.Generator
             ) -> tuple[np.ndarray, np.ndarray]:
    """A training batch (N, 3, S, S) uint8 images and (N, S/2, S/2) labels, augmented: with
    chance `PASTE` an instance of a random frame of the pool pasted, shifted, over each; with
    chance `DISTRACT` a random flat-coloured solid painted in as ``unknown``."""
    images, targets = images.copy(), targets.copy()
    n, _, side, _ = images.shape
    out = targets.shape[1]
    scale = side // out
    for k in range(n):
        if rng.random() < PASTE:
            j = int(rng.integers(len(pool_y)))
            lab = pool_y[j].numpy()
            ids = [c for c in np.unique(lab) if c >= 2]
            if ids:
                c = int(rng.choice(ids))
                mask = lab == c
                dv, du = (int(v) for v in rng.integers(-out // 5, out // 5 + 1, 2))
                moved = np.roll(np.roll(mask, dv, 0), du, 1)
                targets[k][moved] = c
                big = np.repeat(np.repeat(mask, scale, 0), scale, 1)
                big_moved = np.roll(np.roll(big, dv * scale, 0), du * scale, 1)
                src = np.roll(np.roll(pool_x[j].numpy(), dv * scale, 1), du * scale, 2)
                images[k][:, big_moved] = src[:, big_moved]
        if rng.random() < DISTRACT:
            centre = rng.uniform(0.15, 0.85, 2) * out
            radius = rng.uniform(2.0, 7.0)
            angles = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(4, 8))))
            poly = centre + radius * np.c_[np.cos(angles), np.sin(angles)] * rng.uniform(0.6, 1.4, (len(angles), 1))
            vv, uu = np.mgrid[0:side, 0:side]
            inside = np.ones((side, side), bool)
            hull = poly * scale
            for (x0, y0), (x1, y1) in zip(hull, np.roll(hull, -1, axis=0)):
                inside &= (x1 - x0) * (vv + 0.5 - y0) - (y1 - y0) * (uu + 0.5 - x0) >= 0
            colour = rng.integers(0, 256, 3)
            shade = rng.uniform(0.7, 1.0, (side, 1)) * np.ones((1, side))   # a lit top, a darker front
            images[k][:, inside] = np.clip(colour[:, None] * shade[inside][None], 0, 255).astype(np.uint8)
            small = inside[scale // 2::scale, scale // 2::scale]
            targets[k][small] = 1
    return images, targets


class Segmenter:
    """The fitted segmenter: its labels (`names`: background, unknown, then the `labels`) and
    its network."""

    def __init__(self, labels: list[Label], net, size: int = SIZE) -> None:
        self.labels = {x.name: x for x in labels}
        self.names = self.label_names(labels)
        self.net, self.size = net, size

    @staticmethod
    def label_names(labels: Sequence[Label]) -> list[str]:
        """The network's classes, in order."""
        return [BACKGROUND, UNKNOWN] + [x.name for x in labels]

    # -- run time --------------------------------------------------------------------------

    def probabilities(self, rgb: np.ndarray) -> np.ndarray:
        """Per pixel the probability of every label of `names`, (C, H, W), at the image's size."""
        import torch

        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise GroundingError(f"an RGB image (H, W, 3) is needed, got shape {rgb.shape}")
        x = torch.from_numpy(np.array(_resize(rgb, self.size))).permute(2, 0, 1)[None].float() / 255.0
        with torch.inference_mode():
            p = torch.softmax(self.net(x), dim=1)
            p = torch.nn.functional.interpolate(p, size=rgb.shape[:2], mode="bilinear", align_corners=False)
        return p[0].numpy()

    def segments(self, rgb: np.ndarray, exclude: np.ndarray | None = None) -> list[Segment]:
        """The connected segments of every foreground label, largest first; `exclude` (H, W
        bool): pixels never part of one (the hand, where its pose is known)."""
        p = self.probabilities(rgb)
        fg = p[0] < FOREGROUND
        if exclude is not None:
            fg &= ~exclude
        best = np.argmax(p[1:], axis=0) + 1
        parts: list[tuple[int, np.ndarray]] = []   # (label index, mask) of every connected component
        for k in range(1, len(self.names)):
            mask = fg & (best == k)
            if np.count_nonzero(mask) < MIN_SEGMENT:
                continue
            labelled, count = ndimage.label(mask, structure=np.ones((3, 3)))
            parts += [(k, labelled == j) for j in range(1, count + 1)]
        sure = [k > 1 and float(p[k][m].mean()) >= UNSURE for k, m in parts]
        out = [s for s in (self._segment(rgb, p, k, m) for k, m in _merged(parts, sure, rgb))
               if s.pixels >= MIN_SEGMENT]
        return sorted(out, key=lambda s: -s.pixels)

    def _segment(self, rgb: np.ndarray, p: np.ndarray, k: int, mask: np.ndarray) -> Segment:
        confidence = float(p[k][mask].mean())
        return Segment(self.names[k] if confidence >= UNSURE and k > 1 else UNKNOWN, mask, int(np.count_nonzero(mask)),
                       np.median(rgb[mask], axis=0) / 255.0, confidence, self.names[k])

    # -- fitting ---------------------------------------------------------------------------

    @staticmethod
    def fit(frames: Iterable[tuple[np.ndarray, np.ndarray]], labels: list[Label], epochs: int = 12,
            batch: int = 32, seed: int = 0, log=None) -> Segmenter:
        """Train on (RGB image, label indices into background, hand, `labels`) pairs."""
        import torch

        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        images, targets = [], []
        out = SIZE // 2   # the network's output side
        for rgb, lab in frames:
            images.append(_resize(rgb, SIZE))
            step = lab.shape[0] / out
            idx = (np.arange(out) * step + step / 2).astype(int)
            targets.append(lab[np.ix_(idx, idx)])
        if not images:
            raise GroundingError("the segmenter needs demonstration frames to fit on")
        x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous()
        y = torch.from_numpy(np.stack(targets)).long()
        classes = 2 + len(labels)
        counts = torch.bincount(y[y >= 0].ravel(), minlength=classes).float()
        counts[1] = counts[2:].mean()   # the unknown solids are painted in as training goes
        weight = (counts.sum() / (counts + 1.0)).clamp(max=50.0) ** 0.5   # rare labels are not drowned
        net = _network(classes)
        opt = torch.optim.AdamW(net.parameters(), 3e-3, weight_decay=1e-4)
        steps = epochs * math.ceil(len(x) / batch)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, 3e-3, total_steps=steps)
        loss_fn = torch.nn.CrossEntropyLoss(weight=weight / weight.mean(), ignore_index=IGNORE)
        for epoch in range(epochs):
            order = rng.permutation(len(x))
            total = 0.0
            for i in range(0, len(x), batch):
                sel = order[i:i + batch]
                xb, yb = _augment(x[sel].numpy(), y[sel].numpy(), x, y, rng)
                xb = torch.from_numpy(xb).float() / 255.0
                gain = torch.empty(len(sel), 1, 1, 1).uniform_(0.85, 1.15)
                xb = (xb * gain + torch.empty(len(sel), 3, 1, 1).uniform_(-0.04, 0.04)).clamp(0, 1)
                loss = loss_fn(net(xb), torch.from_numpy(yb))
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
                total += float(loss.detach()) * len(sel)
            if log is not None:
                log(f"epoch {epoch + 1}/{epochs}: loss {total / len(x):.4f}")
        net.eval()
        return Segmenter(labels, net)

    def with_residuals(self, residuals: dict[str, tuple[float, float]]) -> Segmenter:
        labels = [Label(x.name, x.kind, x.solid, residuals.get(x.name, x.residual)) for x in self.labels.values()]
        return Segmenter(labels, self.net, self.size)

    # -- the folder ------------------------------------------------------------------------

    def save(self, folder: str | Path) -> None:
        import torch

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        meta = {"format": FORMAT, "version": VERSION, "size": self.size,
                "labels": [{"name": x.name, "kind": x.kind, "half": list(x.solid.half), "round": x.solid.round_,
                            "residual": list(x.residual)} for x in self.labels.values()]}
        torch.save(self.net.state_dict(), folder / "segmenter.pt")
        (folder / "segmenter.json").write_text(json.dumps(meta, indent=1) + "\n")

    @staticmethod
    def load(folder: str | Path) -> Segmenter:
        """A fitted segmenter; `GroundingError` names what is missing or wrong."""
        folder = Path(folder)
        try:
            meta = json.loads((folder / "segmenter.json").read_text())
        except FileNotFoundError:
            raise GroundingError(f"{folder}: no segmenter.json (fit one with reguide-sim fit-detector)") from None
        except json.JSONDecodeError as exc:
            raise GroundingError(f"{folder}/segmenter.json: not JSON ({exc})") from None
        if meta.get("format") != FORMAT or meta.get("version") != VERSION:
            raise GroundingError(f"{folder}/segmenter.json: not a {FORMAT} file of version {VERSION}")
        try:
            labels = [Label(x["name"], x["kind"], Solid(tuple(float(v) for v in x["half"]), bool(x["round"])),
                            tuple(float(v) for v in x["residual"])) for x in meta["labels"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise GroundingError(f"{folder}/segmenter.json: a label is malformed ({exc})") from None
        try:
            import torch
        except ImportError:
            raise GroundingError("the fitted segmenter needs PyTorch: pip install 'reguide[learned]'") from None
        net = _network(2 + len(labels))
        try:
            net.load_state_dict(torch.load(folder / "segmenter.pt", weights_only=True))
        except FileNotFoundError:
            raise GroundingError(f"{folder}: no segmenter.pt") from None
        except (RuntimeError, OSError) as exc:
            raise GroundingError(f"{folder}/segmenter.pt: its weights do not load ({exc})") from None
        net.eval()
        return Segmenter(labels, net, int(meta.get("size", SIZE)))


def _merged(parts: list[tuple[int, np.ndarray]], sure: list[bool], rgb: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """Each component the network is not sure of (``unknown``, or its label under `UNSURE`)
    joined to the largest larger component it touches that shares its colour (`_alike`); each
    group labelled as its largest part. Where the network's labels split
    one object (an unseen box painted half as a known type, half as ``unknown``; a zone's
    corner), the registration sees it whole. Two components it is sure of are never joined: each
    unsure one joins one other, so a group holds at most one sure component."""
    n = len(parts)
    size = np.array([np.count_nonzero(m) for _, m in parts])
    colour = np.array([np.median(rgb[m], axis=0) / 255.0 for _, m in parts]).reshape(n, 3)
    boxes = np.array([_box(m) for _, m in parts]).reshape(n, 4)   # first row, past the last; the same for columns
    larger = (size[None, :] > size[:, None]) | ((size[None, :] == size[:, None])
                                                 & (np.arange(n)[None, :] < np.arange(n)[:, None]))
    alike = _alike(colour)
    into = list(range(n))
    for i in np.flatnonzero(~np.asarray(sure, bool)):
        r0, r1, c0, c1 = boxes[i]
        near = (boxes[:, 0] <= r1) & (boxes[:, 1] >= r0) & (boxes[:, 2] <= c1) & (boxes[:, 3] >= c0)
        candidates = np.flatnonzero(larger[i] & alike[i] & near)
        if not len(candidates):
            continue
        window = (slice(max(r0 - 1, 0), r1 + 1), slice(max(c0 - 1, 0), c1 + 1))
        grown = ndimage.binary_dilation(parts[i][1][window], structure=np.ones((3, 3)))
        touching = [j for j in candidates if (grown & parts[j][1][window]).any()]
        if touching:
            into[i] = int(max(touching, key=lambda j: size[j]))

    def root(i: int) -> int:   # each join is into a larger component: no cycles
        while into[i] != i:
            i = into[i]
        return i

    groups: dict[int, np.ndarray] = {}   # by its root, the group's largest component
    for i in range(n):
        r = root(i)
        groups[r] = groups[r] | parts[i][1] if r in groups else parts[i][1]
    return [(parts[r][0], mask) for r, mask in groups.items()]


def _alike(colour: np.ndarray) -> np.ndarray:
    """(N, N) bool: which of N median colours (N, 3) are one surface's (`SAME_COLOUR`, `SHADE`)."""
    return same_surface(colour[:, None], colour[None, :])


def same_surface(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether colours `a` and `b` (RGB in [0, 1], broadcast over their leading axes) are one
    surface's: within `SAME_COLOUR`, or, both of a colour (saturation at least
    `MIN_SATURATION`), within it once `b` is scaled to `a`'s brightness by a factor between
    `SHADE` and 1 / `SHADE` (the same paint under another shading). Greys, whites and beiges are
    never taken for shadings of each other: LIBERO's basket would take in the pale floor beside it."""
    bright_a, bright_b = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
    ratio = bright_a / np.maximum(bright_b, 1e-6)
    shaded = np.linalg.norm(a - b * ratio[..., None], axis=-1) <= SAME_COLOUR
    within = (ratio >= SHADE) & (ratio <= 1 / SHADE) & (saturation(a) >= MIN_SATURATION) & (
        saturation(b) >= MIN_SATURATION)
    return (shaded & within) | (np.linalg.norm(a - b, axis=-1) <= SAME_COLOUR)


def saturation(colour: np.ndarray) -> np.ndarray:
    """(max - min) / max of RGB colours (..., 3)."""
    top = colour.max(axis=-1)
    return (top - colour.min(axis=-1)) / np.maximum(top, 1e-6)


def chromaticity(colour: np.ndarray) -> np.ndarray:
    """RGB colours (..., 3) divided by their sum: what is left of a colour under another shading."""
    return colour / np.maximum(colour.sum(axis=-1, keepdims=True), 1e-3)


def colour_mask(rgb: np.ndarray, seg: Segment) -> np.ndarray:
    """An object's pixels from its colour: those within `COLOUR_GROW` px of the segment that
    are its surface's, in the connected parts the segment holds. The network paints a grid of
    4 px, rounded at the corners, and a solid fitted to that painting is off by a residual that
    depends on where the object stands and on the scene around it (the white carton 1 cm off on
    another host's table); an unseen object's measured size (`silhouette.measure`) needs the
    image's own edges too.

    A surface of a colour (saturation at least `MIN_SATURATION`) is `same_surface` as the
    segment's median colour, where what surrounds it (the median of the `PALE_RING` around the
    segment) is not: LIBERO's chocolate pudding on the living room's brown table is of the
    table's colour, and its colour's pixels bled 3 px all round, the fit to them 2.1 cm off where
    the fit to the network's painting is 0.8 cm. A pale one (white, grey, black) is not told
    from a table by saturation, and its shaded faces are darker, not another hue: its pixels are
    those whose chromaticity is nearer its own than that of what surrounds it, where its colour
    stands out from that by `PALE_CONTRAST`. A segment whose colour does not stand out so, or
    whose pixels so found overlap it by less than `COLOUR_KEEP`, keeps the network's mask."""
    c = np.asarray(seg.colour, float)
    window = ndimage.binary_dilation(seg.mask, iterations=COLOUR_GROW)
    ring = ndimage.binary_dilation(window, iterations=PALE_RING) & ~window
    if not ring.any():
        return seg.mask
    around = np.median(rgb[ring], axis=0) / 255.0
    alike = np.zeros_like(seg.mask)
    if saturation(c) >= MIN_SATURATION:
        if same_surface(around[None], c)[0]:
            return seg.mask
        alike[window] = same_surface(rgb[window].astype(float) / 255.0, c)
    else:
        if np.linalg.norm(c - around) < PALE_CONTRAST:
            return seg.mask
        hue = chromaticity(rgb[window].astype(float) / 255.0)
        alike[window] = (np.linalg.norm(hue - chromaticity(c), axis=-1)
                         < np.linalg.norm(hue - chromaticity(around), axis=-1))
    alike = ndimage.binary_fill_holes(ndimage.binary_opening(alike))
    labelled, count = ndimage.label(alike, structure=np.ones((3, 3)))
    if count == 0:
        return seg.mask
    held = ndimage.sum(seg.mask, labelled, index=np.arange(count + 1))
    held[0] = 0
    out = (held > COLOUR_PART * held.max())[labelled]
    overlap = np.count_nonzero(out & seg.mask) / np.count_nonzero(out | seg.mask)
    return out if overlap >= COLOUR_KEEP else seg.mask


def _box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """The rows and columns a mask spans: first, one past the last."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
