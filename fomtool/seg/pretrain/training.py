"""The training loop: the model of a recipe, its warm start, the steps, last.pt (resume) and
best/, the curve."""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from fomtool.seg.losses import layer_outputs, sam3_loss
from fomtool.seg.pretrain.evaluation import held_out_measures
from fomtool.seg.pretrain.prompts import ARTWORK, Batch, instance_batch, make_batch, prompt_tokens
from fomtool.seg.pretrain.recipes import (
    PHASE_KEYS,
    RUN_DIR,
    Recipe,
    lr_at,
    recipe_json,
    uses_patterns,
)
from fomtool.seg.pretrain.scenes import (
    SceneSet,
    attach_patterns,
    map_cache,
    render_caches,
)
from fomtool.seg.sam3 import ConceptTokenizer, Segmenter, resolve_device
from fomtool.seg.vocabulary import VISUAL_PROMPT, concept_words
from fomtool.workspace import atomic_write_json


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


NEW_WORD_SEED = 7


def grown_rows(known: torch.Tensor, rows: int, new_words: str) -> torch.Tensor:
    """`known` (n, d) embedding rows grown to `rows`: each added row the known rows' mean
    ("mean"), or drawn around it with their per-dimension spread ("distinct", seeded)."""
    mean = known.mean(0, keepdim=True)
    added = mean.repeat(rows - len(known), *([1] * (known.ndim - 1)))
    if new_words == "distinct":
        g = torch.Generator().manual_seed(NEW_WORD_SEED)
        spread = known.float().std(0, keepdim=True)
        added = added + spread * torch.randn(added.shape, generator=g).to(added)
    elif new_words != "mean":
        raise SystemExit(f"new_words {new_words!r}: use mean or distinct")
    return torch.cat([known, added.to(known.dtype)])


def redraw_new_words(seg: Segmenter, source: Path, opt: torch.optim.Optimizer,
                     keep: tuple[str, ...] = (VISUAL_PROMPT,)) -> list[str]:  # fmt: skip
    """The rows of the words `source`'s vocabulary lacks, drawn anew as `grown_rows`
    "distinct" draws them (a run begun under "mean"), their AdamW moments zeroed; the words
    in `keep` stay as trained ("visual" already carries the exemplar prompts). Returns the
    words drawn."""
    theirs = json.loads((source / "tokenizer.json").read_text())["model"]["vocab"]
    ours = seg.tokenizer.tok.get_vocab()
    n = len(theirs)
    rows = [i for w, i in sorted(ours.items(), key=lambda x: x[1]) if i >= n and w not in keep]
    emb = seg.model.get_submodule("text_encoder.text_model.embeddings.token_embedding").weight
    with torch.no_grad():
        emb[rows] = grown_rows(emb[:n].detach(), emb.shape[0], "distinct")[rows]
    for moment in opt.state.get(emb, {}).values():
        if torch.is_tensor(moment) and moment.shape == emb.shape:
            moment[rows] = 0
    words = {i: w for w, i in ours.items()}
    return [words[i] for i in rows]


def settle_new_words(seg: Segmenter, r: Recipe, state: dict, opt: torch.optim.Optimizer,
                     resumed: bool) -> list[str]:  # fmt: skip
    """Record how the warm start drew the new words (a fresh run), or redraw them once when a
    run begun under "mean" resumes under "distinct". Returns the words redrawn now."""
    if not r.init_from:
        return []
    if not resumed:
        state["new_words_drawn"] = 0 if r.new_words == "distinct" else None
        return []
    if r.new_words != "distinct" or state.get("new_words_drawn") is not None:
        return []
    words = redraw_new_words(seg, Path(r.init_from), opt)
    state["new_words_drawn"] = state["step"]
    return words


def warm_start(seg: Segmenter, source: Path, new_words: str = "mean") -> dict[str, Any]:
    """Load an exported checkpoint's weights into the recipe's model (same config; the same
    vocabulary, or one that only adds words after the checkpoint's: their embeddings start as
    `grown_rows` draws them). Else a clear error; returns the source's recorded history."""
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
            weights[k] = grown_rows(v, own[k].shape[0], new_words)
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
        # a last.pt holds no packaged backbone (tower_state): it comes from its package
        seg.model.load_state_dict({**seg.model.state_dict(), **ck["model"]})
    elif r.init_from:
        warm_start(seg, Path(r.init_from), r.new_words)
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
    words = settle_new_words(seg, r, state, opt, resumed=ck is not None)
    if words:
        print(f"new words drawn distinct at step {state['step']}: {' '.join(words)}", flush=True)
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


def end_of_budget(r: Recipe, run: Path) -> dict[str, Any] | None:
    """The state of a run whose budget its last.pt has spent (None: not spent, or no
    last.pt). A packed state seeded into a fresh folder has no best/: the end of the schedule,
    which is what ships, is written there with the metrics of its last evaluation, the one on
    every held-out scene at that step, so a fresh checkout gets the weights the run made."""
    last = run / "last.pt"
    if not last.exists():
        return None
    ck = load_last(last)
    state = ck["state"]
    if state["elapsed"] < r.minutes * 60:
        return None
    final = state["evals"][-1] if state.get("evals") else None
    if not (run / "best").exists() and final and final["step"] == state["step"]:
        seg = build_segmenter(r)
        seg.model.load_state_dict({**seg.model.state_dict(), **ck["model"]})
        save_best(seg, run / "best", r, state, final["eval"])
    return state


