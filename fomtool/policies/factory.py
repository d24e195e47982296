"""The policy registry: a policy's name -> its model family (configuration, model, training
recipe; the model owns how its actions run: `select_action`, `reset`) and its vision (what it
reads, fomtool/policies/vision.py), as LeRobot's `get_policy_class`. Adding a policy is one
entry here; train, rollout, the CLI help and `rollout report` read the names from it.

    spec = get_policy("dp")
    config = spec.make_config("cpu", {"steps": 100})
    model = spec.build_model(config)          # DiffusionPolicy
    spec.vision.segmenter, spec.vision.reads  # True, ("fsae", "boxes", "present")
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from fomtool.errors import FomtoolError
from fomtool.policies.vision import FSAE, S2, SCENE, Vision, get_vision

if TYPE_CHECKING:  # the registry itself imports no torch: the CLI's help reads it
    import torch
    from torch import nn

PRESETS = ("paper", "cpu", "cpu-2h")
# Settings that may be 0 (every other number must be > 0), and those below 1: a value out of
# range is one line here, not a ZeroDivisionError or an endless loop deep in the model.
MAY_BE_ZERO = {"warmup_steps", "weight_decay", "dropout", "kl_weight", "ema_power",
               "temporal_ensemble_coeff", "betas", "ema_max_decay", "image_shift",
               "fsae_shift", "box_noise", "feature_noise", "n_action_steps",
               "action_offset", "state_noise", "box_fourier"}  # fmt: skip
BELOW_ONE = {"dropout": "< 1", "betas": "< 1", "ema_max_decay": "<= 1"}
# `gripper`: the commanded opening as recorded, or snapped open or closed (dataset.gripper_as)
GRIPPER_MODES = ("width", "binary")
# `state`: what of the arm the policy reads, and its width (two ticks, t and t - 1): the
# flange pose (position + two rotation columns) and gripper, as the paper (20-D); or those and
# the follower's six joint angles, which the joint-target actions are in (32-D)
STATE_LAYOUTS = {"pose": 20, "pose+joints": 32}
JOINTS_NOW = slice(20, 26)  # the follower's joints at t in state pose+joints
# `joint_targets`: the six joint columns of an action as the joints to reach (the paper), or
# as offsets from the follower's joints at the observation, so that holding still is zero
# (needs state pose+joints; dataset.targets_in / targets_out); the gripper is as `gripper` says
JOINT_TARGETS = ("absolute", "relative")


def arm_state_dim(state: str, joint_targets: str, gripper: str) -> int:
    """The state's width, once `state`, `joint_targets` and `gripper` are checked (both
    families' settings: one line for a value out of range)."""
    if state not in STATE_LAYOUTS:
        raise FomtoolError(f"state must be one of {', '.join(STATE_LAYOUTS)}, got {state!r}")
    if joint_targets not in JOINT_TARGETS:
        raise FomtoolError(f"joint_targets must be one of {', '.join(JOINT_TARGETS)}, "
                           f"got {joint_targets!r}")  # fmt: skip
    if joint_targets == "relative" and state != "pose+joints":
        raise FomtoolError("joint_targets=relative is relative to the follower's joints: "
                           "it needs --set state=pose+joints")  # fmt: skip
    if gripper not in GRIPPER_MODES:
        raise FomtoolError(f"gripper must be one of {', '.join(GRIPPER_MODES)}, got {gripper!r}")
    return STATE_LAYOUTS[state]


# the settings that code FSAE's boxes, for the policies that read them
BOX_CODES = ("box_norm", "box_fourier")
# `fsae_level`: the segmenter's FPN level H_inFO is cropped from, by its scale against the
# stride-14 grid (the index into `VisionFeatures.fpn`). x1 is the paper's (24x24 at 336 px; the
# builtin's 12x12 at 168 px), where a can in the static view covers under one cell and its
# features change by 0.7 of their RMS beside look-alikes; x4 by 0.2-0.4 (lookalike_context.py)
FSAE_LEVELS = {"x4": 0, "x2": 1, "x1": 2}
# a preset's settings of what FSAE gives (its boxes, the DP's keypoints' frame, its level): a
# policy that reads no FSAE takes the rest of the preset
FSAE_SETTINGS = (*BOX_CODES, "keypoint_frame", "fsae_level")


