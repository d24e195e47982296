"""The held-out measures: the concept quality bar, and the presence AUCs of artwork and visual
exemplar prompts against their near misses."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from fomtool.seg.losses import mask_iou
from fomtool.seg.pretrain.prompts import (
    ARTWORK,
    Exemplar,
    all_categories,
    lookalike,
    matching,
    prompt_tokens,
    sample_exemplar,
)
from fomtool.seg.pretrain.recipes import Recipe, render_size, uses_patterns
from fomtool.seg.pretrain.scenes import SceneSet, render_cache
from fomtool.seg.sam3 import Segmenter
from fomtool.seg.vocabulary import COLOURS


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
            cats = sorted({o["category"] for o in inst}) or all_categories()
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


TEST_WORLDS = (6000, 6100)  # never rendered for training (1000-1399) or selection (5000-5099)


def test_checkpoint(
    r: Recipe, checkpoint: str | Path, cache: Path, worlds: tuple[int, int] = TEST_WORLDS,
    limit: int | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Every held-out measure of an exported checkpoint on worlds that neither training nor
    checkpoint selection saw, rendered as the recipe renders its held-out scenes (cached in
    `cache`, resumable): the numbers a generation's bars are read on."""
    shards = render_cache(cache, f"test-{worlds[0]}-{worlds[1]}", worlds,
                          r.eval_scenes_per_world, render_size(r), r.n_objects,
                          groups=r.world_groups)  # fmt: skip
    data = SceneSet.load(shards)
    seg = Segmenter.load(checkpoint, device="cpu")
    return {"checkpoint": str(checkpoint), "sha256": seg.sha256[:12], "worlds": list(worlds),
            **held_out_measures(seg, data, r, limit)}  # fmt: skip


def held_out_measures(
    seg: Segmenter, data: SceneSet, r: Recipe, limit: int | None = None
) -> dict[str, float]:
    """The concept bar's measures, and the artwork and exemplar AUCs where the recipe trains
    those prompts."""
    metrics = evaluate(seg, data, limit=limit)
    if uses_patterns(r):
        metrics["artwork_auc"] = artwork_auc(seg, data, limit=limit)
    if r.exemplar_frac:
        metrics.update(exemplar_auc(seg, data, r.eval_scenes_per_world, limit=limit))
    return metrics
