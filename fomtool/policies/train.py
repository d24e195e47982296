"""`fomtool train`: one policy on the recorded demonstrations of one task.

    policies/<task>/<policy>/<run>/
        last.pt                     everything to resume exactly, and to deploy
        checkpoints/step_NNNNNNN.pt every --checkpoint-every steps
    (both safetensors files, kind fomtool-policy: `fomtool.checkpoint`, no pickle)
        train_log.jsonl             one line per logged step (loss, lr, samples/s, val_loss)
        loss_curve.png              train and validation loss
        policy.json                 configuration, data, segmenter and memory checksums, summary

The segmenter never runs in the training loop: `dataset.CacheBuilder` runs it once over
every frame. Exact resume (`--resume`) restores model, EMA, optimizer, LR schedule, RNG and
the position in the data order, so the resumed loss curve equals an uninterrupted one
(single process; under torchrun the other ranks' RNG restarts from their seeds).
Multi-GPU with `torchrun --nproc_per_node N -m fomtool.cli train ...` (DDP; gloo on CPU).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn

from fomtool.checkpoint import load_state, read_state_header, save_state
from fomtool.data.images import encode_image
from fomtool.device import resolve_device
from fomtool.errors import FomtoolError
from fomtool.policies.act.configuration_act import ACTConfig
from fomtool.policies.dataset import (
    MASK_SOURCES,
    CacheBuilder,
    CacheSpec,
    Windows,
    screen_demos,
    split_episodes,
    task_episodes,
)
from fomtool.policies.diffusion.configuration_diffusion import DiffusionConfig
from fomtool.progress import bar
from fomtool.progress import set_enabled as set_progress
from fomtool.workspace import (
    Workspace,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    check_links,
    check_writable,
    naming,
)

log = logging.getLogger(__name__)

# policy name -> (model family, vision)
POLICIES: dict[str, tuple[str, str]] = {
    "dp": ("diffusion", "fsae"),
    "act": ("act", "fsae"),
    "dp-scene": ("diffusion", "scene"),
    "act-scene": ("act", "scene"),
    "dp-s2": ("diffusion", "s2"),
}
PRESETS = ("paper", "cpu")
KIND, VERSION = "fomtool-policy", 2
OLD_FORMAT = "fomtool-policy-1"  # version 1: a torch.save pickle with this "format" key
RUN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


@dataclass
class TrainOptions:
    policy: str
    task: str
    preset: str = "cpu"
    run: str = "run1"
    masks: str = "fom"
    resume: bool = False
    seed: int = 0
    val_episodes: int | None = None
    checkpoint_every: int = 0  # 0: a tenth of the steps
    log_every: int = 10
    val_every: int = 0  # 0: at every checkpoint
    device: str = "auto"
    threads: int = 0  # CPU threads for torch (0: its default); 1 is fastest on a busy machine
    overrides: dict[str, Any] = field(default_factory=dict)  # steps, batch_size, lr, ...


# ---------------------------------------------------------------------------------------------
# Configurations and models


def make_config(family: str, vision: str, preset: str, overrides: dict[str, Any]) -> Any:
    if preset not in PRESETS:
        raise FomtoolError(f"unknown preset {preset!r}: use one of {', '.join(PRESETS)}")
    if family == "diffusion":
        from fomtool.policies.diffusion.configuration_diffusion import preset as p

        known = DiffusionConfig.__dataclass_fields__
    else:
        from fomtool.policies.act.configuration_act import preset as p

        known = ACTConfig.__dataclass_fields__
    bad = [k for k in overrides if k not in known or k in ("vision", "extra")]
    if bad:
        raise FomtoolError(f"{', '.join(bad)} is not a setting of {family} policies")
    defaults = (DiffusionConfig if family == "diffusion" else ACTConfig)()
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
    return p(preset, vision=vision, **clean)


# Settings that may be 0 (every other number must be > 0), and those below 1: a value out of
# range is one line here, not a ZeroDivisionError or an endless loop deep in the model.
MAY_BE_ZERO = {"warmup_steps", "weight_decay", "dropout", "kl_weight", "ema_power",
               "temporal_ensemble_coeff", "betas", "ema_max_decay"}  # fmt: skip
BELOW_ONE = {"dropout": "< 1", "betas": "< 1", "ema_max_decay": "<= 1"}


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


def build_model(family: str, config: Any) -> nn.Module:
    if family == "diffusion":
        from fomtool.policies.diffusion.modeling_diffusion import DiffusionPolicy

        return DiffusionPolicy(config)
    from fomtool.policies.act.modeling_act import ACTPolicy

    return ACTPolicy(config)


def config_from_dict(family: str, d: dict[str, Any]) -> Any:
    if family == "diffusion":
        from fomtool.policies.diffusion.configuration_diffusion import DiffusionConfig

        return DiffusionConfig.from_dict(d)
    from fomtool.policies.act.configuration_act import ACTConfig

    return ACTConfig.from_dict(d)


def parse_settings(items: list[str]) -> dict[str, Any]:
    """`--set KEY=VALUE` items; values are JSON (numbers, lists...) or plain strings."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise FomtoolError(f"--set {item!r}: use KEY=VALUE, e.g. --set down_dims=[64,128,256]")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def horizon(config: Any) -> int:
    return config.horizon if hasattr(config, "horizon") else config.chunk_size


