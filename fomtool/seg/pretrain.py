"""Pretraining recipe of the embedded segmenter (`make pretrain`).

A small Sam3Model (`fomtool.seg.config.small_config`) is trained from scratch on scenes
rendered from many random simulated worlds (seeds >= 1000; never seed 0, SYN-30, nor the
held-out evaluation seeds), prompted with category nouns, colour + category phrases and absent
concepts. Like SAM3 it learns to find a concept, not to tell look-alikes of one concept apart:
a phrase's target is every instance it names.

Steps (each resumable, all under runs/pretrain/):
1. render  cache/train_NNNN.npz and cache/eval_NNNN.npz (images, instance-id maps, phrases)
2. train   time-budgeted, cosine lr over the whole budget, bf16 autocast on CPU,
           last.pt every few minutes, curve.jsonl, best/ (by the held-out quality score)
3. export  best/ -> fomtool/seg/builtin/ with MODEL_CARD.md

    python -m fomtool.seg.pretrain --minutes 85            # all three steps, resumes itself
    python -m fomtool.seg.pretrain --export-only           # re-export runs/pretrain/best
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from fomtool.seg.losses import LossWeights, Target, layer_outputs, mask_iou, sam3_loss
from fomtool.seg.sam3 import (
    BUILTIN_DIR,
    ConceptTokenizer,
    Segmenter,
    resolve_device,
)
from fomtool.seg.vocabulary import COLOURS, PATTERN_WORDS, concept_words
from fomtool.workspace import atomic_write_json, atomic_write_text

RUN_DIR = Path("runs/pretrain")
MIN_PIXELS = 12  # instances with fewer visible pixels are dropped from the targets


@dataclass
class Recipe:
    # model: SAM3's heads over the first generation's ViT (frozen) fused with the frozen
    # packaged CNN (fomtool.seg.tower.FusedTower); warm-started from the first generation, so
    # it starts with that model's concept quality. tower "" = a ViT alone (the first
    # generation, from scratch); "efficientnet-lite0" = the CNN alone under a trained neck
    # (run 6: CNN_ONLY)
    image_size: int = 168  # the CNN sees 384 px (32 per cell), the ViT 168: levels 48 .. 6
    tower: str = "vit+efficientnet-lite0"
    model: dict[str, Any] = field(
        default_factory=lambda: {
            "vit_dim": 96, "vit_layers": 4, "dim": 96, "encoder_layers": 2,
            "decoder_layers": 3, "queries": 10, "text_dim": 96, "text_layers": 2,
        }
    )  # fmt: skip
    # data
    train_worlds: tuple[int, int] = (1000, 1150)  # world seeds [lo, hi)
    scenes_per_world: int = 10
    eval_worlds: tuple[int, int] = (5000, 5100)
    eval_scenes_per_world: int = 2
    n_objects: tuple[int, int] = (1, 5)
    absent_frac: float = 0.4
    category_only_frac: float = 0.25  # of present prompts
    colour_near_miss: float = 0.4  # of absent prompts: a colour in the scene, another category
    # Label artwork: the vision features must keep it for a memory to tell look-alikes apart
    # (a probe on the shipped builtin's features tells group mates apart no better than their
    # mean colour: bench/probe_lookalikes.py). With either share > 0 the tokenizer gains the
    # artwork adjectives (PATTERN_WORDS) and prompts may name an instance's artwork.
    pattern_frac: float = 0.5  # of colour + category prompts: "<artwork> <colour> <category>"
    pattern_near_miss: float = 0.5  # of absent prompts: a present colour + category, other artwork
    # Instance contrast: each step also pools the features under every instance of
    # `instance_scenes` scenes of one world and pulls the same object seen in other scenes
    # together, away from everything else there, its group mates included (a supervised
    # contrastive loss, temperature `instance_temperature`). It asks the features directly for
    # what tells look-alikes apart, which no colour + category prompt does.
    instance_weight: float = 0.0
    instance_scenes: int = 8
    instance_temperature: float = 0.1
    # which pooled levels the contrast reads (0 x4, 1 x2, 2 x1): SAM3's fusion encoder and
    # DETR decoder, so presence and the query scores, read only x1
    instance_levels: tuple[int, ...] = (0, 1, 2)
    # Artwork head: a linear classifier of each instance's artwork family (ARTWORK, or none) on
    # the same pooled features, trained beside the model and not part of it. Families recur
    # across worlds (an object's identity, what the contrast asks for, does not), so it asks
    # those levels for artwork in a form that carries over to objects never seen.
    artwork_weight: float = 0.0
    # The third generation (THIRD_GENERATION): the heads read the CNN's stride-16 grid
    # (fomtool.seg.tower.FineTower) while the frozen ViT reads `vit_size` px (0: the heads
    # read the ViT's own grid, generations 1 and 2)
    vit_size: int = 0
    # FOs of only `world_groups` similar groups of each world (0: all 30), so that an object
    # recurs across its world's scenes with its look-alikes beside it: exemplar prompts need
    # another view of the object they name
    world_groups: int = 0
    # Visual exemplar prompts, through SAM3's own geometry encoder: a box around the object
    # in another scene of its world (positive) and, with `exemplar_negative`, a box around a
    # look-alike in that scene (negative); `absent_frac` of them name an object of that
    # scene that is not in this one (mostly a look-alike of one that is)
    exemplar_frac: float = 0.0  # of prompts
    exemplar_negative: float = 0.5
    # optimisation
    minutes: float = 60.0  # training wall-time budget; the lr schedule spans it
    batch_scenes: int = 4
    prompts_per_scene: int = 2
    lr: float = 2e-4  # a fine-tune of trained heads; the fusion starts at zero
    min_lr_frac: float = 0.02
    warmup_steps: int = 200
    weight_decay: float = 0.05
    clip: float = 1.0
    # bf16 autocast: measured 5-10x SLOWER backward than fp32 on this shared 2-core CPU
    # (the notes' 1.4x gain was on an idle machine); enable it where it measures faster
    bf16: bool = False
    aux_weight: float = 1.0  # box/class/presence losses on the earlier decoder layers
    # the official weighted BCE for query scores (pos_weight 10): a first 108-minute run with
    # focal classification (alpha 0.25, gamma 2) left every query's score at 0.23-0.27, so
    # nothing ever passed the 0.5 acceptance even where the mask was right
    weights: LossWeights = field(default_factory=lambda: LossWeights(semantic=5.0))
    seed: int = 1000
    # warm start: initial weights from an exported checkpoint (a fresh optimiser and schedule);
    # its own history (steps, minutes) is recorded and counted in the card
    init_from: str | None = "docs/pretrain/gen1"  # the first generation, as it shipped
    # bookkeeping
    ckpt_every_min: float = 5.0
    eval_every_min: float = 10.0
    quick_eval_scenes: int = 60


# The first embedded model (shipped in fomtool/seg/builtin/): a ViT trained from scratch. Its
# features do not tell look-alikes apart (docs/pretrain/first-generation.md).
FIRST_GENERATION: dict[str, Any] = {
    "image_size": 168, "tower": "", "train_worlds": (1000, 1300), "minutes": 78.0,
    "model": {"vit_dim": 96, "vit_layers": 4, "dim": 96, "encoder_layers": 2,
              "decoder_layers": 3, "queries": 10, "text_dim": 96, "text_layers": 2},
    "absent_frac": 0.25, "colour_near_miss": 0.0, "pattern_frac": 0.0, "pattern_near_miss": 0.0,
    "lr": 4e-4, "init_from": None,
}  # fmt: skip

# The second generation's first attempt (run 6, docs/pretrain/second-generation.md): the CNN
# alone under a trained FPN neck and SAM3's heads from scratch, at 336 px. Presence stayed at
# chance after 68 minutes; kept to reproduce that measurement (`--cnn-only`).
CNN_ONLY: dict[str, Any] = {
    "image_size": 336, "tower": "efficientnet-lite0", "minutes": 68.0, "lr": 4e-4,
    "init_from": None,
    "model": {"dim": 64, "encoder_layers": 2, "decoder_layers": 3, "queries": 10,
              "text_dim": 64, "text_layers": 2},
}  # fmt: skip


# The third generation (docs/pretrain/third-generation.md): SAM3's heads on a 32 x 32 grid of
# the CNN's stride 16 (448 px; the CNN reads 512), the first generation's ViT fused in on that
# grid; concept, artwork and exemplar prompts from the first step, look-alike near misses in
# each; worlds of four similar groups so objects recur across scenes with their look-alikes;
# warm-started from the first generation (the fusion starts at zero). An 8-hour budget, run
# in sittings (`--stop-after`); the lr's cosine spans the whole budget.
THIRD_GENERATION: dict[str, Any] = {
    "image_size": 448, "vit_size": 168, "tower": "vit+efficientnet-lite0",
    "train_worlds": (1000, 1400), "world_groups": 4, "eval_scenes_per_world": 4,
    "exemplar_frac": 0.3, "exemplar_negative": 0.5, "minutes": 480.0,
    "eval_every_min": 20.0, "init_from": "docs/pretrain/gen1",
}  # fmt: skip


# ---------------------------------------------------------------------------------------------
# 1. Rendering the scene cache


def render_world_scenes(
    seed: int, n: int, size: int, n_objects: tuple[int, int], groups: int = 0
) -> list[dict]:
    """n scenes of the random world `seed`: dict(image, ids (H, W) uint8, instances); with
    `groups`, the FOs of that many of its similar groups only."""
    from fomtool.sim import scenes, world

    spec = world.generate_world(seed)
    model = world.build_model(spec)
    rng = np.random.default_rng(seed)
    pool = None
    if groups:
        names = sorted(spec.groups())
        keep = rng.choice(len(names), size=min(groups, len(names)), replace=False)
        pool = [o.id for k in sorted(keep) for o in spec.groups()[names[k]]]
    out = []
    for _ in range(n):
        s = scenes.random_scene(spec, model, rng, size=size, n_objects=n_objects, fo_pool=pool)
        ids = np.zeros(s["image"].shape[:2], np.uint8)
        inst = []
        for obj in s["instances"]:
            m = np.asarray(obj["mask"], bool)
            if m.sum() < MIN_PIXELS:
                continue
            inst.append({k: str(obj[k]) for k in ("fo_id", "phrase", "category", "colour")})
            inst[-1]["pattern"] = pattern_of(spec, obj["fo_id"])
            ids[m & (ids == 0)] = len(inst)
        out.append({"image": s["image"], "ids": ids, "instances": inst})
    return out


def pattern_of(spec: Any, fo_id: str) -> str | None:
    """The artwork adjective of an object of the world (None: no artwork, or not an FO)."""
    try:
        family = spec.get(fo_id).pattern
    except (KeyError, AttributeError, ValueError):
        return None
    return PATTERN_WORDS.get(family) if family else None


def attach_patterns(data: SceneSet, worlds: tuple[int, int], per_world: int) -> None:
    """Fill in the artwork of a cache rendered before it was recorded: shards hold the worlds
    in seed order, `per_world` scenes each, so scene i comes from world lo + i // per_world."""
    from fomtool.sim import world

    if all("pattern" in o for inst in data.instances for o in inst):
        return
    specs: dict[int, Any] = {}
    for i, inst in enumerate(data.instances):
        seed = worlds[0] + i // per_world
        if seed not in specs:
            specs[seed] = world.generate_world(seed)
        for o in inst:
            o.setdefault("pattern", pattern_of(specs[seed], o["fo_id"]))


