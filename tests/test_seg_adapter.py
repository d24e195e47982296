"""The SAM3 adapter on tiny random models (no checkpoint, no download), through both vision
towers: SAM3's own ViT (as the real SAM3) and the embedded model's packaged CNN + neck."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch

from fomtool.errors import FomtoolError
from fomtool.seg.config import tiny_segmenter
from fomtool.seg.losses import Target, sam3_loss
from fomtool.seg.sam3 import (
    Segmenter,
    SegOutput,
    VisionFeatures,
    checkpoint_sha256,
    load_config,
    mask_nms,
    roi_align,
)


@pytest.fixture(scope="module", params=["vit", "cnn", "fused", "fine"])
def seg(request) -> Segmenter:
    return tiny_segmenter(seed=0, tower=request.param)


def images(n: int, seed: int = 0, size: tuple[int, int] = (60, 80)) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (*size, 3), dtype=np.uint8) for _ in range(n)]


def test_preprocess_resizes_and_normalises(seg):
    white = np.full((30, 90, 3), 255, np.uint8)
    black = np.zeros((200, 100, 3), np.uint8)
    px = seg.preprocess([white, black])
    assert px.shape == (2, 3, seg.pixel_size, seg.pixel_size)
    assert torch.allclose(px[0], torch.ones_like(px[0]))
    assert torch.allclose(px[1], -torch.ones_like(px[1]))
    with pytest.raises(FomtoolError):
        seg.preprocess([np.zeros((10, 10), np.uint8)])


def test_identity_memory_reproduces_text_path(seg):
    phrases = ["red can", "blue cup", "can"]
    px = seg.preprocess(images(3))
    ids, mask = seg.tokenizer(phrases)
    with torch.no_grad():
        ref = seg.model(pixel_values=px, input_ids=ids, attention_mask=mask)
    c, valid = seg.concept_tokens(phrases)
    w = torch.nn.Parameter(torch.eye(seg.hidden_size))
    out = seg.forward(seg.vision(px), c @ w.T, valid)
    if seg.mask_from:  # the third generation's mask decoder reads from the x2 level on
        grid = seg.image_size // 14
        assert out.mask_logits.shape[-2:] == (2 * grid, 2 * grid)
        seg.mask_from = 0  # reading every level, it is Sam3Model's exactly
        try:
            out = seg.forward(seg.vision(px), c @ w.T, valid)
        finally:
            seg.mask_from = seg.tower.mask_from
    for mine, theirs in [
        (out.logits, ref.pred_logits),
        (out.presence_logits, ref.presence_logits),
        (out.boxes_xyxy, ref.pred_boxes),
        (out.mask_logits, ref.pred_masks),
        (out.semantic_logits, ref.semantic_seg),
    ]:
        assert mine.shape == theirs.shape
        assert torch.allclose(mine, theirs, atol=1e-6)
    assert out.scores.shape == out.logits.shape
    expect = ref.pred_logits.sigmoid() * ref.presence_logits.sigmoid()
    assert torch.allclose(out.scores, expect, atol=1e-6)
    assert torch.allclose(out.boxes_xyxy[..., 2] - out.boxes_xyxy[..., 0], out.boxes_cxcywh[..., 2])
    assert out.aux["logits"].shape[0] == seg.model.config.detr_decoder_config.num_layers


def test_n_prompts_share_one_vision_pass(seg):
    vis = seg.vision(seg.preprocess(images(1)))
    c, valid = seg.concept_tokens(["red can", "green box", "lid"])
    shared = seg.forward(vis, c, valid)
    copied = seg.forward(VisionFeatures.cat([vis, vis, vis]), c, valid)
    assert torch.allclose(shared.logits, copied.logits, atol=1e-6)
    assert torch.allclose(shared.mask_logits, copied.mask_logits, atol=1e-6)


def test_vision_features_select_cat_to(seg):
    vis = seg.vision(seg.preprocess(images(3)))
    assert len(vis) == 3
    two = vis.select([2, 0])
    assert torch.equal(two.fpn[1][0], vis.fpn[1][2])
    assert len(VisionFeatures.cat([two, vis[1]])) == 3
    assert vis.to(dtype=torch.float64).fpn[0].dtype == torch.float64
    assert seg.fpn_features(vis, 2).shape[-2:] == (seg.image_size // 14,) * 2


def _target(h: int = 16, w: int = 16) -> Target:
    m = torch.zeros(1, h, w)
    m[0, 4:10, 5:12] = 1
    return Target(m)


def test_only_memory_receives_gradients_and_model_is_unchanged(seg):
    before = {k: v.clone() for k, v in seg.model.state_dict().items()}
    vis = seg.vision(seg.preprocess(images(2)))
    c, valid = seg.concept_tokens(["red can", "red can"])
    w = torch.nn.Parameter(torch.eye(seg.hidden_size))
    opt = torch.optim.AdamW([w], lr=1e-2)
    out = seg.forward(vis, c @ w.T, valid)
    loss = sam3_loss(out, [_target(), Target.absent()])["loss"]
    loss.backward()
    assert w.grad is not None and w.grad.abs().sum() > 0
    assert all(p.grad is None for p in seg.model.parameters())
    opt.step()
    assert not torch.equal(w.detach(), torch.eye(seg.hidden_size))
    after = seg.model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_optimising_memory_alone_lowers_the_loss(seg):
    rng = np.random.default_rng(1)
    ims = images(4, seed=2)
    targets = []
    for _ in ims:
        m = torch.zeros(1, 16, 16)
        y, x = rng.integers(0, 8, 2)
        m[0, y : y + 6, x : x + 7] = 1
        targets.append(Target(m))
    targets[-1] = Target.absent()
    with torch.no_grad():
        vis = seg.vision(seg.preprocess(ims))
        c, valid = seg.concept_tokens(["red can"] * 4)
    w = torch.nn.Parameter(torch.eye(seg.hidden_size))
    b = torch.nn.Parameter(torch.zeros(seg.hidden_size))
    opt = torch.optim.Adam([w, b], lr=3e-2)
    losses = []
    for _ in range(12):
        loss = sam3_loss(seg.forward(vis, c @ w.T + b, valid), targets)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.8 * losses[0], losses


def test_save_load_round_trip(seg, tmp_path):
    seg.save(tmp_path / "ck")
    assert {"config.json", "model.safetensors", "tokenizer.json", "fomtool.json"} <= {
        p.name for p in (tmp_path / "ck").iterdir()
    }
    again = Segmenter.load(tmp_path / "ck", device="cpu")
    assert again.image_size == seg.image_size  # fomtool.json: the checkpoint's own size
    assert again.sha256 == checkpoint_sha256(tmp_path / "ck") == seg.sha256
    assert len(again.sha256) == 64
    sidecar = json.loads((tmp_path / "ck" / "model.safetensors.sha256").read_text())
    weights = (tmp_path / "ck" / "model.safetensors").read_bytes()
    assert sidecar["sha256"] == hashlib.sha256(weights).hexdigest()
    if seg.tower is None:  # a CNN tower's identity also covers its packaged backbone
        assert sidecar["sha256"] == again.sha256
    px = seg.preprocess(images(1))
    c0, v0 = seg.concept_tokens(["yellow box"])
    c1, v1 = again.concept_tokens(["yellow box"])
    assert torch.equal(c0, c1) and torch.equal(v0, v1)
    o0 = seg.forward(seg.vision(px), c0, v0)
    o1 = again.forward(again.vision(px), c1, v1)
    assert torch.allclose(o0.mask_logits, o1.mask_logits, atol=1e-6)
    bigger = Segmenter.load(tmp_path / "ck", image_size=112, device="cpu")
    assert bigger.image_size == 112
    assert bigger.vision(bigger.preprocess(images(1))).fpn[2].shape[-1] == 8
    with pytest.raises(FomtoolError, match="multiple of 14"):
        Segmenter.load(tmp_path / "ck", image_size=100)


def test_missing_or_incomplete_checkpoint_says_what_is_expected(tmp_path):
    with pytest.raises(FomtoolError, match="config.json, model.safetensors"):
        Segmenter.load(tmp_path / "nope")
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "config.json").write_text("{}")
    with pytest.raises(FomtoolError, match="missing model.safetensors"):
        Segmenter.load(tmp_path / "half")


def test_unknown_words_list_the_vocabulary(seg):
    with pytest.raises(FomtoolError, match="unknown words wontae.*knows: can cup lid box"):
        seg.concept_tokens(["red wontae can"])
    ids, mask = seg.tokenizer(["The RED can"])
    assert ids.shape == (1, 32) and int(mask.sum()) == 5  # [BOS] the red can [EOS]


def _hand_output() -> SegOutput:
    h = w = 8
    masks = torch.full((2, 3, h, w), -10.0)
    masks[0, 0, 0:4, 0:4] = 10  # query 0: top-left square
    masks[0, 1, 0:4, 0:4] = 10  # query 1: the same square (a duplicate)
    masks[0, 2, 4:8, 4:8] = 10  # query 2: bottom-right
    boxes = torch.tensor([[0, 0, 0.5, 0.5], [0, 0, 0.5, 0.5], [0.5, 0.5, 1, 1]]).repeat(2, 1, 1)
    return SegOutput(
        logits=torch.tensor([[3.0, 2.0, 1.0], [-5.0, -5.0, -5.0]]),
        presence_logits=torch.tensor([[4.0], [4.0]]),
        boxes_xyxy=boxes,
        boxes_cxcywh=boxes,
        mask_logits=masks,
    )


def test_detect_accepts_thresholds_nms_and_top1(seg):
    out = _hand_output()
    d = seg.detect(out, threshold=0.5, out_size=(16, 32))
    assert d[1] is None  # nothing above 0.5 for the second prompt
    top = d[0]
    assert top.query == 0 and top.mask.shape == (16, 32)
    expect_mask = np.zeros((16, 32), bool)
    expect_mask[:8, :16] = True
    assert not (top.mask & ~expect_mask).any()
    assert (top.mask & expect_mask).sum() >= 127  # the corner pixel is interpolated away
    assert top.box_xyxy == pytest.approx((0, 0, 16, 8))
    expect = torch.sigmoid(torch.tensor(3.0)) * torch.sigmoid(torch.tensor(4.0))
    assert top.score == pytest.approx(float(expect))
    all_dets = seg.detections(out, threshold=0.5)[0]
    assert [x.query for x in all_dets] == [0, 2]  # query 1 duplicates query 0 (mask IoU 1)
    assert len(seg.detections(out, threshold=0.5, nms_iou=1.0)[0]) == 3


def test_mask_nms_hand_case():
    m = torch.zeros(3, 4, 4, dtype=torch.bool)
    m[0, :2] = True
    m[1, :2, :3] = True  # IoU with 0: 6/8 = 0.75
    m[2, 2:] = True
    assert mask_nms(m, 0.8) == [0, 1, 2]
    assert mask_nms(m, 0.7) == [0, 2]


def test_real_sam3_shaped_config_goes_through_the_same_code_path(tmp_path):
    from transformers import Sam3Config, Sam3Model

    # The hub checkpoint is a sam3_video config wrapping the detector's
    video = {"model_type": "sam3_video", "detector_config": Sam3Config().to_dict()}
    (tmp_path / "config.json").write_text(json.dumps(video))
    cfg = load_config(tmp_path)
    assert cfg.detr_encoder_config.hidden_size == 256
    assert cfg.detr_decoder_config.num_queries == 200
    cfg.image_size = 336
    with torch.device("meta"):
        model = Sam3Model(cfg)
    seg = Segmenter(model, tiny_segmenter().tokenizer, 336, "meta")
    assert seg.hidden_size == 256
    with torch.no_grad():
        vis = seg.vision(torch.zeros(1, 3, 336, 336, device="meta"))
    sizes = [tuple(f.shape[-2:]) for f in vis.fpn]
    assert sizes == [(96, 96), (48, 48), (24, 24), (12, 12)]
    assert tuple(seg.fpn_features(vis).shape) == (1, 256, 24, 24)


def test_real_sam3_heads_one_forward():
    """SAM3's real head sizes (D 256, 200 queries, 6 + 6 layers) on a tiny backbone."""
    from transformers import Sam3Config, Sam3Model

    cfg = Sam3Config(
        vision_config={
            "backbone_config": {
                "model_type": "sam3_vit_model", "hidden_size": 32, "intermediate_size": 64,
                "num_hidden_layers": 1, "num_attention_heads": 2, "image_size": 168,
                "window_size": 6, "global_attn_indexes": [0], "pretrain_image_size": 168,
            },
        },
        text_config={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1,
                     "num_attention_heads": 2, "vocab_size": 64, "projection_dim": 32},
    )  # fmt: skip
    torch.manual_seed(0)
    seg = Segmenter(Sam3Model(cfg), tiny_segmenter().tokenizer, 168, "random")
    with torch.no_grad():
        vis = seg.vision(seg.preprocess(images(1)))
        c, valid = seg.concept_tokens(["red can", "blue box"])
        assert c.shape == (2, 32, 256)
        out = seg.forward(vis, c, valid)
    assert out.logits.shape == (2, 200)
    assert out.mask_logits.shape == (2, 200, 48, 48)
    assert out.presence_logits.shape == (2, 1)