class EMA:
    """Exponential moving average of a model's weights (the reference DP's schedule:
    decay = 1 - (1 + step)^-power, capped at max_decay)."""

    def __init__(self, model: nn.Module, power: float, max_decay: float):
        import copy

        self.module = copy.deepcopy(model).requires_grad_(False)
        self.power, self.max_decay, self.step = power, max_decay, 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.step += 1
        decay = min(self.max_decay, max(0.0, 1 - (1 + self.step) ** -self.power))
        for e, p in zip(self.module.parameters(), model.parameters(), strict=True):
            e.mul_(decay).add_(p.detach(), alpha=1 - decay)
        for e, b in zip(self.module.buffers(), model.buffers(), strict=True):
            e.copy_(b)

    def state_dict(self) -> dict[str, Any]:
        return {"step": self.step, "module": self.module.state_dict()}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.step = int(d["step"])
        self.module.load_state_dict(d["module"])


class _Loss(nn.Module):
    """DDP wraps forward(): the policy's training loss as a forward pass."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        return self.policy.loss(batch)


def _lr_lambda(family: str, config: Any) -> Any:
    if family == "act":
        return lambda step: 1.0
    warm, total = max(1, config.warmup_steps), max(1, config.steps)

    def cosine(step: int) -> float:  # the reference DP: linear warm-up, cosine decay
        if step < warm:
            return (step + 1) / warm
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm))))

    return cosine


def _optimizer(family: str, model: nn.Module, config: Any) -> torch.optim.Optimizer:
    params = [p for p in model.parameters() if p.requires_grad]
    if family == "diffusion":
        return torch.optim.Adam(params, lr=config.lr, betas=config.betas,
                                weight_decay=config.weight_decay)  # fmt: skip
    return torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)


# ---------------------------------------------------------------------------------------------
# Data


def cache_spec(vision: str, masks: str, config: Any) -> CacheSpec:
    return CacheSpec(kind=vision, masks=masks, scene_size=int(config.scene_size))


def collate(items: list[dict[str, Tensor]], device: torch.device) -> dict[str, Tensor]:
    return {k: torch.stack([it[k] for it in items]).to(device) for k in items[0]}


def batches(data: Windows, batch: int, seed: int, epoch: int, pos: int, rank: int = 0,
            world: int = 1) -> Iterator[tuple[list[int], int, int]]:  # fmt: skip
    """Endless (indices, epoch, next position): a fresh permutation per epoch from
    (seed, epoch), so the order is a function of the position alone (exact resume)."""
    per_step = batch * world
    if len(data) < per_step:
        raise FomtoolError(
            f"{len(data)} training samples are fewer than one batch of {per_step}: record more "
            "demonstrations or lower --batch-size"
        )
    while True:
        g = torch.Generator().manual_seed(seed * 100_003 + epoch)
        perm = torch.randperm(len(data), generator=g).tolist()
        while pos + per_step <= len(perm):
            mine = perm[pos + rank * batch : pos + (rank + 1) * batch]
            pos += per_step
            yield mine, epoch, pos
        epoch, pos = epoch + 1, 0


@torch.no_grad()
def validation_loss(model: nn.Module, data: Windows, batch: int, device: torch.device,
                    seed: int) -> float | None:  # fmt: skip
    """Mean loss over every held-out window; its own RNG so training's stays untouched."""
    if len(data) == 0:
        return None
    was = model.training
    model.eval()
    total, n = 0.0, 0
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        for start in range(0, len(data), batch):
            items = [data[i] for i in range(start, min(start + batch, len(data)))]
            total += float(model.loss(collate(items, device))) * len(items)
            n += len(items)
    model.train(was)
    return total / n