def render_cache(
    cache: Path, split: str, worlds: tuple[int, int], per_world: int, size: int,
    n_objects: tuple[int, int], worlds_per_shard: int = 20, groups: int = 0,
) -> list[Path]:  # fmt: skip
    """Render shards `<split>_NNNN.npz` of `worlds_per_shard` worlds each; existing shards are
    kept, so an interrupted render resumes."""
    from fomtool.progress import track

    cache.mkdir(parents=True, exist_ok=True)
    starts = list(range(worlds[0], worlds[1], worlds_per_shard))
    shards = []
    for k, lo in enumerate(track(starts, f"render {split}")):
        path = cache / f"{split}_{k:04d}.npz"
        shards.append(path)
        if path.exists():
            continue
        scenes_ = []
        for seed in range(lo, min(lo + worlds_per_shard, worlds[1])):
            scenes_ += render_world_scenes(seed, per_world, size, n_objects, groups)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(
            tmp,
            images=np.stack([s["image"] for s in scenes_]),
            ids=np.stack([s["ids"] for s in scenes_]),
            instances=np.array(json.dumps([s["instances"] for s in scenes_])),
        )
        os.replace(tmp, path)
    return shards


def render_caches(r: Recipe, cache: Path) -> tuple[list[Path], list[Path]]:
    """The recipe's training and held-out shards (rendered where missing)."""
    size, n_obj, g = render_size(r), r.n_objects, r.world_groups
    train = render_cache(cache, "train", r.train_worlds, r.scenes_per_world, size, n_obj, groups=g)
    held_out = render_cache(
        cache, "eval", r.eval_worlds, r.eval_scenes_per_world, size, n_obj, groups=g
    )
    return train, held_out


@dataclass
class SceneSet:
    images: np.ndarray  # (N, S, S, 3) uint8
    ids: np.ndarray  # (N, S, S) uint8, 0 background, k = instance k
    instances: list[list[dict]]
    maps: tuple[np.ndarray, ...] | None = None  # the frozen backbone's maps, fp16 per level

    @classmethod
    def load(cls, shards: list[Path], maps: list[list[Path]] | None = None) -> SceneSet:
        ims, ids, inst = [], [], []
        for p in shards:
            z = np.load(p)
            ims.append(z["images"])
            ids.append(z["ids"])
            inst += json.loads(str(z["instances"]))
        levels = None
        if maps:
            levels = tuple(
                np.concatenate([np.load(m[k], mmap_mode="r") for m in maps])
                for k in range(len(maps[0]))
            )
        return cls(np.concatenate(ims), np.concatenate(ids), inst, levels)

    def __len__(self) -> int:
        return len(self.images)

    def pixels(self, i: int) -> np.ndarray:
        """Visible pixels of each instance of scene i (index 0: background)."""
        if not hasattr(self, "_pixels"):
            self._pixels: dict[int, np.ndarray] = {}
        if i not in self._pixels:
            n = len(self.instances[i]) + 1
            self._pixels[i] = np.bincount(self.ids[i].ravel(), minlength=n)
        return self._pixels[i]


# ---------------------------------------------------------------------------------------------
# Prompts: what a phrase names in a scene


ARTWORK = tuple(PATTERN_WORDS.values())


def concept_of(phrase: str) -> tuple[str | None, str, str | None]:
    """(colour or None, category, artwork or None) of a prompt phrase."""
    words = phrase.split()
    colour = next((w for w in words if w in COLOURS), None)
    artwork = next((w for w in words[:-1] if w in ARTWORK), None)
    return colour, words[-1], artwork


def matching(instances: list[dict], phrase: str) -> list[int]:
    """1-based instance ids a phrase names: same category, and same colour and artwork if it
    names them."""
    colour, category, artwork = concept_of(phrase)
    return [
        i + 1
        for i, o in enumerate(instances)
        if o["category"] == category
        and (colour is None or o["colour"] == colour)
        and (artwork is None or o.get("pattern") == artwork)
    ]


def sample_prompt(instances: list[dict], rng: np.random.Generator, r: Recipe) -> str:
    """A training phrase: a present concept, or an absent one (mostly a near miss)."""
    cats = sorted({o["category"] for o in instances})
    all_cats = sorted(set(cats) | set(_categories()))
    if instances and rng.random() >= r.absent_frac:
        o = instances[int(rng.integers(len(instances)))]
        if rng.random() < r.category_only_frac:
            return o["category"]
        if r.pattern_frac and o.get("pattern") and rng.random() < r.pattern_frac:
            return f"{o['pattern']} {o['colour']} {o['category']}"
        return f"{o['colour']} {o['category']}"
    if r.pattern_near_miss and instances and rng.random() < r.pattern_near_miss:
        # the scene's own colour + category with artwork none of its instances wears
        o = instances[int(rng.integers(len(instances)))]
        others = [
            w for w in ARTWORK if not matching(instances, f"{w} {o['colour']} {o['category']}")
        ]
        if others:
            return f"{rng.choice(others)} {o['colour']} {o['category']}"
    colours = sorted({o["colour"] for o in instances})
    for _ in range(20):
        u = rng.random()
        if colours and u < r.colour_near_miss:  # a present colour on another category
            phrase = f"{rng.choice(colours)} {rng.choice(all_cats)}"
        elif cats and u < r.colour_near_miss + 0.7 * (1 - r.colour_near_miss):
            # a present category in another colour
            phrase = f"{rng.choice(COLOURS)} {rng.choice(cats)}"
        elif rng.random() < 0.8:
            phrase = f"{rng.choice(COLOURS)} {rng.choice(all_cats)}"
        else:
            phrase = str(rng.choice(all_cats))
        if not matching(instances, phrase):
            return phrase
    return str(rng.choice(all_cats))  # pragma: no cover - a scene holding every concept


def _categories() -> list[str]:
    """Every object category a scene can hold (FOs and distractors)."""
    try:
        from fomtool.sim.world import DISTRACTOR_CATEGORIES, FO_CATEGORIES
    except ImportError:
        from fomtool.workspace import CATEGORIES as FO_CATEGORIES

        DISTRACTOR_CATEGORIES = ()
    return [*FO_CATEGORIES, *DISTRACTOR_CATEGORIES]


