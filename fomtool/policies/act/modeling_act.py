"""ACT: a CVAE encoder over [cls, state, action chunk] gives a style latent; a transformer
encoder reads [latent, state, visual tokens] (258 tokens with FSAE: 4 FO-views x 64) with
positions per view and FO; a decoder with `chunk_size` queries predicts the chunk.
Loss L1 (padding masked) + kl_weight * KL; the latent is zero at deployment, where
`ACTTemporalEnsembler` averages the overlapping chunks online (LeRobot's scheme).
"""

from __future__ import annotations

from collections import deque

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fomtool.policies.act.configuration_act import ACTConfig
from fomtool.policies.augment import augment, noisy_state
from fomtool.policies.dataset import (
    BoxNormalizer,
    Normalizer,
    gripper_as,
    targets_in,
    targets_out,
)
from fomtool.policies.fsae import FSAEACT
from fomtool.policies.scene import STRIDE, SceneTokens
from fomtool.policies.vision import get_vision


def sine_1d(n: int, d: int) -> Tensor:
    """(n, d) fixed sinusoidal positions (the VAE encoder's)."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    i = torch.arange(d // 2, dtype=torch.float32)[None]
    angle = pos / 10000 ** (2 * i / d)
    return torch.stack([angle.sin(), angle.cos()], -1).reshape(n, -1)[:, :d]


def sine_2d(h: int, w: int, d: int) -> Tensor:
    """(h * w, d): half the channels encode the row, half the column (DETR's image positions)."""
    rows, cols = sine_1d(h, d // 2), sine_1d(w, d - d // 2)
    grid = torch.cat([rows[:, None].expand(h, w, -1), cols[None].expand(h, w, -1)], -1)
    return grid.flatten(0, 1)


class EncoderLayer(nn.Module):
    """Post-norm transformer layer; positions are added to queries and keys at every layer."""

    def __init__(self, cfg: ACTConfig):
        super().__init__()
        d = cfg.dim_model
        self.attn = nn.MultiheadAttention(d, cfg.n_heads, dropout=cfg.dropout, batch_first=True)
        self.ff = nn.Sequential(nn.Linear(d, cfg.dim_feedforward), nn.ReLU(),
                                nn.Dropout(cfg.dropout), nn.Linear(cfg.dim_feedforward, d))
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor, pos: Tensor, pad: Tensor | None = None) -> Tensor:
        q = x + pos
        x = self.norm1(x + self.drop(self.attn(q, q, x, key_padding_mask=pad)[0]))
        return self.norm2(x + self.drop(self.ff(x)))


class DecoderLayer(nn.Module):
    def __init__(self, cfg: ACTConfig):
        super().__init__()
        d = cfg.dim_model
        self.self_attn = nn.MultiheadAttention(d, cfg.n_heads, dropout=cfg.dropout,
                                               batch_first=True)  # fmt: skip
        self.cross_attn = nn.MultiheadAttention(d, cfg.n_heads, dropout=cfg.dropout,
                                                batch_first=True)  # fmt: skip
        self.ff = nn.Sequential(nn.Linear(d, cfg.dim_feedforward), nn.ReLU(),
                                nn.Dropout(cfg.dropout), nn.Linear(cfg.dim_feedforward, d))
        self.norms = nn.ModuleList([nn.LayerNorm(d) for _ in range(3)])
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor, qpos: Tensor, mem: Tensor, mpos: Tensor) -> Tensor:
        q = x + qpos
        x = self.norms[0](x + self.drop(self.self_attn(q, q, x)[0]))
        x = self.norms[1](x + self.drop(self.cross_attn(x + qpos, mem + mpos, mem)[0]))
        return self.norms[2](x + self.drop(self.ff(x)))


