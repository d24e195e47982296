"""register: one-vs-rest learning of FO memories (and the learned baselines) on a frozen SAM3.

For FO i, scenes come from compose's in-memory generator (its cutouts among every other FO's,
hard negatives from its similar group): `present` scenes holding it and `absent` scenes
without it per epoch. Loss: L_present (all SAM3 loss terms) + absent_weight * L_absent
(presence only). AdamW, gradient clipping; only the memory's parameters learn.

The model is frozen, so the vision features of a composed scene are computed once and reused
(a fixed pool, the same scenes every epoch) and training runs the heads only. Registering
several FOs at once (`register_all`) shares each scene's vision pass among every FO whose
one-vs-rest labels it serves: a scene composed for FO j that also shows FO i is a present
scene for i, and a scene showing i's group mate but not i is a hard negative for i.

A held-out pool of composed scenes (other seeds) is scored before training and after every
epoch; the best epoch is kept (epoch 0 = the untrained memory, i.e. the text prompt for fom).
After each epoch the training state is saved under memory/.train/<method>/<fo_id>/ so an
interrupted run continues with `resume=True`. Under torchrun (WORLD_SIZE > 1) the FOs are
split across ranks; each rank writes its own FOs' banks.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
import zlib
from collections import defaultdict
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from fomtool.checkpoint import load_state, save_state
from fomtool.data.compose import MAX_SCENES, P_MATE_ABSENT, SceneComposer
from fomtool.distributed import all_gather, collective, rank_world
from fomtool.errors import FomtoolError
from fomtool.evaluation.seg_metrics import QueryResult, mask_iou, summarize
from fomtool.memory import bank
from fomtool.memory.tokens import METHOD_DEFAULTS, PromptModule, build, check_method
from fomtool.progress import bar
from fomtool.seg.losses import OFFICIAL, Target, sam3_loss
from fomtool.seg.sam3 import Segmenter, VisionFeatures
from fomtool.workspace import Workspace, check_writable, remove_path

VISION_BATCH = 8  # images per vision pass while building the pool
STATE_FILE = "state.pt"  # safetensors (fomtool.checkpoint), the name kept from version 1
STATE_KIND, STATE_VERSION = "fomtool-register-state", 2
TRAIN_TAG, VAL_TAG = 0, 1


@dataclass
class RegisterConfig:
    method: str = "fom"
    epochs: int = 30
    present: int = 256  # target-present scenes per epoch
    absent: int = 64  # target-absent scenes per epoch
    lr: float = 1e-4
    min_lr: float = 0.0  # end of the cosine schedule
    schedule: str = "constant"  # constant | cosine (over all steps)
    weight_decay: float = 0.1
    batch: int = 8
    clip: float = 1.0
    absent_weight: float = 0.1  # lambda of L_absent
    loss: str = "fom"  # fom: present + lambda * absent; full: every scene at weight 1
    affine: bool = False  # fom only: W (C + delta) + b instead of W C
    seed: int = 0
    val_present: int = 32  # held-out scenes scored after every epoch
    val_absent: int = 16

    @classmethod
    def for_method(cls, method: str = "fom", **overrides: Any) -> RegisterConfig:
        """The paper's settings, the method's own (m2c: its optimiser), then `overrides`
        (None values are ignored, so CLI flags left unset keep the method's defaults)."""
        check_method(method)
        values = {
            **METHOD_DEFAULTS[method],
            **{k: v for k, v in overrides.items() if v is not None},
        }
        cfg = cls(method=method, **values)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        problems = []
        if self.epochs < 1:
            problems.append("--epochs must be >= 1")
        if self.present < 1:
            problems.append("--present must be >= 1")
        if self.absent < 0:
            problems.append("--absent must be >= 0")
        if self.batch < 1:
            problems.append("--batch must be >= 1")
        for flag, n in (("--present", self.present), ("--absent", self.absent),
                        ("--val-present", self.val_present), ("--val-absent", self.val_absent)):
            if n > MAX_SCENES:
                problems.append(f"{flag} must be <= {MAX_SCENES} (the pool is held in memory)")
        for flag, x in (("--lr", self.lr), ("--weight-decay", self.weight_decay),
                        ("--clip", self.clip), ("--absent-weight", self.absent_weight)):
            if not math.isfinite(x):
                problems.append(f"{flag} must be a finite number, got {x}")
        if self.lr <= 0:
            problems.append("--lr must be > 0")
        if self.weight_decay < 0 or self.clip <= 0 or self.absent_weight < 0:
            problems.append("--weight-decay and --absent-weight must be >= 0, --clip > 0")
        if self.val_present < 1 or self.val_absent < 0:
            problems.append("the held-out split needs >= 1 present scene")
        if self.schedule not in ("constant", "cosine") or self.loss not in ("fom", "full"):
            problems.append("schedule must be constant|cosine and loss fom|full")
        if self.affine and self.method != "fom":
            problems.append("--affine applies to --method fom only")
        if self.seed < 0:
            problems.append("--seed must be >= 0")
        if problems:
            raise FomtoolError("; ".join(problems))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def training_keys(self) -> dict[str, Any]:
        """Everything that must match for --resume to continue a saved state."""
        return self.to_dict()


# ---------------------------------------------------------------------------------------------
# The scene pool: composed scenes, their one-vs-rest labels, and lazily computed vision features


def derive_seed(seed: int, tag: int, fo_id: str, kind: int, k: int) -> int:
    key = zlib.crc32(fo_id.encode())
    return int(np.random.SeedSequence([seed, tag, key, kind, k, 0xF0]).generate_state(1)[0])


@dataclass
class PoolScene:
    target: str | None
    present: bool
    seed: int
    labels: dict[str, tuple[Tensor, Tensor]]  # fo_id -> (mask (h, w) half, box xyxy (4,))
    dropped: frozenset[str]


@dataclass
class Split:
    present: list[int]
    absent: list[int]

    @property
    def all(self) -> list[int]:
        return self.present + self.absent


class ScenePool:
    """Composed scenes with labels at mask-logit resolution; vision features computed on demand
    (`ensure`) and freed when no FO needs them any more (`release`)."""

    def __init__(self, segmenter: Segmenter, composer: SceneComposer):
        self.seg = segmenter
        self.composer = composer
        self.scenes: list[PoolScene] = []
        self._images: dict[int, np.ndarray] = {}
        self._features: dict[int, VisionFeatures] = {}
        self.mask_size = 4 * (segmenter.image_size // 14)
        self.vision_passes = 0
        self.scene_bytes = 0  # vision features of one scene
        self.peak_scenes = 0  # most scenes' features held at once

    def __len__(self) -> int:
        return len(self.scenes)

    def add(self, target: str, present: bool, seed: int) -> int:
        scene = self.composer.scene(target, present, seed)
        labels = {}
        size = scene.image.shape[0]
        for inst in scene.instances:
            m = torch.from_numpy(inst.mask).float()[None, None]
            low = F.interpolate(m, size=(self.mask_size,) * 2, mode="area")[0, 0].half()
            box = torch.tensor(inst.bbox_xyxy, dtype=torch.float32) / size
            labels[inst.fo_id] = (low, box.clamp(0, 1))
        self.scenes.append(PoolScene(target, present, seed, labels, frozenset(scene.dropped)))
        self._images[len(self.scenes) - 1] = scene.image
        return len(self.scenes) - 1

    def keep_images(self, needed: set[int]) -> None:
        self._images = {i: im for i, im in self._images.items() if i in needed}

    @torch.no_grad()
    def ensure(self, indices: list[int]) -> None:
        missing = sorted({i for i in indices if i not in self._features})
        if not missing:
            return
        with bar("vision passes", len(missing)) as b:
            for start in range(0, len(missing), VISION_BATCH):
                chunk = missing[start : start + VISION_BATCH]
                vis = self.seg.vision(self.seg.preprocess([self._images[i] for i in chunk]))
                self.vision_passes += len(chunk)
                for j, i in enumerate(chunk):
                    self._features[i] = vis.select(j)
                    self.scene_bytes = sum(t.numel() * t.element_size() for t in vis.fpn) // len(
                        chunk
                    )
                b.advance(len(chunk))
        self.peak_scenes = max(self.peak_scenes, len(self._features))

    def release(self, indices: set[int]) -> None:
        for i in indices:
            self._features.pop(i, None)
            self._images.pop(i, None)

    def features(self, indices: list[int]) -> VisionFeatures:
        return VisionFeatures.cat([self._features[i] for i in indices])

    def target(self, index: int, fo_id: str) -> Target:
        label = self.scenes[index].labels.get(fo_id)
        if label is None:
            return Target.absent((self.mask_size, self.mask_size))
        mask, box = label
        return Target(mask[None].float(), box[None])

    def annotated(self, index: int) -> set[str]:
        return set(self.scenes[index].labels)


def plan(
    pool: ScenePool,
    fo_ids: list[str],
    mates: dict[str, list[str]],
    n_present: int,
    n_absent: int,
    seed: int,
    tag: int,
) -> dict[str, Split]:
    """Compose scenes until every FO has n_present scenes showing it and n_absent without it,
    borrowing other FOs' scenes first; deterministic for (fo_ids, counts, seed, tag)."""
    present_of: dict[str, list[int]] = defaultdict(list)
    first = len(pool)

    def add(target: str, present: bool, s: int) -> int:
        idx = pool.add(target, present, s)
        for f in pool.annotated(idx):
            present_of[f].append(idx)
        return idx

    with bar("compose scene pool", len(fo_ids)) as b:
        for fo in fo_ids:
            k = 0
            while len(present_of[fo]) < n_present:
                add(fo, True, derive_seed(seed, tag, fo, 0, k))
                k += 1
            b.advance(scenes=len(pool))
    splits = {}
    for fo in fo_ids:
        rng = np.random.default_rng(derive_seed(seed, tag, fo, 2, 0))
        free = [
            i
            for i in range(first, len(pool))
            if fo not in pool.scenes[i].labels and fo not in pool.scenes[i].dropped
        ]
        group = set(mates.get(fo, []))
        with_mate = [i for i in free if group & pool.annotated(i)]
        without = [i for i in free if not group & pool.annotated(i)]
        n_mate = min(round(P_MATE_ABSENT * n_absent) if group else 0, len(with_mate))
        absent = _pick(rng, with_mate, n_mate) + _pick(rng, without, n_absent - n_mate)
        k = 0
        while len(absent) < n_absent:
            absent.append(add(fo, False, derive_seed(seed, tag, fo, 1, k)))
            k += 1
        splits[fo] = Split(present_of[fo][:n_present], absent)
    return splits


def _pick(rng: np.random.Generator, items: list[int], n: int) -> list[int]:
    n = max(0, min(n, len(items)))
    return [items[i] for i in sorted(rng.choice(len(items), n, replace=False))] if n else []


# ---------------------------------------------------------------------------------------------
# Training one FO


@dataclass
class TrainState:
    epoch: int = 0  # epochs finished
    best_epoch: int = 0
    best_score: float = -1.0
    best_module: dict[str, Tensor] = field(default_factory=dict)
    history: list[dict[str, Any]] = field(default_factory=list)


def make_optimizer(module: PromptModule, cfg: RegisterConfig, total_steps: int):
    opt = torch.optim.AdamW(module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.schedule == "cosine":
        floor = cfg.min_lr / cfg.lr

        def factor(step: int) -> float:
            t = min(step / max(total_steps, 1), 1.0)
            return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * t))

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    else:
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)
    return opt, sched


