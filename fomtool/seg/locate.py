"""`fomtool locate`: what the segmenter sees in one image for one phrase (or one FO).

The first thing a user runs: every accepted detection (after mask-NMS) with its box and
score, and an overlay picture with the masks drawn in.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fomtool.data.images import overlay_mask, read_image, write_image
from fomtool.errors import FomtoolError
from fomtool.workspace import Workspace

COLOURS = [(255, 0, 80), (0, 170, 255), (255, 190, 0), (0, 210, 120), (190, 80, 255)]


def prompt_for(ws: Workspace, phrase: str | None, fo_id: str | None) -> tuple[str, str]:
    """(phrase, source): --phrase as given, or the FO card's phrase for --fo."""
    if bool(phrase) == bool(fo_id):
        raise FomtoolError("give --phrase P or --fo ID (one of them)")
    if phrase:
        return phrase, "phrase"
    # The FO memory, where one is registered, replaces the card's phrase (memory engineer).
    return ws.load_card(fo_id).phrase, f"card:{fo_id}"


def check_inputs(image_path: Path, threshold: float) -> Path:
    """The checks every locate does before loading a model: the image exists, 0 <= T <= 1."""
    image_path = Path(image_path)
    if not image_path.is_file():
        raise FomtoolError(f"image not found: {image_path}")
    if not 0.0 <= threshold <= 1.0:
        raise FomtoolError(f"--threshold {threshold}: give a score between 0 and 1")
    return image_path


def locate(
    ws: Workspace,
    image_path: Path,
    phrase: str | None = None,
    fo_id: str | None = None,
    threshold: float = 0.5,
    out: Path | None = None,
    segmenter: Any = None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Run the workspace's segmenter on one image. Returns (summary, one row per detection)."""
    from fomtool.seg.sam3 import Segmenter

    image_path = check_inputs(image_path, threshold)
    text, source = prompt_for(ws, phrase, fo_id)
    image = read_image(image_path)
    seg = segmenter or Segmenter.from_settings(ws.settings["segmenter"])
    out_seg = seg.segment([image], [text])
    return report(ws, image_path, image, seg, out_seg, threshold, out, text,
                  {"phrase": text, "prompt": source})  # fmt: skip


def report(
    ws: Workspace,
    image_path: Path,
    image: np.ndarray,
    seg: Any,
    result: Any,
    threshold: float,
    out: Path | None,
    label: str,
    head: dict[str, Any],
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(summary, rows) of one locate query's SegOutput, and its overlay picture written."""
    dets = seg.detections(result, threshold=threshold, out_size=image.shape[:2])[0]
    rows = [
        {
            "rank": i + 1,
            "score": round(d.score, 4),
            "presence": round(d.presence, 4),
            "box_xyxy": [round(v, 1) for v in d.box_xyxy],
            "area_px": int(d.mask.sum()),
            "query": d.query,
        }
        for i, d in enumerate(dets)
    ]
    out = Path(out) if out else ws.report_dir("locate", f"{image_path.stem}.png")
    write_image(out, draw(image, dets, label))
    summary = {
        "image": str(image_path),
        **head,
        "detections": len(dets),
        "presence": round(float(result.presence[0]), 4),
        "best_query_score": round(float(result.scores[0].max()), 4),
        "threshold": threshold,
        "overlay": str(out),
        "segmenter": seg.checkpoint,
        "sha256": seg.sha256[:12],
    }
    return summary, rows


def draw(image: np.ndarray, dets: list[Any], phrase: str) -> np.ndarray:
    """Masks, boxes and scores over the image; the top detection first in red."""
    vis = image.copy()
    for i, d in enumerate(dets):
        colour = COLOURS[i % len(COLOURS)]
        vis = overlay_mask(vis, d.mask, color=colour, box=d.box_xyxy)
        x0, y0 = int(d.box_xyxy[0]), max(int(d.box_xyxy[1]) - 4, 10)
        cv2.putText(vis, f"{d.score:.2f}", (x0, y0), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1,
                    cv2.LINE_AA)  # fmt: skip
    label = f"{phrase}: {len(dets)} found" if dets else f"{phrase}: nothing accepted"
    cv2.putText(
        vis, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 2, cv2.LINE_AA
    )
    cv2.putText(vis, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return vis
