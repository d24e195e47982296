"""FSAE: ROIAlign (aligned=True) against a direct bilinear computation, the DP and ACT
encodings' sizes, and the defined encoding of an absent FO."""

from __future__ import annotations

import math

import pytest
import torch

from fomtool.policies.fsae import (
    FSAEACT,
    FSAEDiffusion,
    SpatialSoftmax,
    box_code,
    keypoints_in_image,
    mask_box,
    roi_align,
    roi_features,
)


def direct_roi_align(feat, box, out, ratio):
    """One scalar at a time, the textbook way: bin centres of a ratio x ratio grid, each
    sampled bilinearly from its four neighbours (zero beyond one pixel outside the map)."""
    c, h, w = feat.shape
    x1, y1, x2, y2 = (float(v) - 0.5 for v in box)
    bw, bh = (x2 - x1) / out, (y2 - y1) / out
    res = torch.zeros(c, out, out, dtype=torch.float64)
    for py in range(out):
        for px in range(out):
            acc = torch.zeros(c, dtype=torch.float64)
            for iy in range(ratio):
                for ix in range(ratio):
                    y = y1 + py * bh + (iy + 0.5) * bh / ratio
                    x = x1 + px * bw + (ix + 0.5) * bw / ratio
                    if y < -1 or y > h or x < -1 or x > w:
                        continue
                    y, x = min(max(y, 0.0), h - 1), min(max(x, 0.0), w - 1)
                    y0, x0 = int(math.floor(y)), int(math.floor(x))
                    y1_, x1_ = min(y0 + 1, h - 1), min(x0 + 1, w - 1)
                    ly, lx = y - y0, x - x0
                    acc += ((1 - ly) * (1 - lx) * feat[:, y0, x0] + (1 - ly) * lx * feat[:, y0, x1_]
                            + ly * (1 - lx) * feat[:, y1_, x0] + ly * lx * feat[:, y1_, x1_])
            res[:, py, px] = acc / ratio**2
    return res


@pytest.mark.parametrize("box", [(2.3, 1.7, 9.6, 7.2), (0.0, 0.0, 12.0, 10.0),
                                 (-0.8, 3.1, 4.4, 11.5), (5.0, 5.0, 5.6, 5.4)])  # fmt: skip
def test_roi_align_matches_direct_bilinear(box):
    torch.manual_seed(0)
    feat = torch.randn(3, 10, 12, dtype=torch.float64)
    got = roi_align(feat[None], torch.tensor([[0.0, *box]], dtype=torch.float64), 5,
                    sampling_ratio=2)[0]  # fmt: skip
    torch.testing.assert_close(got, direct_roi_align(feat, box, 5, 2))


def test_roi_align_of_a_linear_map_is_exact_at_bin_centres():
    # bilinear interpolation reproduces a linear function, so each bin's mean is its value at
    # the bin centre; with aligned=True pixel (i, j) sits at continuous (j + 0.5, i + 0.5)
    h, w = 24, 24
    ii, jj = torch.meshgrid(torch.arange(h).double(), torch.arange(w).double(), indexing="ij")
    feat = (0.3 * jj - 0.7 * ii + 2.0)[None].double()
    x1, y1, x2, y2 = 4.0, 6.0, 16.0, 14.0
    got = roi_align(feat[None], torch.tensor([[0, x1, y1, x2, y2]]).double(), 4)[0, 0]
    cx = x1 - 0.5 + (torch.arange(4).double() + 0.5) * (x2 - x1) / 4
    cy = y1 - 0.5 + (torch.arange(4).double() + 0.5) * (y2 - y1) / 4
    want = 0.3 * cx[None, :] - 0.7 * cy[:, None] + 2.0
    torch.testing.assert_close(got, want.double())


def test_roi_features_masks_then_crops_and_boxes_from_masks():
    d = 7
    fpn = torch.ones(d, 6, 6)
    mask = torch.zeros(60, 60, dtype=torch.bool)
    mask[:30, :30] = True  # the top-left quarter
    box = mask_box(mask)
    torch.testing.assert_close(box, torch.tensor([0.25, 0.25, 0.5, 0.5]))
    inside = roi_features(fpn, mask.float(), box)
    assert inside.shape == (d, 16, 16)
    # inside the mask: 1; only the last bins blend with the masked-out pixel beyond the edge
    torch.testing.assert_close(inside[:, :12, :12], torch.ones(d, 12, 12))
    assert 0.3 < inside[0, 15, 15] < 1.0 and inside.min() >= 0
    outside = roi_features(fpn, mask.float(), torch.tensor([0.75, 0.75, 0.5, 0.5]))
    assert outside[:, 4:, 4:].abs().max() == 0 and outside.mean() < 0.1
    assert mask_box(torch.zeros(4, 4, dtype=torch.bool)) is None


def test_spatial_softmax_finds_the_peak():
    x = torch.full((1, 2, 5, 7), -50.0)
    x[0, 0, 0, 6] = 50.0  # top right
    x[0, 1, 4, 0] = 50.0  # bottom left
    kp = SpatialSoftmax()(x)[0]
    torch.testing.assert_close(kp, torch.tensor([[1.0, -1.0], [-1.0, 1.0]]), atol=1e-4, rtol=0)