def batch_loss(
    seg: Segmenter,
    module: PromptModule,
    pool: ScenePool,
    fo_id: str,
    indices: list[int],
    cfg: RegisterConfig,
) -> tuple[Tensor, dict[str, float], Any]:
    tokens, valid = module.tokens()
    b = len(indices)
    out = seg.forward(pool.features(indices), tokens.expand(b, -1, -1), valid.expand(b, -1))
    targets = [pool.target(i, fo_id) for i in indices]
    terms = sam3_loss(out, targets, OFFICIAL)
    if cfg.loss == "fom":
        w = torch.where(terms["present"], 1.0, cfg.absent_weight)
    else:
        w = torch.ones_like(terms["per_image"])
    loss = (terms["per_image"] * w).sum() / b
    hit = (out.presence.detach() >= 0.5) == terms["present"]
    return loss, {"presence_acc": float(hit.float().mean())}, out


@torch.no_grad()
def validate(
    seg: Segmenter,
    module: PromptModule,
    pool: ScenePool,
    fo_id: str,
    split: Split,
    cfg: RegisterConfig,
) -> dict[str, Any]:
    """Held-out score: mean over scenes of IoU (present) or 1 - accepted (absent), with the
    same post-processing as eval-seg; plus loss, presence accuracy and the five metrics."""
    results, losses, pres = [], [], []
    idx = split.all
    for s in range(0, len(idx), max(cfg.batch, 16)):
        chunk = idx[s : s + max(cfg.batch, 16)]
        loss, info, out = batch_loss(seg, module, pool, fo_id, chunk, cfg)
        losses.append(float(loss.detach()) * len(chunk))
        pres.append(info["presence_acc"] * len(chunk))
        dets = seg.detect(out, out_size=(pool.mask_size, pool.mask_size))
        for i, det in zip(chunk, dets, strict=True):
            label = pool.scenes[i].labels.get(fo_id)
            gt = label[0].float().numpy() >= 0.5 if label is not None else None
            iou = mask_iou(det.mask, gt) if det is not None and gt is not None else 0.0
            results.append(QueryResult(i, fo_id, gt is not None, False, det is not None, iou))
    scores = [(r.iou if r.present else float(not r.accepted)) for r in results]
    m = summarize(results)
    return {
        "score": float(np.mean(scores)),
        "loss": sum(losses) / len(idx),
        "presence_acc": sum(pres) / len(idx),
        **{k: m[k] for k in ("miou", "recall", "precision", "fpr")},
    }