def log_eval(
    seg: Segmenter, held_out: SceneSet, r: Recipe, state: dict, curve: Path, n: int
) -> dict[str, float]:
    """The held-out measures of the model as it is, on `n` scenes, into the curve and state."""
    metrics = held_out_measures(seg, held_out, r, n)
    rec = {"step": state["step"], "minutes": round(state["elapsed"] / 60, 2), "eval": metrics}
    state["evals"].append(rec)
    with open(curve, "a") as f:
        f.write(json.dumps(rec) + "\n")
    print(json.dumps(rec), flush=True)
    return metrics


def record_phase(state: dict, r: Recipe, run: Path) -> None:
    """Note in the state (and so in the card) each stretch of a run trained under other data
    or loss settings; a run paused and resumed with new settings gets a new phase."""
    now = {k: v for k, v in recipe_json(r).items() if k in PHASE_KEYS}
    phases = state.setdefault("phases", [])
    # a key missing from a phase or an old recipe.json is newer than they are: at its default
    default = recipe_json(Recipe())
    if not phases and state["step"] > 0 and (run / "recipe.json").exists():
        # a run from before phases were recorded: its recipe.json holds what it began with
        old = json.loads((run / "recipe.json").read_text())
        phases.append(
            {"step": 0, "minutes": 0.0, **{k: old.get(k, default[k]) for k in PHASE_KEYS}}
        )
    if not phases or {k: phases[-1].get(k, default[k]) for k in PHASE_KEYS} != now:
        phases.append({"step": state["step"], "minutes": round(state["elapsed"] / 60, 2), **now})
    atomic_write_json(run / "recipe.json", recipe_json(r))


# A run's last.pt: safetensors + JSON (fomtool.checkpoint), never a pickle. Version 1 was a
# torch.save file: it is read without unpickling code and converted in place once.
LAST_KIND, LAST_VERSION = "fomtool-pretrain", 2


OLD_LAST_KIND = "fomtool.pretrain.last"


def save_last(
    seg: Segmenter, opt: torch.optim.Optimizer, state: dict, path: Path, extra: dict | None = None
) -> None:
    from fomtool.checkpoint import save_state
    from fomtool.seg.tower import tower_state

    ck = {"model": tower_state(seg.model), "opt": opt.state_dict(), "state": state}
    save_state(path, {**ck, **(extra or {})}, LAST_KIND, LAST_VERSION)


def load_last(path: Path) -> dict[str, Any]:
    """A run's last.pt, its kind and version checked before anything else is read."""
    from fomtool.checkpoint import load_state
    from fomtool.errors import FomtoolError

    ck = load_state(path, LAST_KIND, LAST_VERSION, "fomtool pretraining checkpoint", _old_last)
    if not isinstance(ck, dict) or "model" not in ck:
        raise FomtoolError(f"{path}: not a fomtool pretraining checkpoint (no model weights)")
    return ck


def pack_run(run: Path, dest: Path) -> dict[str, Any]:
    """A run's resumable state for another machine or sitting: last.pt (the current layout,
    no packaged backbone), the curve up to its step, recipe.json, into `dest`; a run folder
    seeded with these files resumes where this one stopped: same weights, step and schedule,
    AdamW's moments started afresh (they are twice the weights: kept, the file would exceed
    what the repository ships, 25 MB)."""
    ck = load_last(run / "last.pt")  # converts an older last.pt in place first
    ck["model"] = {k: v for k, v in ck["model"].items()
                   if not k.startswith("vision_encoder.backbone.")}  # fmt: skip
    ck["opt"] = {**ck["opt"], "state": {}}
    dest.mkdir(parents=True, exist_ok=True)
    from fomtool.checkpoint import save_state

    save_state(dest / "last.pt", ck, LAST_KIND, LAST_VERSION)
    step = ck["state"]["step"]
    lines = [ln for ln in (run / "curve.jsonl").read_text().splitlines()
             if ln.strip() and json.loads(ln)["step"] <= step]  # fmt: skip
    atomic_write_json(dest / "recipe.json", json.loads((run / "recipe.json").read_text()))
    (dest / "curve.jsonl").write_text("\n".join(lines) + "\n")
    return {"step": step, "minutes": round(ck["state"]["elapsed"] / 60, 1),
            "bytes": (dest / "last.pt").stat().st_size}  # fmt: skip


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
    info = {"recipe": recipe_json(r), "step": state["step"], "minutes": state["elapsed"] / 60,
            "metrics": metrics, "prior": state.get("prior"),
            "phases": state.get("phases", [])}  # fmt: skip
    atomic_write_json(tmp / "training.json", info)
    shutil.rmtree(path, ignore_errors=True)
    os.replace(tmp, path)
