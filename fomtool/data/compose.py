"""compose: random copy-paste scenes (Ghiasi et al. 2021) for one FO's one-vs-rest learning.

`SceneComposer` is the generator: it pastes cutouts (RGBA crops, alpha = mask) of several FOs
on a background and yields `Scene`s in memory, with every pasted FO's visible mask. Registration
draws from it directly; `compose_fo` writes the same scenes to `scenes/<fo_id>/` as JPEGs plus
COCO annotations.

A *present* scene holds the target and 0-3 other FOs; an *absent* one holds no target and,
most of the time, a member of its similar group (a hard negative) plus other FOs. Later pastes
occlude earlier ones; an instance left with too little of itself visible is not annotated.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from fomtool.data import coco
from fomtool.data.cutout import load_cutouts, no_cutouts_message, usable_cutouts
from fomtool.data.images import (
    contact_sheet,
    encode_image,
    list_images,
    read_image,
    write_image,
)
from fomtool.errors import FomtoolError
from fomtool.progress import bar
from fomtool.workspace import Workspace, atomic_dir, now_iso

# Objects: longest side = OBJECT_SHARE of the image side, times a jitter in SCALE_JITTER, so
# a can (aspect ~0.6) spans roughly 4-14% of the image width, as in a robot camera view.
OBJECT_SHARE = 0.15
SCALE_JITTER = (0.5, 1.5)
MAX_ANGLE = 20.0  # degrees either way
MAX_OTHERS = 3  # non-target FOs in a present scene; absent scenes hold 1..MAX_OTHERS+1 FOs
P_MATE_ABSENT = 0.8  # absent scene includes a similar-group member (when the group has one)
P_MATE_PRESENT = 0.5  # present scene includes one too, so the target must be told apart
OVERFLOW = 0.1  # a patch may stick out of the frame by this share of its size
AREA_SHARE = (0.3, 0.8)  # side of the square the objects of one scene stand in / image side
EDGE_SIGMA = (0.7, 1.5)  # px: Gaussian softening of every pasted alpha edge
# An instance with less than this share of its pasted pixels visible, or fewer pixels (at
# 504 px; scaled with the image area), is dropped from the annotations (its pixels stay in the
# image, as clutter).
MIN_VISIBLE = 0.15
MIN_PIXELS = 64
MAX_TRIES = 20  # present scenes are redrawn while the target ends up hidden

# Photometric jitter. Hue stays tiny: look-alike FOs sometimes differ only in colour.
BRIGHTNESS = (0.85, 1.15)
CONTRAST = (0.85, 1.15)
SATURATION = (0.8, 1.2)
HUE_DEG = 3.0
P_BLUR, BLUR_SIGMA = 0.3, (0.4, 1.0)
P_NOISE, NOISE_SIGMA = 0.5, (1.0, 4.0)  # in 0-255 units, over the whole scene
NOISE_MARGIN = 64


@dataclass
class Instance:
    """One pasted FO in a scene: its visible mask (after later pastes) and that mask's box."""

    fo_id: str
    mask: np.ndarray  # bool HxW, the visible part
    bbox_xyxy: tuple[float, float, float, float]  # pixel-edge convention: x1 = last col + 1
    visible: float = 1.0  # share of its pasted pixels still visible


@dataclass
class Scene:
    """A composed image. `instances` lists every annotated FO (not just the target), in paste
    order; `composer.scene(target, present, scene.seed)` reproduces it."""

    image: np.ndarray  # RGB uint8, size x size
    instances: list[Instance]
    target: str | None
    present: bool
    seed: int
    dropped: list[str] = field(default_factory=list)  # pasted but too hidden to annotate


@dataclass
class Layer:
    """A patch ready to paste: premultiplied RGB and alpha (float32 in [0, 1]) at (x, y)."""

    fo_id: str
    patch: np.ndarray  # HxWx4 float32
    x: int
    y: int


# ---------------------------------------------------------------------------------------------
# Compositing and occlusion bookkeeping


