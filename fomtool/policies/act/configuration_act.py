"""ACT settings. `paper` is section IV-B with LeRobot's defaults where the paper gives none;
`cpu` keeps the token structure (258 encoder tokens with FSAE) with a narrower transformer."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from fomtool.errors import FomtoolError
from fomtool.policies.factory import arm_state_dim, check_fsae_settings, preset_values
from fomtool.policies.scene import STRIDE
from fomtool.policies.vision import get_vision

VISIONS = ("fsae", "scene")  # of the registry's (fomtool/policies/vision.py), those ACT reads


@dataclass
class ACTConfig:
    vision: str = "fsae"  # fsae (FOM-SAM3), scene (act-scene)
    feature_dim: int = 256  # D of the cached FPN map: set from the cache, never assumed
    fo_views: int = 4
    pool: int = 8  # H_inFO pooled to 8x8: 64 tokens per FO-view
    state: str = "pose"  # pose (the paper) or pose+joints (factory.STATE_LAYOUTS)
    state_dim: int = 20  # set from `state` by validate()
    action_dim: int = 7
    chunk_size: int = 30
    dim_model: int = 512
    n_heads: int = 8
    dim_feedforward: int = 3200
    n_encoder_layers: int = 4
    n_decoder_layers: int = 1
    n_vae_encoder_layers: int = 4
    latent_dim: int = 32
    kl_weight: float = 10.0
    dropout: float = 0.1
    temporal_ensemble_coeff: float = 0.01
    # 0: a chunk predicted at every step, the overlapping chunks temporally ensembled (the
    # paper, ACT's paper); k >= 1: k actions of each chunk executed before the next is
    # predicted, no ensembling (LeRobot's default execution: 87.6 % on transfer-cube against
    # 70.8 % ensembled, its PR #319)
    n_action_steps: int = 0
    action_offset: int = 1  # the chunk's first executed step, as DiffusionConfig's
    scene_size: int = 224
    scene_width: int = 64
    gripper: str = "width"  # width: the commanded opening (m); binary: open or closed
    joint_targets: str = "absolute"  # or relative: offsets from the joints now (pose+joints)
    fsae_level: str = "x1"  # FSAE: the FPN level H_inFO is cropped from (factory.FSAE_LEVELS)
    # training-only augmentation (fomtool/policies/augment.py); 0 is off, as the paper trains
    image_shift: int = 0  # scene images: random shift of up to this many px (DrQ, DP's crop)
    fsae_shift: int = 0  # FSAE: H_inFO grid and box shifted together by up to this many cells
    box_noise: float = 0.0  # FSAE: Gaussian noise on the normalised box [cx, cy, w, h]
    box_norm: bool = False  # FSAE: each FO-view's box min-max to [-1, 1] (dataset.BoxNormalizer)
    box_fourier: int = 0  # FSAE: B with this many Fourier bands (fsae.box_code); 0 as the paper
    feature_noise: float = 0.0  # FSAE: Gaussian noise, this fraction of the features' RMS
    state_noise: float = 0.0  # Gaussian noise on the normalised state (augment.noisy_state)
    # training windows of an episode's first dataset.START_TICKS ticks drawn this many times
    start_repeat: int = 1
    # training
    steps: int = 100_000
    batch_size: int = 16
    lr: float = 1e-4
    weight_decay: float = 1e-3
    grad_clip: float = 10.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def visual_tokens(self) -> int:
        if get_vision(self.vision).fsae:
            return self.fo_views * self.pool**2  # 4 x 64 = 256
        return 2 * (self.scene_size // STRIDE) ** 2

    @property
    def encoder_tokens(self) -> int:
        return self.visual_tokens + 2  # + latent + state = 258

    def validate(self) -> ACTConfig:
        vision = get_vision(self.vision, VISIONS)
        check_fsae_settings(self)
        if self.action_offset not in (0, 1):
            raise FomtoolError(f"action_offset must be 0 or 1, got {self.action_offset}")
        if not 0 <= self.n_action_steps <= self.chunk_size - self.action_offset:
            raise FomtoolError(f"n_action_steps must be 0 (temporal ensembling) to chunk_size "
                               f"less the action offset ({self.chunk_size - self.action_offset}"
                               f"), got {self.n_action_steps}")  # fmt: skip
        self.state_dim = arm_state_dim(self.state, self.joint_targets, self.gripper)
        if self.dim_model % self.n_heads:
            raise FomtoolError("dim_model must divide by n_heads")
        if "images" in vision.reads and self.scene_size % STRIDE:
            raise FomtoolError(f"scene_size must divide by {STRIDE}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ACTConfig:
        return cls(**d)


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu": {"dim_model": 64, "n_heads": 4, "dim_feedforward": 256, "n_encoder_layers": 2,
            "n_vae_encoder_layers": 2, "latent_dim": 16, "steps": 2000, "scene_size": 64,
            "scene_width": 16},  # fmt: skip
}
# `cpu-2h`: the `cpu` sizes trained to be used, in about 2 hours on one core of the project's
# CPU machine (docs/policies.md): 7.5x the steps (Ours-ACT with oracle masks runs 1.8-2.6
# steps/s here) and the Diffusion Policy's `cpu-2h` recipe (configuration_diffusion.py says
# why each value): with it Ours-ACT on oracle masks did Collect_Can 9/10 from 300
# demonstrations (the study's actbn300), where the `cpu` preset on 120 did 1/10.
PRESETS["cpu-2h"] = {**PRESETS["cpu"], "steps": 15_000, "image_shift": 4,
                     "state": "pose+joints", "box_norm": True}  # fmt: skip


def preset(name: str, **overrides: Any) -> ACTConfig:
    return ACTConfig(**preset_values(PRESETS, name, overrides, ACTConfig.vision)).validate()
