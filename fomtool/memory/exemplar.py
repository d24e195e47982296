"""The exemplar prompt: SAM3's own visual prompt, nothing learned.

Before registering anything, a user of SAM3 would point at the object: a box around the FO in
its own photos, through SAM3's geometry encoder (`Segmenter.exemplar_tokens`). That is
Table I's `exemplar` row. The geometry encoder pools its boxes from one image, so up to
`EXEMPLAR_VIEWS` capture photos (spread over the capture order, i.e. over viewpoints) are
tiled 2 x 2 into one square view, each with a positive box from its cutout's mask.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor

from fomtool.data.cutout import no_cutouts_message, usable_cutouts
from fomtool.data.images import read_image
from fomtool.errors import FomtoolError
from fomtool.seg.vocabulary import VISUAL_PROMPT
from fomtool.workspace import Workspace

EXEMPLAR_VIEWS = 4
TILE_PX = 504  # a tile of the mosaic: the paper's test-image side
PAD_GREY = 114  # letterbox padding, as detectors pad


def exemplar_view(
    ws: Workspace, fo_id: str, views: int = EXEMPLAR_VIEWS
) -> tuple[np.ndarray, np.ndarray]:
    """(the mosaic RGB, boxes (views, 4) xyxy normalised to it, one per tile) of FO `fo_id`:
    up to `views` of its usable cutouts' capture photos, evenly spaced over the captures."""
    ws.load_card(fo_id)
    items = usable_cutouts(ws, fo_id)  # the index only: four of them are read, not all
    if not items:
        raise FomtoolError(no_cutouts_message(ws, fo_id))
    pick = np.unique(np.linspace(0, len(items) - 1, min(views, len(items))).round())
    cols = math.ceil(math.sqrt(len(pick)))
    rows = math.ceil(len(pick) / cols)
    canvas = np.full((rows * TILE_PX, cols * TILE_PX, 3), PAD_GREY, np.uint8)
    boxes = []
    for k, i in enumerate(pick.astype(int)):
        item = items[i]
        rgba = read_image(ws.cutouts_dir(fo_id) / item["file"], alpha=True, need_alpha=True)
        ys, xs = np.nonzero(rgba[..., 3] >= 128)
        if not len(xs):
            raise FomtoolError(f"{ws.cutouts_dir(fo_id) / item['file']}: an empty cutout")
        photo = read_image(ws.captures_dir(fo_id) / item["capture"])
        h, w = photo.shape[:2]
        s = TILE_PX / max(h, w)
        nw, nh = max(1, round(w * s)), max(1, round(h * s))
        y0 = (k // cols) * TILE_PX + (TILE_PX - nh) // 2
        x0 = (k % cols) * TILE_PX + (TILE_PX - nw) // 2
        small = cv2.resize(photo, (nw, nh), interpolation=cv2.INTER_AREA)
        canvas[y0 : y0 + nh, x0 : x0 + nw] = small
        box = np.array([x0 + xs.min() * s, y0 + ys.min() * s,
                        x0 + (xs.max() + 1) * s, y0 + (ys.max() + 1) * s])  # fmt: skip
        boxes.append(box / np.tile(canvas.shape[1::-1], 2))
    return canvas, np.asarray(boxes, np.float32)


@torch.no_grad()
def exemplar_prompts(
    ws: Workspace, seg: Any, fo_ids: list[str], views: int = EXEMPLAR_VIEWS
) -> tuple[Tensor, Tensor]:
    """(tokens (F, T, D), valid (F, T)) of each FO's exemplar prompt, as `eval-seg` queries
    them: the positive boxes of its mosaic (padding where an FO has fewer views)."""
    try:
        seg.concept_tokens([VISUAL_PROMPT])
    except FomtoolError:
        raise FomtoolError(
            f"segmenter {seg.checkpoint} has no visual-prompt word ({VISUAL_PROMPT!r}) in its "
            "vocabulary, so it takes no exemplar prompts: use the real SAM3 or a "
            "third-generation embedded segmenter"
        ) from None
    tokens, valid = [], []
    for fo in fo_ids:
        view, boxes = exemplar_view(ws, fo, views)
        k = len(boxes)
        padded = np.zeros((views, 4), np.float32)
        padded[:k] = boxes
        labels = torch.full((1, views), -10)
        labels[0, :k] = 1
        vis = seg.vision(seg.preprocess([view]))
        t, v = seg.exemplar_tokens(vis, torch.from_numpy(padded)[None], labels)
        tokens.append(t[0])
        valid.append(v[0])
    return torch.stack(tokens), torch.stack(valid)