def target_for(ids: np.ndarray, instances: list[dict], phrase: str) -> Target:
    hits = matching(instances, phrase)
    if not hits:
        return Target.absent(ids.shape)
    masks = torch.from_numpy(np.stack([ids == k for k in hits])).float()
    return Target(masks)


# ---------------------------------------------------------------------------------------------
# 2. Training


def build_segmenter(r: Recipe) -> Segmenter:
    from transformers import Sam3Model

    from fomtool.seg.config import embedded_config, small_config

    words = concept_words(uses_patterns(r), visual=r.exemplar_frac > 0)
    tok = ConceptTokenizer.build_word_level(words)
    torch.manual_seed(r.seed)
    if r.tower.startswith("vit+"):  # the first generation's ViT, fused with a frozen CNN
        from fomtool.seg.tower import attach

        vit_size = r.vit_size or None
        model = Sam3Model(small_config(tok.vocab_size, image_size=r.image_size,
                                       vit_image_size=vit_size, **r.model))  # fmt: skip
        spec = {"backbone": r.tower[4:], "dim": r.model["dim"], "fused_with_vit": True}
        attach(model, {**spec, **({"vit_size": r.vit_size} if r.vit_size else {})})
    elif r.tower:
        model = Sam3Model(embedded_config(tok.vocab_size, image_size=r.image_size, **r.model))
        from fomtool.seg.tower import attach

        attach(model, {"backbone": r.tower, "dim": r.model["dim"]})
    else:
        model = Sam3Model(small_config(tok.vocab_size, image_size=r.image_size, **r.model))
    model.to(resolve_device("auto"))  # the same recipe runs on a GPU where there is one
    return Segmenter(model, tok, r.image_size, sha256="untrained")


def render_size(r: Recipe) -> int:
    """The side the scene cache is rendered at: the tower's input (no resampling later)."""
    from fomtool.seg.tower import FUSED_PX_PER_CELL, PX_PER_CELL

    if not r.tower:
        return r.image_size
    if r.vit_size:  # the third generation: the CNN's stride 16 is the heads' grid
        return r.image_size // 14 * PX_PER_CELL
    return r.image_size // 14 * (FUSED_PX_PER_CELL if r.tower.startswith("vit+") else PX_PER_CELL)


def map_cache(seg: Segmenter, shards: list[Path], batch: int = 16) -> list[list[Path]]:
    """The frozen tower parts' maps of every cached scene (`tower.map_names`), fp16, one `.npy`
    per shard and map beside the shard (memory-mapped when loaded); existing ones are kept
    (resumable). Maps of a frozen ViT carry its weights' digest in their name."""
    from fomtool.progress import track

    tag = ""
    if hasattr(seg.tower, "vit"):
        tag = "-" + module_digest(seg.tower.vit)[:10]
    names = [n + (tag if n.startswith("vit") else "") for n in seg.tower.map_names]
    out = []
    for shard in track(shards, "frozen maps"):
        paths = [shard.with_suffix(f".{n}.npy") for n in names]
        out.append(paths)
        if all(p.exists() for p in paths):
            continue
        images = np.load(shard)["images"]
        levels: list[list[np.ndarray]] = [[] for _ in names]
        for lo in range(0, len(images), batch):
            maps = seg.tower.frozen_maps(seg.preprocess(list(images[lo : lo + batch])))
            for k, m in enumerate(maps):
                levels[k].append(m.half().cpu().numpy())
        for p, chunks in zip(paths, levels, strict=True):
            tmp = p.with_suffix(f".{os.getpid()}.tmp.npy")  # a second process may race us
            np.save(tmp, np.concatenate(chunks))
            os.replace(tmp, p)
    return out