def composite(background: np.ndarray, layers: list[Layer]) -> tuple[np.ndarray, list[np.ndarray]]:
    """Paste layers in order over a float RGB background. Returns the image and, per layer,
    its final weight in every pixel (its alpha times the transparency of all later layers)."""
    out = background.astype(np.float32, copy=True)
    height, width = out.shape[:2]
    weights: list[np.ndarray] = []
    for layer in layers:
        h, w = layer.patch.shape[:2]
        x0, y0 = max(layer.x, 0), max(layer.y, 0)
        x1, y1 = min(layer.x + w, width), min(layer.y + h, height)
        weight = np.zeros((height, width), np.float32)
        if x1 > x0 and y1 > y0:
            p = layer.patch[y0 - layer.y : y1 - layer.y, x0 - layer.x : x1 - layer.x]
            cover = 1.0 - p[..., 3]
            region = out[y0:y1, x0:x1]
            region *= cover[..., None]
            region += p[..., :3]
            for earlier in weights:
                earlier[y0:y1, x0:x1] *= cover
            weight[y0:y1, x0:x1] = p[..., 3]
        weights.append(weight)
    return out, weights


def bbox_xyxy(mask: np.ndarray) -> tuple[float, float, float, float]:
    """The box of a mask, xyxy, same convention as `coco.mask_bbox` (but ~100x faster)."""
    x, y, w, h = cv2.boundingRect(mask.astype(np.uint8))
    return (float(x), float(y), float(x + w), float(y + h))


def annotate(
    layers: list[Layer],
    weights: list[np.ndarray],
    min_visible: float = MIN_VISIBLE,
    min_pixels: int = MIN_PIXELS,
) -> tuple[list[Instance], list[str]]:
    """Visible masks (final weight >= 0.5) of the layers; too-hidden ones are dropped.

    Returns (instances in paste order, fo ids of the dropped layers)."""
    instances, dropped = [], []
    for layer, weight in zip(layers, weights, strict=True):
        mask = weight >= 0.5
        n = int(mask.sum())
        pasted = max(1, int((layer.patch[..., 3] >= 0.5).sum()))
        visible = n / pasted
        if n < min_pixels or visible < min_visible:
            dropped.append(layer.fo_id)
            continue
        instances.append(Instance(layer.fo_id, mask, bbox_xyxy(mask), min(visible, 1.0)))
    return instances, dropped


# ---------------------------------------------------------------------------------------------
# Patches: one cutout, jittered, scaled, flipped, rotated, with soft edges


def prepare_crop(rgba: np.ndarray, max_side: int) -> np.ndarray | None:
    """Crop an RGBA cutout to its alpha box (alpha >= 0.5) and shrink it to max_side.
    None if its alpha is empty."""
    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.dtype != np.uint8:
        raise FomtoolError(f"a cutout must be RGBA uint8 (HxWx4), got {rgba.dtype} {rgba.shape}")
    ys, xs = np.nonzero(rgba[..., 3] >= 128)
    if len(xs) == 0:
        return None
    crop = rgba[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]
    scale = max_side / max(crop.shape[:2])
    if scale < 1:
        # Premultiply first so the resize does not bleed the capture background into the rim.
        crop = _premultiplied_resize(crop, scale)
    return np.ascontiguousarray(crop)


def _premultiplied_resize(crop: np.ndarray, scale: float) -> np.ndarray:
    f = crop.astype(np.float32) / 255
    f[..., :3] *= f[..., 3:]
    h, w = crop.shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    f = cv2.resize(f, size, interpolation=cv2.INTER_AREA)
    a = f[..., 3:]
    f[..., :3] = np.where(a > 1e-4, f[..., :3] / np.maximum(a, 1e-4), 0)
    return np.clip(np.rint(f * 255), 0, 255).astype(np.uint8)


