"""SAM3's training losses in pure torch: Hungarian matching, boxes, masks, scores, presence.

The official recipe (sam3/train): matcher costs class 2 / L1 5 / GIoU 2 (focal cost alpha
0.25, gamma 2); box L1 5 (cxcywh) + GIoU 2; classification BCE weight 20 with pos_weight 10;
presence focal (alpha 0.5, gamma 0) weight 20; mask focal 200 + dice 10. An image without the
target (an absent prompt) trains presence only.

Every term is computed per image (normalised by that image's own target count), so a caller
can weight images differently - the FO-memory register loss is
`L_present + 0.1 * L_absent`:

    terms = sam3_loss(out, targets)
    w = torch.where(terms["present"], 1.0, 0.1)
    loss = (terms["per_image"] * w).sum() / len(w)
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from fomtool.seg.sam3 import SegOutput, cxcywh_to_xyxy, xyxy_to_cxcywh


@dataclass(frozen=True)
class LossWeights:
    match_class: float = 2.0
    match_l1: float = 5.0
    match_giou: float = 2.0
    box_l1: float = 5.0
    box_giou: float = 2.0
    classification: float = 20.0
    class_pos_weight: float = 10.0
    class_focal: bool = False  # focal (alpha 0.25, gamma 2) instead of weighted BCE
    presence: float = 20.0
    presence_alpha: float = 0.5
    presence_gamma: float = 0.0
    mask_focal: float = 200.0
    mask_dice: float = 10.0
    semantic: float = 0.0  # BCE + dice of the semantic head vs the union of target masks


OFFICIAL = LossWeights()


@dataclass
class Target:
    """The ground truth of one image for one prompt. N = 0 with present=False: absent."""

    masks: Tensor  # (N, h, w) {0, 1}, any resolution (resized to the mask logits)
    boxes_xyxy: Tensor | None = None  # (N, 4) normalised; None: from the masks
    present: bool | None = None  # None: N > 0

    def __post_init__(self) -> None:
        if self.present is None:
            self.present = len(self.masks) > 0
        if self.boxes_xyxy is None:
            self.boxes_xyxy = boxes_from_masks(self.masks)

    @classmethod
    def absent(cls, size: tuple[int, int] = (1, 1)) -> Target:
        return cls(torch.zeros((0, *size)), torch.zeros((0, 4)), present=False)


def boxes_from_masks(masks: Tensor) -> Tensor:
    """Tight normalised xyxy boxes of (N, h, w) masks (pixel edges, so a 1-pixel mask has area)."""
    n, h, w = masks.shape
    out = torch.zeros((n, 4))
    for i in range(n):
        ys, xs = torch.nonzero(masks[i] > 0.5, as_tuple=True)
        if len(xs):
            out[i] = torch.tensor(
                [xs.min() / w, ys.min() / h, (xs.max() + 1) / w, (ys.max() + 1) / h]
            )
    return out


# ---------------------------------------------------------------------------------------------
# Box geometry


def box_iou_giou(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Pairwise IoU and generalised IoU of xyxy boxes a (N, 4), b (M, 4)."""
    area_a = (a[:, 2] - a[:, 0]).clamp(min=0) * (a[:, 3] - a[:, 1]).clamp(min=0)
    area_b = (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)
    lt = torch.max(a[:, None, :2], b[None, :, :2])
    rb = torch.min(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    union = area_a[:, None] + area_b[None, :] - inter
    iou = inter / union.clamp(min=1e-7)
    hull = torch.max(a[:, None, 2:], b[None, :, 2:]) - torch.min(a[:, None, :2], b[None, :, :2])
    hull_area = hull.clamp(min=0).prod(-1)
    return iou, iou - (hull_area - union) / hull_area.clamp(min=1e-7)


# ---------------------------------------------------------------------------------------------
# Matching


@torch.no_grad()
def hungarian_match(
    logits: Tensor, boxes_xyxy: Tensor, target_xyxy: Tensor, weights: LossWeights = OFFICIAL
) -> tuple[Tensor, Tensor]:
    """One image: queries (Q,) logits and (Q, 4) boxes vs (N, 4) targets -> (query, target)
    index pairs minimising class 2 (focal cost) + L1 5 (cxcywh) + GIoU 2."""
    if len(target_xyxy) == 0:
        empty = torch.zeros(0, dtype=torch.long)
        return empty, empty
    p = logits.float().sigmoid()
    alpha, gamma = 0.25, 2.0
    neg = (1 - alpha) * p**gamma * -(1 - p + 1e-8).log()
    pos = alpha * (1 - p) ** gamma * -(p + 1e-8).log()
    cost_class = (pos - neg)[:, None].expand(-1, len(target_xyxy))
    tgt = target_xyxy.to(boxes_xyxy.device).float()
    cost_l1 = torch.cdist(xyxy_to_cxcywh(boxes_xyxy.float()), xyxy_to_cxcywh(tgt), p=1)
    _, giou = box_iou_giou(boxes_xyxy.float(), tgt)
    cost = weights.match_class * cost_class + weights.match_l1 * cost_l1 - weights.match_giou * giou
    q, t = linear_sum_assignment(cost.cpu().numpy())
    return torch.as_tensor(q, dtype=torch.long), torch.as_tensor(t, dtype=torch.long)


# ---------------------------------------------------------------------------------------------
# Elementary losses


def sigmoid_focal(
    logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0
) -> Tensor:
    """Elementwise focal loss (no reduction); alpha < 0 disables the class balance."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    loss = ce * (1 - p_t) ** gamma if gamma else ce
    if alpha >= 0:
        loss = (alpha * targets + (1 - alpha) * (1 - targets)) * loss
    return loss


def dice(logits: Tensor, targets: Tensor) -> Tensor:
    """Per-mask dice loss of (N, h, w) logits vs {0, 1} targets: (N,)."""
    p = logits.sigmoid().flatten(1)
    t = targets.flatten(1)
    return 1 - (2 * (p * t).sum(1) + 1) / (p.sum(1) + t.sum(1) + 1)


# ---------------------------------------------------------------------------------------------
# The SAM3 loss


def sam3_loss(
    out: SegOutput,
    targets: list[Target],
    weights: LossWeights = OFFICIAL,
    matches: list[tuple[Tensor, Tensor]] | None = None,
) -> dict[str, Tensor]:
    """Weighted loss terms. Each of box_l1, box_giou, classification, presence, mask_focal,
    mask_dice, semantic is the mean over images of its weighted per-image value; "loss" is
    their sum; "per_image" (B,) is each image's weighted sum; "present" (B,) bool.
    Absent images (present=False) contribute presence only."""
    b = len(out)
    if len(targets) != b:
        raise ValueError(f"{len(targets)} targets for {b} outputs")
    dev = out.logits.device
    logits = out.logits.float()
    present = torch.tensor([bool(t.present) for t in targets], device=dev)
    if matches is None:
        matches = [
            hungarian_match(logits[i], out.boxes_xyxy[i].detach(), targets[i].boxes_xyxy, weights)
            for i in range(b)
        ]
    zero = logits.new_zeros(b)
    terms = {k: zero.clone() for k in ("box_l1", "box_giou", "classification", "mask_focal",
                                       "mask_dice", "semantic")}  # fmt: skip

    # Presence: every image, focal with alpha 0.5, gamma 0 (a balanced BCE).
    pres = sigmoid_focal(
        out.presence_logits.float()[:, 0], present.float(), weights.presence_alpha,
        weights.presence_gamma,
    )  # fmt: skip
    terms["presence"] = weights.presence * pres

    for i, tgt in enumerate(targets):
        if not tgt.present or len(tgt.masks) == 0:
            continue  # SAM3 leaves absent prompts to the presence head
        qi, ti = (m.to(dev) for m in matches[i])
        n = max(len(tgt.masks), 1)
        # Classification: matched queries are positives, the rest negatives.
        cls_t = torch.zeros_like(logits[i])
        cls_t[qi] = 1.0
        if weights.class_focal:
            cls = sigmoid_focal(logits[i], cls_t).sum() / n
        else:
            pw = torch.tensor(weights.class_pos_weight, device=dev)
            cls = F.binary_cross_entropy_with_logits(logits[i], cls_t, pos_weight=pw)
        terms["classification"][i] = weights.classification * cls
        # Boxes
        pb = out.boxes_xyxy[i, qi].float()
        tb = tgt.boxes_xyxy.to(dev).float()[ti]
        l1 = (xyxy_to_cxcywh(pb) - xyxy_to_cxcywh(tb)).abs().sum() / n
        _, giou = box_iou_giou(pb, tb)
        terms["box_l1"][i] = weights.box_l1 * l1
        terms["box_giou"][i] = weights.box_giou * (1 - giou.diagonal()).sum() / n
        # Masks, at the resolution of the mask logits
        if out.mask_logits is not None:
            size = out.mask_logits.shape[-2:]
            tm = _resize_masks(tgt.masks.to(dev).float(), size)
            pm = out.mask_logits[i, qi].float()
            focal = sigmoid_focal(pm, tm[ti]).flatten(1).mean(1)
            terms["mask_focal"][i] = weights.mask_focal * focal.sum() / n
            terms["mask_dice"][i] = weights.mask_dice * dice(pm, tm[ti]).sum() / n
            if weights.semantic and out.semantic_logits is not None:
                union = tm.amax(0, keepdim=True)
                sl = _resize_logits(out.semantic_logits[i].float(), size)
                sem = F.binary_cross_entropy_with_logits(sl, union) + dice(sl, union).mean()
                terms["semantic"][i] = weights.semantic * sem

    per_image = sum(terms.values())
    result = {k: v.mean() for k, v in terms.items()}
    result["loss"] = per_image.mean()
    result["per_image"] = per_image
    result["present"] = present
    return result


def layer_outputs(out: SegOutput) -> list[SegOutput]:
    """The decoder layers before the last as mask-less SegOutputs (auxiliary losses)."""
    aux = out.aux
    n = aux["logits"].shape[0] if aux else 0
    return [
        replace(
            out,
            logits=aux["logits"][k],
            presence_logits=aux["presence_logits"][k],
            boxes_xyxy=aux["boxes_xyxy"][k],
            boxes_cxcywh=aux["boxes_cxcywh"][k],
            mask_logits=None,
            semantic_logits=None,
            aux={},
        )
        for k in range(n - 1)
    ]


def _resize_masks(masks: Tensor, size: torch.Size) -> Tensor:
    if tuple(masks.shape[-2:]) == tuple(size):
        return masks
    # area averaging keeps thin parts as soft targets instead of dropping them
    return F.interpolate(masks[None], size=tuple(size), mode="area")[0]


def _resize_logits(x: Tensor, size: torch.Size) -> Tensor:
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x[None], size=tuple(size), mode="bilinear", align_corners=False)[0]


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = np.logical_and(a, b).sum()
    union = np.logical_or(a, b).sum()
    return float(inter / union) if union else 0.0


__all__ = [
    "OFFICIAL", "LossWeights", "Target", "boxes_from_masks", "box_iou_giou", "hungarian_match",
    "sigmoid_focal", "dice", "sam3_loss", "layer_outputs", "mask_iou", "cxcywh_to_xyxy",
]  # fmt: skip
