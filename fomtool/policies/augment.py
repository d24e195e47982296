"""Augmentation of what the policies read, in training only (the models call `augment` from
`loss()` while `training` is set; `select_action`, validation and rollouts never see it).

The policies memorise placements (journal/2026-12-17_table2-simulated.md: 6-11x further from
the demonstrator than holding still on held-out episodes); perturbing the observation while
keeping the action is the cheapest way to make nearby observations mean the same action:

- scene-level images (dp-scene, act-scene, dp-s2): the random shift of DrQ (Kostrikov et al.
  2020: pad 4 px with the edge pixels, random crop back, at 84 px) and Diffusion Policy's
  random crop (84 of 96 px): `image_shift` px, the same shift for an image and its S2 mask,
  drawn per sample and view.
- FSAE (dp, act): the cache holds H_inFO already ROIAligned (16 x 16 cells), so the box jitter
  shifts that grid by up to `fsae_shift` cells (zeros come in: outside its mask H_inFO is
  zero) and moves the box B by the same amount, so the two stay consistent: what a box drawn
  a little off the object would have given. `box_noise` adds Gaussian noise to B (the
  segmenter's boxes are not exact), `feature_noise` Gaussian noise of that fraction of each
  FO-view's feature RMS. FO-views the segmenter did not find are left as they are.
- the arm's state (both families): `state_noise` Gaussian noise on the normalised state
  ([-1, 1] over the training range), added where the model normalises it (`noisy_state`).
  A policy reading the state at t and t - 1 can predict most of a chunk by continuing the
  arm's motion and learn to ignore the cameras (the copycat problem of behaviour cloning
  from observation histories: Wen et al. 2020); noise on the state leaves the cameras as
  the reliable input. joints300 planned its first chunk, from the one state every episode
  starts in, 36 mm from the can, following the can's static-view box at 0.13 of its gain
  (`bench/diagnostics/policy_box_gain.py`).

All draws come from torch's global generator, which the training state saves, so a resumed
run draws what the uninterrupted one would have.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor


def _shift(x: Tensor, pad: int, mode: str) -> tuple[Tensor, Tensor]:
    """x (N, C, H, W) float, each sample shifted by a random whole number of pixels in
    [-pad, pad] per axis (pad, then crop back at a random offset). Returns (shifted, the
    content's shift (N, 2) as (dx, dy) in pixels: + is right / down)."""
    n, _, h, w = x.shape
    padded = F.pad(x, (pad, pad, pad, pad), mode=mode)
    off = torch.randint(0, 2 * pad + 1, (n, 2), device=x.device)
    rows = off[:, 1, None] + torch.arange(h, device=x.device)  # (N, H)
    cols = off[:, 0, None] + torch.arange(w, device=x.device)  # (N, W)
    idx = torch.arange(n, device=x.device)[:, None, None]
    out = padded.permute(0, 2, 3, 1)[idx, rows[:, :, None], cols[:, None, :]]
    return out.permute(0, 3, 1, 2).contiguous(), pad - off


def shift_images(images: Tensor, pad: int, mask: Tensor | None = None
                 ) -> tuple[Tensor, Tensor | None]:  # fmt: skip
    """(B, V, C, S, S) images (and (B, V, S, S) S2 masks) shifted by up to `pad` px, the
    edges replicated as DrQ does; the same shift for an image and its mask. Float out, in the
    input's value range."""
    b, v, c, s, _ = images.shape
    x = images.float().flatten(0, 1)
    if mask is not None:
        x = torch.cat([x, mask.float().flatten(0, 1)[:, None]], 1)
    y, _ = _shift(x, pad, "replicate")
    out = y[:, :c].reshape(b, v, c, s, s)
    return out, None if mask is None else y[:, c].reshape(b, v, s, s)


def jitter_fsae(h_in: Tensor, boxes: Tensor, present: Tensor, shift: int, box_noise: float,
                feature_noise: float) -> tuple[Tensor, Tensor]:  # fmt: skip
    """h_in (B, V, D, S, S), boxes (B, V, 4) [cx, cy, w, h], present (B, V) -> jittered
    (h_in, boxes); FO-views not present are returned unchanged."""
    b, v, d, s, _ = h_in.shape
    h = h_in.float()
    bx = boxes.float()
    keep = present.bool()
    if shift > 0:
        moved, by = _shift(h.flatten(0, 1), shift, "constant")
        by = by.reshape(b, v, 2).to(bx)
        # the content moved by (dx, dy) cells: the box that would show it so moved the other
        # way by as many cells of its own size
        delta = torch.zeros_like(bx)
        delta[..., 0] = -by[..., 0] * bx[..., 2] / s
        delta[..., 1] = -by[..., 1] * bx[..., 3] / s
        h = torch.where(keep[..., None, None, None], moved.reshape(b, v, d, s, s), h)
        bx = torch.where(keep[..., None], bx + delta, bx)
    if box_noise > 0:
        noisy = bx + box_noise * torch.randn_like(bx)
        noisy[..., 2:] = noisy[..., 2:].clamp_min(1e-3)  # a box keeps a size
        bx = torch.where(keep[..., None], noisy, bx)
    if feature_noise > 0:
        rms = h.pow(2).mean((2, 3, 4), keepdim=True).sqrt()
        noisy = h + feature_noise * rms * torch.randn_like(h)
        h = torch.where(keep[..., None, None, None], noisy, h)
    return h, bx


def noisy_state(state: Tensor, config: Any) -> Tensor:
    """The normalised state with `state_noise` Gaussian noise (training only: the models call
    it while `training` is set)."""
    sigma = float(getattr(config, "state_noise", 0.0))
    return state + sigma * torch.randn_like(state) if sigma > 0 else state


def augment(batch: dict[str, Tensor], config: Any) -> dict[str, Tensor]:
    """A training batch with the configuration's augmentations (`image_shift`, `fsae_shift`,
    `box_noise`, `feature_noise`; each 0 is off); the batch itself is not modified."""
    out = dict(batch)
    pad = int(getattr(config, "image_shift", 0))
    if pad > 0 and "images" in batch:
        out["images"], mask = shift_images(batch["images"], pad, batch.get("s2mask"))
        if mask is not None:
            out["s2mask"] = mask
    shift = int(getattr(config, "fsae_shift", 0))
    box = float(getattr(config, "box_noise", 0.0))
    feat = float(getattr(config, "feature_noise", 0.0))
    if "fsae" in batch and (shift > 0 or box > 0 or feat > 0):
        out["fsae"], out["boxes"] = jitter_fsae(batch["fsae"], batch["boxes"], batch["present"],
                                                shift, box, feat)  # fmt: skip
    return out