def test_dp_and_act_encodings_sizes_and_absent_fos():
    torch.manual_seed(0)
    d = 48  # never assumed: read from the features
    h_in, boxes = torch.randn(3, 4, d, 16, 16), torch.rand(3, 4, 4)
    present = torch.tensor([[1, 1, 1, 1], [1, 0, 1, 1], [0, 0, 0, 0]], dtype=torch.bool)
    dp = FSAEDiffusion(d)
    with torch.no_grad():
        dp.absent.fill_(0.5)
    v = dp(h_in, boxes, present)
    assert dp.out_dim == 36 and v.shape == (3, 144) and torch.isfinite(v).all()
    # absent FO-view: the learned embedding whatever its features say
    torch.testing.assert_close(v[1, 36:72], torch.full((36,), 0.5))
    torch.testing.assert_close(v[2], torch.full((144,), 0.5))
    assert (v[0, :36] != 0.5).all()
    act = FSAEACT(d, 32)
    tok = act(h_in, boxes, present)
    assert tok.shape == (3, 256, 32)
    torch.testing.assert_close(tok[1, 64:128], act.absent.expand(64, 32))


def test_box_fourier_codes_the_box_with_its_bands_in_both_heads():
    """`box_fourier` k: B, then sin and cos of pi 2^j B (j < k) per coordinate; 0 is B alone
    (the paper); the DP's encoding and ACT's box projection widen to match."""
    boxes = torch.tensor([[0.25, -0.5, 0.1, 1.0]])
    assert torch.equal(box_code(boxes, 0), boxes)
    code = box_code(boxes, 2)
    assert code.shape == (1, 4 + 16)
    torch.testing.assert_close(code[0, :4], boxes[0])
    angles = torch.tensor([math.pi * f * b for b in boxes[0].tolist() for f in (1, 2)])
    torch.testing.assert_close(code[0, 4:12], angles.sin())
    torch.testing.assert_close(code[0, 12:], angles.cos())
    h_in, present = torch.randn(2, 4, 8, 16, 16), torch.ones(2, 4, dtype=torch.bool)
    b = torch.rand(2, 4, 4)
    dp = FSAEDiffusion(8, box_fourier=3)
    assert dp.out_dim == 36 + 24 and dp(h_in, b, present).shape == (2, 4 * 60)
    moved = b.clone()
    moved[:, 0, 0] += 0.01
    assert not torch.allclose(dp(h_in, b, present)[:, 32:60], dp(h_in, moved, present)[:, 32:60])
    act = FSAEACT(8, 16, box_fourier=3)
    assert act.box.in_features == 28 and act(h_in, b, present).shape == (2, 256, 16)


def test_keypoints_in_the_image_frame_move_with_the_box():
    """keypoint_frame "image": a keypoint at the box's centre lands on the box's centre in the
    frame, one at the box's corner on its corner; moving the FO's box (the features the same)
    moves every keypoint with it, where in the box's frame (the paper) they stay put."""
    box = torch.tensor([[0.6, 0.25, 0.2, 0.1]])
    kp = torch.tensor([[[0.0, 0.0], [1.0, -1.0]]])
    torch.testing.assert_close(keypoints_in_image(kp, box),
                               torch.tensor([[[0.2, -0.5], [0.4, -0.6]]]))  # fmt: skip
    torch.manual_seed(0)
    h_in, present = torch.randn(2, 4, 8, 16, 16), torch.ones(2, 4, dtype=torch.bool)
    b = torch.rand(2, 4, 4) * 0.5 + 0.25
    moved = b.clone()
    moved[:, 0, :2] += 0.05
    paper, image = FSAEDiffusion(8), FSAEDiffusion(8, keypoint_frame="image")
    image.load_state_dict(paper.state_dict())
    assert torch.equal(paper(h_in, b, present)[:, :32], paper(h_in, moved, present)[:, :32])
    shift = image(h_in, moved, present)[:, :32] - image(h_in, b, present)[:, :32]
    torch.testing.assert_close(shift, torch.full_like(shift, 0.1))  # 2 x 0.05 on [-1, 1]
    # the model codes its boxes (box_norm) but maps the keypoints through the boxes on [0, 1]
    coded = b * 2 - 1
    torch.testing.assert_close(image(h_in, coded, present, b)[:, :32],
                               image(h_in, b, present)[:, :32])  # fmt: skip
    assert not torch.allclose(image(h_in, coded, present)[:, :32], image(h_in, b, present)[:, :32])


def test_keypoint_frame_is_checked():
    from fomtool.errors import FomtoolError
    from fomtool.policies.factory import get_policy

    dp = get_policy("dp")
    assert dp.make_config("cpu", {"keypoint_frame": "image"}).keypoint_frame == "image"
    with pytest.raises(FomtoolError, match="keypoint_frame must be one of box, image"):
        get_policy("dp").make_config("cpu", {"keypoint_frame": "world"})
    with pytest.raises(FomtoolError, match="keypoint_frame maps FSAE's keypoints"):
        get_policy("dp-scene").make_config("cpu", {"keypoint_frame": "image"})
    with pytest.raises(FomtoolError, match="not a setting of act policies"):
        get_policy("act").make_config("cpu", {"keypoint_frame": "image"})
