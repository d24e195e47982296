"""The embedded segmenter's vision tower: a frozen ImageNet CNN and a small trained FPN neck that
yields what SAM3's heads expect from SAM3's own ViT + neck.

SAM3's heads (DETR encoder and decoder, presence and scoring heads, mask decoder, all from
`transformers.Sam3Model`) read four FPN levels at x4, x2, x1 and x0.5 of a stride-14 grid, with
sine position encodings. This tower feeds the CNN an input of 16 px per grid cell, so its
stride-4, 8, 16 and 32 maps land exactly on those levels (a 336 px segmenter input: the CNN
sees 384 px; levels 96, 48, 24, 12). The real SAM3 keeps its own tower; this one only
replaces `Sam3Model.vision_encoder` in fomtool's own checkpoints, so `Sam3Model.forward`,
`get_vision_features` and the adapter run unchanged over it.

Why the neck looks like this: the look-alike probe (fomtool/diagnostics/probe_lookalikes.py)
finds label artwork best in the CNN's stride-8 map, but SAM3's fusion encoder and decoder only
read the x1 (stride-16) level; so the x1 level also receives the stride-8 map folded losslessly into
channels (pixel-unshuffle), not only a blurred down-sample of it.
"""

from __future__ import annotations

import hashlib
from functools import partial
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fomtool.seg.efficientnet_lite import EfficientNetLite0, weights_path
from fomtool.workspace import file_sha256

PX_PER_CELL = 16  # CNN input pixels per grid cell (the CNN's stride 16 = SAM3's stride 14)
BACKBONES = {"efficientnet-lite0": EfficientNetLite0}


