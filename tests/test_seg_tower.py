"""The embedded segmenter's vision tower: the packaged EfficientNet-Lite0, the FPN neck, and the
identity of a checkpoint that ships without the backbone's weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fomtool.errors import FomtoolError
from fomtool.seg.config import tiny_segmenter
from fomtool.seg.efficientnet_lite import EfficientNetLite0, weights_path
from fomtool.seg.sam3 import Segmenter, checkpoint_sha256
from fomtool.seg.tower import CnnTower, combined_sha256
from fomtool.workspace import file_sha256


def test_backbone_loads_offline_from_its_package_and_is_frozen():
    state = torch.load(weights_path(), map_location="cpu", weights_only=True)
    net = EfficientNetLite0.pretrained()
    own = net.state_dict()
    # every trunk tensor of the package is used, with its values
    trunk = {k: v for k, v in state.items() if not k.startswith(("_conv_head", "_bn1", "_fc"))}
    assert set(trunk) == set(own)
    assert all(torch.equal(trunk[k], own[k]) for k in own)
    assert not net.training and not any(p.requires_grad for p in net.parameters())
    maps = net(torch.zeros(1, 3, 64, 96))
    assert [m.shape[1] for m in maps] == [24, 40, 112, 320]
    assert [m.shape[-2:] for m in maps] == [(16, 24), (8, 12), (4, 6), (2, 3)]


def test_folded_trunk_computes_the_layer_by_layer_maps_and_refolds_on_load():
    folded = EfficientNetLite0.pretrained()
    assert folded.folded and folded._blocks[3].folded
    plain = EfficientNetLite0()
    plain.load_state_dict(folded.state_dict())  # the same saved state: no folded buffers in it
    plain.eval()
    x = torch.rand(2, 3, 96, 64) * 2 - 1
    with torch.no_grad():
        for p, f in zip(plain(x), folded(x), strict=True):
            assert f.is_contiguous() and f.shape == p.shape
            assert (p - f).abs().max() < 1e-4 * p.abs().mean()
        # other statistics loaded (through a parent module, as a resumed state is): folded anew
        state = {f"0.{k}": v * 1.5 if k.endswith("running_var") else v
                 for k, v in folded.state_dict().items()}  # fmt: skip
        torch.nn.Sequential(folded).load_state_dict(state)
        torch.nn.Sequential(plain).load_state_dict(state)
        p, f = plain(x)[-1], folded(x)[-1]
        assert (p - f).abs().max() < 1e-4 * p.abs().mean()
        assert (p - EfficientNetLite0.pretrained()(x)[-1]).abs().max() > 1e-2 * p.abs().mean()


def test_pretrained_features_differ_from_random_ones():
    # ImageNet weights give a structured response: an image and its colour-inverted copy map to
    # clearly different stride-8 features, while the first block's maps are not all zero
    x = torch.rand(1, 3, 64, 64) * 2 - 1
    net = EfficientNetLite0.pretrained()
    a, b = net(x)[1], net(-x)[1]
    assert a.abs().mean() > 0 and (a - b).abs().mean() > 0.1 * a.abs().mean()


def test_tower_levels_sit_on_sam3s_grid_with_sam3s_position_encoding():
    from transformers.models.sam3.modeling_sam3 import Sam3SinePositionEmbedding

    tower = CnnTower(dim=32)
    grid = 6  # a 84 px segmenter input: the CNN sees 96 px
    out = tower(torch.zeros(2, 3, 16 * grid, 16 * grid))
    sizes = [grid * 4, grid * 2, grid, grid // 2]
    assert [f.shape for f in out.fpn_hidden_states] == [(2, 32, s, s) for s in sizes]
    ref = Sam3SinePositionEmbedding(16, normalize=True)
    for f, p in zip(out.fpn_hidden_states, out.fpn_position_encoding, strict=True):
        assert torch.equal(p, ref(f.shape, f.device, f.dtype))


def test_training_mode_keeps_the_backbone_in_eval():
    seg = tiny_segmenter(tower="cnn")
    seg.model.train()
    assert seg.tower.neck.training and not seg.tower.backbone.training


def test_checkpoint_ships_without_the_backbone_and_its_identity_covers_both(tmp_path):
    seg = tiny_segmenter(tower="cnn")
    seg.save(tmp_path / "ck")
    from safetensors import safe_open

    with safe_open(str(tmp_path / "ck" / "model.safetensors"), "pt") as f:
        keys = list(f.keys())
    assert not any(k.startswith("vision_encoder.backbone.") for k in keys)
    assert any(k.startswith("vision_encoder.neck.") for k in keys)
    again = Segmenter.load(tmp_path / "ck", device="cpu")
    assert again.tower is not None and again.pixel_size == 16 * (again.image_size // 14)
    expected = combined_sha256(
        file_sha256(tmp_path / "ck" / "model.safetensors"), file_sha256(weights_path())
    )
    assert again.sha256 == checkpoint_sha256(tmp_path / "ck") == expected
    im = np.random.default_rng(0).integers(0, 256, (50, 70, 3), dtype=np.uint8)
    a, b = seg.segment([im], ["red can"]), again.segment([im], ["red can"])
    assert torch.allclose(a.mask_logits, b.mask_logits, atol=1e-5)


def test_a_memory_of_another_tower_is_refused(tmp_path):
    """A memory learned on the first-generation (ViT) model is refused by a CNN-tower model."""
    from fomtool.memory import bank
    from fomtool.memory.bank import Memory

    vit, cnn = tiny_segmenter(tower="vit"), tiny_segmenter(tower="cnn")
    assert vit.sha256 != cnn.sha256
    mem = Memory.__new__(Memory)
    mem.backbone_sha256, mem.image_size, mem.fo_id = vit.sha256, vit.image_size, "red_can_1"
    with pytest.raises(FomtoolError, match="backbone"):
        bank.check_backbone(mem, cnn)


def test_fused_tower_adds_the_cnn_to_the_vits_levels_at_the_vits_grid():
    seg = tiny_segmenter(tower="fused")
    grid = seg.image_size // 14
    assert seg.pixel_size == 32 * grid  # the CNN's stride 8 on the x4 level
    pixels = seg.preprocess([np.zeros((60, 80, 3), np.uint8)])
    fused = seg.vision(pixels)
    assert [f.shape[-1] for f in fused.fpn] == [4 * grid, 2 * grid, grid, grid // 2]
    for conv in seg.tower.fuse:  # without the CNN's contribution: the ViT's own levels
        conv.weight.data.zero_()
        conv.bias.data.zero_()
    vit = seg.vision(pixels)
    assert not torch.allclose(fused.fpn[2], vit.fpn[2])
    assert torch.equal(fused.fpn[3], vit.fpn[3])  # x0.5 is the ViT's alone
    seg.model.train()
    assert seg.tower.fuse.training and not seg.tower.vit.training
    assert not seg.tower.backbone.training


def test_fused_checkpoint_ships_the_vit_not_the_cnn_and_round_trips(tmp_path):
    seg = tiny_segmenter(tower="fused")
    seg.save(tmp_path / "ck")
    from safetensors import safe_open

    with safe_open(str(tmp_path / "ck" / "model.safetensors"), "pt") as f:
        keys = list(f.keys())
    assert not any(k.startswith("vision_encoder.backbone.") for k in keys)
    assert any(k.startswith("vision_encoder.vit.") for k in keys)
    assert any(k.startswith("vision_encoder.fuse.") for k in keys)
    again = Segmenter.load(tmp_path / "ck", device="cpu")
    assert type(again.tower).__name__ == "FusedTower" and again.pixel_size == seg.pixel_size
    assert again.sha256 == combined_sha256(
        file_sha256(tmp_path / "ck" / "model.safetensors"), file_sha256(weights_path())
    )
    im = np.random.default_rng(0).integers(0, 256, (50, 70, 3), dtype=np.uint8)
    a, b = seg.segment([im], ["red can"]), again.segment([im], ["red can"])
    assert torch.allclose(a.mask_logits, b.mask_logits, atol=1e-5)


def test_fine_tower_puts_the_heads_on_the_cnns_stride_16_grid():
    """The third generation: the FPN levels are the shapes Sam3Model expects at the heads' own
    size (x4, x2, x1, x0.5 of a grid of image_size / 14 cells), the CNN's strides 4-32 sit on
    them, and at the fusion's zero start the levels are the ViT's own, resampled (x4: the
    fused x2 upsampled); the stride-4 map reaches x4 only, the fold of it x2."""
    import torch.nn.functional as F

    seg = tiny_segmenter(tower="fine")
    grid = seg.image_size // 14
    assert seg.pixel_size == 16 * grid and seg.mask_from == 1
    expected = seg.model.config.vision_config.backbone_feature_sizes
    pixels = seg.preprocess([np.zeros((60, 80, 3), np.uint8)])
    fused = seg.vision(pixels)
    sizes = [list(f.shape[-2:]) for f in fused.fpn]
    assert sizes == [*expected, [grid // 2, grid // 2]]
    assert sizes == [[4 * grid] * 2, [2 * grid] * 2, [grid] * 2, [grid // 2] * 2]
    vit_grid = seg.tower.vit_size // 14
    assert vit_grid < grid  # the ViT reads a coarser grid than the heads
    for conv in seg.tower.fuse:
        conv.weight.data.zero_()
        conv.bias.data.zero_()
    small = F.interpolate(pixels, size=(seg.tower.vit_size,) * 2, mode="bilinear",
                          align_corners=False, antialias=True)  # fmt: skip
    vit = seg.tower.vit(small).fpn_hidden_states
    fpn = seg.vision(pixels).fpn

    def up(v, like):
        return F.interpolate(v, size=like.shape[-2:], mode="bilinear", align_corners=False)

    for f, v in zip(fpn[1:], vit[1:], strict=True):
        assert torch.allclose(f, up(v, f), atol=1e-6)
    assert torch.allclose(fpn[0], up(fpn[1], fpn[0]), atol=1e-6)
    seg.tower.fuse[0].bias.data.fill_(1.0)  # x4's own convolution adds to x4 alone
    again = seg.vision(pixels).fpn
    assert torch.allclose(again[0], fpn[0] + 1.0, atol=1e-5)
    assert all(torch.equal(a, b) for a, b in zip(again[1:], fpn[1:], strict=True))


def test_fine_checkpoint_round_trips_and_refuses_older_memories(tmp_path):
    seg = tiny_segmenter(tower="fine")
    seg.save(tmp_path / "ck")
    again = Segmenter.load(tmp_path / "ck", device="cpu")
    assert type(again.tower).__name__ == "FineTower"
    assert (again.image_size, again.pixel_size, again.mask_from) == (56, 64, 1)
    im = np.random.default_rng(0).integers(0, 256, (50, 70, 3), dtype=np.uint8)
    a, b = seg.segment([im], ["red can"]), again.segment([im], ["red can"])
    assert torch.allclose(a.mask_logits, b.mask_logits, atol=1e-5)
    from fomtool.memory import bank
    from fomtool.memory.bank import Memory

    old = Segmenter.load(tiny_segmenter(tower="fused").save(tmp_path / "old"), device="cpu")
    mem = Memory.__new__(Memory)  # a memory learned on the second generation's shape
    mem.backbone_sha256, mem.image_size, mem.fo_id = old.sha256, old.image_size, "red_can_1"
    with pytest.raises(FomtoolError, match="backbone"):
        bank.check_backbone(mem, again)