def _save_state(
    path, module, opt, sched, state: TrainState, cfg: RegisterConfig, fo_id: str
) -> None:
    saved = {
        "fo_id": fo_id,
        "config": cfg.training_keys(),
        "module": module.state_dict(),
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "state": asdict(state),
    }
    save_state(path, saved, STATE_KIND, STATE_VERSION)


def _old_state(old: Any) -> dict[str, Any] | None:
    """Version 1 (torch.save, read by the restricted unpickler) holds the same dict."""
    keys = {"fo_id", "config", "module", "optimizer", "scheduler", "state"}
    return old if isinstance(old, dict) and keys <= set(old) else None


def _load_state(path, fo_id: str, cfg: RegisterConfig) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    saved = load_state(path, STATE_KIND, STATE_VERSION, "fomtool registration state", _old_state)
    if not isinstance(saved, dict) or not {"module", "optimizer", "scheduler", "state"} <= set(
        saved
    ):
        raise FomtoolError(f"{path} is a damaged fomtool registration state (keys missing); "
                           "rerun without --resume to start over")  # fmt: skip
    if saved.get("fo_id") != fo_id or saved.get("config") != cfg.training_keys():
        diff = sorted(
            k for k, v in cfg.training_keys().items() if saved.get("config", {}).get(k) != v
        )
        raise FomtoolError(
            f"the saved training state of FO {fo_id!r} was made with other settings "
            f"({', '.join(diff) or 'fo id'}); pass the same flags, or rerun without --resume"
        )
    return saved