def preset_values(presets: dict[str, dict[str, Any]], name: str, overrides: dict[str, Any],
                  default_vision: str) -> dict[str, Any]:
    """A preset's values under `overrides`. A preset's FSAE settings (`FSAE_SETTINGS`: the
    box codes, the DP's keypoint frame) apply only to a policy that reads FSAE: `cpu-2h`
    normalises the boxes and maps the DP's keypoints onto the image, and its scene-level
    policies, which read none, take the rest of the recipe."""
    if name not in presets:
        raise FomtoolError(f"unknown preset {name!r}: use one of {', '.join(presets)}")
    values = dict(presets[name])
    if not get_vision(overrides.get("vision", values.get("vision", default_vision))).fsae:
        for knob in FSAE_SETTINGS:
            values.pop(knob, None)
    return {**values, **overrides}


def box_code_dim(bands: int) -> int:
    """How many numbers `fsae.box_code` makes of one box with `box_fourier` bands."""
    return 4 + 8 * bands


def check_fsae_settings(config: Any) -> None:
    """`box_norm` and `box_fourier` code FSAE's boxes, `fsae_level` picks its features: a
    policy that reads none refuses them (both families' settings: one line)."""
    fsae = get_vision(config.vision).fsae
    for knob in BOX_CODES:
        if getattr(config, knob) and not fsae:
            raise FomtoolError(f"{knob} codes FSAE's boxes: {config.vision} reads none")
    if config.fsae_level not in FSAE_LEVELS:
        raise FomtoolError(f"fsae_level must be one of {', '.join(FSAE_LEVELS)}, "
                           f"got {config.fsae_level!r}")  # fmt: skip
    if config.fsae_level != "x1" and not fsae:
        raise FomtoolError(f"fsae_level picks FSAE's features: {config.vision} reads none")


# ---------------------------------------------------------------------------------------------
# Model families


class Family(abc.ABC):
    """A model family: its configuration, model and training recipe."""

    name: str
    ema = False  # training keeps an exponential moving average of the weights for deployment

    @abc.abstractmethod
    def config_class(self) -> type:
        ...

    @abc.abstractmethod
    def preset(self, preset: str, **settings: Any) -> Any:
        ...

    @abc.abstractmethod
    def model_class(self) -> type[nn.Module]:
        ...

    @abc.abstractmethod
    def optimizer(self, model: nn.Module, config: Any) -> torch.optim.Optimizer:
        ...

    def lr_lambda(self, config: Any) -> Any:
        """The learning-rate factor of each step."""
        return lambda step: 1.0

    @abc.abstractmethod
    def horizon(self, config: Any) -> int:
        """How many future actions a training window holds."""
        ...

    def make_config(self, vision: str, preset: str, overrides: dict[str, Any]) -> Any:
        """A preset with `overrides` (--steps, --set ...), each checked by type and range."""
        if preset not in PRESETS:
            raise FomtoolError(f"unknown preset {preset!r}: use one of {', '.join(PRESETS)}")
        known = self.config_class().__dataclass_fields__
        bad = [k for k in overrides if k not in known or k in ("vision", "extra")]
        if bad:
            raise FomtoolError(f"{', '.join(bad)} is not a setting of {self.name} policies")
        defaults = self.config_class()()
        clean = {}
        for key, value in overrides.items():
            default = getattr(defaults, key)
            if isinstance(default, tuple) and isinstance(value, list):
                value = tuple(value)
            ok = isinstance(value, type(default)) or (isinstance(default, float)
                                                      and isinstance(value, int))  # fmt: skip
            if not ok or isinstance(value, bool) != isinstance(default, bool):
                raise FomtoolError(f"setting {key} must be {type(default).__name__}, got {value!r}")
            _check_range(key, value)
            clean[key] = float(value) if isinstance(default, float) else value
        return self.preset(preset, vision=vision, **clean)

    def config_from_dict(self, d: dict[str, Any]) -> Any:
        return self.config_class().from_dict(d)

    def build_model(self, config: Any) -> nn.Module:
        return self.model_class()(config)


def fused(params: list[Any]) -> dict[str, bool]:
    """Adam(W)'s fused kernel where the parameters' device has one: on a CPU torch otherwise
    loops over the tensors one by one, 17 % of a `cpu-2h` DP step
    (bench/benchmarks/bench_train.py times both)."""
    return {"fused": True} if all(p.device.type in ("cpu", "cuda") for p in params) else {}


def _check_range(key: str, value: Any) -> None:
    for v in value if isinstance(value, tuple) else (value,):
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            continue
        low = v >= 0 if key in MAY_BE_ZERO else v > 0
        high = {"< 1": v < 1, "<= 1": v <= 1}.get(BELOW_ONE.get(key, ""), True)
        if not (math.isfinite(v) and low and high):
            want = ">= 0" if key in MAY_BE_ZERO else "> 0"
            want += f" and {BELOW_ONE[key]}" if key in BELOW_ONE else ""
            raise FomtoolError(f"setting {key} must be {want}, got {value!r}")


