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


def decode_mask(rle: dict[str, Any]) -> np.ndarray:
    """COCO RLE (compressed string or uncompressed list counts) -> bool HxW."""
    h, w = rle["size"]
    if isinstance(rle["counts"], list):
        rle = mask_utils.frPyObjects(rle, h, w)
    else:
        rle = {"size": [h, w], "counts": rle["counts"].encode("ascii")}
    return mask_utils.decode(rle).astype(bool)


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
    data = read_json(path, "COCO annotations")
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key), list):
            raise FomtoolError(f"malformed COCO annotations {path}: no {key!r} list")
    return data
