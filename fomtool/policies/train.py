"""`fomtool train`: one policy on the recorded demonstrations of one task, into a run folder
(its layout: fomtool/policies/run.py; its checkpoints: fomtool/policies/checkpoints.py).

The segmenter never runs in the training loop: `dataset.CacheBuilder` runs it once over
every frame. Exact resume (`--resume`) restores model, EMA, optimizer, LR schedule, RNG and
the position in the data order, so the resumed loss curve equals an uninterrupted one
(single process; under torchrun the other ranks' RNG restarts from their seeds).
Multi-GPU with `torchrun --nproc_per_node N -m fomtool.cli train ...` (DDP; gloo on CPU), in
one process group per run (fomtool/distributed.py).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor, nn

from fomtool import distributed
from fomtool.data.episodes import read_episode
from fomtool.data.images import encode_image
from fomtool.device import resolve_device
from fomtool.errors import FomtoolError
from fomtool.policies.checkpoints import TrainingState, load_checkpoint
from fomtool.policies.dataset import (
    MASK_SOURCES,
    CacheBuilder,
    CacheSpec,
    Windows,
    model_labels,
    screen_demos,
    split_episodes,
    task_episodes,
    with_joints,
)
from fomtool.policies.factory import PolicySpec, get_policy, policy_names
from fomtool.policies.run import Run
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
        # one call over every tensor, not a loop (it refuses lists of unequal length)
        torch._foreach_lerp_(list(self.module.parameters()),
                             [p.detach() for p in model.parameters()], 1 - decay)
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


# ---------------------------------------------------------------------------------------------
# Data


def cache_spec(spec: PolicySpec, masks: str, config: Any) -> CacheSpec:
    return CacheSpec(kind=spec.vision.name, masks=masks, scene_size=int(config.scene_size),
                     fsae_level=config.fsae_level)  # fmt: skip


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
# Training


@dataclass
class _Data:
    """What a run trains on: the demonstrations and their cached observations."""

    paths: list[Path]
    left_out: dict[str, str]
    builder: CacheBuilder
    episodes: list[dict[str, Tensor]]
    train_idx: list[int]
    val_idx: list[int]
    seg_info: dict[str, Any] | None


@distributed.collective
def train(ws: Workspace, opts: TrainOptions, stop_after: int | None = None,
          segmenter: Any = None) -> dict[str, Any]:  # fmt: skip
    """Train (or resume) one policy; returns the summary. `stop_after` ends the run after that
    many steps of this call as an interruption would (last.pt saved), for tests of resume.
    `segmenter`: an already loaded one (default: the workspace's, loaded here)."""
    rank, world = distributed.rank_world()
    if rank:
        set_progress(False)  # one bar, from rank 0
    spec = get_policy(opts.policy)
    if opts.masks == "segmenter":  # rollout's name for it; a run records FOM-SAM3 masks as "fom"
        opts.masks = "fom"
    if opts.masks not in MASK_SOURCES:
        raise FomtoolError(f"unknown --masks {opts.masks!r}: use segmenter (fom) or oracle")
    if opts.masks == "oracle" and not spec.vision.fsae:
        raise FomtoolError(f"--masks oracle builds FSAE: it applies to "
                           f"{policy_names(lambda p: p.vision.fsae, ' and ')}, not "
                           f"{opts.policy}")  # fmt: skip
    device = resolve_device(opts.device, "--device", distributed.local_rank())
    run = Run.named(ws, opts.task, opts.policy, opts.run)
    resume_from = run.resume_point(opts.resume)
    if opts.threads:
        torch.set_num_threads(opts.threads)
    if rank == 0:
        check_writable(run.folder, "run folder")  # before the cache's minutes, not after
    paths = task_episodes(ws, opts.task)
    ck = load_checkpoint(resume_from) if resume_from is not None else None
    if ck is None:  # a new run: the demonstrations screened first
        paths, left_out, read = _demonstrations(paths, opts, ck, run)
        config = _config(spec, opts, ck, run)
    else:  # a resumed one: its own settings first
        config = _config(spec, opts, ck, run)
        paths, left_out, read = _demonstrations(paths, opts, ck, run)
    data = _cache(ws, spec, opts, config, (paths, left_out, read), segmenter)
    del read  # the decoded demonstrations (~4 GB at 300): the fit reads only the cache
    return _fit(spec, opts, config, data, run, ck, device, stop_after)


def _demonstrations(paths: list[Path], opts: TrainOptions, ck: dict[str, Any] | None,
                    run: Run) -> tuple[list[Path], dict[str, str], dict[Path, Any]]:  # fmt: skip
    """(the episodes to train on, those left out by name with why, those already read). A
    resumed run keeps the demonstrations it started with."""
    if ck is not None:
        kept = [p for p in paths if p.name in ck["episodes"]]
        if [p.name for p in kept] != ck["episodes"]:
            raise FomtoolError(f"the episodes of {run.folder} changed since it started: resume "
                               "needs the same demonstrations")  # fmt: skip
        return kept, ck.get("left_out", {}), {}
    left_out, read = screen_demos(paths, opts.task)
    if len(left_out) == len(paths):
        raise FomtoolError(f"all {len(paths)} demonstrations of {opts.task} are left out "
                           f"(cut short, invalid or of another task; see the warnings): "
                           f"record others with `fomtool record-demo`")  # fmt: skip
    for name, why in left_out.items():
        log.warning("train: %s left out: %s", name, why)
    return [p for p in paths if p.name not in left_out], left_out, read


def _config(spec: PolicySpec, opts: TrainOptions, ck: dict[str, Any] | None, run: Run) -> Any:
    """A new run's configuration (the preset with the overrides), or a resumed one's own, its
    options back in `opts`; only --steps may change."""
    if ck is None:
        return spec.make_config(opts.preset, opts.overrides)
    changed = sorted(set(opts.overrides) - {"steps"})
    if changed:
        raise FomtoolError(f"--resume continues the run with its own settings; only --steps "
                           f"may change (not {', '.join(changed)})")  # fmt: skip
    config = spec.config_from_dict(ck["config"])
    if "steps" in opts.overrides:
        if int(opts.overrides["steps"]) < ck["step"]:
            raise FomtoolError(f"{run.folder} is at step {ck['step']}: --steps "
                               f"{opts.overrides['steps']} would end it before that; give "
                               f"--steps {ck['step']} or more")  # fmt: skip
        config.steps = int(opts.overrides["steps"])
    saved = ck["options"]
    opts.seed, opts.masks, opts.preset = saved["seed"], saved["masks"], saved["preset"]
    opts.val_episodes = saved["val_episodes"]
    return config


def _cache(ws: Workspace, spec: PolicySpec, opts: TrainOptions, config: Any,
           demos: tuple[list[Path], dict[str, str], dict[Path, Any]],
           seg: Any) -> _Data:  # fmt: skip
    """The cached observations of every episode: the segmenter runs here, once per frame,
    never in the loop (rank 0 builds, the other ranks then read)."""
    paths, left_out, read = demos
    if not spec.vision.segmenter:
        seg = None
    elif seg is None:
        from fomtool.seg.sam3 import Segmenter

        seg = Segmenter.from_settings(ws.settings["segmenter"])
    seg_info = None if seg is None else {"sha256": seg.sha256, "image_size": seg.image_size,
                                         "checkpoint": seg.checkpoint}  # fmt: skip
    builder = CacheBuilder(ws, opts.task, cache_spec(spec, opts.masks, config), seg)
    rank = distributed.rank_world()[0]
    if rank == 0:
        episodes = builder.build(paths, read)
    distributed.barrier()
    if rank != 0:
        episodes = builder.build(paths, read)
    if spec.vision.fsae:
        config.feature_dim = int(episodes[0]["fsae"].shape[2])
    if config.state == "pose+joints":  # not in the cache, whose key it would change
        episodes = with_joints(episodes, [(read.get(p) or read_episode(p)).joints for p in paths])
    train_idx, val_idx = split_episodes(len(episodes), opts.val_episodes)
    return _Data(paths, left_out, builder, episodes, train_idx, val_idx, seg_info)


def _run_meta(spec: PolicySpec, opts: TrainOptions, config: Any, data: _Data) -> dict[str, Any]:
    """The run's settings and data, in every checkpoint and in policy.json: with the task, the
    trained FOs and the masks source, everything a rollout needs."""
    paths, builder = data.paths, data.builder
    active, passive = builder.episode_fos[data.train_idx[0]]
    return {
        "policy": opts.policy, "family": spec.family.name, "vision": spec.vision.name,
        "task": opts.task, "run": opts.run, "config": config.to_dict(),
        "options": {"seed": opts.seed, "masks": opts.masks, "preset": opts.preset,
                    "val_episodes": opts.val_episodes},
        "episodes": [p.name for p in paths], "left_out": data.left_out,
        "train_episodes": [paths[i].name for i in data.train_idx],
        "val_episodes": [paths[i].name for i in data.val_idx],
        "cache_key": builder.key(list(builder.memory_sha)), "segmenter": data.seg_info,
        "memories": dict(builder.memory_sha), "cameras": ["static", "wrist"],
        "fos": {"active": active, "passive": passive},
        "masks": opts.masks if spec.vision.fsae else None,
    }  # fmt: skip


def _fit(spec: PolicySpec, opts: TrainOptions, config: Any, data: _Data, run: Run,
         ck: dict[str, Any] | None, device: torch.device, stop_after: int | None
         ) -> dict[str, Any]:  # fmt: skip
    """The model, its optimiser, schedule and EMA; the training loop; the summary."""
    rank, world = distributed.rank_world()
    episodes, train_idx = data.episodes, data.train_idx
    h = spec.family.horizon(config)
    train_data = Windows([episodes[i] for i in train_idx], h, config.start_repeat)
    val_data = Windows([episodes[i] for i in data.val_idx], h)
    torch.manual_seed(opts.seed + rank)
    model = spec.build_model(config)
    model.state_norm.fit(torch.cat([episodes[i]["state"] for i in train_idx]))
    model.action_norm.fit(model_labels([episodes[i] for i in train_idx], h, config.joint_targets))
    if getattr(model, "box_norm", None) is not None:
        model.box_norm.fit_present(torch.cat([episodes[i]["boxes"] for i in train_idx]),
                                   torch.cat([episodes[i]["present"] for i in train_idx]))
    model.to(device)
    ema = EMA(model, config.ema_power, config.ema_max_decay) if spec.family.ema else None
    optim = spec.family.optimizer(model, config)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, spec.family.lr_lambda(config))
    state = TrainingState(_run_meta(spec, opts, config, data), model, ema, optim, sched)
    step, epoch, pos = 0, 0, 0
    if ck is not None:
        step, epoch, pos = state.restore(ck)
        if rank == 0:  # lines past the checkpoint are re-run: drop them
            kept = [r for r in read_log(run.log) if r["step"] <= step]
            atomic_write_text(run.log, "".join(json.dumps(r) + "\n" for r in kept))
    elif rank == 0 and run.log.exists():  # a run that never reached a checkpoint: begun again
        atomic_write_text(run.log, "")
    if ema is not None:
        ema.module.to(device)
    wrapped: nn.Module = _Loss(model)
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        wrapped = DistributedDataParallel(wrapped, device_ids=[device.index]
                                          if device.type == "cuda" else None)  # fmt: skip
    if rank == 0:
        run.folder.mkdir(parents=True, exist_ok=True)
    model.train()
    loop = _Loop(opts, config, state, wrapped, (train_data, val_data), run, device)
    loop.run((step, epoch, pos), stop_after)
    return _finish(spec, opts, config, data, run, state, loop, len(train_data))