def test_load_bf16_from_settings_and_devices(seg, tmp_path):
    from fomtool.seg.sam3 import image_size_for, resolve_device

    ck = seg.save(tmp_path / "ck")
    half = Segmenter.from_settings(
        {"checkpoint": str(ck), "image_size": 0, "device": "cpu", "dtype": "bf16"}
    )
    assert half.dtype == torch.bfloat16 and half.image_size == seg.image_size
    out = half.segment(images(1), ["red can"])
    assert out.mask_logits.dtype == torch.bfloat16
    assert half.detect(out, threshold=0.0)[0] is not None
    assert image_size_for({"checkpoint": str(ck), "image_size": 0}) == seg.image_size
    assert image_size_for({"checkpoint": str(ck), "image_size": 336}) == 336
    with pytest.raises(FomtoolError, match="dtype"):
        Segmenter.load(ck, dtype="fp8")
    if not torch.cuda.is_available():
        with pytest.raises(FomtoolError, match="CUDA is not available"):
            resolve_device("cuda")
        assert resolve_device("auto").type == "cpu"


def _roi_align_reference(feat: torch.Tensor, box: list[float], p: int) -> torch.Tensor:
    """torchvision's roi_align kernel (aligned=False, sampling_ratio=-1), one box, written
    out sample by sample from its C++ source."""
    import math

    c, h, w = feat.shape
    x0, y0, x1, y1 = box
    rw, rh = max(x1 - x0, 1.0), max(y1 - y0, 1.0)
    bw, bh = rw / p, rh / p
    gw, gh = math.ceil(rw / p), math.ceil(rh / p)
    out = torch.zeros(c, p, p, dtype=torch.float64)

    def at(y: float, x: float) -> torch.Tensor:
        if y < -1.0 or y > h or x < -1.0 or x > w:
            return torch.zeros(c, dtype=torch.float64)
        y, x = max(y, 0.0), max(x, 0.0)
        yl, xl = int(y), int(x)
        yh, xh = (yl + 1, xl + 1)
        if yl >= h - 1:
            yh = yl = h - 1
            y = float(yl)
        if xl >= w - 1:
            xh = xl = w - 1
            x = float(xl)
        ly, lx = y - yl, x - xl
        f = feat.double()
        return ((1 - ly) * (1 - lx) * f[:, yl, xl] + (1 - ly) * lx * f[:, yl, xh]
                + ly * (1 - lx) * f[:, yh, xl] + ly * lx * f[:, yh, xh])  # fmt: skip

    for py in range(p):
        for px in range(p):
            acc = torch.zeros(c, dtype=torch.float64)
            for iy in range(gh):
                y = y0 + py * bh + (iy + 0.5) * bh / gh
                for ix in range(gw):
                    acc += at(y, x0 + px * bw + (ix + 0.5) * bw / gw)
            out[:, py, px] = acc / (gh * gw)
    return out