def jitter_colour(rgb: np.ndarray, alpha: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Small brightness/contrast/saturation changes and a tiny hue shift (float RGB in [0, 1])."""
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)  # H in [0, 360)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-HUE_DEG, HUE_DEG)) % 360
    hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(*SATURATION), 0, 1)
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    inside = alpha >= 0.5
    mean = float(rgb[inside].mean()) if inside.any() else 0.5
    rgb = ((rgb - mean) * rng.uniform(*CONTRAST) + mean) * rng.uniform(*BRIGHTNESS)
    return np.clip(rgb, 0, 1)


def rotate(patch: np.ndarray, angle: float, pad: int) -> np.ndarray:
    """Rotate about the centre onto a canvas that holds the whole result plus `pad` px."""
    h, w = patch.shape[:2]
    m = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle, 1.0)
    cos, sin = abs(m[0, 0]), abs(m[0, 1])
    nw = int(np.ceil(h * sin + w * cos)) + 2 * pad
    nh = int(np.ceil(h * cos + w * sin)) + 2 * pad
    m[0, 2] += (nw - w) / 2
    m[1, 2] += (nh - h) / 2
    return cv2.warpAffine(
        patch, m, (nw, nh), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )


def soften_edges(patch: np.ndarray, sigma: float) -> np.ndarray:
    """Blur the alpha edge only: the object's inside stays sharp (labels carry identity) and
    the soft rim takes the object's own colour, never the capture background's."""
    blurred = cv2.GaussianBlur(patch, (0, 0), sigma)
    a, a_soft = patch[..., 3:], blurred[..., 3:]
    colour = np.where(
        a >= 0.5,
        patch[..., :3] / np.maximum(a, 1e-6),
        blurred[..., :3] / np.maximum(a_soft, 1e-6),
    )
    return np.concatenate([np.clip(colour, 0, 1) * a_soft, a_soft], axis=2)


def make_patch(
    crop: np.ndarray,
    rng: np.random.Generator,
    longest: float,
    photometric: bool = True,
) -> np.ndarray:
    """One augmented paste of an RGBA uint8 crop, `longest` px on its longest side before
    rotation: HxWx4 float32, premultiplied RGB + alpha."""
    f = crop.astype(np.float32) / 255
    rgb, a = f[..., :3], f[..., 3:]
    if photometric:
        rgb = jitter_colour(rgb, a[..., 0], rng)
    patch = np.concatenate([rgb * a, a], axis=2)
    h, w = crop.shape[:2]
    s = longest / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    patch = cv2.resize(patch, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    if rng.random() < 0.5:
        patch = patch[:, ::-1]
    edge_sigma = rng.uniform(*EDGE_SIGMA)
    patch = rotate(np.ascontiguousarray(patch), rng.uniform(-MAX_ANGLE, MAX_ANGLE), pad=4)
    if photometric and rng.random() < P_BLUR:
        patch = cv2.GaussianBlur(patch, (0, 0), rng.uniform(*BLUR_SIGMA))
    return soften_edges(patch, edge_sigma)


# ---------------------------------------------------------------------------------------------
# Backgrounds


def _colour(rng: np.random.Generator) -> np.ndarray:
    hsv = np.array([[[rng.uniform(0, 360), rng.uniform(0, 0.6), rng.uniform(0.2, 0.95)]]])
    return cv2.cvtColor(hsv.astype(np.float32), cv2.COLOR_HSV2RGB)[0, 0]


def _low_freq_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    grid = rng.random((cells, cells), dtype=np.float32)
    return cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)


def _ramp(size: int, theta: float) -> np.ndarray:
    """x cos(theta) + y sin(theta) over the image, in image-side units."""
    axis = np.arange(size, dtype=np.float32) / size
    return axis[None, :] * np.float32(np.cos(theta)) + axis[:, None] * np.float32(np.sin(theta))


def generated_background(rng: np.random.Generator, size: int) -> np.ndarray:
    """A plain, gradient, wood-grain or noise-texture table top: float32 RGB in [0, 1]."""
    kind = rng.integers(4)
    c0, c1 = _colour(rng), _colour(rng)
    if kind == 0:  # plain
        t = np.zeros((size, size), np.float32)
    elif kind == 1:  # linear gradient at a random angle
        t = _ramp(size, rng.uniform(0, 2 * np.pi))
        t = (t - t.min()) / max(1e-6, float(t.max() - t.min()))
    elif kind == 2:  # wood: stripes bent by low-frequency noise
        u = _ramp(size, rng.uniform(0, np.pi))
        warp = _low_freq_noise(rng, size, int(rng.integers(3, 7)))
        phase = np.float32(2 * np.pi) * (
            np.float32(rng.uniform(6, 20)) * u + np.float32(rng.uniform(0.5, 2)) * warp
        )
        t = np.float32(0.5) + np.float32(0.5) * np.sin(phase)
        c0 = np.array(
            [rng.uniform(0.35, 0.75), rng.uniform(0.2, 0.5), rng.uniform(0.05, 0.3)], np.float32
        )
        c1 = c0 * np.float32(rng.uniform(0.55, 0.85))
    else:  # mottled noise texture
        t = 0.6 * _low_freq_noise(rng, size, int(rng.integers(4, 16)))
        t += 0.4 * _low_freq_noise(rng, size, int(rng.integers(24, 64)))
    # per channel: numpy broadcasting over a last axis of 3 is ~10x slower
    img = cv2.merge([np.float32(c0[i]) + np.float32(c1[i] - c0[i]) * t for i in range(3)])
    return np.clip(img, 0, 1, out=img)


def background_from(photo: np.ndarray, rng: np.random.Generator, size: int) -> np.ndarray:
    """A random square crop of a background photo, resized to size, maybe mirrored."""
    h, w = photo.shape[:2]
    side = max(1, int(min(h, w) * rng.uniform(0.6, 1.0)))
    y, x = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    crop = photo[y : y + side, x : x + side, :3]
    interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    crop = cv2.resize(crop, (size, size), interpolation=interp)
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    return crop.astype(np.float32) / 255


# ---------------------------------------------------------------------------------------------
# The generator


def scene_seed(seed: int, target: str | None, index: int) -> int:
    """The seed of scene `index` of a run; each scene is reproducible on its own."""
    key = zlib.crc32((target or "").encode())
    return int(np.random.SeedSequence([seed, key, index]).generate_state(1)[0])


class SceneComposer:
    """Random copy-paste scenes from a pool of FO cutouts.

    pool: fo_id -> RGBA uint8 crops (alpha = mask); groups: fo_id -> similar group or None;
    backgrounds: RGB photos of the work scene (empty: generate plain/gradient/textured ones).
    photometric=False turns off colour jitter, blur and noise (geometry still varies).
    """

    def __init__(
        self,
        pool: dict[str, list[np.ndarray]],
        groups: dict[str, str | None],
        backgrounds: list[np.ndarray],
        size: int = 504,
        photometric: bool = True,
        object_share: float = OBJECT_SHARE,
    ):
        if size < 32:
            raise FomtoolError(f"scene size must be >= 32 px, got {size}")
        if not pool:
            raise FomtoolError("no cutouts to compose from")
        self.size = size
        self.min_pixels = max(4, round(MIN_PIXELS * (size / 504) ** 2))
        self.photometric = photometric
        self.object_share = object_share
        max_side = int(np.ceil(object_share * SCALE_JITTER[1] * size)) + 2
        self.pool: dict[str, list[np.ndarray]] = {}
        for fo_id in sorted(pool):
            crops = [c for c in (prepare_crop(r, max_side) for r in pool[fo_id]) if c is not None]
            if not crops:
                raise FomtoolError(f"every cutout of FO {fo_id!r} has an empty alpha mask")
            self.pool[fo_id] = crops
        self.ids = list(self.pool)
        self.groups = {f: groups.get(f) for f in self.ids}
        self.backgrounds = [_rgb(b) for b in backgrounds]
        self._noise_field: np.ndarray | None = None

    # -- who goes in a scene ------------------------------------------------------------------
    def group_mates(self, fo_id: str) -> list[str]:
        group = self.groups.get(fo_id)
        return [f for f in self.ids if f != fo_id and group and self.groups[f] == group]

    def _choose(self, target: str | None, present: bool, rng: np.random.Generator) -> list[str]:
        """The FOs of one scene, in paste order."""
        others = [f for f in self.ids if f != target]
        mates = self.group_mates(target) if target else []
        if target is not None and present:
            k, want_mate = int(rng.integers(0, MAX_OTHERS + 1)), rng.random() < P_MATE_PRESENT
        else:
            k, want_mate = int(rng.integers(1, MAX_OTHERS + 2)), rng.random() < P_MATE_ABSENT
        chosen: list[str] = []
        if mates and want_mate:
            chosen.append(mates[int(rng.integers(len(mates)))])
        rest = [f for f in others if f not in chosen]
        n_rest = max(0, min(k - len(chosen), len(rest)))
        chosen += [rest[i] for i in rng.permutation(len(rest))[:n_rest]]
        if target is not None and present:
            chosen.append(target)
        return [chosen[i] for i in rng.permutation(len(chosen))]

    # -- one scene -----------------------------------------------------------------------------
    def _background(self, rng: np.random.Generator) -> np.ndarray:
        if not self.backgrounds:
            return generated_background(rng, self.size)
        photo = self.backgrounds[int(rng.integers(len(self.backgrounds)))]
        return background_from(photo, rng, self.size)

    def _noise(self, rng: np.random.Generator) -> np.ndarray:
        # Sensor noise: a random window of one fixed field is as good as fresh noise and
        # costs a slice instead of size*size*3 normal draws.
        if self._noise_field is None:
            n = self.size + NOISE_MARGIN
            self._noise_field = np.random.default_rng(0).standard_normal((n, n, 3), np.float32)
        y, x = rng.integers(0, NOISE_MARGIN + 1, 2)
        return self._noise_field[y : y + self.size, x : x + self.size]

    def _area(self, rng: np.random.Generator) -> tuple[float, float, float]:
        """The part of the table this scene's objects stand on (x, y, side): objects
        gathered in a corner overlap more than objects spread over the whole frame."""
        side = self.size * rng.uniform(*AREA_SHARE)
        return rng.uniform(0, self.size - side), rng.uniform(0, self.size - side), side

    def _layer(self, fo_id: str, rng: np.random.Generator, area: tuple) -> Layer:
        crops = self.pool[fo_id]
        crop = crops[int(rng.integers(len(crops)))]
        longest = self.object_share * self.size * rng.uniform(*SCALE_JITTER)
        patch = make_patch(crop, rng, longest, self.photometric)
        h, w = patch.shape[:2]
        ax, ay, side = area
        x = round(rng.uniform(ax, ax + side) - w / 2)
        y = round(rng.uniform(ay, ay + side) - h / 2)
        ox, oy = int(OVERFLOW * w), int(OVERFLOW * h)
        x = int(np.clip(x, -ox, max(-ox, self.size - w + ox)))
        y = int(np.clip(y, -oy, max(-oy, self.size - h + oy)))
        return Layer(fo_id, patch, x, y)

    def scene(self, target: str | None, present: bool, rng: np.random.Generator | int) -> Scene:
        """One scene. `rng` is a Generator (a scene seed is drawn from it) or the scene seed.

        present: the target is pasted (and redrawn until it is visible); absent: it is not.
        target None: 1..4 random FOs, none of them a target."""
        if target is not None and target not in self.pool:
            known = ", ".join(self.ids)
            raise FomtoolError(f"FO {target!r} has no cutouts in this composer (have: {known})")
        if isinstance(rng, np.random.Generator):
            rng = int(rng.integers(2**32))
        seed = int(rng)
        g = np.random.default_rng(seed)
        present = bool(present and target is not None)
        for _ in range(MAX_TRIES):
            ids = self._choose(target, present, g)
            background = self._background(g)
            area = self._area(g)
            layers = [self._layer(f, g, area) for f in ids]
            image, weights = composite(background, layers)
            instances, dropped = annotate(layers, weights, MIN_VISIBLE, self.min_pixels)
            if not present or any(i.fo_id == target for i in instances):
                break
        else:
            raise FomtoolError(
                f"could not compose a scene with FO {target!r} visible in {MAX_TRIES} tries:"
                " its cutouts may be empty or very thin; check fos/<id>/cutouts/"
            )
        if self.photometric and g.random() < P_NOISE:
            image += self._noise(g) * np.float32(g.uniform(*NOISE_SIGMA) / 255)
        pixels = cv2.convertScaleAbs(np.maximum(image, 0, out=image), alpha=255)  # rounds
        return Scene(pixels, instances, target, present, seed, dropped)

    def scenes(
        self, target: str | None, n_present: int, n_absent: int, seed: int
    ) -> Iterator[Scene]:
        """n_present + n_absent scenes, present and absent shuffled; deterministic per seed."""
        if n_present < 0 or n_absent < 0:
            raise FomtoolError("scene counts must be >= 0")
        if seed < 0:
            raise FomtoolError(f"seed must be >= 0, got {seed}")
        flags = np.array([True] * n_present + [False] * n_absent)
        np.random.default_rng([seed, zlib.crc32((target or "").encode())]).shuffle(flags)
        for i, present in enumerate(flags):
            yield self.scene(target, bool(present), scene_seed(seed, target, i))

    # -- from a workspace ----------------------------------------------------------------------
    @classmethod
    def from_workspace(
        cls,
        ws: Workspace,
        fo_ids: list[str] | None = None,
        include_flagged: bool = False,
        size: int = 504,
        photometric: bool = True,
    ) -> SceneComposer:
        """A composer over the cutouts of `fo_ids` (each must have cutouts), or of every FO
        that has any (None), with the workspace's backgrounds/ photos if there are some."""
        pool: dict[str, list[np.ndarray]] = {}
        for fo_id in fo_ids if fo_ids is not None else ws.fo_ids():
            if fo_ids is None and not usable_cutouts(ws, fo_id, include_flagged):
                continue  # with every FO: those without usable cutouts take no part
            pool[fo_id] = [rgba for rgba, _ in load_cutouts(ws, fo_id, include_flagged)]
        if not pool:
            raise FomtoolError(
                f"no FO in {ws.root} has usable cutouts; run `fomtool cutout --all` first"
            )
        groups = {c.id: c.similar_group for c in (ws.load_card(f) for f in pool)}
        return cls(pool, groups, load_backgrounds(ws, size), size, photometric)


def _rgb(img: np.ndarray) -> np.ndarray:
    if img.ndim != 3 or img.shape[2] not in (3, 4) or img.dtype != np.uint8:
        raise FomtoolError(f"a background must be RGB uint8 (HxWx3), got {img.dtype} {img.shape}")
    return np.ascontiguousarray(img[..., :3])


def load_backgrounds(ws: Workspace, size: int) -> list[np.ndarray]:
    """Photos in backgrounds/, shrunk so their short side is at most 2 x size."""
    folder = ws.backgrounds_dir
    photos = []
    for path in list_images(folder) if folder.is_dir() else []:
        img = read_image(path)
        s = 2 * size / min(img.shape[:2])
        if s < 1:
            new = (round(img.shape[1] * s), round(img.shape[0] * s))
            img = cv2.resize(img, new, interpolation=cv2.INTER_AREA)
        photos.append(img)
    return photos


# ---------------------------------------------------------------------------------------------
# Writing scenes/<fo_id>/


SHEET_SCENES = 12
TARGET_COLOUR, MATE_COLOUR, OTHER_COLOUR = (0, 210, 0), (255, 150, 0), (0, 120, 255)


def scene_picture(scene: Scene, mates: list[str]) -> np.ndarray:
    """The scene with every annotated instance outlined and labelled (target green, similar
    group mates orange, others blue)."""
    img = scene.image.copy()
    for inst in scene.instances:
        colour = (
            TARGET_COLOUR
            if inst.fo_id == scene.target
            else MATE_COLOUR
            if inst.fo_id in mates
            else OTHER_COLOUR
        )
        contours, _ = cv2.findContours(
            inst.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE
        )
        cv2.drawContours(img, contours, -1, colour, 2)
        x0, y0 = int(inst.bbox_xyxy[0]), max(18, int(inst.bbox_xyxy[1]) - 4)
        font = cv2.FONT_HERSHEY_SIMPLEX
        cv2.putText(img, inst.fo_id, (x0, y0), font, 0.7, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(img, inst.fo_id, (x0, y0), font, 0.7, colour, 2, cv2.LINE_AA)
    return img


MAX_SCENES = 100_000  # per FO and count: about 3 GB of JPEGs at 504 px, hours of composing


def check_counts(n_present: int, n_absent: int) -> None:
    """Scene counts that can be done: >= 1 scene in all, <= MAX_SCENES each."""
    if n_present < 0 or n_absent < 0 or n_present + n_absent == 0:
        raise FomtoolError(
            f"nothing to compose: --present {n_present} --absent {n_absent}; ask for >= 1 scene"
        )
    for flag, n in (("--present", n_present), ("--absent", n_absent)):
        if n > MAX_SCENES:
            raise FomtoolError(f"{flag} {n} is more than the {MAX_SCENES} scenes allowed per FO")


def compose_fo(
    ws: Workspace,
    fo_id: str,
    n_present: int = 256,
    n_absent: int = 64,
    seed: int = 0,
    size: int | None = None,
    include_flagged: bool = False,
    composer: SceneComposer | None = None,
) -> dict[str, Any]:
    """Write scenes/<fo_id>/: images/NNNNNN.jpg, annotations.json (COCO, RLE; each image has
    `present` and `target`), contact_sheet.png. The folder is swapped in only when complete.

    size None: the workspace's segmenter.image_size. `composer` lets `compose_all` load the
    cutouts once (its size then wins); it must hold fo_id."""
    ws.load_card(fo_id)
    from fomtool.seg.sam3 import image_size_for  # segmenter.image_size 0: its own size

    size = size or image_size_for(ws.settings["segmenter"])
    check_counts(n_present, n_absent)
    if composer is None:
        if not usable_cutouts(ws, fo_id, include_flagged):
            raise FomtoolError(no_cutouts_message(ws, fo_id, include_flagged))
        composer = SceneComposer.from_workspace(ws, None, include_flagged, size)
    if fo_id not in composer.pool:
        raise FomtoolError(no_cutouts_message(ws, fo_id, include_flagged))
    size = composer.size
    cats = coco.categories([ws.load_card(f) for f in composer.ids])
    cat_ids = {c["name"]: c["id"] for c in cats}
    mates = composer.group_mates(fo_id)
    total = n_present + n_absent
    sample = set(np.linspace(0, total - 1, min(SHEET_SCENES, total)).round().astype(int))
    images, anns, sheet, labels = [], [], [], []
    n_dropped = n_occluded = n_absent_mate = 0
    start = time.perf_counter()
    with atomic_dir(ws.scenes_dir(fo_id)) as out, bar(f"compose {fo_id}", total) as b:
        (out / "images").mkdir()
        for i, scene in enumerate(composer.scenes(fo_id, n_present, n_absent, seed)):
            name = f"images/{i:06d}.jpg"
            # No per-file fsync: the whole folder is swapped in atomically when complete.
            (out / name).write_bytes(encode_image(scene.image, ".jpg"))
            images.append(
                {
                    "id": i + 1,
                    "file_name": name,
                    "width": size,
                    "height": size,
                    "present": scene.present,
                    "target": fo_id,
                    "seed": scene.seed,
                }
            )
            for inst in scene.instances:
                anns.append(
                    coco.annotation(
                        len(anns) + 1,
                        i + 1,
                        cat_ids[inst.fo_id],
                        inst.mask,
                        visible=round(inst.visible, 4),
                    )
                )
            n_dropped += len(scene.dropped)
            n_occluded += sum(inst.visible < 0.95 for inst in scene.instances)
            n_absent_mate += not scene.present and any(j.fo_id in mates for j in scene.instances)
            if i in sample:
                sheet.append(scene_picture(scene, mates))
                labels.append(f"{i:06d} {'present' if scene.present else 'absent'}")
            b.advance()
        seconds = time.perf_counter() - start
        info = {
            "description": f"fomtool compose: one-vs-rest scenes for {fo_id}",
            "created": now_iso(),
            "target": fo_id,
            "seed": seed,
            "size": size,
            "present": n_present,
            "absent": n_absent,
            "include_flagged": include_flagged,
            "backgrounds": len(composer.backgrounds) or "generated",
            "cutouts": {f: len(c) for f, c in composer.pool.items()},
        }
        coco.write_coco(out / "annotations.json", images, anns, cats, info)
        write_image(out / "contact_sheet.png", contact_sheet(sheet, labels, tile=252, cols=4))
    return {
        "fo_id": fo_id,
        "scenes": total,
        "present": n_present,
        "absent": n_absent,
        "instances": len(anns),
        "occluded_instances": n_occluded,
        "dropped_instances": n_dropped,
        "absent_with_group_mate": f"{n_absent_mate}/{n_absent}" if mates else "no group mates",
        "categories": len(cats),
        "backgrounds": info["backgrounds"],
        "seconds": round(seconds, 2),
        "scenes_per_s": round(total / max(seconds, 1e-9), 1),
        "path": str(ws.scenes_dir(fo_id)),
    }


def compose_all(
    ws: Workspace,
    n_present: int = 256,
    n_absent: int = 64,
    seed: int = 0,
    size: int | None = None,
    include_flagged: bool = False,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """compose_fo for every FO with cutouts, loading them once. Returns (totals, per-FO rows)."""
    check_counts(n_present, n_absent)
    from fomtool.seg.sam3 import image_size_for  # segmenter.image_size 0: its own size

    size = size or image_size_for(ws.settings["segmenter"])
    composer = SceneComposer.from_workspace(ws, None, include_flagged, size)
    rows, start = [], time.perf_counter()
    for fo_id in composer.ids:
        s = compose_fo(ws, fo_id, n_present, n_absent, seed, size, include_flagged, composer)
        rows.append({k: s[k] for k in ROW_KEYS})
    totals = {
        "fos": len(rows),
        "scenes": sum(r["scenes"] for r in rows),
        "instances": sum(r["instances"] for r in rows),
        "seconds": round(time.perf_counter() - start, 2),
        "backgrounds": len(composer.backgrounds) or "generated",
        "path": str(ws.root / "scenes"),
    }
    return totals, rows


ROW_KEYS = (
    "fo_id",
    "scenes",
    "instances",
    "occluded_instances",
    "dropped_instances",
    "absent_with_group_mate",
)