class ACTPolicy(nn.Module):
    def __init__(self, cfg: ACTConfig):
        super().__init__()
        self.config = cfg = cfg.validate()
        d = cfg.dim_model
        self.state_norm = Normalizer(cfg.state_dim)
        self.action_norm = Normalizer(cfg.action_dim)
        self.box_norm = BoxNormalizer(cfg.fo_views) if cfg.box_norm else None
        # CVAE encoder
        self.vae_cls = nn.Parameter(torch.zeros(1, 1, d))
        self.vae_state = nn.Linear(cfg.state_dim, d)
        self.vae_action = nn.Linear(cfg.action_dim, d)
        self.vae_layers = nn.ModuleList(
            [EncoderLayer(cfg) for _ in range(cfg.n_vae_encoder_layers)])
        self.vae_out = nn.Linear(d, 2 * cfg.latent_dim)
        self.register_buffer("vae_pos", sine_1d(cfg.chunk_size + 2, d)[None], persistent=False)
        # observation encoder
        self.vision = get_vision(cfg.vision)
        if self.vision.fsae:
            self.visual: nn.Module = FSAEACT(cfg.feature_dim, d, cfg.pool, cfg.box_fourier)
            cells, slots = cfg.pool, cfg.fo_views  # positions per FO-view and per cell
        else:
            self.visual = SceneTokens("s2mask" in self.vision.reads, cfg.scene_width, d)
            cells, slots = cfg.scene_size // STRIDE, 2  # positions per view and per cell
        self.register_buffer("cell_pos", sine_2d(cells, cells, d), persistent=False)
        self.slot_pos = nn.Parameter(torch.randn(slots, 1, d) * 0.02)
        self.latent_in = nn.Linear(cfg.latent_dim, d)
        self.state_in = nn.Linear(cfg.state_dim, d)
        self.token_pos = nn.Parameter(torch.randn(2, d) * 0.02)  # latent, state
        self.encoder = nn.ModuleList([EncoderLayer(cfg) for _ in range(cfg.n_encoder_layers)])
        self.query_pos = nn.Parameter(torch.randn(cfg.chunk_size, d) * 0.02)
        self.decoder = nn.ModuleList([DecoderLayer(cfg) for _ in range(cfg.n_decoder_layers)])
        self.decoder_norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, cfg.action_dim)
        self.reset()

    def _visual_tokens(self, batch: dict[str, Tensor]) -> Tensor:
        if self.vision.fsae:
            boxes = batch["boxes"] if self.box_norm is None else self.box_norm(batch["boxes"])
            tok = self.visual(batch["fsae"], boxes, batch["present"].bool())
            return tok.reshape(len(tok), self.config.fo_views, -1, tok.shape[-1])
        return self.visual(batch)  # (B, 2, cells, d)

    def _posterior(self, state: Tensor, actions: Tensor, pad: Tensor | None
                   ) -> tuple[Tensor, Tensor]:  # fmt: skip
        """(mu, logvar) of the style latent from the normalised state and chunk."""
        b = len(state)
        x = torch.cat([self.vae_cls.expand(b, -1, -1), self.vae_state(state)[:, None],
                       self.vae_action(actions)], 1)  # fmt: skip
        mask = None
        if pad is not None:
            mask = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=pad.device), pad], 1)
        for layer in self.vae_layers:
            x = layer(x, self.vae_pos, mask)
        mu, logvar = self.vae_out(x[:, 0]).chunk(2, -1)
        return mu, logvar

    @torch.no_grad()
    def posterior(self, batch: dict[str, Tensor], labels: Tensor) -> tuple[Tensor, Tensor]:
        """(mu, logvar) the CVAE encoder gives a chunk of demonstrated actions (B, chunk, A,
        robot units) at the observation: what the latent would carry, where deployment sets
        it to zero."""
        state = self.state_norm(batch["state"])
        return self._posterior(state, self.normalised_actions(labels, batch["state"]), None)

    def normalised_actions(self, labels: Tensor, state: Tensor) -> Tensor:
        """Demonstrated actions (B, chunk, A) in robot units as the model predicts them."""
        labels = gripper_as(self.config.gripper, labels, self.action_norm)
        return self.action_norm(targets_in(self.config.joint_targets, labels, state))

    def forward(
        self, batch: dict[str, Tensor], actions: Tensor | None = None, pad: Tensor | None = None,
        latent: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """Normalised chunk (B, chunk, A), and (mu, logvar) when training actions are given;
        without them the latent is `latent` (B, latent_dim), zero where not given."""
        cfg = self.config
        state = self.state_norm(batch["state"])
        state = noisy_state(state, cfg) if self.training else state
        b = len(state)
        mu = logvar = None
        if actions is not None:
            mu, logvar = self._posterior(state, actions, pad)
            z = mu + (0.5 * logvar).exp() * torch.randn_like(mu)
        else:
            z = state.new_zeros(b, cfg.latent_dim) if latent is None else latent
        vis = self._visual_tokens(batch)  # (B, slots, cells, d)
        vpos = (self.slot_pos + self.cell_pos[None]).flatten(0, 1)
        tokens = torch.cat([self.latent_in(z)[:, None], self.state_in(state)[:, None],
                            vis.flatten(1, 2)], 1)  # fmt: skip
        pos = torch.cat([self.token_pos, vpos], 0)[None]
        for layer in self.encoder:
            tokens = layer(tokens, pos)
        q = tokens.new_zeros(b, cfg.chunk_size, cfg.dim_model)
        for layer in self.decoder:
            q = layer(q, self.query_pos[None], tokens, pos)
        return self.head(self.decoder_norm(q)), mu, logvar

    def augmented(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The batch with the configuration's augmentation while training, else as it is."""
        return augment(batch, self.config) if self.training else batch

    def loss(self, batch: dict[str, Tensor]) -> Tensor:
        actions = self.normalised_actions(batch["action"], batch["state"])
        pad = batch["action_is_pad"]
        pred, mu, logvar = self(self.augmented(batch), actions, pad)
        keep = (~pad).float()[..., None]
        l1 = (F.l1_loss(pred, actions, reduction="none") * keep).sum() / (
            keep.sum() * actions.shape[-1]).clamp_min(1)  # fmt: skip
        kld = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
        return l1 + self.config.kl_weight * kld

    @torch.no_grad()
    def predict_chunk(self, batch: dict[str, Tensor], generator: torch.Generator | None = None,
                      latent: Tensor | None = None) -> Tensor:  # fmt: skip
        """(B, chunk - action_offset, A) in robot units from the step `action_offset` on,
        latent zero (deterministic: no generator needed) unless `latent` is given."""
        x = self.action_norm.inverse(self(batch, latent=latent)[0][:, self.config.action_offset:])
        x = targets_out(self.config.joint_targets, x, batch["state"])
        return gripper_as(self.config.gripper, x, self.action_norm)

    # -- running actions (a rollout) --------------------------------------------------------

    def reset(self) -> None:
        """A new episode: the ensembled chunks (or the queued actions) are forgotten."""
        cfg = self.config
        self.ensembler = ACTTemporalEnsembler(cfg.temporal_ensemble_coeff,
                                              cfg.chunk_size - cfg.action_offset)  # fmt: skip
        self._queue: deque[Tensor] = deque()

    @property
    def plans_next(self) -> bool:
        """Whether the next `select_action` predicts a chunk: at every observation when
        ensembling (n_action_steps 0), else once the executed actions ran out."""
        return self.config.n_action_steps == 0 or not self._queue

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor] | None,
                      generator: torch.Generator | None = None
                      ) -> tuple[Tensor, Tensor | None]:  # fmt: skip
        """The action (B, A) to execute now, in robot units, and the chunk (B, chunk, A) when
        this call predicted one. Ensembling (n_action_steps 0): a chunk at every step, the
        action the temporal ensemble of every chunk so far for this step. Chunked execution
        (k >= 1): the next of the k queued actions of the last chunk (`batch` read only when
        a new chunk is predicted)."""
        k = self.config.n_action_steps
        if k == 0:
            chunk = self.predict_chunk(batch)
            # binary: the ensemble of snapped chunks is their weighted vote, snapped again
            action = self.ensembler.update(chunk.cpu())
            return gripper_as(self.config.gripper, action, self.action_norm), chunk
        chunk = None
        if not self._queue:
            chunk = self.predict_chunk(batch)
            self._queue.extend(chunk[:, :k].transpose(0, 1))
        return self._queue.popleft(), chunk