# ---------------------------------------------------------------------------------------------
# Files


def save_checkpoint(path: Path, ck: dict[str, Any]) -> None:
    save_state(path, ck, KIND, VERSION)


def _old_checkpoint(old: Any) -> dict[str, Any] | None:
    """Version 1 (torch.save, read by the restricted unpickler) holds the same dict."""
    if not isinstance(old, dict) or old.get("format") != OLD_FORMAT:
        return None
    return {k: v for k, v in old.items() if k != "format"}


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A policy checkpoint (last.pt, checkpoints/step_N.pt): safetensors, kind and version
    checked first; an older fomtool's pickle is converted once."""
    ck = load_state(path, KIND, VERSION, "fomtool policy checkpoint", _old_checkpoint)
    if not isinstance(ck, dict) or not {"policy", "family", "task", "config", "model"} <= set(ck):
        raise FomtoolError(f"{path} is a damaged fomtool policy checkpoint (keys missing)")
    return ck


def checkpoint_header(path: Path) -> dict[str, Any]:
    """A checkpoint's settings (task, policy, config, ...) without its tensors: fast."""
    ck = read_state_header(path, KIND, VERSION, "fomtool policy checkpoint", _old_checkpoint)
    if not isinstance(ck, dict) or not {"policy", "task"} <= set(ck):
        raise FomtoolError(f"{path} is a damaged fomtool policy checkpoint (keys missing)")
    return ck


