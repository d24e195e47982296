"""Focused Spatial-Appearance Encoding (FSAE, paper III-C/III-D).

From one FO in one view: the FPN map H (D, h, w), the FO's mask Y and its normalised box
B = [cx, cy, w, h]. H_inFO = ROIAlign(H * Y, B) to 16x16 is computed once per frame by the
dataset cache (`roi_features`); the learned parts below turn it into a policy condition:

- `FSAEDiffusion`: 1x1 projection D -> 16, spatial softmax -> 16 (x, y) keypoints, + B: 36.
- `FSAEACT`: average-pool to 8x8, project D -> d_model: 64 appearance tokens, + a projected
  box embedding added to each.

An FO the segmenter does not find in a view gets a defined encoding: zeros plus a learned
"absent" embedding. D and the grid size are read from the features, never assumed.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fomtool.policies.factory import box_code_dim

ROI_SIZE = 16  # the paper's unified resolution of H_inFO
DP_KEYPOINTS = 16
ACT_POOL = 8


# ---------------------------------------------------------------------------------------------
# ROIAlign, torchvision's `aligned=True` semantics, written in torch (torchvision does not
# import beside the local torch build).


def _bilinear(feat: Tensor, y: Tensor, x: Tensor) -> Tensor:
    """feat (C, H, W) sampled at points y, x (any equal shape) as torchvision's roi_align does:
    0 outside [-1, size], edges clamped. Returns (C, *y.shape)."""
    c, h, w = feat.shape
    outside = (y < -1.0) | (y > h) | (x < -1.0) | (x > w)
    y, x = y.clamp(min=0), x.clamp(min=0)
    y0, x0 = y.floor().long(), x.floor().long()
    y_last, x_last = y0 >= h - 1, x0 >= w - 1
    y0, x0 = torch.where(y_last, h - 1, y0), torch.where(x_last, w - 1, x0)
    y1, x1 = torch.where(y_last, y0, y0 + 1), torch.where(x_last, x0, x0 + 1)
    y, x = torch.where(y_last, y0.to(y), y), torch.where(x_last, x0.to(x), x)
    ly, lx = y - y0, x - x0
    hy, hx = 1 - ly, 1 - lx
    flat = feat.reshape(c, h * w)

    def at(yy: Tensor, xx: Tensor) -> Tensor:
        return flat[:, (yy * w + xx).reshape(-1)].reshape(c, *yy.shape)

    out = (hy * hx) * at(y0, x0) + (hy * lx) * at(y0, x1) + (ly * hx) * at(y1, x0) \
        + (ly * lx) * at(y1, x1)
    return out * (~outside).to(out)


def roi_align(
    features: Tensor,
    boxes: Tensor,
    output_size: int = ROI_SIZE,
    spatial_scale: float = 1.0,
    sampling_ratio: int = 2,
) -> Tensor:
    """features (N, C, H, W); boxes (R, 5) as [batch index, x1, y1, x2, y2] in input units.
    Returns (R, C, output_size, output_size): torchvision.ops.roi_align with aligned=True
    and a fixed sampling_ratio (sampling_ratio x sampling_ratio points per bin)."""
    if sampling_ratio < 1:
        raise ValueError("sampling_ratio must be at least 1 (adaptive sampling is not supported)")
    out = []
    g = sampling_ratio
    steps = (torch.arange(g, dtype=features.dtype, device=features.device) + 0.5) / g
    bins = torch.arange(output_size, dtype=features.dtype, device=features.device)
    for box in boxes.to(features.dtype):
        n = int(box[0])
        x1, y1, x2, y2 = (box[1:] * spatial_scale - 0.5).unbind()  # aligned: pixel centres
        bw, bh = (x2 - x1) / output_size, (y2 - y1) / output_size
        ys = y1 + (bins[:, None] + steps[None]) * bh  # (P, g)
        xs = x1 + (bins[:, None] + steps[None]) * bw
        yy = ys[:, None, :, None].expand(output_size, output_size, g, g)
        xx = xs[None, :, None, :].expand(output_size, output_size, g, g)
        out.append(_bilinear(features[n], yy, xx).mean((-1, -2)))
    if not out:
        return features.new_zeros(0, features.shape[1], output_size, output_size)
    return torch.stack(out)


def roi_features(fpn: Tensor, mask: Tensor, box_cxcywh: Tensor, size: int = ROI_SIZE) -> Tensor:
    """H_inFO of one FO-view: fpn (D, h, w), mask (Hm, Wm) in [0, 1] at any resolution, box
    normalised [cx, cy, w, h]. The mask is area-resized to the FPN grid, multiplied in, and
    the box region ROIAligned to size x size. Returns (D, size, size)."""
    d, h, w = fpn.shape
    y = F.interpolate(mask[None, None].to(fpn), size=(h, w), mode="area")[0, 0]
    cx, cy, bw, bh = box_cxcywh.to(fpn).unbind()
    xyxy = torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2])
    roi = torch.cat([xyxy.new_zeros(1), xyxy * xyxy.new_tensor([w, h, w, h])])
    return roi_align((fpn * y)[None], roi[None], size)[0]


def mask_box(mask: Tensor) -> Tensor | None:
    """The normalised [cx, cy, w, h] box around a boolean mask's pixels (None if empty)."""
    ys, xs = torch.nonzero(mask, as_tuple=True)
    if len(ys) == 0:
        return None
    h, w = mask.shape
    x1, x2 = xs.min().float() / w, (xs.max().float() + 1) / w
    y1, y2 = ys.min().float() / h, (ys.max().float() + 1) / h
    return torch.stack([(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1])


# ---------------------------------------------------------------------------------------------
# Learned parts


class SpatialSoftmax(nn.Module):
    """(B, K, H, W) -> (B, K, 2): the expected (x, y) of each channel's softmax over H*W on a
    [-1, 1] grid (Levine et al.; LeRobot's SpatialSoftmax without its projection)."""

    def forward(self, x: Tensor) -> Tensor:
        b, k, h, w = x.shape
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1).reshape(h * w, 2)
        attn = x.reshape(b, k, h * w).softmax(-1)
        return attn @ grid