class _Loop:
    """The training steps of one call: batches, loss, optimiser and EMA steps, the log, the
    validation loss, the checkpoints (last.pt also on Ctrl-C)."""

    def __init__(self, opts: TrainOptions, config: Any, state: TrainingState,
                 wrapped: nn.Module, data: tuple[Windows, Windows], run: Run,
                 device: torch.device):  # fmt: skip
        self.opts, self.config, self.state, self.wrapped, self.run_ = (opts, config, state,
                                                                       wrapped, run)
        self.train_data, self.val_data = data
        self.device = device
        self.done_here, self.samples, self.wall = 0, 0, 0.0
        self.first_loss: float | None = None
        self.last_loss: float | None = None
        self.val: float | None = None

    def run(self, at: tuple[int, int, int], stop_after: int | None) -> None:
        opts, config, state, run = self.opts, self.config, self.state, self.run_
        model, ema, optim, sched = state.model, state.ema, state.optim, state.sched
        rank, world = distributed.rank_world()
        step, epoch, pos = at
        every = opts.checkpoint_every or max(1, config.steps // 10)
        val_every = opts.val_every or every
        order = batches(self.train_data, config.batch_size, opts.seed, epoch, pos, rank, world)
        t0 = time.perf_counter()
        window: list[float] = []
        try:
            with bar(f"train {opts.policy}", total=config.steps) as b:
                b.advance(step)
                while step < config.steps:
                    if stop_after is not None and self.done_here >= stop_after:
                        break
                    idx, epoch, pos = next(order)
                    batch = collate([self.train_data[i] for i in idx], self.device)
                    loss = self.wrapped(batch)
                    optim.zero_grad(set_to_none=True)
                    loss.backward()
                    nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
                    optim.step()
                    sched.step()
                    if ema is not None:
                        ema.update(model)
                    step += 1
                    self.done_here += 1
                    self.samples += len(idx) * world
                    value = float(loss.detach())
                    window.append(value)
                    self.first_loss = value if self.first_loss is None else self.first_loss
                    self.last_loss = value
                    rate = self.samples / max(1e-9, time.perf_counter() - t0)
                    lr = sched.get_last_lr()[0]
                    b.advance(1, loss=value, lr=lr, samples_s=rate)
                    if rank != 0:
                        continue
                    row: dict[str, Any] | None = None
                    if step % opts.log_every == 0 or step == config.steps:
                        row = {"step": step, "loss": round(sum(window) / len(window), 6),
                               "lr": lr, "samples_per_s": round(rate, 2)}  # fmt: skip
                        window = []
                    if step % val_every == 0 or step == config.steps:
                        net = ema.module if ema is not None else model
                        self.val = validation_loss(net, self.val_data, config.batch_size,
                                                   self.device, opts.seed)  # fmt: skip
                        row = row or {"step": step}
                        row["val_loss"] = None if self.val is None else round(self.val, 6)
                    if row is not None:  # appended: check the path as the atomic writers do
                        with naming(run.log), open(check_links(run.log), "a") as f:
                            f.write(json.dumps(row) + "\n")
                    if step % every == 0:
                        state.save([run.step_file(step), run.last], step, epoch, pos)
        except KeyboardInterrupt:
            state.save([run.last], step, epoch, pos)
            raise
        self.wall = time.perf_counter() - t0
        self.at = (step, epoch, pos)


def _finish(spec: PolicySpec, opts: TrainOptions, config: Any, data: _Data, run: Run,
            state: TrainingState, loop: _Loop, train_samples: int) -> dict[str, Any]:  # fmt: skip
    """The summary; rank 0 writes last.pt, the loss curve and policy.json."""
    step = loop.at[0]
    wall, builder = loop.wall, data.builder
    absent = None
    if spec.vision.fsae:
        present = torch.cat([e["present"].flatten() for e in data.episodes]).float()
        absent = round(1 - float(present.mean()), 4)
    summary: dict[str, Any] = {
        "task": opts.task, "policy": opts.policy, "run": opts.run, "preset": opts.preset,
        "masks": opts.masks if spec.vision.fsae else None, "step": step, "steps": config.steps,
        "complete": step >= config.steps, "train_episodes": len(data.train_idx),
        "val_episodes": len(data.val_idx), "left_out": data.left_out,
        "train_samples": train_samples,
        "first_loss": loop.first_loss, "last_loss": loop.last_loss, "val_loss": loop.val,
        "steps_per_s": round(loop.done_here / wall, 3) if wall > 0 else None,
        "samples_per_s": round(loop.samples / wall, 2) if wall > 0 else None,
        "absent_rate": absent, "cache": {k: builder.stats[k] for k in
                                         ("episodes", "hits", "built", "frames", "seconds")},
        "run_dir": str(run.folder),
    }  # fmt: skip
    if builder.stats["built"] and builder.stats.get("compute_s"):
        summary["cache"]["frames_per_s"] = round(
            builder.stats["frames"] / builder.stats["compute_s"], 2)
    if distributed.rank_world()[0] == 0:
        state.save([run.last], *loop.at)
        atomic_write_bytes(run.curve, loss_curve_png(read_log(run.log),
                                                     f"{opts.task} {opts.policy} {opts.run}"))
        atomic_write_json(run.info, {**state.meta, "summary": summary})
    return summary