def train_fo(
    ws: Workspace,
    seg: Segmenter,
    fo_id: str,
    pool: ScenePool,
    split: Split,
    val_pool: ScenePool,
    val_split: Split,
    cfg: RegisterConfig,
    resume: bool = False,
) -> dict[str, Any]:
    """Learn one FO's memory on the pool, keep the best held-out epoch, write the bank."""
    card = ws.load_card(fo_id)
    start = time.perf_counter()
    with torch.no_grad():
        concept, valid = seg.concept_tokens([card.phrase])
    options = {"affine": cfg.affine, "seed": cfg.seed}
    module = build(cfg.method, concept[0], valid[0], **options).to(seg.device)
    steps_per_epoch = math.ceil(len(split.all) / cfg.batch)
    opt, sched = make_optimizer(module, cfg, cfg.epochs * steps_per_epoch)
    state_path = bank.train_dir(ws, fo_id, cfg.method) / STATE_FILE
    state = TrainState()
    saved = _load_state(state_path, fo_id, cfg) if resume else None
    resumed_from = 0
    if saved is not None:
        module.load_state_dict(saved["module"])
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
        state = TrainState(**saved["state"])
        resumed_from = state.epoch
    if state.epoch == 0 and not state.history:
        v = validate(seg, module, val_pool, fo_id, val_split, cfg)
        state.best_score, state.best_module = v["score"], _cpu_state(module)
        state.history.append({"epoch": 0, **{f"val_{k}": x for k, x in v.items()}})
    total = (cfg.epochs - state.epoch) * steps_per_epoch
    key = zlib.crc32(fo_id.encode())
    with bar(f"register {cfg.method} {fo_id}", total) as b:
        for epoch in range(state.epoch + 1, cfg.epochs + 1):
            rng = np.random.default_rng([cfg.seed, key, epoch])
            order = [split.all[i] for i in rng.permutation(len(split.all))]
            losses, accs = [], []
            module.train()
            for s in range(0, len(order), cfg.batch):
                loss, info, _ = batch_loss(seg, module, pool, fo_id, order[s : s + cfg.batch], cfg)
                _check_finite(loss, module, fo_id, epoch, state.epoch, state_path)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(module.parameters(), cfg.clip)
                opt.step()
                sched.step()
                _check_finite(loss, module, fo_id, epoch, state.epoch, state_path)
                losses.append(float(loss.detach()))
                accs.append(info["presence_acc"])
                b.advance(epoch=epoch, loss=float(np.mean(losses)), pres_acc=float(np.mean(accs)))
            module.eval()
            v = validate(seg, module, val_pool, fo_id, val_split, cfg)
            row = {
                "epoch": epoch,
                "loss": float(np.mean(losses)),
                "presence_acc": float(np.mean(accs)),
            }
            state.history.append({**row, **{f"val_{k}": x for k, x in v.items()}})
            if v["score"] > state.best_score:
                state.best_score, state.best_epoch = v["score"], epoch
                state.best_module = _cpu_state(module)
            state.epoch = epoch
            _save_state(state_path, module, opt, sched, state, cfg, fo_id)
    module.load_state_dict(state.best_module)
    best = next(h for h in state.history if h["epoch"] == state.best_epoch)
    first = state.history[0]
    metrics = {
        "best_epoch": state.best_epoch,
        "val_score": round(state.best_score, 4),
        "val_score_untrained": round(first["val_score"], 4),
        **{k: best.get(k) for k in ("val_miou", "val_recall", "val_precision", "val_fpr",
                                    "val_presence_acc", "val_loss")},
        "train_loss_first_epoch": state.history[1]["loss"] if len(state.history) > 1 else None,
        "train_loss_last_epoch": state.history[-1].get("loss"),
        "history": state.history,
        "scenes": {"present": len(split.present), "absent": len(split.absent),
                   "val_present": len(val_split.present), "val_absent": len(val_split.absent)},
    }  # fmt: skip
    memory = bank.Memory.from_module(module, card, seg, cfg.to_dict(), metrics)
    path = bank.save(ws, memory)
    with contextlib.suppress(OSError):  # the state of a finished FO: nothing to resume
        remove_path(state_path.parent)
    return {
        "fo_id": fo_id,
        "method": cfg.method,
        "best_epoch": state.best_epoch,
        "val_score": round(state.best_score, 4),
        "val_untrained": round(first["val_score"], 4),
        "val_recall": _round(best.get("val_recall")),
        "val_fpr": _round(best.get("val_fpr")),
        "loss_first": _round(metrics["train_loss_first_epoch"]),
        "loss_last": _round(metrics["train_loss_last_epoch"]),
        "resumed_from": resumed_from,
        "seconds": round(time.perf_counter() - start, 2),
        "path": str(path),
    }


