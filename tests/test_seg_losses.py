"""SAM3's losses on hand-computed cases."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from fomtool.seg.losses import (
    OFFICIAL,
    LossWeights,
    Target,
    box_iou_giou,
    boxes_from_masks,
    dice,
    hungarian_match,
    layer_outputs,
    sam3_loss,
    sigmoid_focal,
)
from fomtool.seg.sam3 import SegOutput, xyxy_to_cxcywh


def test_boxes_from_masks():
    m = torch.zeros(2, 10, 20)
    m[0, 2:5, 4:10] = 1
    b = boxes_from_masks(m)
    assert torch.allclose(b[0], torch.tensor([4 / 20, 2 / 10, 10 / 20, 5 / 10]))
    assert torch.equal(b[1], torch.zeros(4))  # an empty mask has no box


def test_iou_and_giou_hand_case():
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0]])
    b = torch.tensor([[1.0, 1.0, 3.0, 3.0], [0.0, 0.0, 2.0, 2.0]])
    iou, giou = box_iou_giou(a, b)
    # overlap 1, union 7, hull 9
    assert iou[0, 0] == pytest.approx(1 / 7)
    assert giou[0, 0] == pytest.approx(1 / 7 - 2 / 9)
    assert iou[0, 1] == pytest.approx(1) and giou[0, 1] == pytest.approx(1)


def test_hungarian_picks_the_obvious_assignment():
    boxes = torch.tensor([[0.6, 0.6, 0.9, 0.9], [0.0, 0.0, 0.1, 0.1], [0.1, 0.1, 0.4, 0.4]])
    targets = torch.tensor([[0.1, 0.1, 0.4, 0.4], [0.6, 0.6, 0.9, 0.9]])
    q, t = hungarian_match(torch.zeros(3), boxes, targets)
    assert dict(zip(t.tolist(), q.tolist(), strict=True)) == {0: 2, 1: 0}
    # a confident query wins a tie in geometry
    same = torch.tensor([[0.1, 0.1, 0.4, 0.4]] * 2)
    q, _ = hungarian_match(torch.tensor([-4.0, 4.0]), same, targets[:1])
    assert q.tolist() == [1]
    q, t = hungarian_match(torch.zeros(3), boxes, torch.zeros(0, 4))
    assert len(q) == len(t) == 0


def test_focal_and_dice_hand_values():
    x, y = torch.tensor([0.0]), torch.tensor([1.0])
    # p = 0.5: ce = ln 2, (1 - p_t)^2 = 0.25, alpha 0.25
    assert float(sigmoid_focal(x, y)) == pytest.approx(0.25 * 0.25 * math.log(2))
    assert float(sigmoid_focal(x, 1 - y, alpha=0.5, gamma=0)) == pytest.approx(0.5 * math.log(2))
    t = torch.zeros(1, 4, 4)
    t[0, :2] = 1
    assert float(dice(torch.where(t > 0, 50.0, -50.0), t)[0]) == pytest.approx(0, abs=1e-6)
    # all 0.5: 2 * 4 + 1 over 8 + 8 + 1
    assert float(dice(torch.zeros(1, 4, 4), t)[0]) == pytest.approx(1 - 9 / 17)


def _output(logits, presence, boxes, masks=None) -> SegOutput:
    boxes = torch.tensor(boxes)
    return SegOutput(
        logits=torch.tensor(logits),
        presence_logits=torch.tensor(presence),
        boxes_xyxy=boxes,
        boxes_cxcywh=xyxy_to_cxcywh(boxes),
        mask_logits=masks,
    )


def test_sam3_loss_on_a_hand_case():
    # one image, two queries, one target equal to query 0's box; query 1 far away
    box_t = torch.tensor([[0.25, 0.25, 0.75, 0.75]])
    mask_t = torch.zeros(1, 4, 4)
    mask_t[0, 1:3, 1:3] = 1
    masks = torch.zeros(1, 2, 4, 4)  # logit 0 everywhere: p = 0.5
    out = _output([[0.0, 0.0]], [[0.0]], [[[0.25, 0.25, 0.75, 0.75], [0.0, 0.0, 0.1, 0.1]]], masks)
    terms = sam3_loss(out, [Target(mask_t, box_t)])
    assert float(terms["box_l1"]) == pytest.approx(0, abs=1e-6)
    assert float(terms["box_giou"]) == pytest.approx(0, abs=1e-6)
    # BCE with pos_weight 10 over the two queries: (10 ln2 + ln2) / 2, weight 20
    assert float(terms["classification"]) == pytest.approx(20 * 11 * math.log(2) / 2, rel=1e-5)
    # presence: 0.5 * ln 2, weight 20
    assert float(terms["presence"]) == pytest.approx(20 * 0.5 * math.log(2), rel=1e-5)
    # mask focal at p = 0.5: every pixel 0.25 * ln2 * alpha (0.25 pos / 0.75 neg), mean
    focal = (4 * 0.25 + 12 * 0.75) * 0.25 * math.log(2) / 16
    assert float(terms["mask_focal"]) == pytest.approx(200 * focal, rel=1e-5)
    assert float(terms["mask_dice"]) == pytest.approx(10 * (1 - (2 * 2 + 1) / (8 + 4 + 1)))
    total = sum(float(terms[k]) for k in ("box_l1", "box_giou", "classification", "presence",
                                          "mask_focal", "mask_dice"))  # fmt: skip
    assert float(terms["loss"]) == pytest.approx(total, rel=1e-6)


def test_box_terms_hand_case():
    target = torch.tensor([[0.0, 0.0, 0.5, 0.5]])
    pred = [[[0.1, 0.0, 0.6, 0.5]]]  # shifted right by 0.1: L1 on cxcywh = 0.1
    out = _output([[5.0]], [[5.0]], pred)
    terms = sam3_loss(out, [Target(torch.zeros(1, 4, 4), target)])
    assert float(terms["box_l1"]) == pytest.approx(5 * 0.1, rel=1e-5)
    iou = 0.2 / 0.3  # overlap 0.4 x 0.5, union 0.3
    giou = iou - (0.6 * 0.5 - 0.3) / (0.6 * 0.5)
    assert float(terms["box_giou"]) == pytest.approx(2 * (1 - giou), rel=1e-5)


def test_absent_images_train_presence_only():
    out = _output([[3.0, -1.0]], [[2.0]], [[[0.1, 0.1, 0.3, 0.3], [0.5, 0.5, 0.9, 0.9]]],
                  torch.randn(1, 2, 4, 4))  # fmt: skip
    terms = sam3_loss(out, [Target.absent((4, 4))])
    for k in ("box_l1", "box_giou", "classification", "mask_focal", "mask_dice"):
        assert float(terms[k]) == 0
    expect = 20 * 0.5 * F.softplus(torch.tensor(2.0))  # BCE(2, target 0) = softplus(2)
    assert float(terms["presence"]) == pytest.approx(float(expect), rel=1e-5)
    assert terms["present"].tolist() == [False]


def test_per_image_terms_build_the_register_loss():
    box = [[0.2, 0.2, 0.6, 0.6]]
    out = _output([[1.0], [1.0]], [[1.0], [1.0]], [box, box], torch.zeros(2, 1, 4, 4))
    m = torch.zeros(1, 4, 4)
    m[0, 1:3, 1:3] = 1
    terms = sam3_loss(out, [Target(m), Target.absent((4, 4))])
    per = terms["per_image"]
    assert per.shape == (2,) and float(terms["loss"]) == pytest.approx(float(per.mean()))
    assert float(per[1]) == pytest.approx(20 * 0.5 * float(F.softplus(torch.tensor(1.0))))
    w = torch.where(terms["present"], 1.0, 0.1)
    register = (per * w).sum() / len(w)
    assert float(register) == pytest.approx((float(per[0]) + 0.1 * float(per[1])) / 2)


def test_loss_weights_and_gradients():
    assert (OFFICIAL.match_class, OFFICIAL.match_l1, OFFICIAL.match_giou) == (2, 5, 2)
    assert (OFFICIAL.classification, OFFICIAL.class_pos_weight, OFFICIAL.presence) == (20, 10, 20)
    assert (OFFICIAL.mask_focal, OFFICIAL.mask_dice) == (200, 10)
    masks = torch.zeros(1, 3, 8, 8, requires_grad=True)
    logits = torch.zeros(1, 3, requires_grad=True)
    out = SegOutput(logits, torch.zeros(1, 1), torch.tensor([[[0.1, 0.1, 0.5, 0.5]] * 3]),
                    torch.zeros(1, 3, 4), masks)  # fmt: skip
    m = torch.zeros(1, 16, 16)  # targets at another resolution are resized to the logits
    m[0, 2:8, 2:8] = 1
    terms = sam3_loss(out, [Target(m)], LossWeights(class_focal=True))
    terms["loss"].backward()
    assert masks.grad.abs().sum() > 0 and logits.grad.abs().sum() > 0
    assert int((masks.grad.flatten(1).abs().sum(1) > 0).sum()) == 1  # only the matched query


def test_layer_outputs_are_the_earlier_decoder_layers():
    from fomtool.seg.config import tiny_segmenter

    seg = tiny_segmenter()
    vis = seg.vision(seg.preprocess([torch.zeros(40, 40, 3, dtype=torch.uint8).numpy()]))
    out = seg.forward(vis, *seg.concept_tokens(["red can"]))
    layers = layer_outputs(out)
    assert len(layers) == seg.model.config.detr_decoder_config.num_layers - 1
    assert layers[0].mask_logits is None
    terms = sam3_loss(layers[0], [Target(torch.ones(1, 4, 4))])
    assert float(terms["mask_dice"]) == 0 and float(terms["box_l1"]) > 0
