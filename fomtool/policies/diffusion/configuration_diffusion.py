"""Diffusion Policy settings. `paper` is section IV-B (with LeRobot's defaults where the paper
gives none); `cpu` keeps the structure and condition sizes with a narrower U-Net."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from fomtool.errors import FomtoolError
from fomtool.policies.factory import arm_state_dim, box_code_dim, check_fsae_settings, preset_values
from fomtool.policies.vision import get_vision

KEYPOINT_FRAMES = ("box", "image")


@dataclass
class DiffusionConfig:
    vision: str = "fsae"  # fsae (FOM-SAM3), scene (dp-scene), s2 (dp-s2)
    feature_dim: int = 256  # D of the cached FPN map: set from the cache, never assumed
    fo_views: int = 4  # 2 FOs x 2 views
    keypoints: int = 16  # FSAE: 1x1 projection to 16 channels -> 16 keypoints
    # FSAE: the keypoints' frame: "box" (the paper: [-1, 1] over the FO's box, so only B says
    # where in the image the FO is) or "image" (each keypoint mapped through its box onto the
    # whole frame, as spatial softmax is used on whole images: every keypoint moves with the FO)
    keypoint_frame: str = "box"
    state: str = "pose"  # pose (the paper) or pose+joints (factory.STATE_LAYOUTS)
    state_dim: int = 20  # set from `state` by validate()
    action_dim: int = 7
    horizon: int = 24  # predicted actions
    n_action_steps: int = 16  # executed per chunk
    # the chunk's first executed step: its actions are the demonstrator's commands at each
    # tick, and a rollout moves the arm to an action over the tick after it, so the action
    # for the tick that starts now is the chunk's next one (docs/rollout.md)
    action_offset: int = 1
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128
    num_train_timesteps: int = 100
    num_inference_steps: int = 35  # DDIM at deployment
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"  # the only one: the loss and the sampler predict noise
    clip_sample_range: float = 1.0
    # scene-level baselines: a small ResNet from scratch with spatial softmax, both views
    scene_size: int = 224
    scene_width: int = 64
    scene_keypoints: int = 32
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
    steps: int = 150_000
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 1e-5
    betas: tuple[float, float] = (0.95, 0.999)
    warmup_steps: int = 500
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    grad_clip: float = 10.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def visual_dim(self) -> int:
        if get_vision(self.vision).fsae:
            # the paper: 4 x 36 = 144
            return self.fo_views * (2 * self.keypoints + box_code_dim(self.box_fourier))
        return 2 * 2 * self.scene_keypoints  # two views, (x, y) per keypoint

    @property
    def global_cond_dim(self) -> int:
        return self.visual_dim + self.state_dim  # 144 + 20 = 164

    @property
    def film_cond_dim(self) -> int:
        return self.global_cond_dim + self.diffusion_step_embed_dim  # 164 + 128 = 292

    def validate(self) -> DiffusionConfig:
        get_vision(self.vision)
        check_fsae_settings(self)
        if self.horizon % 2 ** (len(self.down_dims) - 1):
            raise FomtoolError(f"horizon {self.horizon} must divide by "
                               f"{2 ** (len(self.down_dims) - 1)} for {len(self.down_dims)} "
                               "U-Net levels")  # fmt: skip
        if self.action_offset not in (0, 1):
            raise FomtoolError(f"action_offset must be 0 or 1, got {self.action_offset}")
        if not 1 <= self.n_action_steps <= self.horizon - self.action_offset:
            raise FomtoolError(f"the execution horizon must be between 1 and the horizon less "
                               f"the action offset ({self.horizon - self.action_offset})")
        self.state_dim = arm_state_dim(self.state, self.joint_targets, self.gripper)
        if self.keypoint_frame not in KEYPOINT_FRAMES:
            raise FomtoolError(f"keypoint_frame must be one of {', '.join(KEYPOINT_FRAMES)}, "
                               f"got {self.keypoint_frame!r}")  # fmt: skip
        if self.keypoint_frame != "box" and not get_vision(self.vision).fsae:
            raise FomtoolError(f"keypoint_frame maps FSAE's keypoints: {self.vision} has none")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise FomtoolError("the denoising steps must be between 1 and the training "
                               f"timesteps ({self.num_train_timesteps})")
        if self.prediction_type != "epsilon":
            raise FomtoolError(f"prediction_type {self.prediction_type!r}: the Diffusion "
                               "Policy here predicts the noise (epsilon)")
        return self

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DiffusionConfig:
        d = dict(d)
        for k in ("down_dims", "betas"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu": {"down_dims": (32, 64, 128), "n_groups": 8, "kernel_size": 5, "steps": 2000,
            "warmup_steps": 50, "scene_size": 64, "scene_width": 16},  # fmt: skip
}
# `cpu-2h`: the `cpu` sizes trained to be used, in about 2 hours on one core of the project's
# CPU machine (docs/policies.md, the policy study of issue 35): 15x the steps (the `cpu` DP's
# open-loop error was still falling at 10,000), the reference DP's 500 warm-up steps, the
# follower's joints in the state and each FO-view's box min-max normalised (the study's
# boxnorm300: held-out open loop 1.9x holding still, against 5.4x with the pose alone and the
# raw box, clean300), no FSAE augmentation (the rows that did best ran without it; with it
# clean300 did 5/10, without noaug300 4/10: no difference at n = 10), and scene images
# shifted by up to 4 of 64 px (6 %: DP's 84-of-96 crop, DrQ's 4 px at 84), and the keypoints
# in the image frame (kpimg300: with the DDIM sampler mended, 8/10 on Collect_Can with oracle
# masks against boxnorm300's 5/10, its first plan following the can's box at 0.69 of the
# geometric gain against 0.25; boxnorm300 failed every can on the table's y < 0 half). The
# U-Net stays 32/64/128 wide: 64/128/256 costs 3x the 35 DDIM steps of every chunk in a
# rollout (2.2 s against 0.6-0.8 s here), and the width is one of the study's rows.
PRESETS["cpu-2h"] = {**PRESETS["cpu"], "steps": 30_000, "warmup_steps": 500, "image_shift": 4,
                     "state": "pose+joints", "box_norm": True,
                     "keypoint_frame": "image"}  # fmt: skip


def preset(name: str, **overrides: Any) -> DiffusionConfig:
    values = preset_values(PRESETS, name, overrides, DiffusionConfig.vision)
    return DiffusionConfig(**values).validate()