class ACTTemporalEnsembler:
    """Online weighted average of the overlapping chunks: the action for time t averages every
    chunk's prediction for t with weights exp(-coeff * i), i = 0 for the oldest chunk."""

    def __init__(self, coeff: float, chunk_size: int):
        self.chunk_size = chunk_size
        self.weights = torch.exp(-coeff * torch.arange(chunk_size, dtype=torch.float64))
        self.cumsum = torch.cumsum(self.weights, 0)
        self.reset()

    def reset(self) -> None:
        self.avg: Tensor | None = None  # (B, n, A) running averages for the next n steps
        self.count: Tensor | None = None  # (n,) how many chunks each average holds

    def update(self, chunk: Tensor) -> Tensor:
        """Add a new chunk (B, chunk, A); returns the action to execute now (B, A)."""
        chunk = chunk.double()
        if self.avg is None:
            self.avg = chunk.clone()
            self.count = torch.ones(self.chunk_size, dtype=torch.long)
        else:
            n = self.count
            w_old, w_all = self.cumsum[n - 1], self.cumsum[n]
            new = chunk[:, :-1] * self.weights[n][None, :, None]
            self.avg = (self.avg * w_old[None, :, None] + new) / w_all[None, :, None]
            self.count = torch.cat([(n + 1).clamp(max=self.chunk_size), n.new_ones(1)])
            self.avg = torch.cat([self.avg, chunk[:, -1:]], 1)
        action = self.avg[:, 0]
        self.avg, self.count = self.avg[:, 1:], self.count[1:]
        return action.float()