def _round(x: float | None) -> float | None:
    return None if x is None else round(float(x), 4)


def _check_finite(loss: Tensor, module: PromptModule, fo_id: str, epoch: int, saved: int,
                  state_path) -> None:
    """Stop a diverging run (NaN/inf loss or weights) before the matcher chokes on it; the
    state saved after the last good epoch stays as it is."""
    if torch.isfinite(loss).all() and all(torch.isfinite(p).all() for p in module.parameters()):
        return
    kept = (f"the state of epoch {saved} stays in {state_path.parent}" if saved
            else "nothing was saved")
    raise FomtoolError(f"register {fo_id}: training diverged in epoch {epoch} (the loss is not"
                       f" finite): lower --lr; {kept}")  # fmt: skip


def _cpu_state(module: PromptModule) -> dict[str, Tensor]:
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}


# ---------------------------------------------------------------------------------------------
# Registering one FO or many


@collective
def register(
    ws: Workspace,
    fo_ids: list[str] | None,
    cfg: RegisterConfig,
    resume: bool = False,
    segmenter: Segmenter | None = None,
    distributed: bool | None = None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Register the given FOs (None: every FO of the workspace) with one shared scene pool.

    Under torchrun the FOs are split across ranks (rank r takes every world-th FO); every
    rank plans the same pool and computes vision only for its own FOs' scenes. Returns
    (totals, per-FO rows); under torchrun the rows of every rank, gathered."""
    cfg.validate()
    check_writable(ws.memory_dir, "memory bank")  # before the vision passes, not after them
    all_ids = ws.fo_ids()
    if not all_ids:
        raise FomtoolError(f"no FOs in {ws.root}; capture one with `fomtool capture --fo ID ...`")
    targets = list(dict.fromkeys(all_ids if fo_ids is None else fo_ids))  # a repeat counts once
    for fo in targets:
        ws.load_card(fo)  # unknown FO -> a clear error
    no_cutouts = [fo for fo in targets if not _has_cutouts(ws, fo)]
    if fo_ids is None:  # --all: every FO that has cutouts, as compose --all
        targets = [fo for fo in targets if fo not in no_cutouts]
        if not targets:
            raise FomtoolError(
                f"no FO in {ws.root} has usable cutouts; run `fomtool cutout --all` first"
            )
    elif no_cutouts:
        from fomtool.data.cutout import no_cutouts_message

        if len(no_cutouts) == 1:
            raise FomtoolError(no_cutouts_message(ws, no_cutouts[0], False))
        raise FomtoolError(
            f"FOs without usable cutouts: {', '.join(no_cutouts)}; run `fomtool cutout --all`"
        )
    rank, world = rank_world()
    if distributed is None:
        distributed = world > 1
    if not distributed:
        rank, world = 0, 1
    start = time.perf_counter()
    seg = segmenter or Segmenter.from_settings(ws.settings["segmenter"])
    # composed at the tower's own input size, so that no resampling blurs the label artwork
    composer = SceneComposer.from_workspace(ws, None, size=seg.pixel_size)
    mates = {fo: composer.group_mates(fo) for fo in targets}

    todo = []
    skipped = []
    for fo in targets:
        if resume and _finished(ws, fo, cfg, seg):
            skipped.append(fo)
        else:
            todo.append(fo)
    mine = todo[rank::world]
    if resume:  # every saved state checked (kind, version, settings) before the vision passes
        for fo in mine:
            _load_state(bank.train_dir(ws, fo, cfg.method) / STATE_FILE, fo, cfg)

    pool, val_pool = ScenePool(seg, composer), ScenePool(seg, composer)
    t0 = time.perf_counter()
    # Planned over every target (finished ones too), so a resumed FO sees the very scenes it
    # started on; composing is cheap, only the scenes of this rank's FOs get a vision pass.
    splits = plan(pool, targets, mates, cfg.present, cfg.absent, cfg.seed, TRAIN_TAG)
    val_splits = plan(val_pool, targets, mates, cfg.val_present, cfg.val_absent, cfg.seed, VAL_TAG)
    plan_seconds = time.perf_counter() - t0
    users = _users({fo: splits[fo] for fo in mine})
    val_users = _users({fo: val_splits[fo] for fo in mine})
    pool.keep_images(set(users))
    val_pool.keep_images(set(val_users))

    rows = []
    vision_seconds = 0.0
    for fo in mine:
        t = time.perf_counter()
        pool.ensure(splits[fo].all)
        val_pool.ensure(val_splits[fo].all)
        vision_seconds += time.perf_counter() - t
        rows.append(train_fo(ws, seg, fo, pool, splits[fo], val_pool, val_splits[fo], cfg, resume))
        pool.release(_done(users, fo))
        val_pool.release(_done(val_users, fo))
    totals = {
        "method": cfg.method,
        "fos": len(rows),
        "skipped_finished": skipped,
        "without_cutouts": no_cutouts if fo_ids is None else [],
        "epochs": cfg.epochs,
        "scenes_planned": len(pool) + len(val_pool),
        "vision_passes": pool.vision_passes + val_pool.vision_passes,
        "vision_passes_one_by_one": sum(len(splits[f].all) + len(val_splits[f].all) for f in mine),
        "features_mb_per_scene": round(pool.scene_bytes / 2**20, 2),
        "features_peak_mb": round(
            (pool.peak_scenes * pool.scene_bytes + val_pool.peak_scenes * val_pool.scene_bytes)
            / 2**20
        ),
        "plan_seconds": round(plan_seconds, 2),
        "vision_seconds": round(vision_seconds, 2),
        "seconds": round(time.perf_counter() - start, 2),
        "backbone": seg.sha256[:12],
        "image_size": seg.image_size,
    }
    if distributed:
        totals, rows = _gather(totals, rows, world)
    # A kept memory that accepted every held-out absent scene has a presence that says
    # "present" whatever it sees: it cannot reject look-alikes, however well it segments.
    totals["accept_every_absent"] = [r["fo_id"] for r in rows if r.get("val_fpr") == 1.0]
    return totals, rows


def _has_cutouts(ws: Workspace, fo_id: str) -> bool:
    from fomtool.data.cutout import usable_cutouts

    return bool(usable_cutouts(ws, fo_id))


def _finished(ws: Workspace, fo_id: str, cfg: RegisterConfig, seg: Segmenter) -> bool:
    """A bank entry learned with the same settings on this backbone, and no unfinished state."""
    path = bank.memory_path(ws, fo_id, cfg.method)
    if not path.is_file() or (bank.train_dir(ws, fo_id, cfg.method) / STATE_FILE).is_file():
        return False
    m = bank.read(path)
    return m.config == cfg.to_dict() and m.backbone_sha256 == seg.sha256


def _users(splits: dict[str, Split]) -> dict[int, list[str]]:
    out: dict[int, list[str]] = defaultdict(list)
    for fo, split in splits.items():
        for i in split.all:
            out[i].append(fo)
    return out


def _done(users: dict[int, list[str]], fo: str) -> set[int]:
    """Scenes whose every user is `fo` or trained before it: their features can go."""
    freed = set()
    for i, fos in users.items():
        if fo in fos:
            fos.remove(fo)
            if not fos:
                freed.add(i)
    return freed


def _gather(totals: dict[str, Any], rows: list[dict[str, Any]], world: int):
    everything = all_gather((totals, rows))  # @collective: barrier, then destroy the group
    all_rows = [r for _, rs in everything for r in rs]
    merged = copy.deepcopy(everything[0][0])
    for key in ("fos", "vision_passes", "vision_passes_one_by_one"):
        merged[key] = sum(t[key] for t, _ in everything)
    merged["seconds"] = max(t["seconds"] for t, _ in everything)
    merged["ranks"] = world
    return merged, all_rows


CONFIG_FIELDS = tuple(f.name for f in fields(RegisterConfig))
