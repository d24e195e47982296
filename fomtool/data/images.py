"""Reading and writing images. Arrays are RGB (or RGBA) uint8, HxWxC, everywhere in fomtool."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from fomtool.errors import FomtoolError
from fomtool.workspace import atomic_write_bytes

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


def read_image(path: Path, alpha: bool = False, need_alpha: bool = False) -> np.ndarray:
    """RGB (or RGBA with alpha=True) uint8. Unreadable or corrupt files raise FomtoolError,
    and so does a file without an alpha channel when need_alpha (a cutout: alpha = mask)."""
    path = Path(path)
    if not path.is_file():
        raise FomtoolError(f"image not found: {path}")
    data = np.fromfile(str(path), dtype=np.uint8)
    img = _imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise FomtoolError(f"cannot read image (corrupt or not an image): {path}")
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / max(1, int(img.max())))
    if need_alpha and (img.ndim != 3 or img.shape[2] != 4):
        raise FomtoolError(
            f"{path} has no alpha channel: a cutout is an RGBA PNG whose alpha is the mask"
        )
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        rgba = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
        return rgba if alpha else rgba[..., :3].copy()
    rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if alpha:
        return np.dstack([rgb, np.full(rgb.shape[:2], 255, np.uint8)])
    return rgb


def _imdecode(data: np.ndarray, flags: int) -> np.ndarray | None:
    """cv2.imdecode with OpenCV's own log silenced: a broken file is our one error line, not
    that line after OpenCV's `[ WARN:0@...] PNG input buffer is incomplete` on stderr."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        return cv2.imdecode(data, flags)
    finally:
        cv2.utils.logging.setLogLevel(level)


def check_image_path(path: Path, what: str = "image") -> Path:
    """An output path an image can be written to: a known suffix, not a folder."""
    path = Path(path)
    if path.is_dir():
        raise FomtoolError(f"{what} {path} is a folder; give a file name such as out.png")
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise FomtoolError(
            f"{what} {path}: unknown image type {path.suffix or '(no suffix)'};"
            f" use one of {', '.join(IMAGE_SUFFIXES)}"
        )
    return path


def encode_image(img: np.ndarray, suffix: str, quality: int = 95) -> bytes:
    """Encode an RGB/RGBA/grey uint8 array as .jpg or .png bytes."""
    if suffix.lower() not in IMAGE_SUFFIXES:
        raise FomtoolError(f"cannot encode an image as {suffix or '(no suffix)'}")
    if img.ndim == 3 and img.shape[2] == 4:
        bgr = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    elif img.ndim == 3:
        bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    else:
        bgr = img
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if suffix in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(suffix, bgr, params)
    if not ok:
        raise FomtoolError(f"cannot encode image as {suffix}")
    return buf.tobytes()


def decode_image(data: bytes) -> np.ndarray:
    """RGB uint8 from encoded bytes (JPEG/PNG)."""
    img = _imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise FomtoolError("cannot decode image bytes")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_image(path: Path, img: np.ndarray, quality: int = 95) -> Path:
    """Atomically write an image; the format follows the suffix."""
    path = check_image_path(path)
    return atomic_write_bytes(path, encode_image(img, path.suffix.lower(), quality))


def list_images(folder: Path) -> list[Path]:
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def contact_sheet(
    tiles: list[np.ndarray], labels: list[str] | None = None, tile: int = 160, cols: int = 8
) -> np.ndarray:
    """A grid of thumbnails (RGB) with optional captions, for a person to check at a glance."""
    if not tiles:
        return np.full((tile, tile, 3), 255, np.uint8)
    cols = max(1, min(cols, len(tiles)))
    rows = (len(tiles) + cols - 1) // cols
    cap = 18 if labels else 0
    sheet = np.full((rows * (tile + cap), cols * tile, 3), 255, np.uint8)
    for i, t in enumerate(tiles):
        t = t[..., :3] if t.ndim == 3 else cv2.cvtColor(t, cv2.COLOR_GRAY2RGB)
        h, w = t.shape[:2]
        s = tile / max(h, w)
        small = cv2.resize(
            t, (max(1, int(w * s)), max(1, int(h * s))), interpolation=cv2.INTER_AREA
        )
        r, c = divmod(i, cols)
        y0, x0 = r * (tile + cap), c * tile
        sheet[y0 : y0 + small.shape[0], x0 : x0 + small.shape[1]] = small
        if labels:
            cv2.putText(
                sheet,
                labels[i][:24],
                (x0 + 2, y0 + tile + 13),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                (0, 0, 0),
                1,
                cv2.LINE_AA,
            )
    return sheet


def overlay_mask(
    img: np.ndarray,
    mask: np.ndarray,
    color=(255, 0, 80),
    alpha: float = 0.45,
    box: tuple[float, float, float, float] | None = None,
) -> np.ndarray:
    """Tint `mask` on `img` and draw its outline (and an optional xyxy box)."""
    out = img[..., :3].astype(np.float32).copy()
    m = mask.astype(bool)
    out[m] = out[m] * (1 - alpha) + np.array(color, np.float32) * alpha
    out = out.astype(np.uint8)
    contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, color, 2)
    if box is not None:
        x0, y0, x1, y1 = (int(round(v)) for v in box)
        cv2.rectangle(out, (x0, y0), (x1, y1), color, 2)
    return out
