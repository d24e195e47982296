"""The baselines' whole-image encoders: a small ResNet-style trunk trained from scratch (as
LeRobot's DP and ACT do without ImageNet weights, which cannot be had here), shared by both
views, with GroupNorm in place of BatchNorm (batches of 16 are too small for batch statistics).

- `dp-scene`, `act-scene`: RGB of both views, no object selection.
- `dp-s2`: RGB plus a fourth channel, the category-phrase mask from the segmenter's text
  prompt (S2-Diffusion's semantic mask; S2 also uses monocular depth, which is left out).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from fomtool.policies.fsae import SpatialSoftmax

STRIDE = 16  # feature map = image / 16


def _norm(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, c // 4) or 1, c)


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = _norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = _norm(cout)
        self.skip = nn.Identity() if stride == 1 and cin == cout else nn.Sequential(
            nn.Conv2d(cin, cout, 1, stride, bias=False), _norm(cout))  # fmt: skip

    def forward(self, x: Tensor) -> Tensor:
        y = torch.relu(self.norm1(self.conv1(x)))
        return torch.relu(self.norm2(self.conv2(y)) + self.skip(x))


class SceneTrunk(nn.Module):
    """(N, C, S, S) images in [-1, 1] -> (N, 8 width, S / 16, S / 16)."""

    def __init__(self, in_channels: int = 3, width: int = 32):
        super().__init__()
        self.out_channels = 8 * width
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, width, 5, 2, 2, bias=False), _norm(width), nn.ReLU(),
            BasicBlock(width, width), BasicBlock(width, 2 * width, 2),
            BasicBlock(2 * width, 4 * width, 2), BasicBlock(4 * width, 8 * width, 2),
        )  # fmt: skip

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


def scene_input(batch: dict[str, Tensor], s2: bool) -> Tensor:
    """(B, 2, C, S, S) float in [-1, 1] from the cached uint8 images (+ the S2 mask)."""
    x = batch["images"].float() / 127.5 - 1
    if s2:
        x = torch.cat([x, batch["s2mask"].float()[:, :, None] / 127.5 - 1], 2)
    return x


class SceneKeypoints(nn.Module):
    """DP baselines: both views through one trunk, spatial softmax -> (B, 2 * 2 keypoints)."""

    def __init__(self, s2: bool, width: int, keypoints: int):
        super().__init__()
        self.s2 = s2
        self.trunk = SceneTrunk(4 if s2 else 3, width)
        self.proj = nn.Conv2d(self.trunk.out_channels, keypoints, 1)
        self.ssp = SpatialSoftmax()

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        x = scene_input(batch, self.s2)
        b, v = x.shape[:2]
        return self.ssp(self.proj(self.trunk(x.flatten(0, 1)))).reshape(b, -1)


class SceneTokens(nn.Module):
    """ACT baseline: both views through one trunk, each cell a d_model token."""

    def __init__(self, s2: bool, width: int, d_model: int):
        super().__init__()
        self.s2 = s2
        self.trunk = SceneTrunk(4 if s2 else 3, width)
        self.proj = nn.Conv2d(self.trunk.out_channels, d_model, 1)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """-> (B, 2, h * w, d_model)."""
        x = scene_input(batch, self.s2)
        b, v = x.shape[:2]
        f = self.proj(self.trunk(x.flatten(0, 1)))
        return f.flatten(2).transpose(1, 2).reshape(b, v, -1, f.shape[1])
