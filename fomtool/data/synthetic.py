"""Synthetic plain-background "photos" with exact masks: for cutout tests, benchmarks and the
demo fixtures (`fixtures/make_photos.py`), where no real photos may be shipped.

What a phone photo of an object on a sheet of paper has, in simple form: an uneven light
(gradient, vignette), paper grain, a shaded object (cylinder, box faces, radial), labels and
stripes, a soft cast shadow and a dark contact shadow, lens softness, sensor noise and JPEG.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fomtool.data.images import decode_image, encode_image

SHAPES = ("can", "box", "bottle", "fruit", "block")
COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (200, 30, 40),
    "blue": (30, 70, 190),
    "green": (40, 150, 60),
    "yellow": (230, 200, 40),
    "orange": (235, 120, 30),
    "purple": (120, 50, 150),
    "brown": (120, 75, 40),
    "black": (35, 35, 40),
    "silver": (170, 172, 178),
    "teal": (20, 140, 140),
}
BACKGROUNDS: dict[str, tuple[int, int, int]] = {
    "white": (236, 236, 232),
    "grey": (190, 192, 194),
    "beige": (225, 212, 185),
    "paleblue": (200, 215, 230),
    "dark": (45, 45, 50),
}


@dataclass
class PhotoSpec:
    shape: str = "can"
    colour: tuple[int, int, int] = COLOURS["red"]
    background: tuple[int, int, int] = BACKGROUNDS["white"]
    scale: float = 0.35  # object height / image height
    center: tuple[float, float] = (0.5, 0.55)  # fractions of width, height
    angle: float = 0.0  # degrees, in-plane tilt
    stripe: tuple[int, int, int] | None = (240, 240, 240)  # label/stripe colour, None = plain
    label: str | None = None  # text printed on the stripe (None: 5 random letters)
    shadow: float = 0.35  # how much the cast shadow darkens the paper (0..1)
    shadow_offset: tuple[float, float] = (0.06, 0.03)  # fractions of the object height
    light: float = 0.15  # strength of the illumination gradient
    noise: float = 2.5  # sensor noise (std, 0-255)
    jpeg_quality: int = 90


def random_spec(rng: np.random.Generator, low_contrast: bool = False) -> PhotoSpec:
    """A random photo of a random object; `low_contrast` puts it close to the paper colour."""
    bg_name = rng.choice(list(BACKGROUNDS))
    bg = np.array(BACKGROUNDS[bg_name], float)
    if low_contrast:
        # A pale, tinted object on a similar paper: mostly a hue/chroma difference.
        # A tint off the grey axis: a darker shade of the paper's own colour would be a
        # shadow, which no colour rule can tell from an object.
        grey = np.ones(3) / np.sqrt(3)
        for _ in range(50):
            tint = rng.normal(0, 1, 3)
            tint = tint / (np.linalg.norm(tint) + 1e-6) * rng.uniform(30, 45)
            colour = np.clip(bg + tint - rng.uniform(5, 15), 0, 255)
            d = colour - bg
            if np.linalg.norm(d - (d @ grey) * grey) >= 20:
                break
    else:
        names = [n for n in COLOURS if not (bg_name == "dark" and n == "black")]
        colour = np.array(COLOURS[rng.choice(names)], float)
    stripe = (
        None
        if rng.random() < 0.3
        else tuple(
            int(v)
            for v in rng.choice([(240, 240, 240), (30, 30, 30), (230, 190, 40), (200, 30, 40)])
        )
    )
    return PhotoSpec(
        shape=str(rng.choice(SHAPES)),
        colour=tuple(int(v) for v in colour),
        background=tuple(int(v) for v in bg),
        scale=float(rng.uniform(0.3, 0.55)),
        center=(float(rng.uniform(0.38, 0.62)), float(rng.uniform(0.42, 0.6))),
        angle=float(rng.uniform(-25, 25)),
        stripe=stripe,
        shadow=float(rng.uniform(0.15, 0.45)),
        shadow_offset=(float(rng.uniform(-0.12, 0.12)), float(rng.uniform(0.0, 0.08))),
        light=float(rng.uniform(0.05, 0.25)),
        noise=float(rng.uniform(1.5, 3.5)),
        jpeg_quality=int(rng.integers(80, 95)),
    )


def photo(
    spec: PhotoSpec, height: int, width: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Render one photo: (RGB uint8 HxWx3 after JPEG, exact bool mask HxW)."""
    ss = 3  # the object is drawn supersampled: anti-aliased edges like a real lens
    obj_h = spec.scale * height * ss
    cx, cy = spec.center[0] * width * ss, spec.center[1] * height * ss
    rot = cv2.getRotationMatrix2D((0.0, 0.0), spec.angle, 1.0)
    parts = [(poly @ rot[:, :2].T + (cx, cy), t) for poly, t in _parts(spec.shape, obj_h, rng)]

    # Only the object's box is drawn at ss times the resolution.
    pts = np.concatenate([p for p, _ in parts])
    x0 = max(0, int(pts[:, 0].min()) // ss * ss - ss)
    y0 = max(0, int(pts[:, 1].min()) // ss * ss - ss)
    x1 = min(width * ss, (int(pts[:, 0].max()) // ss + 2) * ss)
    y1 = min(height * ss, (int(pts[:, 1].max()) // ss + 2) * ss)
    h_c, w_c = y1 - y0, x1 - x0
    silhouette = np.zeros((h_c, w_c), np.uint8)
    tone = np.zeros((h_c, w_c), np.float32)
    for poly, t in parts:
        p = (poly - (x0, y0)).astype(np.int32)
        cv2.fillPoly(silhouette, [p], 255)
        cv2.fillPoly(tone, [p], t)
    surface = _surface(h_c, w_c, spec, np.array(spec.colour, np.float32), silhouette, rng)
    obj = np.clip(surface * tone[..., None], 0, 255) * (silhouette > 0)[..., None]

    # Down to the photo's resolution: coverage (alpha) and the premultiplied object colour.
    size = (w_c // ss, h_c // ss)
    cover_c = cv2.resize((silhouette > 0).astype(np.float32), size, interpolation=cv2.INTER_AREA)
    obj_c = cv2.resize(obj, size, interpolation=cv2.INTER_AREA)
    cover = np.zeros((height, width), np.float32)
    premult = np.zeros((height, width, 3), np.float32)
    ny, nx = y0 // ss, x0 // ss
    cover[ny : ny + size[1], nx : nx + size[0]] = cover_c
    premult[ny : ny + size[1], nx : nx + size[0]] = obj_c

    paper = _paper(height, width, spec, rng)
    shadow = _shadow(cover, spec.scale * height, spec)
    img = paper * (1.0 - spec.shadow * shadow)[..., None] * (1 - cover[..., None]) + premult
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    img = img + rng.normal(0, spec.noise, img.shape).astype(np.float32)
    rgb = np.clip(img, 0, 255).astype(np.uint8)
    rgb = decode_image(encode_image(rgb, ".jpg", spec.jpeg_quality))
    return rgb, cover >= 0.5


def _parts(shape: str, h: float, rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
    """Polygons (object space, centred at 0) with a brightness tone each."""

    def ellipse(cx: float, cy: float, rx: float, ry: float, a0=0, a1=360) -> np.ndarray:
        t = np.deg2rad(np.linspace(a0, a1, 72))
        return np.stack([cx + rx * np.cos(t), cy + ry * np.sin(t)], 1)

    def rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)

    if shape == "can":
        w = h * rng.uniform(0.45, 0.65)
        ry = w * rng.uniform(0.12, 0.25)
        top, bot = -h / 2 + ry, h / 2 - ry
        return [
            (ellipse(0, bot, w / 2, ry), 0.85),
            (rect(-w / 2, top, w / 2, bot), 1.0),
            (ellipse(0, top, w / 2, ry), 1.25),
        ]
    if shape == "box":
        w, d = h * rng.uniform(0.5, 0.9), h * rng.uniform(0.15, 0.3)
        x0, y0 = -w / 2 - d / 4, -h / 2 + d / 2
        front = rect(x0, y0, x0 + w, h / 2)
        top = np.array(
            [[x0, y0], [x0 + d / 2, y0 - d / 2], [x0 + w + d / 2, y0 - d / 2], [x0 + w, y0]], float
        )
        side = np.array(
            [
                [x0 + w, y0],
                [x0 + w + d / 2, y0 - d / 2],
                [x0 + w + d / 2, h / 2 - d / 2],
                [x0 + w, h / 2],
            ],
            float,
        )
        return [(front, 1.0), (top, 1.2), (side, 0.75)]
    if shape == "bottle":
        w = h * rng.uniform(0.3, 0.42)
        neck = w * 0.38
        shoulder = -h / 2 + h * 0.35
        body = rect(-w / 2, shoulder, w / 2, h / 2)
        cap = rect(-neck / 2, -h / 2, neck / 2, shoulder - w * 0.25)
        return [(ellipse(0, shoulder, w / 2, w * 0.3), 1.05), (body, 1.0), (cap, 0.9)]
    if shape == "fruit":
        rx, ry = h * rng.uniform(0.38, 0.5), h / 2
        return [(ellipse(0, 0, rx, ry), 1.0)]
    # block: an irregular convex polygon
    n = int(rng.integers(5, 8))
    t = (np.arange(n) + rng.uniform(-0.3, 0.3, n)) * (2 * np.pi / n)
    r = h / 2 * rng.uniform(0.75, 1.0, n)
    return [(np.stack([r * np.cos(t), r * np.sin(t)], 1), 1.0)]


def _paper(H: int, W: int, spec: PhotoSpec, rng: np.random.Generator) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    a = rng.uniform(0, 2 * np.pi)
    ramp = (np.cos(a) * (xx / W - 0.5) + np.sin(a) * (yy / H - 0.5)) * 2
    vignette = ((xx / W - 0.5) ** 2 + (yy / H - 0.5) ** 2) * 0.6
    light = 1.0 + spec.light * 0.5 * ramp - spec.light * vignette
    grain = cv2.GaussianBlur(rng.normal(0, 1, (H, W)).astype(np.float32), (0, 0), 0.7) * 1.5
    bg = np.array(spec.background, np.float32)
    return bg * light[..., None] + grain[..., None]


def _shadow(cover: np.ndarray, obj_h: float, spec: PhotoSpec) -> np.ndarray:
    """A soft cast shadow (offset, blurred) plus a tight dark contact shadow, 0..1."""
    dx, dy = spec.shadow_offset[0] * obj_h, spec.shadow_offset[1] * obj_h
    shift = np.float32([[1, 0, dx], [0, 1, dy]])
    cast = cv2.warpAffine(cover, shift, (cover.shape[1], cover.shape[0]))
    cast = cv2.GaussianBlur(cast, (0, 0), max(1.0, obj_h * 0.06))
    contact = cv2.GaussianBlur(cover, (0, 0), max(0.5, obj_h * 0.015))
    return np.clip(0.8 * cast + 0.5 * contact, 0, 1)


def _surface(
    H: int,
    W: int,
    spec: PhotoSpec,
    colour: np.ndarray,
    silhouette: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """Object colour with cylinder-like shading, a label band or stripes, and some print."""
    ys, xs = np.nonzero(silhouette)
    x0, x1 = xs.min(), xs.max() + 1
    y0, y1 = ys.min(), ys.max() + 1
    surf = np.empty((H, W, 3), np.float32)
    surf[:] = colour
    u = (np.arange(W, dtype=np.float32) - x0) / max(1, x1 - x0)
    shading = 0.75 + 0.35 * np.sin(np.clip(u, 0, 1) * np.pi)  # bright centre, dark rims
    surf *= shading[None, :, None]
    if spec.stripe is not None:
        band = slice(int(y0 + 0.35 * (y1 - y0)), int(y0 + 0.6 * (y1 - y0)))
        surf[band] = np.array(spec.stripe, np.float32) * shading[None, :, None]
        text = spec.label or "".join(rng.choice(list("ABCDEFGHJKLMNPRSTUVWXYZ"), 5))
        org = (int(x0 + 0.18 * (x1 - x0)), int(y0 + 0.53 * (y1 - y0)))
        scale = (x1 - x0) / 260
        ink = tuple(float(v) for v in (255 - np.array(spec.stripe)) * 0.8)
        cv2.putText(
            surf,
            text,
            org,
            cv2.FONT_HERSHEY_SIMPLEX,
            scale,
            ink,
            max(1, int(scale * 2)),
            cv2.LINE_AA,
        )
    return surf


def table_photo(kind: str, height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """An empty work scene (for `capture --backgrounds`): "wood", "mat" (a cutting mat with a
    grid) or "desk" (a pale desk in front of a wall)."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    if kind == "wood":
        base = np.array([150, 105, 65], np.float32)
        wobble = cv2.GaussianBlur(rng.normal(0, 1, (height, width)).astype(np.float32), (0, 0), 8)
        grain = np.sin(yy / height * 40 + wobble * 25 + np.sin(xx / width * 3) * 2)
        fine = np.sin(yy / height * 300 + wobble * 60)
        img = base * (0.85 + 0.12 * grain[..., None] + 0.08 * fine[..., None])
    elif kind == "mat":
        img = np.empty((height, width, 3), np.float32)
        img[:] = (40, 95, 75)
        step = max(8, width // 16)
        for v in range(0, width, step):
            cv2.line(img, (v, 0), (v, height), (110, 160, 140), 1, cv2.LINE_AA)
        for v in range(0, height, step):
            cv2.line(img, (0, v), (width, v), (110, 160, 140), 1, cv2.LINE_AA)
    elif kind == "desk":
        img = np.empty((height, width, 3), np.float32)
        horizon = int(height * rng.uniform(0.2, 0.35))
        img[:horizon] = (205, 200, 190)
        img[horizon:] = (225, 222, 215)
        img[horizon : horizon + 3] = (120, 115, 110)
    else:
        raise ValueError(f"unknown table kind {kind!r}")
    a = rng.uniform(0, 2 * np.pi)
    light = 1.0 + 0.12 * (np.cos(a) * (xx / width - 0.5) + np.sin(a) * (yy / height - 0.5))
    img = cv2.GaussianBlur(img * light[..., None], (0, 0), 0.6)
    img = img + rng.normal(0, 2.5, img.shape).astype(np.float32)
    rgb = np.clip(img, 0, 255).astype(np.uint8)
    return decode_image(encode_image(rgb, ".jpg", 90))
