"""Diffusion Policy: a 1D conditional U-Net with FiLM denoising the action sequence, global
condition = FSAE (144) + robot state (20), FiLM condition = that + the diffusion-time
embedding (128) = 292 (paper preset). DDPM noising in training (`diffusers`' scheduler), DDIM
sampling at deployment over the same noise schedule (`ddim_sample`).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import torch
import torch.nn.functional as F
from diffusers import DDPMScheduler
from torch import Tensor, nn

from fomtool.policies.augment import augment, noisy_state
from fomtool.policies.dataset import (
    BoxNormalizer,
    Normalizer,
    gripper_as,
    targets_in,
    targets_out,
)
from fomtool.policies.diffusion.configuration_diffusion import DiffusionConfig
from fomtool.policies.fsae import FSAEDiffusion
from fomtool.policies.scene import SceneKeypoints
from fomtool.policies.vision import get_vision

# what a rollout summary records of how the chunks were sampled (runner.BEFORE_SAMPLER: the
# sampler before 2026-12-24, whose rollouts are not continued by this one)
SAMPLER = "ddim-whole-schedule"


def ddim_timesteps(train_steps: int, steps: int) -> Tensor:
    """The `steps` timesteps a DDIM sample visits: evenly from the last training timestep to 0.

    Not diffusers' DDIMScheduler: it steps from t to t - train_steps // steps, so the paper's
    35 of 100 visit 68, 66, ..., 0, and pure noise enters at t = 68, where the clean actions
    still weigh 0.46 in a sample: the plans came out pulled towards the demonstrations' mean
    (docs/policies.md, the sampler).
    """
    return torch.linspace(train_steps - 1, 0, steps).round().long()


def ddim_sample(predict_noise: Callable[[Tensor, Tensor], Tensor], noise: Tensor,
                alphas_cumprod: Tensor, steps: int, clip: float) -> Tensor:  # fmt: skip
    """Deterministic DDIM (eta 0) from `noise` at the last timestep down to a sample;
    `predict_noise(x, t)` is the epsilon model, the estimate of the clean sample is clipped
    to [-clip, clip] at each step (as the Diffusion Policy's schedulers do)."""
    ts = ddim_timesteps(len(alphas_cumprod), steps)
    x = noise
    for i, t in enumerate(ts):
        eps = predict_noise(x, t)
        a = alphas_cumprod[t]
        a_next = alphas_cumprod[ts[i + 1]] if i + 1 < len(ts) else alphas_cumprod.new_ones(())
        x0 = ((x - (1 - a).sqrt() * eps) / a.sqrt()).clamp(-clip, clip)
        x = a_next.sqrt() * x0 + (1 - a_next).sqrt() * eps
    return x


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:
        half = self.dim // 2
        f = torch.exp(torch.arange(half, device=t.device) * -(math.log(10000) / (half - 1)))
        e = t.float()[:, None] * f[None]
        return torch.cat([e.sin(), e.cos()], -1)


class Conv1dBlock(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int, groups: int):
        super().__init__(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(groups, cout),
                         nn.Mish())  # fmt: skip


class ResidualBlock1d(nn.Module):
    """Two conv blocks; FiLM (scale and bias from the condition) between them."""

    def __init__(self, cin: int, cout: int, cond_dim: int, k: int, groups: int):
        super().__init__()
        self.conv1 = Conv1dBlock(cin, cout, k, groups)
        self.conv2 = Conv1dBlock(cout, cout, k, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()
        self.cout = cout

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        scale, bias = self.film(cond)[..., None].chunk(2, 1)
        y = self.conv1(x) * scale + bias
        return self.conv2(y) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """LeRobot's `DiffusionConditionalUnet1d`: (B, T, A) noisy actions, (B,) timesteps,
    (B, G) global condition -> (B, T, A) predicted noise."""

    def __init__(self, cfg: DiffusionConfig):
        super().__init__()
        e = cfg.diffusion_step_embed_dim
        self.time_mlp = nn.Sequential(SinusoidalPosEmb(e), nn.Linear(e, 4 * e), nn.Mish(),
                                      nn.Linear(4 * e, e))  # fmt: skip
        cond, k, g = cfg.film_cond_dim, cfg.kernel_size, cfg.n_groups
        dims = [cfg.action_dim, *cfg.down_dims]
        pairs = list(zip(dims[:-1], dims[1:], strict=True))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([
                ResidualBlock1d(a, b, cond, k, g), ResidualBlock1d(b, b, cond, k, g),
                nn.Identity() if last else nn.Conv1d(b, b, 3, 2, 1)]))  # fmt: skip
        mid = cfg.down_dims[-1]
        self.mid = nn.ModuleList([ResidualBlock1d(mid, mid, cond, k, g) for _ in range(2)])
        self.up = nn.ModuleList()
        for a, b in reversed(pairs[1:]):
            self.up.append(nn.ModuleList([
                ResidualBlock1d(2 * b, a, cond, k, g), ResidualBlock1d(a, a, cond, k, g),
                nn.ConvTranspose1d(a, a, 4, 2, 1)]))  # fmt: skip
        d0 = cfg.down_dims[0]
        self.final = nn.Sequential(Conv1dBlock(d0, d0, k, g), nn.Conv1d(d0, cfg.action_dim, 1))

    def forward(self, x: Tensor, t: Tensor, global_cond: Tensor) -> Tensor:
        cond = torch.cat([self.time_mlp(t), global_cond], -1)
        x = x.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for block in self.mid:
            x = block(x, cond)
        for res1, res2, up in self.up:
            x = up(res2(res1(torch.cat([x, skips.pop()], 1), cond), cond))
        return self.final(x).transpose(1, 2)


class DiffusionPolicy(nn.Module):
    """Observation (FSAE or scene images, state) -> action chunk by conditional denoising."""

    def __init__(self, cfg: DiffusionConfig):
        super().__init__()
        self.config = cfg.validate()
        self.vision = get_vision(cfg.vision)
        if self.vision.fsae:
            self.encoder: nn.Module = FSAEDiffusion(cfg.feature_dim, cfg.keypoints,
                                                   cfg.box_fourier, cfg.keypoint_frame)  # fmt: skip
        else:
            self.encoder = SceneKeypoints("s2mask" in self.vision.reads, cfg.scene_width,
                                          cfg.scene_keypoints)  # fmt: skip
        self.unet = ConditionalUnet1D(cfg)
        self.state_norm = Normalizer(cfg.state_dim)
        self.action_norm = Normalizer(cfg.action_dim)
        self.box_norm = BoxNormalizer(cfg.fo_views) if cfg.box_norm else None
        # its noise schedule and add_noise only: ddim_sample does the stepping (and clipping)
        self.ddpm = DDPMScheduler(num_train_timesteps=cfg.num_train_timesteps,
                                  beta_schedule=cfg.beta_schedule)  # fmt: skip
        self.reset()

    @property
    def sampler(self) -> str:
        """How `sample` draws a chunk: DDIM over the whole schedule, in this many steps."""
        return f"{SAMPLER}-{self.config.num_inference_steps}"

    def global_condition(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, 164) in the paper preset: the visual condition and the normalised state."""
        if self.vision.fsae:
            boxes = batch["boxes"] if self.box_norm is None else self.box_norm(batch["boxes"])
            vis = self.encoder(batch["fsae"], boxes, batch["present"].bool(), batch["boxes"])
        else:
            vis = self.encoder(batch)
        state = self.state_norm(batch["state"])
        return torch.cat([vis, noisy_state(state, self.config) if self.training else state], -1)

    def augmented(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The batch with the configuration's augmentation while training, else as it is."""
        return augment(batch, self.config) if self.training else batch

    def loss(self, batch: dict[str, Tensor]) -> Tensor:
        """Epsilon-prediction MSE at a random DDPM timestep (augmented inputs in training)."""
        cond = self.global_condition(self.augmented(batch))
        labels = gripper_as(self.config.gripper, batch["action"], self.action_norm)
        actions = self.action_norm(targets_in(self.config.joint_targets, labels, batch["state"]))
        noise = torch.randn_like(actions)
        t = torch.randint(0, self.config.num_train_timesteps, (len(actions),),
                          device=actions.device)  # fmt: skip
        noisy = self.ddpm.add_noise(actions, noise, t)
        return F.mse_loss(self.unet(noisy, t, cond), noise)

    @torch.no_grad()
    def sample(self, batch: dict[str, Tensor], steps: int | None = None,
               generator: torch.Generator | None = None) -> Tensor:  # fmt: skip
        """(B, horizon, action_dim) normalised actions, by DDIM with `steps` denoising steps."""
        cond = self.global_condition(batch)
        b = len(cond)
        noise = torch.randn(b, self.config.horizon, self.config.action_dim, generator=generator,
                            device=cond.device)  # fmt: skip
        alphas = self.ddpm.alphas_cumprod.to(cond.device)
        return ddim_sample(lambda x, t: self.unet(x, t.expand(b).to(cond.device), cond), noise,
                           alphas, steps or self.config.num_inference_steps,
                           self.config.clip_sample_range)  # fmt: skip

    @torch.no_grad()
    def predict_chunk(self, batch: dict[str, Tensor], steps: int | None = None,
                      generator: torch.Generator | None = None) -> Tensor:  # fmt: skip
        """(B, n_action_steps, action_dim) actions in robot units: what a rollout executes,
        from the step `action_offset` on."""
        cfg = self.config
        x = self.sample(batch, steps, generator)[:, cfg.action_offset:][:, : cfg.n_action_steps]
        x = targets_out(self.config.joint_targets, self.action_norm.inverse(x), batch["state"])
        return gripper_as(self.config.gripper, x, self.action_norm)

    # -- running actions (a rollout) --------------------------------------------------------

    def reset(self) -> None:
        """A new episode: the queued actions of the last chunk are forgotten."""
        self._queue: deque[Tensor] = deque()

    @property
    def plans_next(self) -> bool:
        """Whether the next `select_action` predicts a chunk (and so reads its observation)."""
        return not self._queue

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor] | None,
                      generator: torch.Generator | None = None
                      ) -> tuple[Tensor, Tensor | None]:  # fmt: skip
        """The action (B, action_dim) to execute now, in robot units, and the chunk
        (B, n_action_steps, action_dim) when this call predicted one: a new chunk by DDIM once
        the executed actions of the last one ran out (`batch` is read only then)."""
        chunk = None
        if not self._queue:
            chunk = self.predict_chunk(batch, generator=generator)
            self._queue.extend(chunk.transpose(0, 1))
        return self._queue.popleft(), chunk
