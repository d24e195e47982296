"""Export: a run's best/ into the package as the builtin segmenter, with its model card."""

from __future__ import annotations

import json
import os
import shutil
import string
from pathlib import Path

import numpy as np

from fomtool.seg.pretrain.evaluation import QUALITY_BAR, evaluate
from fomtool.seg.pretrain.recipes import RUN_DIR, recipe_from_json, render_size
from fomtool.seg.pretrain.scenes import SceneSet
from fomtool.seg.sam3 import BUILTIN_DIR, Segmenter
from fomtool.workspace import atomic_write_json, atomic_write_text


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


CARD_TEMPLATE = Path(__file__).with_name("model_card.md")


def model_card(info: dict, curve_path: Path, dest: Path) -> str:
    """MODEL_CARD.md of an exported checkpoint: the template filled in from the run's recipe,
    its measured metrics and its curve."""
    r, m = info["recipe"], info["metrics"]
    cfg = json.loads((dest / "config.json").read_text())
    curve = [json.loads(line) for line in curve_path.read_text().splitlines() if line.strip()]
    fields = {
        "tower": _tower_line(r),
        "model": "\n".join(_model_lines(r, cfg, _param_count(dest / "model.safetensors"), dest)),
        "data": "\n".join(_data_lines(r)),
        "training": "\n".join([_training_line(info), *_history_lines(info)]),
        "quality": "\n".join(_quality_lines(m, info.get("sweep", {}))),
        "curve": "\n".join(_curve_lines(curve)),
    }
    return string.Template(CARD_TEMPLATE.read_text()).substitute(fields)


def _tower_line(r: dict) -> str:
    if r.get("vit_size"):
        return ("the first generation's ViT + FPN neck (frozen) fused, on a grid of the CNN's "
                "stride 16, with a frozen ImageNet-pretrained CNN (`fomtool/seg/tower.py`, "
                "`FineTower`).")  # fmt: skip
    if str(r.get("tower", "")).startswith("vit+"):
        return ("SAM3's own ViT + FPN neck (the first generation's, frozen) fused level by level "
                "with a frozen ImageNet-pretrained CNN (`fomtool/seg/tower.py`, `FusedTower`).")
    return "a frozen ImageNet-pretrained CNN with a trained FPN neck (`fomtool/seg/tower.py`)."


def _data_lines(r: dict) -> list[str]:
    artwork = (
        f" Artwork: {r.get('pattern_frac', 0):.0%} of colour + category prompts also name "
        "the instance's label artwork (\"dotted white can\"), and "
        f"{r.get('pattern_near_miss', 0):.0%} of absent prompts name a colour + category "
        "of the scene with artwork none of its instances wears."
        if r.get("pattern_frac") or r.get("pattern_near_miss") else ""
    )  # fmt: skip
    exemplars = (
        f" Visual exemplars: {r['exemplar_frac']:.0%} of prompts are a box around the object "
        "in another scene of its world (SAM3's geometry encoder), with a look-alike's box "
        f"there as a negative in {r.get('exemplar_negative', 0):.0%}; worlds of "
        f"{r.get('world_groups')} similar groups, so objects recur with their look-alikes."
        if r.get("exemplar_frac") else ""
    )  # fmt: skip
    near = (f"; {r['colour_near_miss']:.0%} of them a colour in the scene on another category"
            if r.get("colour_near_miss") else "")  # fmt: skip
    flips = "flips, brightness"
    if r.get("tower"):
        flips = "horizontal flips of the cached backbone maps"
    return [
        f"- training: worlds of seeds {r['train_worlds'][0]}..{r['train_worlds'][1] - 1}, "
        f"{r['scenes_per_world']} scenes each, {r['n_objects'][0]}-{r['n_objects'][1]} objects, "
        f"{render_size(recipe_from_json(r))} px renders (the static camera and random "
        f"robot-like views, varied lighting, the arm in view); augmentation: {flips}.",
        f"- prompts: colour + category phrases and category nouns ({r['category_only_frac']:.0%} "
        f"of present prompts); {r['absent_frac']:.0%} absent concepts, mostly near misses "
        f"(a category in the scene in another colour{near}).{artwork}{exemplars}",
        f"- held out: worlds {r['eval_worlds'][0]}..{r['eval_worlds'][1] - 1}, "
        f"{r['eval_scenes_per_world']} scenes each; never seed 0 (SYN-30).",
    ]