class FpnNeck(nn.Module):
    """CNN maps (strides 4, 8, 16, 32) -> D-channel maps at x4, x2, x1, x0.5 of the grid:
    1x1 laterals, a top-down pathway, a 3x3 smoothing on the three coarse levels (the x4 level,
    96 x 96 at 336 px, keeps only its lateral: a 3x3 there would cost more than all the heads)."""

    def __init__(self, channels: tuple[int, ...], dim: int):
        super().__init__()
        c4, c8, c16, c32 = channels
        self.lateral = nn.ModuleList(
            [nn.Conv2d(c4, dim, 1), nn.Conv2d(c8, dim, 1), nn.Conv2d(c16 + 4 * c8, dim, 1),
             nn.Conv2d(c32, dim, 1)]
        )  # fmt: skip
        self.smooth = nn.ModuleList([nn.Conv2d(dim, dim, 3, padding=1) for _ in range(3)])

    def forward(self, maps: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
        s4, s8, s16, s32 = maps
        folded = F.pixel_unshuffle(s8[..., : 2 * s16.shape[-2], : 2 * s16.shape[-1]], 2)
        p32 = self.lateral[3](s32)
        p16 = self.lateral[2](torch.cat([s16, folded], 1)) + _up(p32, s16)
        p8 = self.lateral[1](s8) + _up(p16, s8)
        p4 = self.lateral[0](s4) + _up(p8, s4)
        return p4, self.smooth[0](p8), self.smooth[1](p16), self.smooth[2](p32)


def _up(x: Tensor, like: Tensor) -> Tensor:
    return F.interpolate(x, size=like.shape[-2:], mode="nearest")


class CnnTower(nn.Module):
    """`pixel_values` (SAM3's normalisation, mean = std = 0.5, at `PX_PER_CELL` px per grid cell)
    -> `Sam3VisionEncoderOutput` with `fpn_hidden_states` and `fpn_position_encoding`.

    The backbone is frozen and stays in eval mode (its batch-norm statistics are ImageNet's);
    only the neck trains. `backbone_maps` and `from_maps` split the pass so that pretraining can
    cache the backbone's maps once per scene."""

    px_per_cell = PX_PER_CELL
    map_names = ("s4", "s8", "s16", "s32")
    mask_from = 0  # the first FPN level the mask decoder reads (SAM3's own: x4)

    def __init__(self, backbone: str = "efficientnet-lite0", dim: int = 128, pretrained=True):
        super().__init__()
        from transformers.models.sam3.modeling_sam3 import Sam3SinePositionEmbedding

        if backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {backbone!r}: one of {', '.join(BACKBONES)}")
        net = BACKBONES[backbone]
        self.backbone_name = backbone
        self.backbone = net.pretrained() if pretrained else net().eval().requires_grad_(False)
        self.neck = FpnNeck(net.channels, dim)
        # SAM3's own position encoding of its FPN levels (same class, same settings)
        self.position_encoding = Sam3SinePositionEmbedding(dim // 2, normalize=True)

    def train(self, mode: bool = True) -> CnnTower:
        super().train(mode)
        for m in self.frozen():
            m.eval()  # frozen: ImageNet statistics, never updated
        return self

    def frozen(self) -> list[nn.Module]:
        return [self.backbone]

    def frozen_maps(self, pixel_values: Tensor) -> tuple[Tensor, ...]:
        """Everything the frozen parts compute (`map_names`), cacheable per image."""
        return self.backbone_maps(pixel_values)

    @torch.no_grad()
    def backbone_maps(self, pixel_values: Tensor) -> tuple[Tensor, ...]:
        # SAM3 normalises to (p / 255 - 0.5) / 0.5; the Lite weights expect (p - 127) / 128
        x = (pixel_values * 127.5 + 127.5 - 127.0) / 128.0
        return self.backbone(x.to(next(self.backbone.parameters()).dtype))

    def from_maps(self, maps: tuple[Tensor, ...]) -> Any:
        from transformers.models.sam3.modeling_sam3 import Sam3VisionEncoderOutput

        dtype = self.neck.lateral[0].weight.dtype
        fpn = self.neck(tuple(m.to(dtype) for m in maps))
        pos = tuple(self.position_encoding(f.shape, f.device, f.dtype) for f in fpn)
        return Sam3VisionEncoderOutput(
            last_hidden_state=fpn[2], fpn_hidden_states=fpn, fpn_position_encoding=pos
        )

    def forward(self, pixel_values: Tensor, **_: Any) -> Any:
        return self.from_maps(self.backbone_maps(pixel_values))

    def backbone_sha256(self) -> str:
        """Checksum of the pretrained weights file this backbone loads (part of the
        segmenter's identity: a memory learned over other features is refused)."""
        return file_sha256(weights_path())

    def spec(self) -> dict[str, Any]:
        return {"backbone": self.backbone_name, "dim": int(self.neck.smooth[0].out_channels)}


FUSED_PX_PER_CELL = 32  # the CNN's stride 8 lands on the x4 level of the ViT's grid


class FusedTower(CnnTower):
    """The second generation's tower: the first generation's ViT + FPN neck (SAM3's own tower,
    pretrained here on concepts, frozen) and the frozen ImageNet CNN, fused level by level.

    `pixel_values` come at `FUSED_PX_PER_CELL` px per grid cell (384 px for the 168 px, 12-cell
    grid); the ViT reads them down-sampled to its own 14 px per cell. Each of the x4, x2, x1
    levels becomes `vit_level + conv1x1(CNN maps of the same cell)`, the CNN's finer maps
    folded into channels (pixel-unshuffle) so nothing finer than the level is averaged away.
    The 1x1 convolutions start at zero: the fused model starts as exactly the first
    generation (its concept quality) and learns what the CNN adds (the label artwork that
    tells look-alikes apart). Why not a CNN alone: a CNN + neck trained from scratch under
    SAM3's heads at 336 px stayed at chance presence after 68 CPU minutes (run 6,
    journal/2026-12-17_segmenter-second-generation.md), while the first generation's heads
    already find concepts; and at 12 cells the heads cost a quarter of what they cost at 24."""

    px_per_cell = FUSED_PX_PER_CELL
    map_names = ("s4", "s8", "s16", "s32", "vit4", "vit2", "vit1", "vit05")

    def __init__(self, vit: nn.Module, backbone: str = "efficientnet-lite0", dim: int = 96,
                 pretrained: bool = True):  # fmt: skip
        super().__init__(backbone, dim, pretrained)
        del self.neck, self.position_encoding
        self.vit = vit
        c4, c8, c16, c32 = BACKBONES[backbone].channels
        self.fuse = _zero_convs(
            [nn.Conv2d(c8 + 4 * c4, dim, 1), nn.Conv2d(c16 + 4 * c8, dim, 1),
             nn.Conv2d(c32 + 4 * c16 + 16 * c8, dim, 1)]
        )  # fmt: skip

    def frozen(self) -> list[nn.Module]:
        return [self.backbone, self.vit]

    def vit_side(self, pixel_values: Tensor) -> int:
        """The ViT's input side: 14 px per cell of the heads' grid."""
        return pixel_values.shape[-1] // self.px_per_cell * 14

    @torch.no_grad()
    def frozen_maps(self, pixel_values: Tensor) -> tuple[Tensor, ...]:
        side = self.vit_side(pixel_values)
        # in fp32: antialiased resampling has no bf16 kernel
        small = F.interpolate(pixel_values.float(), size=(side, side), mode="bilinear",
                              align_corners=False, antialias=True)  # fmt: skip
        vit = self.vit(small.to(next(self.vit.parameters()).dtype))
        return (*self.backbone_maps(pixel_values), *vit.fpn_hidden_states)

    def from_maps(self, maps: tuple[Tensor, ...]) -> Any:
        from transformers.models.sam3.modeling_sam3 import Sam3VisionEncoderOutput

        dtype = self.fuse[0].weight.dtype
        s4, s8, s16, s32, *vit = (m.to(dtype) for m in maps)
        g = vit[2].shape[-1]  # the x1 level's side: the grid
        cnn = (
            torch.cat([s8, _fold(s4, 4 * g)], 1),
            torch.cat([s16, _fold(s8, 2 * g)], 1),
            torch.cat([s32, _fold(s16, g), _fold(s8, g)], 1),
        )
        fpn = [v + conv(c) for v, conv, c in zip(vit[:3], self.fuse, cnn, strict=True)] + [vit[3]]
        pos = tuple(
            self.vit.neck.position_encoding(f.shape, f.device, f.dtype) for f in fpn
        )
        return Sam3VisionEncoderOutput(
            last_hidden_state=fpn[2], fpn_hidden_states=tuple(fpn), fpn_position_encoding=pos
        )

    def forward(self, pixel_values: Tensor, **_: Any) -> Any:
        return self.from_maps(self.frozen_maps(pixel_values))

    def spec(self) -> dict[str, Any]:
        return {"backbone": self.backbone_name, "dim": int(self.fuse[0].out_channels),
                "fused_with_vit": True}  # fmt: skip


class FineTower(FusedTower):
    """The third generation's tower: SAM3's heads read a grid as fine as the CNN's stride 16.

    The second generation's heads read a 12 x 12 grid, where a small object covers 1-2 cells
    and label artwork is averaged away (the look-alike probe: 0.49 on that level, 0.84 on the
    CNN's stride-8 map). Here the CNN reads `PX_PER_CELL` (16) px per cell, so its strides 4,
    8, 16, 32 are the x4, x2, x1, x0.5 levels (a 448 px segmenter input, 32 cells: the CNN
    sees 512 px; levels 128, 64, 32, 16, the shapes Sam3Model expects at 448). The first
    generation's ViT (frozen; it finds concepts) still reads the image at `vit_size` px; its
    levels are resampled onto the finer grid and each level becomes
    `up(vit_level) + conv(CNN maps of its cells)`, the finer CNN map folded into channels.
    The convolutions start at zero, so step 0 is the ViT's features on the finer grid and
    the heads warm-started from the second generation keep what they found; the read level
    gets a 3x3 convolution (neighbouring cells of an object's artwork), the others 1x1.

    `mask_from = 1`: the mask decoder reads the x2 and x1 levels only, so masks come at twice
    the grid (64 x 64) instead of four times: at 128 x 128 the mask decoder's convolutions
    would cost more than all the rest of a training step (bench/benchmarks/bench_seg.py).
    The x4 level, which only mask-pooled features (memories, the probe) and `mask_from = 0`
    read, is the fused x2 upsampled plus the stride-4 map's own convolution."""

    px_per_cell = PX_PER_CELL
    mask_from = 1

    def __init__(self, vit: nn.Module, backbone: str = "efficientnet-lite0", dim: int = 96,
                 pretrained: bool = True, vit_size: int = 168):  # fmt: skip
        super().__init__(vit, backbone, dim, pretrained)
        self.vit_size = int(vit_size)
        c4, c8, c16, c32 = BACKBONES[backbone].channels
        self.fuse = _zero_convs(
            [nn.Conv2d(c4, dim, 1), nn.Conv2d(c8 + 4 * c4, dim, 1),
             nn.Conv2d(c16 + 4 * c8, dim, 3, padding=1), nn.Conv2d(c32 + 4 * c16, dim, 1)]
        )  # fmt: skip

    def vit_side(self, pixel_values: Tensor) -> int:
        return self.vit_size

    def from_maps(self, maps: tuple[Tensor, ...]) -> Any:
        from transformers.models.sam3.modeling_sam3 import Sam3VisionEncoderOutput

        dtype = self.fuse[0].weight.dtype
        s4, s8, s16, s32, *vit = (m.to(dtype) for m in maps)
        g = s16.shape[-1]  # the read grid
        cnn = (s4, torch.cat([s8, _fold(s4, 2 * g)], 1), torch.cat([s16, _fold(s8, g)], 1),
               torch.cat([s32, _fold(s16, s32.shape[-1])], 1))  # fmt: skip
        up = partial(F.interpolate, mode="bilinear", align_corners=False)
        x2, x1, x05 = (
            up(v, size=c.shape[-2:]) + conv(c)
            for v, conv, c in zip(vit[1:], self.fuse[1:], cnn[1:], strict=True)
        )
        # x4 from the fused x2 (an FPN's top-down path), not from the ViT's x4: nothing reads
        # x4 in training (mask_from = 1), so a level of its own would never learn and would
        # carry none of what the fused levels gained to memories' mask-pooled features
        x4 = up(x2, size=s4.shape[-2:]) + self.fuse[0](s4)
        fpn = (x4, x2, x1, x05)
        pos = tuple(self.vit.neck.position_encoding(f.shape, f.device, f.dtype) for f in fpn)
        return Sam3VisionEncoderOutput(
            last_hidden_state=fpn[2], fpn_hidden_states=fpn, fpn_position_encoding=pos
        )

    def spec(self) -> dict[str, Any]:
        return {"backbone": self.backbone_name, "dim": int(self.fuse[0].out_channels),
                "fused_with_vit": True, "vit_size": self.vit_size}  # fmt: skip


def _zero_convs(convs: list[nn.Conv2d]) -> nn.ModuleList:
    """Fusion convolutions that start at zero: the fused model starts as its ViT alone."""
    for conv in convs:
        nn.init.zeros_(conv.weight)
        nn.init.zeros_(conv.bias)
    return nn.ModuleList(convs)


def _fold(x: Tensor, side: int) -> Tensor:
    """A map of `side * k` cells folded into k*k times the channels at `side` cells."""
    k = x.shape[-1] // side
    return F.pixel_unshuffle(x[..., : side * k, : side * k], k) if k > 1 else x


def tower_state(model: nn.Module) -> dict[str, Tensor]:
    """The weights a fomtool checkpoint ships: everything but the packaged backbone."""
    return {
        k: v.contiguous()
        for k, v in model.state_dict().items()
        if not k.startswith("vision_encoder.backbone.")
    }


def combined_sha256(weights_sha: str, backbone_sha: str) -> str:
    """One identity for heads + neck (the checkpoint's file) and the packaged backbone."""
    return hashlib.sha256(f"{weights_sha}+{backbone_sha}".encode()).hexdigest()


def attach(model: nn.Module, spec: dict[str, Any], pretrained: bool = True) -> CnnTower:
    """Put a CNN tower in place of a Sam3Model's vision encoder, or (`fused_with_vit`) fuse one
    with it (fomtool's own models only)."""
    if spec.get("vit_size"):
        tower = FineTower(model.vision_encoder, spec["backbone"], int(spec["dim"]), pretrained,
                          int(spec["vit_size"]))  # fmt: skip
    elif spec.get("fused_with_vit"):
        tower = FusedTower(model.vision_encoder, spec["backbone"], int(spec["dim"]), pretrained)
    else:
        tower = CnnTower(spec["backbone"], int(spec["dim"]), pretrained=pretrained)
    p = next(model.parameters())
    model.vision_encoder = tower.to(device=p.device, dtype=p.dtype)
    return tower


def load_weights(model: nn.Module, path: Path) -> None:
    """Load a checkpoint's heads + neck; the backbone's weights come from its package."""
    from safetensors.torch import load_file

    state = load_file(str(path), device=str(next(model.parameters()).device))
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("vision_encoder.backbone.")]
    if missing or unexpected:
        raise ValueError(
            f"{path}: weights do not match the model (missing {missing[:3]}, unexpected "
            f"{unexpected[:3]})"
        )