class Diffusion(Family):
    """Diffusion Policy: Adam, linear warm-up and cosine decay, EMA weights deployed; a chunk
    of `n_action_steps` executed before it replans."""

    name = "diffusion"
    ema = True

    def config_class(self) -> type:
        from fomtool.policies.diffusion.configuration_diffusion import DiffusionConfig

        return DiffusionConfig

    def preset(self, preset: str, **settings: Any) -> Any:
        from fomtool.policies.diffusion.configuration_diffusion import preset as make

        return make(preset, **settings)

    def model_class(self) -> type[nn.Module]:
        from fomtool.policies.diffusion.modeling_diffusion import DiffusionPolicy

        return DiffusionPolicy

    def optimizer(self, model: nn.Module, config: Any) -> torch.optim.Optimizer:
        import torch

        params = [p for p in model.parameters() if p.requires_grad]
        return torch.optim.Adam(params, lr=config.lr, betas=config.betas,
                                weight_decay=config.weight_decay, **fused(params))  # fmt: skip

    def lr_lambda(self, config: Any) -> Any:
        warm, total = max(1, config.warmup_steps), max(1, config.steps)

        def cosine(step: int) -> float:  # the reference DP: linear warm-up, cosine decay
            if step < warm:
                return (step + 1) / warm
            return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm))))

        return cosine

    def horizon(self, config: Any) -> int:
        return config.horizon


class ACT(Family):
    """ACT: AdamW at a constant rate; a chunk at every step, temporally ensembled."""

    name = "act"

    def config_class(self) -> type:
        from fomtool.policies.act.configuration_act import ACTConfig

        return ACTConfig

    def preset(self, preset: str, **settings: Any) -> Any:
        from fomtool.policies.act.configuration_act import preset as make

        return make(preset, **settings)

    def model_class(self) -> type[nn.Module]:
        from fomtool.policies.act.modeling_act import ACTPolicy

        return ACTPolicy

    def optimizer(self, model: nn.Module, config: Any) -> torch.optim.Optimizer:
        import torch

        params = [p for p in model.parameters() if p.requires_grad]
        return torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay,
                                 **fused(params))

    def horizon(self, config: Any) -> int:
        return config.chunk_size


FAMILIES: dict[str, Family] = {f.name: f for f in (Diffusion(), ACT())}


# ---------------------------------------------------------------------------------------------
# Policies


@dataclass(frozen=True)
class PolicySpec:
    name: str  # --policy
    family: Family
    vision: Vision
    row: str  # its row in `rollout report` (the paper's name)

    def make_config(self, preset: str, overrides: dict[str, Any]) -> Any:
        return self.family.make_config(self.vision.name, preset, overrides)

    def config_from_dict(self, d: dict[str, Any]) -> Any:
        return self.family.config_from_dict(d)

    def build_model(self, config: Any) -> nn.Module:
        return self.family.build_model(config)


POLICIES: dict[str, PolicySpec] = {p.name: p for p in (  # the paper's rows, in its order
    PolicySpec("dp", FAMILIES["diffusion"], FSAE, "Ours-DP"),
    PolicySpec("act", FAMILIES["act"], FSAE, "Ours-ACT"),
    PolicySpec("dp-scene", FAMILIES["diffusion"], SCENE, "DP"),
    PolicySpec("act-scene", FAMILIES["act"], SCENE, "ACT"),
    PolicySpec("dp-s2", FAMILIES["diffusion"], S2, "S2-style DP"),
)}  # fmt: skip


def get_policy(name: str) -> PolicySpec:
    """The registry's entry of `name` (FomtoolError naming the known ones)."""
    if name not in POLICIES:
        raise FomtoolError(f"unknown policy {name!r}: use one of {', '.join(POLICIES)}")
    return POLICIES[name]


def policy_names(which: Any = None, last: str = ", ", notes: bool = False) -> str:
    """The policies (`which(spec)` true, default all) as text: "dp, act or dp-s2" with
    last=" or "; `notes` adds each vision's note after the last policy of a run sharing it
    ("dp, act (FOM-SAM3 + FSAE), dp-scene, ...")."""
    specs = [p for p in POLICIES.values() if which is None or which(p)]
    words = []
    for i, p in enumerate(specs):
        end = i + 1 == len(specs) or specs[i + 1].vision != p.vision
        words.append(f"{p.name} ({p.vision.note})" if notes and end and p.vision.note else p.name)
    return ", ".join(words[:-1]) + last + words[-1] if len(words) > 1 else "".join(words)