def _training_line(info: dict) -> str:
    r = info["recipe"]
    w = r["weights"]
    scores = "focal" if w["class_focal"] else f"weighted-BCE (pos_weight {w['class_pos_weight']})"
    return (
        f"- {info['step']} steps in {info['minutes']:.1f} min of training wall time "
        f"(budget {r['minutes']} min), batch {r['batch_scenes']} scenes x "
        f"{r['prompts_per_scene']} prompts, AdamW lr {r['lr']} (warm-up {r['warmup_steps']} "
        f"steps, cosine over the whole budget), {'bf16 autocast' if r['bf16'] else 'fp32'}, clip "
        f"{r['clip']}; SAM3 losses (`fomtool/seg/losses.py`) with {scores} query scores, "
        "presence and box/class losses on every decoder layer, plus the semantic head."
    )


def _quality_lines(m: dict, sweep: dict) -> list[str]:
    lines = ["| metric | measured | bar |", "|---|---|---|"]
    for k, bar in QUALITY_BAR.items():
        lines.append(f"| {k} | {m[k]:.3f} | >= {bar} ({'meets' if m[k] >= bar else 'below'}) |")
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
    return lines + [f"- threshold {t}: recall {s['recall']:.3f}, precision {s['precision']:.3f}, "
                    f"mIoU {s['miou']:.3f}" for t, s in sweep.items()]  # fmt: skip


def _curve_lines(curve: list[dict]) -> list[str]:
    evals = [c for c in curve if "eval" in c]
    train_rows = [c for c in curve if "eval" not in c]
    lines = [
        "| step | minutes | loss | presence | mask dice | best-query recall | recall | precision "
        "| AUC |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in train_rows[:: max(1, len(train_rows) // 12)]:
        lines.append(
            f"| {c['step']} | {c['minutes']} | {c.get('total', 0):.3f} | "
            f"{c.get('presence', 0):.3f} | {c.get('mask_dice', 0):.3f} | | | | |"
        )
    for c in evals:
        e = c["eval"]
        lines.append(
            f"| {c['step']} (eval, {e['scenes']} scenes) | {c['minutes']} | | | | "
            f"{e['best_query_recall']:.3f} | {e['recall']:.3f} | {e['precision']:.3f} | "
            f"{e['presence_auc']:.3f} |"
        )
    return lines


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
    if r.get("vit_size"):
        return lines + [
            f"- input {r['image_size']} px: SAM3's heads read a {grid} x {grid} grid, the CNN "
            f"sees {grid * 16} px, so its strides 4 / 8 / 16 / 32 are the x4 / x2 / x1 / x0.5 "
            f"levels ({4 * grid}, {2 * grid}, {grid}, {grid // 2}); the ViT "
            f"({m.get('vit_dim')}-d x {m.get('vit_layers')} layers and SAM3's FPN neck, from the "
            f"first generation, frozen) reads {r['vit_size']} px, its levels resampled onto "
            "that grid.",
            backbone,
            "- fusion: each level adds a convolution (3x3 on the x1 level the heads read, 1x1 "
            f"elsewhere; {m['dim']} channels out, zero at the start) of the CNN maps of its "
            "cells, the next finer map folded into channels (pixel-unshuffle). The mask "
            f"decoder reads the x2 and x1 levels: masks at {2 * grid} x {2 * grid}.",
            f"- heads: {heads}; exemplar prompts through SAM3's geometry encoder.",
        ]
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
                + (f"; new words' embeddings: {ph['new_words']}" if "new_words" in ph else "")
            )
    prior = info.get("prior")
    if not prior:
        return lines
    return lines + [
        f"- warm-started from `{prior['from']}` (sha256 `{str(prior.get('sha256'))[:12]}`...), "
        f"itself trained for {prior['steps']} steps in {prior['minutes']:.1f} min; with this "
        f"run's {info['step']} steps: {prior['steps'] + info['step']} steps in "
        f"{prior['minutes'] + info['minutes']:.1f} min of training in all. The curve below is "
        "this run's; the earlier runs' curves and recipes are in `results/pretrain/`.",
    ]


def _param_count(path: Path) -> int:
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        return sum(int(np.prod(f.get_slice(k).get_shape())) for k in f.keys())
