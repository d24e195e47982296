"""FO segmentation metrics on per-query results (the paper's Table I, section IV-A 3).

Each test image is queried with every registered FO. A query is *present* when the FO is
annotated in the image, *absent* otherwise; an absent query is *SimilarFO-negative* when a
member of the FO's similar group is present.

- per present query: IoU of the top accepted mask with the ground truth, 0 if none accepted;
- mIoU = mean IoU over present queries; Recall@0.5 = share of them with IoU >= 0.5;
- Prec@0.5 = correct top-1 acceptances (present, IoU >= 0.5) / all queries with an acceptance
  (any acceptance on an absent query is a false positive);
- Sim. FPR = share of SimilarFO-negative queries with an acceptance; FPR = the same over all
  absent queries.

Values are fractions in [0, 1]; a metric whose denominator is empty is None.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

IOU_THRESHOLD = 0.5
METRICS = ("miou", "recall", "precision", "sim_fpr", "fpr")
LABELS = {
    "miou": "mIoU",
    "recall": "Recall@0.5",
    "precision": "Prec@0.5",
    "sim_fpr": "Sim. FPR",
    "fpr": "FPR",
}
HIGHER_IS_BETTER = {"miou": True, "recall": True, "precision": True, "sim_fpr": False, "fpr": False}


@dataclass
class QueryResult:
    image_id: int
    fo_id: str
    present: bool  # the FO is annotated in the image
    similar: bool  # absent, and a member of its similar group is present
    accepted: bool  # the segmenter returned a detection (score >= threshold)
    iou: float = 0.0  # IoU of the top detection with the ground truth (present queries)
    score: float = 0.0  # top detection's score, or the best query score when none accepted
    presence: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def mask_iou(pred: np.ndarray | None, gt: np.ndarray) -> float:
    """IoU of two bool masks of one size; a missing prediction scores 0."""
    if pred is None:
        return 0.0
    if pred.shape != gt.shape:
        raise ValueError(f"mask shapes differ: {pred.shape} vs {gt.shape}")
    union = np.logical_or(pred, gt).sum()
    return float(np.logical_and(pred, gt).sum() / union) if union else 0.0


def _ratio(num: int | float, den: int) -> float | None:
    return float(num) / den if den else None


def summarize(results: Iterable[QueryResult], iou_threshold: float = IOU_THRESHOLD) -> dict:
    """The five metrics plus the query counts behind them."""
    results = list(results)
    present = [r for r in results if r.present]
    absent = [r for r in results if not r.present]
    similar = [r for r in absent if r.similar]
    ious = [r.iou if r.accepted else 0.0 for r in present]
    hits = sum(1 for r in present if r.accepted and r.iou >= iou_threshold)
    accepted = sum(1 for r in results if r.accepted)
    return {
        "miou": float(np.mean(ious)) if ious else None,
        "recall": _ratio(hits, len(present)),
        "precision": _ratio(hits, accepted),
        "sim_fpr": _ratio(sum(r.accepted for r in similar), len(similar)),
        "fpr": _ratio(sum(r.accepted for r in absent), len(absent)),
        "queries": len(results),
        "present_queries": len(present),
        "absent_queries": len(absent),
        "similar_queries": len(similar),
        "accepted": accepted,
        "correct": hits,
    }


def per_fo(results: Iterable[QueryResult], iou_threshold: float = IOU_THRESHOLD) -> dict:
    """`summarize` for each FO's queries: {fo_id: metrics}."""
    groups: dict[str, list[QueryResult]] = {}
    for r in results:
        groups.setdefault(r.fo_id, []).append(r)
    return {fo: summarize(rs, iou_threshold) for fo, rs in sorted(groups.items())}


def beats(
    a: dict, b: dict, metrics: tuple[str, ...] = ("miou", "recall", "precision", "sim_fpr")
) -> dict[str, bool]:
    """Per metric: is summary `a` strictly better than `b` (higher, or lower for FPRs)?"""
    out = {}
    for k in metrics:
        x, y = a.get(k), b.get(k)
        if x is None or y is None:
            out[k] = False
        else:
            out[k] = x > y if HIGHER_IS_BETTER[k] else x < y
    return out


def percent(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.2f}"
