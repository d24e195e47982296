"""Procedural label artwork: what tells the members of a similar group apart.

Members of a group share a base colour (the "red" of "red can") and an accent colour; they
differ only in artwork that no short noun phrase names: stripes, bands, logo shapes, two-tone
layouts, dots, chevrons, checkers. A pattern is a `(family, params)` pair; `draw_label` paints
it on a label canvas (u around the object, v = 0 at the top row, as MuJoCo maps PNG rows).

Around cans and cups the artwork repeats `reps` times, so every viewpoint shows what makes a
member itself (a real label has a back, but a test view should never see only the shared part).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

# Named colours of the concept vocabulary (RGB). A group's base colour is a jittered shade.
COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (200, 30, 35),
    "green": (40, 150, 60),
    "blue": (35, 80, 190),
    "yellow": (240, 205, 40),
    "orange": (240, 125, 25),
    "purple": (120, 50, 150),
    "white": (235, 235, 230),
    "black": (32, 32, 34),
    "brown": (125, 80, 45),
    "pink": (235, 130, 170),
    "grey": (135, 135, 138),
    "cyan": (40, 190, 205),
}
LIGHT_COLOURS = ("white", "yellow", "pink", "cyan", "orange", "grey")

FAMILIES = ("stripes", "bands", "logo", "two_tone", "dots", "chevron", "checker")
LOGO_SHAPES = ("circle", "triangle", "square", "star", "diamond", "cross", "hexagon", "ring")


def jitter_colour(name: str, rng: np.random.Generator, amount: int = 14) -> tuple[int, int, int]:
    base = np.array(COLOURS[name], np.int32) + rng.integers(-amount, amount + 1, 3)
    return tuple(int(v) for v in np.clip(base, 0, 255))


def accent_for(colour: str, rng: np.random.Generator) -> tuple[int, int, int]:
    """A contrasting accent: dark on light bases, light on dark ones (shared by the group)."""
    if colour in LIGHT_COLOURS:
        choices = [(25, 25, 30), (20, 40, 110), (120, 20, 25), (30, 80, 40)]
    else:
        choices = [(245, 245, 240), (250, 215, 80), (230, 230, 235), (245, 200, 160)]
    return choices[int(rng.integers(len(choices)))]


# ---------------------------------------------------------------------------------------------
# Pattern parameters


def random_params(family: str, rng: np.random.Generator) -> dict[str, Any]:
    """Parameters of one pattern of `family`; two draws of one family give "hard" mates."""
    u = lambda lo, hi: round(float(rng.uniform(lo, hi)), 3)  # noqa: E731
    if family == "stripes":
        return {"count": int(rng.integers(1, 4)), "width": u(0.06, 0.18), "offset": u(0, 1)}
    if family == "bands":
        n = int(rng.integers(1, 4))
        return {"centres": sorted(u(0.15, 0.85) for _ in range(n)), "width": u(0.05, 0.14)}
    if family == "logo":
        shape = LOGO_SHAPES[int(rng.integers(len(LOGO_SHAPES)))]
        return {"shape": shape, "size": u(0.45, 0.75), "v": u(0.38, 0.62)}
    if family == "two_tone":
        style = ("straight", "wave", "diagonal")[int(rng.integers(3))]
        return {"style": style, "fraction": u(0.25, 0.42), "top": bool(rng.integers(2))}
    if family == "dots":
        return {
            "rows": int(rng.integers(2, 5)),
            "cols": int(rng.integers(1, 4)),
            "radius": u(0.2, 0.38),
        }
    if family == "chevron":
        return {
            "v": u(0.3, 0.7),
            "amplitude": u(0.06, 0.16),
            "width": u(0.05, 0.1),
            "periods": int(rng.integers(1, 4)),
        }
    if family == "checker":
        return {"v": u(0.3, 0.7), "rows": int(rng.integers(1, 3)), "cols": int(rng.integers(2, 5))}
    raise ValueError(f"unknown pattern family {family!r}")


def signature(family: str, params: dict[str, Any]) -> tuple:
    """A coarse key: patterns with one signature would look alike, so mates differ in it."""
    p = params
    if family == "stripes":
        return (family, p["count"], round(p["width"] * 10))
    if family == "bands":
        return (family, len(p["centres"]), tuple(round(c * 5) for c in p["centres"]))
    if family == "logo":
        return (family, p["shape"])
    if family == "two_tone":
        return (family, p["style"], p["top"])
    if family == "dots":
        return (family, p["rows"], p["cols"])
    if family == "chevron":
        return (family, p["periods"], round(p["amplitude"] * 20))
    if family == "checker":
        return (family, p["rows"], p["cols"])
    raise ValueError(family)


# ---------------------------------------------------------------------------------------------
# Drawing: one tile (h x w) per repetition; coordinates in tile fractions.

AA = cv2.LINE_AA


def _poly(shape: str, cx: float, cy: float, r: float) -> np.ndarray:
    if shape == "triangle":
        a = np.radians([-90, 30, 150])
        pts = np.stack([np.cos(a), np.sin(a)], 1)
    elif shape == "square":
        pts = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * 0.8
    elif shape == "diamond":
        pts = np.array([[0, -1], [0.75, 0], [0, 1], [-0.75, 0]])
    elif shape == "hexagon":
        a = np.radians(np.arange(6) * 60)
        pts = np.stack([np.cos(a), np.sin(a)], 1)
    elif shape == "star":
        a = np.radians(np.arange(10) * 36 - 90)
        rad = np.where(np.arange(10) % 2 == 0, 1.0, 0.42)
        pts = np.stack([np.cos(a) * rad, np.sin(a) * rad], 1)
    elif shape == "cross":
        t = 0.34
        pts = np.array(
            [
                [-t, -1],
                [t, -1],
                [t, -t],
                [1, -t],
                [1, t],
                [t, t],
                [t, 1],
                [-t, 1],
                [-t, t],
                [-1, t],
                [-1, -t],
                [-t, -t],
            ]
        )
    else:
        raise ValueError(shape)
    return (pts * r + [cx, cy]).round().astype(np.int32)


def _draw_tile(tile: np.ndarray, family: str, p: dict[str, Any], accent: tuple) -> None:
    h, w = tile.shape[:2]
    if family == "stripes":
        sw = max(2, int(p["width"] * w / p["count"] * 1.6))
        for i in range(p["count"]):
            x = int(((p["offset"] + i / p["count"]) % 1.0) * w)
            cv2.rectangle(tile, (x - sw // 2, 0), (x + sw // 2, h), accent, -1)
            if x + sw // 2 > w:  # wrap so the tile repeats seamlessly
                cv2.rectangle(tile, (x - sw // 2 - w, 0), (x + sw // 2 - w, h), accent, -1)
    elif family == "bands":
        bw = max(2, int(p["width"] * h))
        for c in p["centres"]:
            y = int(c * h)
            cv2.rectangle(tile, (0, y - bw // 2), (w, y + bw // 2), accent, -1)
    elif family == "logo":
        r = p["size"] * min(w, h) / 2
        cx, cy = w / 2, p["v"] * h
        if p["shape"] == "circle":
            cv2.circle(tile, (int(cx), int(cy)), int(r), accent, -1, AA)
        elif p["shape"] == "ring":
            cv2.circle(tile, (int(cx), int(cy)), int(r * 0.85), accent, max(2, int(r * 0.3)), AA)
        else:
            cv2.fillPoly(tile, [_poly(p["shape"], cx, cy, r)], accent, AA)
    elif family == "two_tone":
        f = p["fraction"]
        xs = np.arange(w + 1)
        if p["style"] == "straight":
            ys = np.full(w + 1, (1 - f) * h)
        elif p["style"] == "wave":
            ys = (1 - f) * h + 0.08 * h * np.sin(2 * np.pi * xs / w)
        else:  # diagonal, periodic: rises over the tile then drops back
            ys = (1 - f) * h + 0.16 * h * (np.abs(2 * xs / w - 1) - 0.5)
        pts = np.concatenate([np.stack([xs, ys], 1), [[w, h], [0, h]]]).astype(np.int32)
        if p["top"]:
            pts[:, 1] = h - pts[:, 1]
        cv2.fillPoly(tile, [pts], accent, AA)
    elif family == "dots":
        rows, cols = p["rows"], p["cols"]
        r = max(2, int(p["radius"] * min(h / rows, w / cols) / 2 * 1.6))
        for i in range(rows):
            for j in range(cols):
                x = int((j + 0.5 + 0.5 * (i % 2)) / cols * w) % w
                cv2.circle(tile, (x, int((i + 0.5) / rows * h)), r, accent, -1, AA)
    elif family == "chevron":
        n = p["periods"]
        xs = np.linspace(0, w, 4 * n + 1)
        ys = p["v"] * h + p["amplitude"] * h * np.where(np.arange(4 * n + 1) % 2 == 0, -1, 1)
        pts = np.stack([xs, ys], 1).round().astype(np.int32)
        cv2.polylines(tile, [pts], False, accent, max(2, int(p["width"] * h)), AA)
    elif family == "checker":
        rows, cols = p["rows"], p["cols"]
        sq = w / (2 * cols)
        y0 = p["v"] * h - rows * sq / 2
        for i in range(rows):
            for j in range(2 * cols):
                if (i + j) % 2 == 0:
                    x1, y1 = int(j * sq), int(y0 + i * sq)
                    cv2.rectangle(tile, (x1, y1), (int(x1 + sq) - 1, int(y1 + sq) - 1), accent, -1)
    else:
        raise ValueError(f"unknown pattern family {family!r}")


def draw_label(
    width: int,
    height: int,
    base: tuple[int, int, int],
    accent: tuple[int, int, int],
    family: str,
    params: dict[str, Any],
    reps: int = 1,
    trim: bool = False,
    seed: int = 0,
) -> np.ndarray:
    """An RGB label canvas (height x width): base colour, the pattern repeated `reps` times
    along u, an optional darker trim line at top and bottom (shared by a group), faint print
    noise so flat areas are not perfectly flat."""
    tw = width // reps
    tile = np.empty((height, tw, 3), np.uint8)
    tile[:] = base
    _draw_tile(tile, family, params, accent)
    img = np.tile(tile, (1, reps, 1))
    if img.shape[1] < width:
        img = np.concatenate([img, img[:, : width - img.shape[1]]], 1)
    if trim:
        dark = tuple(int(c * 0.6) for c in base)
        t = max(2, height // 24)
        img[:t] = dark
        img[-t:] = dark
    noise = np.random.default_rng(seed).normal(0, 3.0, img.shape[:2])[..., None]
    return np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)


def plain(
    width: int, height: int, rgb: tuple[int, int, int], seed: int = 0, noise: float = 3.0
) -> np.ndarray:
    img = np.empty((height, width, 3), np.float32)
    img[:] = rgb
    img += np.random.default_rng(seed).normal(0, noise, (height, width, 1))
    return np.clip(img, 0, 255).astype(np.uint8)


def box_atlas(
    face: int,
    base: tuple[int, int, int],
    accent: tuple[int, int, int],
    family: str,
    params: dict[str, Any],
    trim: bool,
    seed: int = 0,
) -> np.ndarray:
    """The 3x2 atlas of a box (see meshes.box): row 0 +X, -X, +Y; row 1 -Y, +Z (top), -Z."""
    side = draw_label(face, face, base, accent, family, params, 1, trim, seed)
    top = plain(face, face, base, seed + 1)
    row0 = np.concatenate([side, side[:, ::-1], side], 1)
    row1 = np.concatenate([side[:, ::-1], top, top], 1)
    return np.concatenate([row0, row1], 0)
