"""What a pretraining run trains and on what: the Recipe, and the presets of the embedded
segmenter's generations (each a set of Recipe fields; the Recipe's defaults are the second)."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fomtool.seg.losses import LossWeights

RUN_DIR = Path("runs/pretrain")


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
    # mean colour: fomtool/diagnostics/probe_lookalikes.py). With either share > 0 the tokenizer
    # gains the artwork adjectives (PATTERN_WORDS) and prompts may name an instance's artwork.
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
    init_from: str | None = "results/pretrain/gen1"  # the first generation, as it shipped
    # the embeddings of words the warm start's vocabulary lacks (the artwork adjectives,
    # "visual"): "mean" starts them all at the known words' mean, one vector; "distinct" draws
    # each around it with the known rows' spread. With "mean" the third generation's artwork
    # words were still 0.05-0.2 apart after 5,500 steps, colours 0.3-0.7, and its artwork AUC
    # stayed at chance (journal/2026-12-23_segmenter-third-generation.md). A run resumed under
    # "distinct" redraws them once (`state["new_words_drawn"]`, a phase of its card).
    new_words: str = "mean"
    # bookkeeping
    ckpt_every_min: float = 5.0
    eval_every_min: float = 10.0
    quick_eval_scenes: int = 60


# The first embedded model (shipped in fomtool/seg/builtin/): a ViT trained from scratch. Its
# features do not tell look-alikes apart (journal/2026-12-13_segmenter-first-generation.md).
FIRST_GENERATION: dict[str, Any] = {
    "image_size": 168, "tower": "", "train_worlds": (1000, 1300), "minutes": 78.0,
    "model": {"vit_dim": 96, "vit_layers": 4, "dim": 96, "encoder_layers": 2,
              "decoder_layers": 3, "queries": 10, "text_dim": 96, "text_layers": 2},
    "absent_frac": 0.25, "colour_near_miss": 0.0, "pattern_frac": 0.0, "pattern_near_miss": 0.0,
    "lr": 4e-4, "init_from": None,
}  # fmt: skip


# The second generation's first attempt (run 6,
# journal/2026-12-17_segmenter-second-generation.md): the CNN alone under a trained FPN neck
# and SAM3's heads from scratch, at 336 px. Presence stayed at chance after 68 minutes; kept
# to reproduce that measurement (`--cnn-only`).
CNN_ONLY: dict[str, Any] = {
    "image_size": 336, "tower": "efficientnet-lite0", "minutes": 68.0, "lr": 4e-4,
    "init_from": None,
    "model": {"dim": 64, "encoder_layers": 2, "decoder_layers": 3, "queries": 10,
              "text_dim": 64, "text_layers": 2},
}  # fmt: skip


# The third generation (journal/2026-12-23_segmenter-third-generation.md): SAM3's heads on a
# 32 x 32 grid of the CNN's stride 16 (448 px; the CNN reads 512), the first generation's ViT
# fused in on that grid; concept, artwork and exemplar prompts from the first step, look-alike
# near misses in each; worlds of four similar groups so objects recur across scenes with their
# look-alikes; warm-started from the first generation (the fusion starts at zero). An 8-hour
# budget, run in sittings (`--stop-after`); the lr's cosine spans the whole budget.
THIRD_GENERATION: dict[str, Any] = {
    "image_size": 448, "vit_size": 168, "tower": "vit+efficientnet-lite0",
    "train_worlds": (1000, 1400), "world_groups": 4, "eval_scenes_per_world": 4,
    "exemplar_frac": 0.3, "exemplar_negative": 0.5, "minutes": 480.0,
    "eval_every_min": 20.0, "init_from": "results/pretrain/gen1", "new_words": "distinct",
}  # fmt: skip


def render_size(r: Recipe) -> int:
    """The side the scene cache is rendered at: the tower's input (no resampling later)."""
    from fomtool.seg.tower import FUSED_PX_PER_CELL, PX_PER_CELL

    if not r.tower:
        return r.image_size
    if r.vit_size:  # the third generation: the CNN's stride 16 is the heads' grid
        return r.image_size // 14 * PX_PER_CELL
    return r.image_size // 14 * (FUSED_PX_PER_CELL if r.tower.startswith("vit+") else PX_PER_CELL)


def uses_patterns(r: Recipe) -> bool:
    return r.pattern_frac > 0 or r.pattern_near_miss > 0


def lr_at(step: int, progress: float, r: Recipe) -> float:
    """Linear warm-up, then a cosine over the whole time budget down to min_lr_frac."""
    warm = min(1.0, (step + 1) / r.warmup_steps)
    cos = 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
    return r.lr * warm * (r.min_lr_frac + (1 - r.min_lr_frac) * cos)


PHASE_KEYS = (
    "absent_frac", "colour_near_miss", "category_only_frac", "pattern_frac", "pattern_near_miss",
    "instance_weight", "instance_scenes", "instance_temperature", "instance_levels",
    "artwork_weight", "weights", "lr", "new_words",
)  # fmt: skip


def recipe_json(r: Recipe) -> dict:
    d = dataclasses.asdict(r)
    return json.loads(json.dumps(d, default=str))


def recipe_from_json(d: dict) -> Recipe:
    known = {f.name for f in dataclasses.fields(Recipe)}
    return Recipe(**{k: v for k, v in d.items() if k in known and k != "weights"})
