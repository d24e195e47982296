"""COCO annotations with RLE masks: the format of composed scenes and test sets.

Categories are FO ids, `supercategory` the coarse category; each image may carry fomtool's
extra fields (e.g. `present` for composed one-vs-rest scenes).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from pycocotools import mask as mask_utils

from fomtool.errors import FomtoolError
from fomtool.workspace import atomic_write_json, read_json


def encode_mask(mask: np.ndarray) -> dict[str, Any]:
    """Binary HxW mask -> JSON-ready COCO RLE ({"size": [h, w], "counts": str})."""
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(v) for v in rle["size"]], "counts": rle["counts"].decode("ascii")}


def decode_mask(seg: Any, size: tuple[int, int] | None = None) -> np.ndarray:
    """A COCO segmentation -> bool HxW: RLE (compressed string or list counts) or polygons
    ([[x1, y1, x2, y2, ...], ...], what CVAT exports; they need the image `size` (h, w)).
    Malformed ones, or an RLE whose size is not `size`, raise FomtoolError."""
    return mask_utils.decode(to_rle(seg, size)).astype(bool)


def to_rle(seg: Any, size: tuple[int, int] | None = None) -> dict[str, Any]:
    """The pycocotools RLE of a segmentation, checked (see decode_mask)."""
    if isinstance(seg, list):
        if size is None:
            raise FomtoolError("a polygon segmentation needs its image's size")
        polys = [p for p in seg if isinstance(p, list)]
        if not polys or len(polys) != len(seg) or any(
            len(p) < 6 or len(p) % 2 or not all(_number(v) for v in p) for p in polys
        ):
            raise FomtoolError("malformed polygon segmentation: expected [[x1, y1, x2, y2, ...]]")
        return mask_utils.merge(mask_utils.frPyObjects(polys, *size))
    if not isinstance(seg, dict) or not isinstance(seg.get("size"), list):
        raise FomtoolError(f"malformed segmentation: expected RLE or polygons, got {_short(seg)}")
    hw = seg["size"]
    if len(hw) != 2 or not all(isinstance(v, int) and v > 0 for v in hw):
        raise FomtoolError(f"malformed RLE: size {hw!r} is not [height, width]")
    h, w = hw
    if size is not None and (h, w) != tuple(size):
        raise FomtoolError(f"RLE of size {h}x{w} on an image of {size[0]}x{size[1]}")
    counts = seg.get("counts")
    if isinstance(counts, list) and all(isinstance(c, int) and c >= 0 for c in counts):
        runs = counts
        rle = mask_utils.frPyObjects({"size": [h, w], "counts": counts}, h, w)
    elif isinstance(counts, str) and counts.isascii():
        runs = _string_counts(counts)
        rle = {"size": [h, w], "counts": counts.encode("ascii")}
    else:
        raise FomtoolError("malformed RLE: counts must be a string or a list of counts >= 0")
    if runs is None or sum(runs) != h * w:
        raise FomtoolError(f"malformed RLE: its runs do not cover {h}x{w} pixels")
    return rle


def _string_counts(s: str) -> list[int] | None:
    """Run lengths of COCO's compressed counts string (maskApi.c rleFrString); None if bad."""
    runs: list[int] = []
    p = 0
    while p < len(s):
        x = k = 0
        more = True
        while more:
            if p >= len(s) or not 48 <= ord(s[p]) < 48 + 64:
                return None
            c = ord(s[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(runs) > 2:
            x += runs[-2]
        if x < 0:
            return None
        runs.append(x)
    return runs


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v)


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def mask_bbox(mask: np.ndarray) -> list[float]:
    """COCO bbox [x, y, w, h] of a binary mask (pixel-edge convention)."""
    # row/column any() instead of np.nonzero: several times faster on full-size masks
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        return [0.0, 0.0, 0.0, 0.0]
    x0, y0 = float(cols[0]), float(rows[0])
    return [x0, y0, float(cols[-1]) + 1 - x0, float(rows[-1]) + 1 - y0]


def annotation(
    ann_id: int, image_id: int, category_id: int, mask: np.ndarray, **extra: Any
) -> dict[str, Any]:
    return {
        "id": ann_id,
        "image_id": image_id,
        "category_id": category_id,
        "segmentation": encode_mask(mask),
        "area": int(mask.sum()),
        "bbox": mask_bbox(mask),
        "iscrowd": 0,
        **extra,
    }


def categories(cards: list[Any]) -> list[dict[str, Any]]:
    """COCO categories from FO cards: id 1.., name = FO id, supercategory = coarse category."""
    return [
        {
            "id": i + 1,
            "name": c.id,
            "supercategory": c.category,
            "phrase": c.phrase,
            "similar_group": c.similar_group,
        }
        for i, c in enumerate(cards)
    ]


def write_coco(
    path: Path,
    images: list[dict],
    annotations: list[dict],
    cats: list[dict],
    info: dict[str, Any] | None = None,
) -> Path:
    return atomic_write_json(
        path, {"info": info or {}, "images": images, "annotations": annotations, "categories": cats}
    )


def load_coco(path: Path) -> dict[str, Any]:
    """A COCO file checked for what fomtool reads: the three lists and their keys."""
    data = read_json(path, "COCO annotations")
    if not isinstance(data, dict):
        raise FomtoolError(
            f"malformed COCO annotations {path}: expected a JSON object with images,"
            f" annotations and categories, got a {type(data).__name__}"
        )
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key), list):
            raise FomtoolError(f"malformed COCO annotations {path}: no {key!r} list")
    need = {"images": ("id", "file_name"), "annotations": ("image_id", "category_id",
            "segmentation"), "categories": ("id", "name")}  # fmt: skip
    for key, fields in need.items():
        for n, item in enumerate(data[key]):
            if not isinstance(item, dict) or any(f not in item for f in fields):
                raise FomtoolError(
                    f"malformed COCO annotations {path}: {key}[{n}] needs {', '.join(fields)}"
                )
    return data