def module_digest(module: torch.nn.Module) -> str:
    """sha256 of a module's weights (names, shapes and values)."""
    import hashlib

    h = hashlib.sha256()
    for k, v in sorted(module.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def uses_patterns(r: Recipe) -> bool:
    return r.pattern_frac > 0 or r.pattern_near_miss > 0


def warm_start(seg: Segmenter, source: Path) -> dict[str, Any]:
    """Load an exported checkpoint's weights into the recipe's model (same config; the same
    vocabulary, or one that only adds words after the checkpoint's: their embeddings start at
    the mean of the known ones). Else a clear error; returns the source's recorded history."""
    from safetensors.torch import load_file

    ours = seg.tokenizer.tok.get_vocab()
    theirs = json.loads((source / "tokenizer.json").read_text())["model"]["vocab"]
    if any(ours.get(w) != i for w, i in theirs.items()):
        raise SystemExit(f"{source}: its vocabulary differs from the recipe's; cannot warm-start")
    weights = load_file(str(source / "model.safetensors"))
    own = seg.model.state_dict()
    if seg.tower is not None and hasattr(seg.tower, "vit"):
        # a first-generation source into a fused tower: its whole vision encoder is the ViT
        # side; the fusion convolutions keep their zero start
        prefix = "vision_encoder."
        for k in [k for k in weights if k.startswith(prefix)]:
            fused = prefix + "vit." + k[len(prefix) :]
            if fused in own:
                weights[fused] = weights.pop(k)
        weights.update({k: v for k, v in own.items() if k.startswith("vision_encoder.fuse.")
                        and k not in weights})  # fmt: skip
    for k, v in weights.items():
        if k in own and v.shape != own[k].shape and v.shape[0] == len(theirs) < own[k].shape[0]:
            grown = v.mean(0, keepdim=True).repeat(own[k].shape[0], *([1] * (v.ndim - 1)))
            grown[: len(theirs)] = v
            weights[k] = grown
    # a CNN tower's backbone ships in its package, not in the checkpoint
    weights.update({k: v for k, v in own.items() if k.startswith("vision_encoder.backbone.")})
    seg.model.load_state_dict(weights, strict=True)
    meta = json.loads((source / "fomtool.json").read_text())
    print(f"warm start from {source} ({meta.get('step')} steps, {meta.get('minutes')} min)")
    return meta


def source_history(r: Recipe) -> dict[str, Any] | None:
    """What the warm-start checkpoint had already been trained for (None: from scratch)."""
    from fomtool.seg.sam3 import checkpoint_sha256

    if not r.init_from:
        return None
    meta = json.loads((Path(r.init_from) / "fomtool.json").read_text())
    prior = meta.get("history") or {"steps": meta.get("step", 0), "minutes": meta.get("minutes", 0)}
    training = Path(r.init_from) / "training.json"
    if "history" not in meta and "step" not in meta and training.exists():
        # a run's best/ (not exported): its own steps plus what it was warm-started from
        t = json.loads(training.read_text())
        before = t.get("prior") or {"steps": 0, "minutes": 0.0}
        prior = {"steps": before["steps"] + t["step"], "minutes": before["minutes"] + t["minutes"]}
    return {"from": r.init_from, "steps": prior["steps"], "minutes": prior["minutes"],
            "sha256": checkpoint_sha256(Path(r.init_from))}  # fmt: skip


def lr_at(step: int, progress: float, r: Recipe) -> float:
    """Linear warm-up, then a cosine over the whole time budget down to min_lr_frac."""
    warm = min(1.0, (step + 1) / r.warmup_steps)
    cos = 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
    return r.lr * warm * (r.min_lr_frac + (1 - r.min_lr_frac) * cos)


def make_batch(data: SceneSet, seg: Segmenter, rng: np.random.Generator, r: Recipe) -> Batch:
    idx = list(rng.integers(len(data), size=r.batch_scenes))
    images, flips, scene_of, prompts, targets = [], [], [], [], []
    views: list[int] = []  # the scenes exemplar boxes lie on
    for j, i in enumerate(idx):
        if data.maps is None:
            im, ids = augment(data.images[i], data.ids[i], rng)
            images.append(im)
        else:  # cached backbone maps: a flip of the maps stands in for a flip of the image
            flips.append(bool(rng.random() < 0.5))
            ids = np.ascontiguousarray(data.ids[i][:, ::-1] if flips[-1] else data.ids[i])
        for _ in range(r.prompts_per_scene):
            ex = None
            if r.exemplar_frac and rng.random() < r.exemplar_frac:
                ex = sample_exemplar(data, int(i), rng, r.scenes_per_world,
                                     rng.random() < r.absent_frac,
                                     rng.random() < r.exemplar_negative)  # fmt: skip
            scene_of.append(j)
            if ex is None:
                phrase = sample_prompt(data.instances[i], rng, r)
                prompts.append(phrase)
                targets.append(target_for(ids, data.instances[i], phrase))
                continue
            view, boxes, labels, named, _ = ex
            if view not in views:  # the exemplar's scene rides along after the batch, unflipped
                views.append(view)
            prompts.append(Exemplar(r.batch_scenes + views.index(view), boxes, labels))
            hit = [k for k, o in enumerate(data.instances[i], 1) if o["fo_id"] == named]
            targets.append(Target(torch.from_numpy(np.stack([ids == k for k in hit])).float())
                           if hit else Target.absent(ids.shape))  # fmt: skip
    idx += views
    flips += [False] * len(views)
    if data.maps is None:
        images += [data.images[v] for v in views]
        return Batch(seg.preprocess(images), scene_of, prompts, targets)
    maps = []
    for level in data.maps:
        m = torch.from_numpy(np.stack([level[i] for i in idx]).astype(np.float32))
        flip = torch.tensor(flips)[:, None, None, None]
        maps.append(torch.where(flip, m.flip(-1), m).to(seg.device))
    return Batch(tuple(maps), scene_of, prompts, targets)


@dataclass
class Exemplar:
    """A visual exemplar prompt: boxes (K, 4) xyxy normalised on scene `view` of the batch,
    labels (K,) 1 positive, 0 negative, -10 padding."""

    view: int
    boxes: np.ndarray
    labels: np.ndarray


@dataclass
class Batch:
    inputs: torch.Tensor | tuple  # pixels, or the cached frozen maps, of every scene used
    scene_of: list[int]  # per prompt: the scene it searches
    prompts: list[str | Exemplar]
    targets: list[Target]


EXEMPLAR_PIXELS = 64  # an exemplar box is drawn only around an object at least this visible


def lookalike(a: dict, b: dict) -> bool:
    """Two instances of one similar group: same category and colour, different objects."""
    same = a["category"] == b["category"] and a["colour"] == b["colour"]
    return same and a["fo_id"] != b["fo_id"]


def sample_exemplar(
    data: SceneSet, i: int, rng: np.random.Generator, per_world: int, absent: bool,
    negative: bool,
) -> tuple[int, np.ndarray, np.ndarray, str | None, dict] | None:  # fmt: skip
    """An exemplar prompt for scene i from another scene of its world: (that scene, boxes
    (2, 4), labels (2,), the object it names in scene i or None when `absent`, the instance
    the positive box shows). Present: an
    object of scene i as seen in the other scene. Absent: an object of the other scene that
    scene i does not hold, a look-alike of one it holds where there is one (7 in 10). With
    `negative`, a look-alike's box in the exemplar's scene is added as a negative. None when
    the world offers no such view."""
    w0 = i // per_world * per_world
    here = data.instances[i]
    names = {o["fo_id"] for o in here}
    views = [
        (j, k) for j in range(w0, min(w0 + per_world, len(data))) if j != i
        for k in range(1, len(data.instances[j]) + 1) if data.pixels(j)[k] >= EXEMPLAR_PIXELS
    ]  # fmt: skip

    def obj(v: tuple[int, int]) -> dict:
        return data.instances[v[0]][v[1] - 1]

    if absent:
        views = [v for v in views if obj(v)["fo_id"] not in names]
        near = [v for v in views if any(lookalike(obj(v), o) for o in here)]
        views = near if near and rng.random() < 0.7 else views
    else:
        views = [v for v in views if obj(v)["fo_id"] in names]
    if not views:
        return None
    j, k = views[int(rng.integers(len(views)))]
    o = obj((j, k))
    boxes = np.zeros((2, 4), np.float32)
    labels = np.array([1, -10])
    boxes[0] = box_of(data.ids[j] == k)
    mates = [
        m for m, p in enumerate(data.instances[j], 1)
        if lookalike(p, o) and data.pixels(j)[m] >= EXEMPLAR_PIXELS
    ]  # fmt: skip
    if negative and mates:
        boxes[1] = box_of(data.ids[j] == mates[int(rng.integers(len(mates)))])
        labels[1] = 0
    return j, boxes, labels, None if absent else o["fo_id"], o


def box_of(mask: np.ndarray) -> np.ndarray:
    """The tight xyxy box of a mask, normalised to [0, 1] (pixel edges)."""
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    return np.array([xs.min() / w, ys.min() / h, (xs.max() + 1) / w, (ys.max() + 1) / h],
                    np.float32)  # fmt: skip


def prompt_tokens(
    seg: Segmenter, vis: Any, prompts: list[str | Exemplar]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Tokens of a batch of phrase and exemplar prompts, one row each; phrase rows are padded
    (invalid tokens) to the exemplar rows' length."""
    text = [p for p in prompts if isinstance(p, str)]
    shown = [p for p in prompts if isinstance(p, Exemplar)]
    rows: list[tuple[torch.Tensor, torch.Tensor]] = []
    if text:
        rows += list(zip(*seg.concept_tokens(text), strict=True))
    if shown:
        boxes = torch.from_numpy(np.stack([p.boxes for p in shown]))
        labels = torch.from_numpy(np.stack([p.labels for p in shown]))
        tokens, valid = seg.exemplar_tokens(vis.select([p.view for p in shown]), boxes, labels)
        rows += list(zip(tokens, valid, strict=True))
    length = max(t.shape[0] for t, _ in rows)
    order = [i for i, p in enumerate(prompts) if isinstance(p, str)]
    order += [i for i, p in enumerate(prompts) if isinstance(p, Exemplar)]
    out_t, out_v = [None] * len(prompts), [None] * len(prompts)
    for i, (t, v) in zip(order, rows, strict=True):
        pad = length - t.shape[0]
        out_t[i] = F.pad(t, (0, 0, 0, pad))
        out_v[i] = F.pad(v, (0, pad), value=False)
    return torch.stack(out_t), torch.stack(out_v)


def augment(
    image: np.ndarray, ids: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A random horizontal flip and brightness gain (brightness only: hue is the concept)."""
    if rng.random() < 0.5:
        image, ids = image[:, ::-1], ids[:, ::-1]
    gain = rng.uniform(0.85, 1.15)
    return np.clip(image.astype(np.float32) * gain, 0, 255).astype(np.uint8), ids


def instance_batch(
    data: SceneSet, seg: Segmenter, rng: np.random.Generator, r: Recipe
) -> tuple[torch.Tensor, torch.Tensor, list[int], list[str]]:
    """Up to `instance_scenes` augmented scenes of one random world (pixels, or with cached
    maps those maps, unflipped), and every instance's mask, scene, object id and artwork (None:
    none): the same object recurs across scenes, its mates beside it."""
    worlds = len(data) // r.scenes_per_world
    first = int(rng.integers(worlds)) * r.scenes_per_world
    picked = rng.permutation(r.scenes_per_world)[: r.instance_scenes]
    images, masks, scene_of, labels, artwork = [], [], [], [], []
    for j, i in enumerate(first + picked):
        if data.maps is None:
            im, ids = augment(data.images[i], data.ids[i], rng)
            images.append(im)
        else:
            ids = data.ids[i]
        for k, o in enumerate(data.instances[i], start=1):
            m = ids == k
            if m.sum() >= MIN_PIXELS:
                masks.append(m)
                scene_of.append(j)
                labels.append(o["fo_id"])
                artwork.append(o.get("pattern"))
    stacked = torch.from_numpy(np.stack(masks)) if masks else torch.zeros(0, *ids.shape, dtype=bool)
    if data.maps is not None:
        scenes = list(first + picked)
        maps = tuple(
            torch.from_numpy(np.stack([level[i] for i in scenes]).astype(np.float32)).to(seg.device)
            for level in data.maps
        )
        return maps, stacked, scene_of, labels, artwork
    return seg.preprocess(images), stacked, scene_of, labels, artwork


def instance_loss(z: torch.Tensor, labels: list[str], temperature: float) -> torch.Tensor:
    """Supervised contrastive loss (Khosla et al. 2020) over L2-normalised features: for each
    instance with another view of its object, -log of its views' share of the similarity mass
    (itself excluded). Zero when no object recurs."""
    if len(labels) < 2:
        return z.sum() * 0.0
    z = F.normalize(z.float(), dim=1)
    names = {n: i for i, n in enumerate(dict.fromkeys(labels))}
    y = torch.tensor([names[n] for n in labels], device=z.device)
    eye = torch.eye(len(y), dtype=torch.bool, device=z.device)
    pos = (y[:, None] == y[None, :]) & ~eye
    anchors = pos.any(1)
    if not anchors.any():
        return z.sum() * 0.0
    logits = (z @ z.T / temperature).masked_fill(eye, float("-inf"))
    log_prob = logits - logits.logsumexp(1, keepdim=True)
    per_anchor = -(log_prob.masked_fill(~pos, 0).sum(1) / pos.sum(1).clamp_min(1))
    return per_anchor[anchors].mean()


def artwork_loss(z: torch.Tensor, artwork: list[str | None], head: torch.nn.Module) -> torch.Tensor:
    """Cross-entropy of the artwork head over the pooled instance features (class
    len(ARTWORK): no artwork)."""
    y = torch.tensor([ARTWORK.index(a) if a else len(ARTWORK) for a in artwork], device=z.device)
    return F.cross_entropy(head(z.float()), y)


def artwork_head(r: Recipe) -> torch.nn.Module:
    return torch.nn.Linear(r.model["dim"] * len(r.instance_levels), len(ARTWORK) + 1)


def vision_of(seg: Segmenter, inputs: torch.Tensor | tuple) -> Any:
    """The FPN features of a batch: from pixels, or from cached backbone maps (a tuple)."""
    if isinstance(inputs, tuple):
        from fomtool.seg.sam3 import VisionFeatures

        v = seg.tower.from_maps(inputs)
        pos = tuple(p[:1] for p in v.fpn_position_encoding)
        return VisionFeatures(tuple(v.fpn_hidden_states), pos)
    return seg.vision(inputs)


def train_step(
    seg: Segmenter, batch: Batch, r: Recipe, instances: tuple | None = None,
    head: torch.nn.Module | None = None,
) -> dict[str, float]:  # fmt: skip
    targets = batch.targets
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=r.bf16 and seg.device.type == "cpu"):
        scenes = vision_of(seg, batch.inputs)
        tokens, valid = prompt_tokens(seg, scenes, batch.prompts)
        out = seg.forward(scenes.select(batch.scene_of), tokens, valid)
        contrast = instances is not None and len(instances[3]) >= 2
        if contrast:
            inst_pixels, masks, inst_scene, labels, artwork = instances
            pooled = vision_of(seg, inst_pixels).mask_pooled(masks, inst_scene)
            d = pooled.shape[1] // 3
            z = torch.cat([pooled[:, k * d : (k + 1) * d] for k in r.instance_levels], 1)
    terms = sam3_loss(out, targets, r.weights)
    loss = terms["loss"]
    for layer in layer_outputs(out):
        loss = loss + r.aux_weight * sam3_loss(layer, targets, r.weights)["loss"]
    if contrast:
        terms["instance"] = instance_loss(z, labels, r.instance_temperature)
        loss = loss + r.instance_weight * terms["instance"]
    if contrast and head is not None:
        terms["artwork"] = artwork_loss(z, artwork, head)
        loss = loss + r.artwork_weight * terms["artwork"]
    loss.backward()
    logs = {k: float(v.detach()) for k, v in terms.items() if v.ndim == 0}
    logs["total"] = float(loss.detach())
    return logs


def train(
    r: Recipe, run: Path = RUN_DIR, resume: bool = True, stop_after: float | None = None
) -> dict[str, Any]:
    """Train until the budget is spent, or until `stop_after` minutes (a pause: last.pt is
    written and a later call resumes, possibly with another data recipe)."""
    # 1 thread: on the shared 2-core machine (load ~6) a step took 2.5 s on 1 thread and
    # 7-14 s on 2; set FOMTOOL_THREADS on an idle or bigger machine
    torch.set_num_threads(int(os.environ.get("FOMTOOL_THREADS", "1")))
    cache = run / "cache"
    train_shards, eval_shards = render_caches(r, cache)
    seg = build_segmenter(r)
    last = run / "last.pt"
    ck = load_last(last) if resume and last.exists() else None
    # the weights first: a frozen ViT's cached maps are those of the weights it starts from
    if ck is not None:
        seg.model.load_state_dict(ck["model"])
    elif r.init_from:
        warm_start(seg, Path(r.init_from))
    maps = map_cache(seg, train_shards) if seg.tower is not None else None
    data, held_out = SceneSet.load(train_shards, maps), SceneSet.load(eval_shards)
    if uses_patterns(r):
        attach_patterns(data, r.train_worlds, r.scenes_per_world)
        attach_patterns(held_out, r.eval_worlds, r.eval_scenes_per_world)
    print(f"data: {len(data)} training scenes, {len(held_out)} held-out scenes", flush=True)

    seg.model.train().requires_grad_(True)
    if seg.tower is not None:
        for m in seg.tower.frozen():  # frozen: only the neck (or fusion) and the heads learn
            m.requires_grad_(False)
    params = [(n, p) for n, p in seg.model.named_parameters() if p.requires_grad]
    decay = [p for n, p in params if p.ndim >= 2 and "embed" not in n]
    other = [p for n, p in params if not (p.ndim >= 2 and "embed" not in n)]
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": r.weight_decay}, {"params": other, "weight_decay": 0}],
        lr=r.lr,
    )
    state = {"step": 0, "elapsed": 0.0, "best_score": -1.0, "best_step": -1, "evals": []}
    # the artwork head trains beside the model with its own optimiser (a run may add it later)
    head = head_opt = None
    if r.artwork_weight > 0:
        head = artwork_head(r).to(seg.device)
        head_opt = torch.optim.AdamW(head.parameters(), lr=r.lr, weight_decay=0.0)
        if ck is not None and "artwork_head" in ck:
            head.load_state_dict(ck["artwork_head"]["model"])
            head_opt.load_state_dict(ck["artwork_head"]["opt"])
    if ck is not None:
        opt.load_state_dict(ck["opt"])
        state = ck["state"]
        print(f"resumed at step {state['step']}, {state['elapsed'] / 60:.1f} min", flush=True)
    record_phase(state, r, run)
    if "prior" not in state:  # kept in last.pt: the export may overwrite the source
        state["prior"] = source_history(r)
    prior = state["prior"]
    # a warm start draws other batches than the run it continues
    rng = np.random.default_rng(r.seed + state["step"] + (prior["steps"] if prior else 0))
    budget = r.minutes * 60
    curve = run / "curve.jsonl"
    if state["step"] == 0 and not state["evals"]:  # where the warm start begins, on the curve
        log_eval(seg, held_out, r, state, curve, r.quick_eval_scenes)
    t_ckpt = t_eval = time.time()
    t0, e0 = time.time(), state["elapsed"]
    running: dict[str, float] = {}
    stop = min(budget, (stop_after or r.minutes) * 60)
    while state["elapsed"] < stop:
        progress = state["elapsed"] / budget
        for o in (opt, head_opt) if head_opt else (opt,):
            for g in o.param_groups:
                g["lr"] = lr_at(state["step"], progress, r)
        seg.model.train()
        wants = r.instance_weight > 0 or r.artwork_weight > 0
        inst = instance_batch(data, seg, rng, r) if wants else None
        logs = train_step(seg, make_batch(data, seg, rng, r), r, inst, head)
        torch.nn.utils.clip_grad_norm_(seg.model.parameters(), r.clip)
        opt.step()
        opt.zero_grad(set_to_none=True)
        if head_opt:
            head_opt.step()
            head_opt.zero_grad(set_to_none=True)
        state["step"] += 1
        state["elapsed"] = e0 + time.time() - t0
        for k, v in logs.items():
            running[k] = 0.98 * running.get(k, v) + 0.02 * v
        if state["step"] % 50 == 0:
            rec = {"step": state["step"], "minutes": round(state["elapsed"] / 60, 2)}
            rec["lr"] = opt.param_groups[0]["lr"]
            rec.update({k: round(v, 4) for k, v in running.items()})
            with open(curve, "a") as f:
                f.write(json.dumps(rec) + "\n")
            print(json.dumps(rec), flush=True)
        done = state["elapsed"] >= budget
        if done or time.time() - t_eval > r.eval_every_min * 60:
            n = len(held_out) if done else r.quick_eval_scenes
            metrics = log_eval(seg, held_out, r, state, curve, n)
            # the end of the schedule ships (evaluated on every held-out scene); until then
            # best/ holds the best quick-evaluated model, in case the run is cut short
            if done or metrics["score"] >= state["best_score"]:
                state["best_score"], state["best_step"] = metrics["score"], state["step"]
                save_best(seg, run / "best", r, state, metrics)
            t_eval = time.time()
            # the held-out pass is not training time
            t0, e0 = time.time(), state["elapsed"]
        paused = state["elapsed"] >= stop
        if done or paused or time.time() - t_ckpt > r.ckpt_every_min * 60:
            extra = None
            if head is not None:
                extra = {"artwork_head": {"model": head.state_dict(), "opt": head_opt.state_dict()}}
            save_last(seg, opt, state, last, extra)
            t_ckpt = time.time()
    return state


def log_eval(
    seg: Segmenter, held_out: SceneSet, r: Recipe, state: dict, curve: Path, n: int
) -> dict[str, float]:
    """The held-out measures of the model as it is, on `n` scenes, into the curve and state."""
    metrics = evaluate(seg, held_out, limit=n)
    if uses_patterns(r):
        metrics["artwork_auc"] = artwork_auc(seg, held_out, limit=n)
    if r.exemplar_frac:
        metrics.update(exemplar_auc(seg, held_out, r.eval_scenes_per_world, limit=n))
    rec = {"step": state["step"], "minutes": round(state["elapsed"] / 60, 2), "eval": metrics}
    state["evals"].append(rec)
    with open(curve, "a") as f:
        f.write(json.dumps(rec) + "\n")
    print(json.dumps(rec), flush=True)
    return metrics


PHASE_KEYS = (
    "absent_frac", "colour_near_miss", "category_only_frac", "pattern_frac", "pattern_near_miss",
    "instance_weight", "instance_scenes", "instance_temperature", "instance_levels",
    "artwork_weight", "weights", "lr",
)  # fmt: skip


def record_phase(state: dict, r: Recipe, run: Path) -> None:
    """Note in the state (and so in the card) each stretch of a run trained under other data
    or loss settings; a run paused and resumed with new settings gets a new phase."""
    now = {k: v for k, v in _jsonable(r).items() if k in PHASE_KEYS}
    phases = state.setdefault("phases", [])
    # a key missing from a phase or an old recipe.json is newer than they are: at its default
    default = _jsonable(Recipe())
    if not phases and state["step"] > 0 and (run / "recipe.json").exists():
        # a run from before phases were recorded: its recipe.json holds what it began with
        old = json.loads((run / "recipe.json").read_text())
        phases.append(
            {"step": 0, "minutes": 0.0, **{k: old.get(k, default[k]) for k in PHASE_KEYS}}
        )
    if not phases or {k: phases[-1].get(k, default[k]) for k in PHASE_KEYS} != now:
        phases.append({"step": state["step"], "minutes": round(state["elapsed"] / 60, 2), **now})
    atomic_write_json(run / "recipe.json", _jsonable(r))


# A run's last.pt: safetensors + JSON (fomtool.checkpoint), never a pickle. Version 1 was a
# torch.save file: it is read without unpickling code and converted in place once.
LAST_KIND, LAST_VERSION = "fomtool-pretrain", 2
OLD_LAST_KIND = "fomtool.pretrain.last"


def save_last(
    seg: Segmenter, opt: torch.optim.Optimizer, state: dict, path: Path, extra: dict | None = None
) -> None:
    from fomtool.checkpoint import save_state

    ck = {"model": seg.model.state_dict(), "opt": opt.state_dict(), "state": state}
    save_state(path, {**ck, **(extra or {})}, LAST_KIND, LAST_VERSION)


def load_last(path: Path) -> dict[str, Any]:
    """A run's last.pt, its kind and version checked before anything else is read."""
    from fomtool.checkpoint import load_state
    from fomtool.errors import FomtoolError

    ck = load_state(path, LAST_KIND, LAST_VERSION, "fomtool pretraining checkpoint", _old_last)
    if not isinstance(ck, dict) or "model" not in ck:
        raise FomtoolError(f"{path}: not a fomtool pretraining checkpoint (no model weights)")
    return ck


def _old_last(old: Any) -> dict[str, Any] | None:
    """A version-1 (torch.save) last.pt as this version's state; None: not one."""
    if not isinstance(old, dict) or "model" not in old:
        return None
    if old.get("kind", OLD_LAST_KIND) != OLD_LAST_KIND:
        return None
    return {k: v for k, v in old.items() if k not in ("kind", "version")}


def save_best(seg: Segmenter, path: Path, r: Recipe, state: dict, metrics: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    seg.model.eval()
    seg.save(tmp)
    info = {"recipe": _jsonable(r), "step": state["step"], "minutes": state["elapsed"] / 60,
            "metrics": metrics, "prior": state.get("prior"),
            "phases": state.get("phases", [])}  # fmt: skip
    atomic_write_json(tmp / "training.json", info)
    shutil.rmtree(path, ignore_errors=True)
    os.replace(tmp, path)


def _jsonable(r: Recipe) -> dict:
    d = dataclasses.asdict(r)
    return json.loads(json.dumps(d, default=str))


# ---------------------------------------------------------------------------------------------
# Evaluation: the quality bar


@torch.no_grad()
def evaluate(
    seg: Segmenter, data: SceneSet, limit: int | None = None, threshold: float = 0.5,
    batch: int = 8,
) -> dict[str, float]:  # fmt: skip
    """Colour + category prompts on held-out scenes: every present concept of a scene, and one
    absent near-miss concept per scene.

    best_query_recall: share of present prompts where some query's mask has IoU >= 0.5 with a
      named instance, ignoring scores; recall: the top accepted mask has IoU >= 0.5;
    precision: correct top-1 acceptances / prompts with an acceptance (absent ones included);
    presence_auc: presence score ranks present above absent prompts."""
    seg.model.eval()
    rng = np.random.default_rng(0)
    n = len(data) if limit is None else min(limit, len(data))
    rows = []  # (present, best_iou, accepted, top_iou, presence)
    for lo in range(0, n, batch):
        idx = list(range(lo, min(lo + batch, n)))
        vis = seg.vision(seg.preprocess([data.images[i] for i in idx]))
        scene_of, phrases, gts = [], [], []
        for j, i in enumerate(idx):
            inst = data.instances[i]
            concepts = sorted({f"{o['colour']} {o['category']}" for o in inst})
            cats = sorted({o["category"] for o in inst}) or _categories()
            absent = None
            for _ in range(50):
                p = f"{rng.choice(COLOURS)} {rng.choice(cats)}"
                if not matching(inst, p):
                    absent = p
                    break
            for p in [*concepts, *([absent] if absent else [])]:
                scene_of.append(j)
                phrases.append(p)
                gts.append([data.ids[i] == k for k in matching(inst, p)])
        tokens, valid = seg.concept_tokens(phrases)
        out = seg.forward(vis.select(scene_of), tokens, valid)
        size = data.images[0].shape[:2]
        dets = seg.detect(out, threshold=threshold, out_size=size)
        probs = F.interpolate(out.mask_logits.float(), size=size, mode="bilinear").sigmoid() > 0.5
        probs = probs.numpy()
        for k, gt in enumerate(gts):
            presence = float(out.presence[k])
            if not gt:
                rows.append((False, 0.0, dets[k] is not None, 0.0, presence))
                continue
            best = max(mask_iou(q, g) for q in probs[k] for g in gt)
            top = max(mask_iou(dets[k].mask, g) for g in gt) if dets[k] is not None else 0.0
            rows.append((True, best, dets[k] is not None, top, presence))
    pres = [r for r in rows if r[0]]
    accepted = [r for r in rows if r[2]]
    recall = float(np.mean([r[3] >= 0.5 for r in pres])) if pres else 0.0
    precision = float(np.mean([r[0] and r[3] >= 0.5 for r in accepted])) if accepted else 0.0
    auc = presence_auc([r[4] for r in rows if r[0]], [r[4] for r in rows if not r[0]])
    best_recall = float(np.mean([r[1] >= 0.5 for r in pres])) if pres else 0.0
    m = {
        "scenes": n,
        "present_prompts": len(pres),
        "absent_prompts": len(rows) - len(pres),
        "best_query_recall": best_recall,
        "recall": recall,
        "precision": precision,
        "presence_auc": auc,
        "miou": float(np.mean([r[3] for r in pres])) if pres else 0.0,
    }
    # one number to pick the best checkpoint: the bar's four metrics, each relative to its bar
    m["score"] = float(np.mean([min(m[k] / bar, 1.2) for k, bar in QUALITY_BAR.items()]))
    return m


QUALITY_BAR = {"best_query_recall": 0.8, "recall": 0.6, "precision": 0.6, "presence_auc": 0.9}


def artwork_prompts(
    data: SceneSet, limit: int | None = None
) -> Iterator[tuple[int, str, str, str]]:
    """(scene, "<its artwork> <colour> <category>", the same with artwork no instance there
    wears, the plain "<colour> <category>") for one instance of each scene that wears artwork;
    deterministic."""
    rng = np.random.default_rng(0)
    for i in range(len(data) if limit is None else min(limit, len(data))):
        inst = data.instances[i]
        worn = [o for o in inst if o.get("pattern")]
        if not worn:
            continue
        o = worn[int(rng.integers(len(worn)))]
        cc = f"{o['colour']} {o['category']}"
        others = [w for w in ARTWORK if not matching(inst, f"{w} {cc}")]
        if not others:
            continue
        yield i, f"{o['pattern']} {cc}", f"{rng.choice(others)} {cc}", cc


@torch.no_grad()
def artwork_auc(seg: Segmenter, data: SceneSet, limit: int | None = None) -> float:
    """Presence AUC of "<its artwork> <colour> <category>" for an instance of each scene that
    wears artwork, against the same colour + category with artwork no instance wears: does
    the model see label artwork at all? (0.5: not at all.)"""
    seg.model.eval()
    pos, neg = [], []
    for i, worn, other, _ in artwork_prompts(data, limit):
        tokens, valid = seg.concept_tokens([worn, other])
        vis = seg.vision(seg.preprocess([data.images[i]])).select([0, 0])
        p = seg.forward(vis, tokens, valid).presence.tolist()
        pos.append(p[0])
        neg.append(p[1])
    return presence_auc(pos, neg)


@torch.no_grad()
def exemplar_auc(
    seg: Segmenter, data: SceneSet, per_world: int, limit: int | None = None
) -> dict[str, float]:
    """Presence AUC of visual exemplar prompts (a box on another scene of the world, with a
    look-alike's box as a negative where one is in view): for each scene, one exemplar of an
    object it holds against one of an object it does not hold (a look-alike of one it holds
    where the world has one); `exemplar_auc_lookalike` counts only look-alike negatives.
    Deterministic."""
    seg.model.eval()
    rng = np.random.default_rng(0)
    pos, neg, near = [], [], []
    for i in range(len(data) if limit is None else min(limit, len(data))):
        shown = [sample_exemplar(data, i, rng, per_world, absent, True) for absent in (0, 1)]
        if None in shown:
            continue
        vis = seg.vision(seg.preprocess([data.images[i], *(data.images[e[0]] for e in shown)]))
        prompts = [Exemplar(k + 1, e[1], e[2]) for k, e in enumerate(shown)]
        tokens, valid = prompt_tokens(seg, vis, prompts)
        p = seg.forward(vis.select([0, 0]), tokens, valid).presence.tolist()
        pos.append(p[0])
        neg.append(p[1])
        if any(lookalike(shown[1][4], o) for o in data.instances[i]):
            near.append(p[1])
    return {
        "exemplar_auc": presence_auc(pos, neg),
        "exemplar_auc_lookalike": presence_auc(pos, near),
        "exemplar_pairs": len(pos),
    }


def presence_auc(pos: list[float], neg: list[float]) -> float:
    """Probability that a present prompt outranks an absent one (ties count half)."""
    if not pos or not neg:
        return 0.0
    p, n = np.asarray(pos)[:, None], np.asarray(neg)[None, :]
    return float(((p > n).sum() + 0.5 * (p == n).sum()) / (p.size * n.size))


# ---------------------------------------------------------------------------------------------
# 3. Export into the package


def export(run: Path = RUN_DIR, dest: Path = BUILTIN_DIR) -> Path:
    best = run / "best"
    info = json.loads((best / "training.json").read_text())
    dest.mkdir(parents=True, exist_ok=True)
    for name in ("config.json", "model.safetensors", "tokenizer.json"):
        shutil.copyfile(best / name, dest / f".{name}.tmp")
        os.replace(dest / f".{name}.tmp", dest / name)
    meta = json.loads((best / "fomtool.json").read_text())
    meta.update(step=info["step"], minutes=round(info["minutes"], 1), metrics=info["metrics"])
    prior = info.get("prior") or {"steps": 0, "minutes": 0.0}
    meta["history"] = {  # every run behind these weights, warm starts included
        "steps": prior["steps"] + info["step"],
        "minutes": round(prior["minutes"] + info["minutes"], 1),
    }
    shards = sorted((run / "cache").glob("eval_*.npz"))
    if shards:  # lower acceptance thresholds on the same held-out scenes, for the card
        seg = Segmenter.load(best, device="cpu")
        held_out = SceneSet.load(shards)
        info["sweep"] = {str(t): evaluate(seg, held_out, threshold=t) for t in (0.3, 0.1)}
    atomic_write_json(dest / "fomtool.json", meta)  # the tests' quick bar reads the metrics
    atomic_write_text(dest / "MODEL_CARD.md", model_card(info, run / "curve.jsonl", dest))
    return dest


def model_card(info: dict, curve_path: Path, dest: Path) -> str:

    r, m = info["recipe"], info["metrics"]
    cfg = json.loads((dest / "config.json").read_text())
    params = _param_count(dest / "model.safetensors")
    curve = [json.loads(line) for line in curve_path.read_text().splitlines() if line.strip()]
    evals = [c for c in curve if "eval" in c]
    train_rows = [c for c in curve if "eval" not in c]
    step_of = max(1, len(train_rows) // 12)
    lines = [
        "# The embedded segmenter (builtin)",
        "",
        "SAM3's heads (`transformers.Sam3Model`: fusion encoder, DETR decoder, presence and",
        "scoring heads, mask decoder) and a small text encoder, trained by `make pretrain`",
        "(`fomtool/seg/pretrain.py`) on scenes rendered from random simulated worlds, over "
        + (
            "SAM3's own ViT + FPN neck (the first generation's, frozen) fused level by level "
            "with a frozen ImageNet-pretrained CNN (`fomtool/seg/tower.py`, `FusedTower`)."
            if str(r.get("tower", "")).startswith("vit+")
            else "a frozen ImageNet-pretrained CNN with a trained FPN neck "
            "(`fomtool/seg/tower.py`)."
        ),
        'It finds a concept ("red can"); telling look-alikes of one concept apart is the FO',
        "memory's job, which the pretrained features make possible (the look-alike probe,",
        "docs/reproduction-syn30.md).",
        "",
        "## Model",
        *_model_lines(r, cfg, params, dest),
        "",
        "## Data",
        f"- training: worlds of seeds {r['train_worlds'][0]}..{r['train_worlds'][1] - 1}, "
        f"{r['scenes_per_world']} scenes each, {r['n_objects'][0]}-{r['n_objects'][1]} objects, "
        f"{render_size(_recipe_of(r))} px renders (the static camera and random robot-like views, "
        "varied lighting, the arm in view); augmentation: "
        + ("horizontal flips of the cached backbone maps." if r.get("tower") else
           "flips, brightness."),
        f"- prompts: colour + category phrases and category nouns ({r['category_only_frac']:.0%} "
        f"of present prompts); {r['absent_frac']:.0%} absent concepts, mostly near misses "
        "(a category in the scene in another colour"
        + (
            f"; {r['colour_near_miss']:.0%} of them a colour in the scene on another category"
            if r.get("colour_near_miss")
            else ""
        )
        + ")."
        + (
            f" Artwork: {r.get('pattern_frac', 0):.0%} of colour + category prompts also name "
            "the instance's label artwork (\"dotted white can\"), and "
            f"{r.get('pattern_near_miss', 0):.0%} of absent prompts name a colour + category "
            "of the scene with artwork none of its instances wears."
            if r.get("pattern_frac") or r.get("pattern_near_miss")
            else ""
        ),
        f"- held out: worlds {r['eval_worlds'][0]}..{r['eval_worlds'][1] - 1}, "
        f"{r['eval_scenes_per_world']} scenes each; never seed 0 (SYN-30).",
        "",
        "## Training",
        f"- {info['step']} steps in {info['minutes']:.1f} min of training wall time "
        f"(budget {r['minutes']} min), batch {r['batch_scenes']} scenes x "
        f"{r['prompts_per_scene']} prompts, AdamW lr {r['lr']} (warm-up {r['warmup_steps']} "
        f"steps, cosine over the whole budget), {'bf16 autocast' if r['bf16'] else 'fp32'}, clip "
        f"{r['clip']}; SAM3 losses (`fomtool/seg/losses.py`) with "
        + (
            "focal"
            if r["weights"]["class_focal"]
            else f"weighted-BCE (pos_weight {r['weights']['class_pos_weight']})"
        )
        + " query scores, presence and box/class losses on every decoder layer, plus the "
        "semantic head.",
        *_history_lines(info),
        "",
        "## Measured quality (held-out scenes, colour + category prompts, threshold 0.5)",
        "",
        "| metric | measured | bar |",
        "|---|---|---|",
    ]
    for k, bar in QUALITY_BAR.items():
        ok = "meets" if m[k] >= bar else "below"
        lines.append(f"| {k} | {m[k]:.3f} | >= {bar} ({ok}) |")
    lines += [
        f"| mIoU (top accepted) | {m['miou']:.3f} | |",
        "",
        f"{m['present_prompts']} present and {m['absent_prompts']} absent prompts on "
        f"{m['scenes']} scenes.",
        "",
    ]
    below = [k for k, bar in QUALITY_BAR.items() if m[k] < bar]
    if below:
        lines += [
            f"**Below the quality bar** on {', '.join(below)}: the best checkpoint of the "
            "budget is shipped with its measured curve (the thresholds below give what a lower "
            "acceptance would find). More training is the first lever to try: `python -m "
            "fomtool.seg.pretrain --run runs/more --init-from fomtool/seg/builtin --minutes M`.",
            "",
        ]
    for t, sm in info.get("sweep", {}).items():
        lines.append(
            f"- threshold {t}: recall {sm['recall']:.3f}, precision {sm['precision']:.3f}, "
            f"mIoU {sm['miou']:.3f}"
        )
    lines += [
        "",
        "## Learning curve",
        "",
        "| step | minutes | loss | presence | mask dice | best-query recall | recall | precision "
        "| AUC |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    ev_by_step = {e["step"]: e["eval"] for e in evals}
    for c in train_rows[::step_of]:
        lines.append(
            f"| {c['step']} | {c['minutes']} | {c.get('total', 0):.3f} | "
            f"{c.get('presence', 0):.3f} | {c.get('mask_dice', 0):.3f} | | | | |"
        )
    for s, e in sorted(ev_by_step.items()):
        mins = next(c["minutes"] for c in evals if c["step"] == s)
        lines.append(
            f"| {s} (eval, {e['scenes']} scenes) | {mins} | | | | {e['best_query_recall']:.3f} | "
            f"{e['recall']:.3f} | {e['precision']:.3f} | {e['presence_auc']:.3f} |"
        )
    lines += [
        "",
        "Reproduce: `make pretrain` (every run of the recipe; each resumes from its own last.pt).",
        "",
    ]
    return "\n".join(lines)


def _model_lines(r: dict, cfg: dict, params: int, dest: Path) -> list[str]:
    from fomtool.seg.sam3 import checkpoint_sha256

    m = r["model"]
    size = (dest / "model.safetensors").stat().st_size / 1e6
    heads = (
        f"DETR {m['dim']}-d (encoder {m['encoder_layers']}, decoder {m['decoder_layers']} "
        f"layers, {m['queries']} queries), text encoder {m['text_dim']}-d x {m['text_layers']} "
        f"over a word-level vocabulary of {cfg['text_config']['vocab_size']} tokens "
        "(`tokenizer.json`)"
    )
    lines = [
        f"- shipped weights (heads, neck or ViT + fusion, text encoder): {params / 1e6:.2f} M "
        "parameters, fp32, "
        f"`model.safetensors` {size:.1f} MB; identity (sha256 of these weights and the "
        f"backbone's together, what a memory records): `{checkpoint_sha256(dest)}`",
    ]
    if not r.get("tower"):
        return lines + [f"- input {r['image_size']} px; ViT {m.get('vit_dim')}-d x "
                        f"{m.get('vit_layers')} layers, {heads}."]  # fmt: skip
    from fomtool.seg.efficientnet_lite import PACKAGE, weights_path
    from fomtool.workspace import file_sha256

    grid = r["image_size"] // 14
    backbone = (
        f"- backbone: {r['tower'].removeprefix('vit+')}, ImageNet weights, frozen (not in "
        f"`model.safetensors`): from the pip package `{PACKAGE}` 0.1.0 (Apache-2.0, ML "
        f"Illustrated), file `{weights_path().name}`, sha256 `{file_sha256(weights_path())}`."
    )
    if r["tower"].startswith("vit+"):
        return lines + [
            f"- input {r['image_size']} px (a {grid} x {grid} grid of SAM3's stride 14) for the "
            f"ViT ({m.get('vit_dim')}-d x {m.get('vit_layers')} layers and SAM3's FPN neck, "
            f"from the first generation, frozen); the CNN sees the same image at {grid * 32} "
            f"px, so its strides 8 / 16 / 32 land on the x4 / x2 / x1 levels ({4 * grid}, "
            f"{2 * grid}, {grid}).",
            backbone,
            f"- fusion: each of the x4, x2, x1 levels adds a 1x1 convolution ({m['dim']} "
            "channels out, zero at the start) of the CNN maps of its cells, the finer maps "
            "folded into channels (pixel-unshuffle); x0.5 is the ViT's alone.",
            f"- heads: {heads}.",
        ]
    return lines + [
        f"- input {r['image_size']} px (a {grid} x {grid} grid of SAM3's stride 14); the tower "
        f"sees {grid * 16} px, so the CNN's strides 4 / 8 / 16 / 32 give SAM3's FPN levels "
        f"x4 / x2 / x1 / x0.5 ({4 * grid}, {2 * grid}, {grid}, {grid // 2}).",
        backbone,
        f"- neck: 1x1 laterals to {m['dim']} channels, top-down pathway, 3x3 smoothing on the x2, "
        "x1 and x0.5 levels; the x1 level also receives the stride-8 map folded into channels.",
        f"- heads: {heads}.",
    ]


def _history_lines(info: dict) -> list[str]:
    lines = []
    phases = info.get("phases", [])
    if len(phases) > 1:
        lines.append("- this run in phases (resumed with other settings):")
        for k, ph in enumerate(phases):
            end = phases[k + 1]["step"] if k + 1 < len(phases) else info["step"]
            w = ph.get("weights") or {}
            lines.append(
                f"  - steps {ph['step']}-{end} (from minute {ph['minutes']}): absent prompts "
                f"{ph.get('absent_frac')}, of them colour near misses "
                f"{ph.get('colour_near_miss') or 0}; query scores "
                f"{'focal' if w.get('class_focal') else 'weighted BCE'}"
            )
    prior = info.get("prior")
    if not prior:
        return lines
    return lines + [
        f"- warm-started from `{prior['from']}` (sha256 `{str(prior.get('sha256'))[:12]}`...), "
        f"itself trained for {prior['steps']} steps in {prior['minutes']:.1f} min; with this "
        f"run's {info['step']} steps: {prior['steps'] + info['step']} steps in "
        f"{prior['minutes'] + info['minutes']:.1f} min of training in all. The curve below is "
        "this run's; the earlier runs' curves and recipes are in `docs/pretrain/`.",
    ]


def _recipe_of(d: dict) -> Recipe:
    known = {f.name for f in dataclasses.fields(Recipe)}
    return Recipe(**{k: v for k, v in d.items() if k in known and k != "weights"})


def _param_count(path: Path) -> int:
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        return sum(int(np.prod(f.get_slice(k).get_shape())) for k in f.keys())


def recipe_from_args(a: argparse.Namespace) -> Recipe:
    """The generation's recipe with the flags that were given in place of its defaults."""
    presets = {1: FIRST_GENERATION, 3: THIRD_GENERATION}
    base = Recipe(**presets.get(a.generation, {}))
    if a.generation == 2 and getattr(a, "cnn_only", False):
        base = Recipe(**CNN_ONLY)
    given = {
        k: getattr(a, k, None)
        for k in ("minutes", "absent_frac", "colour_near_miss", "pattern_frac",
                  "pattern_near_miss", "instance_weight", "artwork_weight")  # fmt: skip
        if getattr(a, k, None) is not None
    }
    if getattr(a, "instance_levels", None):
        given["instance_levels"] = tuple(int(k) for k in a.instance_levels.split(","))
    return dataclasses.replace(
        base,
        init_from=str(a.init_from) if a.init_from else base.init_from,
        weights=LossWeights(semantic=5.0, class_focal=a.class_loss == "focal"),
        **given,
    )


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", type=Path, default=RUN_DIR)
    ap.add_argument(
        "--generation", type=int, choices=(1, 2, 3), default=2,
        help="2: SAM3's heads over the first generation's ViT fused with the frozen packaged "
        "CNN (default); 1: the first embedded model, a ViT trained from scratch at 168 px; "
        "3: the heads on a 32-cell grid of the CNN, exemplar prompts",
    )  # fmt: skip
    ap.add_argument("--cnn-only", action="store_true",
                    help="generation 2's first attempt (run 6): the CNN alone, heads from scratch")
    ap.add_argument("--minutes", type=float, default=None, help="budget [default: the recipe's]")
    ap.add_argument("--fresh", action="store_true", help="ignore runs/<run>/last.pt")
    ap.add_argument("--cache-only", action="store_true", help="render the scene cache, stop")
    ap.add_argument("--export-only", action="store_true", help="export <run>/best, stop")
    ap.add_argument("--no-export", action="store_true")
    ap.add_argument("--init-from", type=Path, help="warm start from an exported checkpoint dir")
    ap.add_argument("--stop-after", type=float, help="pause after M minutes (resumable)")
    for name, text in (
        ("absent_frac", "share of absent prompts"),
        ("colour_near_miss", "share of absent prompts: a colour of the scene, another category"),
        ("pattern_frac", "share of colour + category prompts also naming the instance's artwork"),
        ("pattern_near_miss", "share of absent prompts: a present concept with other artwork"),
        ("instance_weight", "weight of the instance-contrast term on pooled features (0: off)"),
        ("artwork_weight", "weight of the artwork head's loss on pooled features (0: off)"),
    ):  # fmt: skip
        flag = "--" + name.replace("_", "-")
        ap.add_argument(flag, type=float, default=None, help=f"{text} [default: the recipe's]")
    ap.add_argument("--instance-levels", default=None,
                    help="pooled levels the instance terms read, e.g. 2 (x1) [0,1,2]")
    ap.add_argument(
        "--class-loss", choices=("bce", "focal"), default="bce",
        help="query-score loss: the official weighted BCE, or focal (the first runs)",
    )  # fmt: skip
    a = ap.parse_args(argv)
    r = recipe_from_args(a)
    if a.export_only:
        print(f"exported to {export(a.run)}")
        return
    a.run.mkdir(parents=True, exist_ok=True)
    if a.cache_only:
        render_caches(r, a.run / "cache")
        return
    state = train(r, a.run, resume=not a.fresh, stop_after=a.stop_after)
    if state["elapsed"] < r.minutes * 60:
        print(f"paused at {state['elapsed'] / 60:.1f} min, step {state['step']}")
        return
    print(
        f"done: {state['step']} steps, best score {state['best_score']:.3f} at {state['best_step']}"
    )
    if not a.no_export:
        print(f"exported to {export(a.run)}")


if __name__ == "__main__":
    main()