def test_roi_align_is_torchvisions_kernel():
    torch.manual_seed(0)
    feat = torch.randn(2, 3, 9, 11)
    boxes = [torch.tensor([[0.3, 1.2, 7.9, 8.4], [-0.6, 0.0, 2.0, 1.5]]),
             torch.tensor([[4.0, 4.0, 4.2, 4.1], [8.5, 6.0, 11.7, 9.6]])]  # fmt: skip
    got = roi_align(feat, boxes, 3)
    assert got.shape == (4, 3, 3, 3)
    ref = [_roi_align_reference(feat[b], box.tolist(), 3) for b in range(2) for box in boxes[b]]
    assert torch.allclose(got.double(), torch.stack(ref), atol=1e-5)
    # on a linear ramp, bilinear sampling is exact: each bin reads the ramp at its centre
    ramp = torch.arange(11.0).repeat(9, 1)[None, None]
    one = roi_align(ramp, [torch.tensor([[2.0, 1.0, 8.0, 7.0]])], 3)[0, 0]
    assert torch.allclose(one, torch.tensor([3.0, 5.0, 7.0]).repeat(3, 1))


def test_exemplar_prompts_run_through_sams_geometry_encoder(seg):
    """A box on one image prompts the heads on another; the box and its label matter, and
    gradients reach the geometry encoder. (With a phrase beside the boxes, as SAM3 allows: the
    tiny models' vocabulary has no "visual".)"""
    px = seg.preprocess(images(2))
    vis = seg.vision(px)
    boxes = torch.tensor([[[0.1, 0.2, 0.5, 0.7], [0.0, 0.0, 0.0, 0.0]],
                          [[0.1, 0.2, 0.5, 0.7], [0.6, 0.5, 0.9, 0.9]]])  # fmt: skip
    labels = torch.tensor([[1, -10], [1, 0]])
    with torch.no_grad():
        tokens, valid = seg.exemplar_tokens(vis[[1, 1]], boxes, labels, "can")
        assert tokens.shape == (2, 32 + 2 + 1, seg.hidden_size)  # text, boxes, SAM3's CLS
        assert valid[0, 32:].tolist() == [True, True, False]  # SAM3 packs CLS after the boxes
        assert valid[1, 32:].tolist() == [True, True, True]
        out = seg.forward(vis[[0, 0]], tokens, valid)  # exemplars from image 1 search image 0
        assert out.logits.shape[0] == 2 and torch.isfinite(out.presence_logits).all()
        assert not torch.allclose(out.logits[0], out.logits[1], atol=1e-6)  # the negative box
        moved = seg.exemplar_tokens(vis[[1]], boxes[:1] * 0.5 + 0.4, labels[:1], "can")[0]
        assert not torch.allclose(moved[0, 32], tokens[0, 32])
    geo = seg.model.geometry_encoder
    geo.requires_grad_(True)
    try:
        tokens, valid = seg.exemplar_tokens(vis[[1]], boxes[1:], labels[1:], "can")
        seg.forward(vis[[0]], tokens, valid).presence_logits.sum().backward()
        assert geo.boxes_pool_project.weight.grad.abs().sum() > 0
        assert geo.label_embed.weight.grad.abs().sum() > 0
    finally:
        geo.requires_grad_(False)
        seg.model.zero_grad(set_to_none=True)