def box_code(boxes: Tensor, bands: int) -> Tensor:
    """(..., 4) -> (..., 4 + 8 * bands): the box B and, with `box_fourier` bands, sin and cos
    of pi 2^k B for k < bands (Fourier features, Tancik et al. 2020), so that a small network
    can follow a box across the frame instead of a blurred average of it."""
    boxes = boxes.float()
    if not bands:
        return boxes
    freqs = math.pi * 2.0 ** torch.arange(bands, device=boxes.device, dtype=boxes.dtype)
    x = (boxes[..., None] * freqs).flatten(-2)
    return torch.cat([boxes, x.sin(), x.cos()], -1)


def keypoints_in_image(kp: Tensor, boxes: Tensor) -> Tensor:
    """(..., K, 2) keypoints on [-1, 1] over each box -> on [-1, 1] over the whole frame, for
    boxes (..., 4) normalised [cx, cy, w, h] on [0, 1]."""
    centre, size = boxes[..., None, :2].float(), boxes[..., None, 2:].float()
    return 2 * (centre + kp * size / 2) - 1


class FSAEDiffusion(nn.Module):
    """v_DP = Concat(SSP(Conv1x1(H_inFO)), B): 2 * keypoints + 4 numbers per FO-view (and B's
    Fourier features with `box_fourier`). `keypoint_frame` "image" maps each keypoint through
    its box onto the whole frame (`keypoints_in_image`)."""

    def __init__(self, feature_dim: int, keypoints: int = DP_KEYPOINTS, box_fourier: int = 0,
                 keypoint_frame: str = "box"):  # fmt: skip
        super().__init__()
        self.proj = nn.Conv2d(feature_dim, keypoints, 1)
        self.ssp = SpatialSoftmax()
        self.box_fourier, self.keypoint_frame = box_fourier, keypoint_frame
        self.out_dim = 2 * keypoints + box_code_dim(box_fourier)
        self.absent = nn.Parameter(torch.zeros(self.out_dim))

    def forward(self, h_in: Tensor, boxes: Tensor, present: Tensor,
                frame_boxes: Tensor | None = None) -> Tensor:  # fmt: skip
        """h_in (B, V, D, S, S), boxes (B, V, 4) as the model codes them, present (B, V) ->
        (B, V * out_dim). `frame_boxes`: the boxes on [0, 1] the keypoints are mapped through
        with `keypoint_frame` "image" (`boxes` where not given)."""
        b, v = h_in.shape[:2]
        kp = self.ssp(self.proj(h_in.flatten(0, 1).float())).reshape(b, v, -1, 2)
        if self.keypoint_frame == "image":
            kp = keypoints_in_image(kp, boxes if frame_boxes is None else frame_boxes)
        enc = torch.cat([kp.flatten(2), box_code(boxes, self.box_fourier)], -1)
        p = present.float()[..., None]
        return (enc * p + self.absent * (1 - p)).flatten(1)


class FSAEACT(nn.Module):
    """v_ACT = {pool8x8(H_inFO) projected to d_model + Linear(B)}: pool^2 tokens per FO-view
    (Linear of B and its Fourier features with `box_fourier`)."""

    def __init__(self, feature_dim: int, d_model: int, pool: int = ACT_POOL, box_fourier: int = 0):
        super().__init__()
        self.pool = pool
        self.proj = nn.Linear(feature_dim, d_model)
        self.box_fourier = box_fourier
        self.box = nn.Linear(box_code_dim(box_fourier), d_model)
        self.absent = nn.Parameter(torch.zeros(d_model))

    def forward(self, h_in: Tensor, boxes: Tensor, present: Tensor) -> Tensor:
        """h_in (B, V, D, S, S), boxes (B, V, 4), present (B, V) -> (B, V * pool^2, d_model)."""
        b, v = h_in.shape[:2]
        x = F.adaptive_avg_pool2d(h_in.flatten(0, 1).float(), self.pool)  # (B V, D, p, p)
        tok = self.proj(x.flatten(2).transpose(1, 2)).reshape(b, v, self.pool**2, -1)
        tok = tok + self.box(box_code(boxes, self.box_fourier))[:, :, None]
        p = present.float()[..., None, None]
        return (tok * p + self.absent * (1 - p)).flatten(1, 2)