def read_log(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # the line a kill cut short
            continue
    return rows


def loss_curve_png(rows: list[dict[str, Any]], title: str, size: tuple[int, int] = (640, 360)
                   ) -> bytes:  # fmt: skip
    """Train (blue) and validation (orange) loss against step, log10 scale, drawn with cv2."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 60, 15, 30, 40
    train = [(r["step"], r["loss"]) for r in rows if r.get("loss") is not None]
    val = [(r["step"], r["val_loss"]) for r in rows if r.get("val_loss") is not None]
    pts = [p for p in train + val if p[1] > 0]
    cv2.putText(img, title, (left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if pts:
        xs = [p[0] for p in pts]
        ys = [math.log10(p[1]) for p in pts]
        x0, x1 = min(xs), max(max(xs), min(xs) + 1)
        y0, y1 = min(ys), max(max(ys), min(ys) + 1e-3)

        def px(s: float, v: float) -> tuple[int, int]:
            x = left + (s - x0) / (x1 - x0) * (w - left - right)
            y = top + (y1 - math.log10(v)) / (y1 - y0) * (h - top - bottom)
            return int(round(x)), int(round(y))

        cv2.rectangle(img, (left, top), (w - right, h - bottom), (180, 180, 180), 1)
        for label, v in (("%.3g" % 10**y1, 10**y1), ("%.3g" % 10**y0, 10**y0)):
            cv2.putText(img, label, (2, px(x0, v)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
        cv2.putText(img, f"step {x0}..{x1}  (log loss; blue train, orange val)",
                    (left, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        for series, colour in ((train, (31, 119, 180)), (val, (255, 127, 14))):
            line = [px(s, v) for s, v in series if v > 0]
            if len(line) > 1:
                cv2.polylines(img, [np.array(line, np.int32)], False, colour, 2, cv2.LINE_AA)
            for p in line if len(line) == 1 else []:
                cv2.circle(img, p, 3, colour, -1)
    return encode_image(img, ".png")


# ---------------------------------------------------------------------------------------------
# Distributed


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()


def init_distributed() -> Dist:
    """From torchrun's environment (WORLD_SIZE, RANK, LOCAL_RANK); one process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))




# ---------------------------------------------------------------------------------------------
# Training


def run_dir(ws: Workspace, task: str, policy: str, run: str) -> Path:
    if not RUN_NAME.match(run or ""):
        raise FomtoolError(f"invalid run name {run!r}: use letters, digits, '_', '-' and '.'")
    return ws.policy_dir(task, policy) / run


def train(ws: Workspace, opts: TrainOptions, stop_after: int | None = None,
          segmenter: Any = None) -> dict[str, Any]:  # fmt: skip
    """Train (or resume) one policy; returns the summary. `stop_after` ends the run after that
    many steps of this call as an interruption would (last.pt saved), for tests of resume.
    `segmenter`: an already loaded one (default: the workspace's, loaded here)."""
    d = init_distributed()
    if not d.main:
        set_progress(False)  # one bar, from rank 0
    try:
        return _train(ws, opts, d, stop_after, segmenter)
    finally:
        if d.world > 1 and dist.is_initialized():
            with contextlib.suppress(Exception):
                dist.barrier()
            dist.destroy_process_group()


def _check_run(folder: Path, resume: bool) -> Path | None:
    """The checkpoint --resume continues from: last.pt, else the newest of checkpoints/ (a
    full disk can fail last.pt after its step file). None for a new run. A folder without any
    checkpoint holds nothing a run could continue (it stopped before its first one, a full
    disk say): a new run starts over in it rather than wedge on it."""
    saved = sorted((folder / "checkpoints").glob("step_*.pt")) if folder.is_dir() else []
    point = folder / "last.pt" if (folder / "last.pt").is_file() else (saved or [None])[-1]
    if resume and point is None:
        raise FomtoolError(f"nothing to resume: {folder} has no last.pt (the run stopped before "
                           "its first checkpoint); start it again without --resume")  # fmt: skip
    if point is not None and not resume:
        raise FomtoolError(
            f"run {folder} exists: continue it with --resume or give a new --run name"
        )
    return point


def _train(ws: Workspace, opts: TrainOptions, d: Dist, stop_after: int | None,
           seg: Any) -> dict[str, Any]:  # fmt: skip
    if opts.policy not in POLICIES:
        raise FomtoolError(f"unknown policy {opts.policy!r}: use one of {', '.join(POLICIES)}")
    family, vision = POLICIES[opts.policy]
    if opts.masks == "segmenter":  # rollout's name for it; a run records FOM-SAM3 masks as "fom"
        opts.masks = "fom"
    if opts.masks not in MASK_SOURCES:
        raise FomtoolError(f"unknown --masks {opts.masks!r}: use segmenter (fom) or oracle")
    if opts.masks == "oracle" and vision != "fsae":
        raise FomtoolError(f"--masks oracle builds FSAE: it applies to dp and act, not "
                           f"{opts.policy}")  # fmt: skip
    device = resolve_device(opts.device, "--device", d.local_rank)
    folder = run_dir(ws, opts.task, opts.policy, opts.run)
    resume_from = _check_run(folder, opts.resume)
    if opts.threads:
        torch.set_num_threads(opts.threads)
    if d.main:
        check_writable(folder, "run folder")  # before the cache's minutes, not after
    paths = task_episodes(ws, opts.task)
    ck = load_checkpoint(resume_from) if resume_from is not None else None
    left_out: dict[str, str] = {}
    read: dict[Path, Any] = {}
    if ck is None:  # a resumed run keeps the demonstrations it started with
        left_out, read = screen_demos(paths, opts.task)
        if len(left_out) == len(paths):
            raise FomtoolError(f"all {len(paths)} demonstrations of {opts.task} are left out "
                               f"(cut short, invalid or of another task; see the warnings): "
                               f"record others with `fomtool record-demo`")  # fmt: skip
        for name, why in left_out.items():
            log.warning("train: %s left out: %s", name, why)
        paths = [p for p in paths if p.name not in left_out]
    if ck is not None:
        changed = sorted(set(opts.overrides) - {"steps"})
        if changed:
            raise FomtoolError(f"--resume continues the run with its own settings; only --steps "
                               f"may change (not {', '.join(changed)})")  # fmt: skip
        config = config_from_dict(family, ck["config"])
        left_out = ck.get("left_out", {})
        if "steps" in opts.overrides:
            if int(opts.overrides["steps"]) < ck["step"]:
                raise FomtoolError(f"{folder} is at step {ck['step']}: --steps "
                                   f"{opts.overrides['steps']} would end it before that; give "
                                   f"--steps {ck['step']} or more")  # fmt: skip
            config.steps = int(opts.overrides["steps"])
        saved = ck["options"]
        opts.seed, opts.masks, opts.preset = saved["seed"], saved["masks"], saved["preset"]
        opts.val_episodes = saved["val_episodes"]
        paths = [p for p in paths if p.name in ck["episodes"]]
        if [p.name for p in paths] != ck["episodes"]:
            raise FomtoolError(f"the episodes of {folder} changed since it started: resume needs "
                               "the same demonstrations")  # fmt: skip
    else:
        config = make_config(family, vision, opts.preset, opts.overrides)

    # -- the cache: the segmenter runs here, once per frame, never in the loop ------------------
    if vision == "scene":
        seg = None
    elif seg is None:
        from fomtool.seg.sam3 import Segmenter

        seg = Segmenter.from_settings(ws.settings["segmenter"])
    seg_info = None if seg is None else {"sha256": seg.sha256, "image_size": seg.image_size,
                                         "checkpoint": seg.checkpoint}  # fmt: skip
    builder = CacheBuilder(ws, opts.task, cache_spec(vision, opts.masks, config), seg)
    if d.main:
        episodes = builder.build(paths, read)
    d.barrier()
    if not d.main:
        episodes = builder.build(paths, read)
    del seg
    if vision == "fsae":
        config.feature_dim = int(episodes[0]["fsae"].shape[2])
    absent = None
    if vision == "fsae":
        present = torch.cat([e["present"].flatten() for e in episodes]).float()
        absent = round(1 - float(present.mean()), 4)
    train_idx, val_idx = split_episodes(len(episodes), opts.val_episodes)
    h = horizon(config)
    train_data = Windows([episodes[i] for i in train_idx], h)
    val_data = Windows([episodes[i] for i in val_idx], h)

    # -- model, optimiser, schedule, EMA ---------------------------------------------------------
    torch.manual_seed(opts.seed + d.rank)
    model = build_model(family, config)
    model.state_norm.fit(torch.cat([episodes[i]["state"] for i in train_idx]))
    model.action_norm.fit(torch.cat([episodes[i]["action"] for i in train_idx]))
    model.to(device)
    ema = EMA(model, config.ema_power, config.ema_max_decay) if family == "diffusion" else None
    optim = _optimizer(family, model, config)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, _lr_lambda(family, config))
    step, epoch, pos = 0, 0, 0
    log_path = folder / "train_log.jsonl"
    if ck is not None:
        model.load_state_dict(ck["model"])
        if ema is not None:
            ema.load_state_dict(ck["ema"])
        optim.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        step, epoch, pos = ck["step"], ck["data"]["epoch"], ck["data"]["pos"]
        torch.set_rng_state(ck["rng"]["torch"])
        if torch.cuda.is_available() and ck["rng"].get("cuda") is not None:
            torch.cuda.set_rng_state_all(ck["rng"]["cuda"])
        if d.main:  # lines past the checkpoint are re-run: drop them
            kept = [r for r in read_log(log_path) if r["step"] <= step]
            atomic_write_text(log_path, "".join(json.dumps(r) + "\n" for r in kept))
    elif d.main and log_path.exists():  # a run that never reached a checkpoint: begun again
        atomic_write_text(log_path, "")
    if ema is not None:
        ema.module.to(device)
    wrapped: nn.Module = _Loss(model)
    if d.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        wrapped = DistributedDataParallel(wrapped, device_ids=[device.index]
                                          if device.type == "cuda" else None)  # fmt: skip

    meta = {
        "policy": opts.policy, "family": family, "vision": vision,
        "task": opts.task, "run": opts.run, "config": config.to_dict(),
        "options": {"seed": opts.seed, "masks": opts.masks, "preset": opts.preset,
                    "val_episodes": opts.val_episodes},
        "episodes": [p.name for p in paths], "left_out": left_out,
        "train_episodes": [paths[i].name for i in train_idx],
        "val_episodes": [paths[i].name for i in val_idx],
        "cache_key": builder.key(list(builder.memory_sha)), "segmenter": seg_info,
        "memories": dict(builder.memory_sha), "cameras": ["static", "wrist"],
    }  # fmt: skip

    def checkpoint() -> dict[str, Any]:
        return {
            **meta, "step": step, "data": {"epoch": epoch, "pos": pos},
            "model": model.state_dict(), "ema": None if ema is None else ema.state_dict(),
            "optimizer": optim.state_dict(), "scheduler": sched.state_dict(),
            "rng": {"torch": torch.get_rng_state(),
                    "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None},
        }  # fmt: skip

    every = opts.checkpoint_every or max(1, config.steps // 10)
    val_every = opts.val_every or every
    if d.main:
        folder.mkdir(parents=True, exist_ok=True)
    model.train()
    order = batches(train_data, config.batch_size, opts.seed, epoch, pos, d.rank, d.world)
    t0, done_here, samples = time.perf_counter(), 0, 0
    first_loss, last_loss, val = None, None, None
    window: list[float] = []
    try:
        with bar(f"train {opts.policy}", total=config.steps) as b:
            b.advance(step)
            while step < config.steps:
                if stop_after is not None and done_here >= stop_after:
                    break
                idx, epoch, pos = next(order)
                batch = collate([train_data[i] for i in idx], device)
                loss = wrapped(batch)
                optim.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
                optim.step()
                sched.step()
                if ema is not None:
                    ema.update(model)
                step += 1
                done_here += 1
                samples += len(idx) * d.world
                value = float(loss.detach())
                window.append(value)
                first_loss = value if first_loss is None else first_loss
                last_loss = value
                rate = samples / max(1e-9, time.perf_counter() - t0)
                lr = sched.get_last_lr()[0]
                b.advance(1, loss=value, lr=lr, samples_s=rate)
                if not d.main:
                    continue
                row: dict[str, Any] | None = None
                if step % opts.log_every == 0 or step == config.steps:
                    row = {"step": step, "loss": round(sum(window) / len(window), 6),
                           "lr": lr, "samples_per_s": round(rate, 2)}  # fmt: skip
                    window = []
                if step % val_every == 0 or step == config.steps:
                    net = ema.module if ema is not None else model
                    val = validation_loss(net, val_data, config.batch_size, device, opts.seed)
                    row = row or {"step": step}
                    row["val_loss"] = None if val is None else round(val, 6)
                if row is not None:  # appended: check the path as the atomic writers do
                    with naming(log_path), open(check_links(log_path), "a") as f:
                        f.write(json.dumps(row) + "\n")
                if step % every == 0:
                    save_checkpoint(folder / "checkpoints" / f"step_{step:07d}.pt", checkpoint())
                    save_checkpoint(folder / "last.pt", checkpoint())
    except KeyboardInterrupt:
        if d.main:
            save_checkpoint(folder / "last.pt", checkpoint())
        raise
    wall = time.perf_counter() - t0
    summary: dict[str, Any] = {
        "task": opts.task, "policy": opts.policy, "run": opts.run, "preset": opts.preset,
        "masks": opts.masks if vision == "fsae" else None, "step": step, "steps": config.steps,
        "complete": step >= config.steps, "train_episodes": len(train_idx),
        "val_episodes": len(val_idx), "left_out": left_out, "train_samples": len(train_data),
        "first_loss": first_loss, "last_loss": last_loss, "val_loss": val,
        "steps_per_s": round(done_here / wall, 3) if wall > 0 else None,
        "samples_per_s": round(samples / wall, 2) if wall > 0 else None,
        "absent_rate": absent, "cache": {k: builder.stats[k] for k in
                                         ("episodes", "hits", "built", "frames", "seconds")},
        "run_dir": str(folder),
    }  # fmt: skip
    if builder.stats["built"] and builder.stats.get("compute_s"):
        summary["cache"]["frames_per_s"] = round(
            builder.stats["frames"] / builder.stats["compute_s"], 2)
    if d.main:
        save_checkpoint(folder / "last.pt", checkpoint())
        rows = read_log(log_path)
        atomic_write_bytes(folder / "loss_curve.png",
                           loss_curve_png(rows, f"{opts.task} {opts.policy} {opts.run}"))
        atomic_write_json(folder / "policy.json", {**meta, "summary": summary})
    return summary
