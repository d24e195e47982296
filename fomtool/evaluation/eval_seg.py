"""eval-seg: every test image queried with every registered FO, for several prompt methods.

One vision pass per test image serves every query and every method: `fom` (the FO memory
bank), `text` (the FO's phrase through the frozen text encoder), `exemplar` (boxes around the
FO in its own photos through SAM3's geometry encoder: nothing learned), and the learned baselines
`text-token`, `ptsam`, `m2c` (their own banks). Post-processing as the paper's authors do it
(`Segmenter.detect`: score >= 0.5, masks at 0.5, mask-NMS 0.8, top-1).

Writes reports/eval-seg/<testset>/ (swapped in when complete):
  report.json               metrics overall and per FO for every method, counts, timing
  table.md                  the paper's Table I layout (percent)
  queries_<method>.jsonl    one line per (image, FO) query: present, similar, accepted, IoU, score
  predictions_<method>.json accepted detections in COCO results format (RLE masks)
  overlays/{present,similar,absent}.png  sampled queries: ground truth, then each method
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from fomtool import __version__
from fomtool.data import coco
from fomtool.data.images import contact_sheet, overlay_mask, read_image, write_image
from fomtool.distributed import all_gather, collective, rank_world
from fomtool.errors import FomtoolError
from fomtool.evaluation.seg_metrics import (
    LABELS,
    METRICS,
    QueryResult,
    mask_iou,
    per_fo,
    percent,
    summarize,
)
from fomtool.memory import bank
from fomtool.progress import bar
from fomtool.workspace import (
    Workspace,
    atomic_dir,
    atomic_write_json,
    atomic_write_text,
    check_writable,
    now_iso,
)

# Table I's row order; `text` and `exemplar` (SAM3's box prompt on the FO's own photos,
# fomtool.memory.exemplar) need no memory
EVAL_METHODS = ("text", "exemplar", "text-token", "ptsam", "m2c", "fom")
UNLEARNED = ("text", "exemplar")
DEFAULT_METHODS = ("fom", "text")
QUERY_BATCH = 32
TIMING_IMAGES = 20
PRED_COLOUR, GT_COLOUR = (255, 0, 80), (0, 200, 0)


@dataclass
class TestSet:
    name: str
    path: Path
    images: list[dict[str, Any]]
    fo_ids: list[str]  # categories, in category order
    groups: dict[str, str | None]
    masks: dict[int, dict[str, list[dict]]]  # image id -> fo id -> its RLE annotations


def load_testset(ws: Workspace, name: str) -> TestSet:
    path = ws.testset_dir(name)
    ann_path = path / "annotations.json"
    if not ann_path.is_file():
        root = ws.root / "testsets"
        known = (
            sorted(p.name for p in root.iterdir() if (p / "annotations.json").is_file())
            if root.is_dir()
            else []
        )
        raise FomtoolError(
            f"unknown test set {name!r}: {ann_path} does not exist (known: "
            f"{', '.join(known) or 'none'}); render one with `fomtool sim testset {name}`"
        )
    data = coco.load_coco(ann_path)
    cat_name = {c["id"]: c["name"] for c in data["categories"]}
    groups = {c["name"]: c.get("similar_group") or None for c in data["categories"]}
    masks: dict[int, dict[str, list[dict]]] = {}
    sizes = {im["id"]: _size(im) for im in data["images"]}
    for a in data["annotations"]:
        fo = cat_name.get(a["category_id"])
        if fo is None:
            raise FomtoolError(f"{ann_path}: annotation {a.get('id')} has an unknown category")
        try:  # checked now, not after minutes of queries
            coco.to_rle(a["segmentation"], sizes.get(a["image_id"]))
        except FomtoolError as e:
            raise FomtoolError(f"{ann_path}, annotation {a.get('id')}: {e}") from None
        masks.setdefault(a["image_id"], {}).setdefault(fo, []).append(a["segmentation"])
    if not data["images"]:
        raise FomtoolError(f"test set {name!r} has no images ({ann_path})")
    for im in data["images"]:
        _inside_images(path, im, ann_path)
    return TestSet(name, path, data["images"], list(cat_name.values()), groups, masks)


def _inside_images(testset: Path, image: dict[str, Any], ann_path: Path) -> None:
    """An annotations file names images by `file_name`; one outside the test set's images/
    (an absolute path, "../", a link out) is refused before anything is read: an annotations
    file someone sends must not make eval-seg read, and draw overlays of, other files."""
    name = image["file_name"]
    folder = (testset / "images").resolve()
    where = (folder / str(name)).resolve() if isinstance(name, str) and name else None
    if where is None or os.path.commonpath([where, folder]) != str(folder) or where == folder:
        raise FomtoolError(f"{ann_path}: image {image.get('id')} has file_name {name!r}, outside "
                           f"the test set's {testset / 'images'}: eval-seg reads only its own "
                           "images")  # fmt: skip


def _size(image: dict[str, Any]) -> tuple[int, int] | None:
    h, w = image.get("height"), image.get("width")
    return (h, w) if isinstance(h, int) and isinstance(w, int) else None


def gt_mask(rles: list[Any], size: tuple[int, int] | None = None, where: str = "") -> np.ndarray:
    """The union of an FO's segmentations (RLE or polygons) on an image of `size` (h, w)."""
    try:
        out = coco.decode_mask(rles[0], size)
        for r in rles[1:]:
            out |= coco.decode_mask(r, size)
    except FomtoolError as e:
        raise FomtoolError(f"{where}{e}") from None
    return out


def query_fos(ws: Workspace, ts: TestSet, methods: list[str]) -> list[str]:
    """The test set's FOs that are registered (in the fom bank) and have every method's bank."""
    registered = bank.registered(ws, "fom")
    if not registered:
        raise FomtoolError(
            f"the memory bank is empty ({ws.memory_dir}); register FOs first: "
            "`fomtool register --all`"
        )
    fos = [f for f in ts.fo_ids if f in registered]
    if not fos:
        raise FomtoolError(
            f"none of test set {ts.name!r}'s FOs ({_short(ts.fo_ids)}) is registered "
            f"(the bank holds {_short(registered)}); register them with `fomtool register --fo ID`"
        )
    for m in methods:
        if m == "fom" or m in UNLEARNED:
            continue
        have = set(bank.registered(ws, m))
        missing = [f for f in fos if f not in have]
        if missing:
            raise FomtoolError(
                f"{len(missing)} FO(s) have no {m} memory ({_short(missing)}); run "
                f"`fomtool register --all --method {m}` first"
            )
    return fos


def _short(items: list[str], n: int = 6) -> str:
    return ", ".join(items[:n]) + (f" and {len(items) - n} more" if len(items) > n else "")


def prompts(ws: Workspace, seg: Any, method: str, fos: list[str]):
    """(tokens (F, 32, D), valid (F, 32)) of every query FO for one method."""
    if method == "text":
        phrases = [ws.load_card(f).phrase for f in fos]
        with torch.no_grad():
            return seg.concept_tokens(phrases)
    if method == "exemplar":
        from fomtool.memory.exemplar import exemplar_prompts

        return exemplar_prompts(ws, seg, fos)
    mems = [bank.load(ws, f, seg, method) for f in fos]
    return (
        torch.stack([m.tokens for m in mems]).to(seg.device),
        torch.stack([m.valid for m in mems]).to(seg.device),
    )


def check_methods(methods: list[str] | None) -> list[str]:
    methods = list(methods or DEFAULT_METHODS)
    bad = [m for m in methods if m not in EVAL_METHODS]
    if bad:
        raise FomtoolError(f"unknown method {bad[0]!r}: use {', '.join(EVAL_METHODS)}")
    return [m for m in EVAL_METHODS if m in methods]  # table order, no duplicates


def sample_queries(ts: TestSet, images: list[dict], fos: list[str], k: int, seed: int = 0):
    """K (image index, fo) pairs each of present, SimilarFO-negative and other absent queries."""
    kinds: dict[str, list[tuple[int, str]]] = {"present": [], "similar": [], "absent": []}
    for n, im in enumerate(images):
        kinds_here = _query_kinds(ts, im["id"], fos)
        for fo, kind in kinds_here.items():
            kinds[kind].append((n, fo))
    rng = np.random.default_rng(seed)
    out = {}
    for kind, items in kinds.items():
        pick = sorted(rng.choice(len(items), min(k, len(items)), replace=False)) if items else []
        out[kind] = [items[i] for i in pick]
    return out


def _query_kinds(ts: TestSet, image_id: int, fos: list[str]) -> dict[str, str]:
    here = set(ts.masks.get(image_id, {}))
    groups_here = {ts.groups.get(f) for f in here} - {None}
    out = {}
    for fo in fos:
        if fo in here:
            out[fo] = "present"
        elif ts.groups.get(fo) in groups_here:
            out[fo] = "similar"
        else:
            out[fo] = "absent"
    return out


# ---------------------------------------------------------------------------------------------
# The runner


@collective
def evaluate(
    ws: Workspace,
    name: str,
    methods: list[str] | None = None,
    limit: int | None = None,
    overlays: int = 4,
    segmenter: Any = None,
    timing_images: int = TIMING_IMAGES,
) -> dict[str, Any]:
    """Run every method on the test set and write the report; returns report.json's content.

    Under torchrun (WORLD_SIZE > 1) the images are split across ranks and rank 0 gathers the
    queries and writes the report; the other ranks return {"rank": r}."""
    from fomtool.seg.sam3 import Segmenter

    methods = check_methods(methods)
    ts = load_testset(ws, name)
    fos = query_fos(ws, ts, methods)
    if limit is not None and limit < 1:
        raise FomtoolError(f"--limit must be >= 1, got {limit}")
    images = ts.images[:limit] if limit else ts.images
    check_writable(ws.report_dir("eval-seg", ts.path.name), "report folder")  # before the work
    rank, world = rank_world()
    seg = segmenter or Segmenter.from_settings(ws.settings["segmenter"])
    toks = {m: prompts(ws, seg, m, fos) for m in methods}
    sample = sample_queries(ts, images, fos, overlays)
    wanted = {(n, fo): kind for kind, items in sample.items() for n, fo in items}
    pictures: dict[tuple[int, str], dict[str, Any]] = {}
    results: dict[str, list[QueryResult]] = {m: [] for m in methods}
    preds: dict[str, list[dict]] = {m: [] for m in methods}
    head_seconds = dict.fromkeys(methods, 0.0)
    vision_seconds = 0.0
    start = time.perf_counter()
    with bar(f"eval-seg {ts.name}", len(range(rank, len(images), world))) as b:
        for n, im in enumerate(images):
            if n % world != rank:
                continue
            rgb = read_image(ts.path / "images" / im["file_name"])
            h, w = rgb.shape[:2]
            kinds = _query_kinds(ts, im["id"], fos)
            where = f"{ts.path / 'annotations.json'}, image {im['id']}: "
            gts = {f: gt_mask(r, (h, w), where)
                   for f, r in ts.masks.get(im["id"], {}).items() if f in kinds}  # fmt: skip
            t0 = time.perf_counter()
            with torch.no_grad():
                vis = seg.vision(seg.preprocess([rgb]))
            vision_seconds += _sync(seg, t0)
            for m in methods:
                t0 = time.perf_counter()
                dets = _run_queries(seg, vis, *toks[m], (h, w))
                head_seconds[m] += _sync(seg, t0)
                for fo, det in zip(fos, dets, strict=True):
                    kind = kinds[fo]
                    gt = gts.get(fo)
                    iou = mask_iou(det.mask, gt) if det is not None and gt is not None else 0.0
                    results[m].append(
                        QueryResult(
                            im["id"], fo, kind == "present", kind == "similar", det is not None,
                            round(iou, 5), round(det.score, 5) if det else 0.0,
                            round(det.presence, 5) if det else 0.0,
                        )
                    )  # fmt: skip
                    if det is not None:
                        preds[m].append(_coco_result(im["id"], ts.fo_ids.index(fo) + 1, det))
                    if (n, fo) in wanted:
                        pic = pictures.setdefault(
                            (n, fo), {"image": rgb, "gt": gt, "kind": wanted[(n, fo)]}
                        )
                        pic[m] = (det, iou)
            b.advance()
    seconds = time.perf_counter() - start
    if world > 1:
        merged = _gather(images, fos, results, preds, pictures, head_seconds, vision_seconds)
        if rank != 0:
            return {"rank": rank}
        results, preds, pictures, head_seconds, vision_seconds = merged
    n_queries = len(images) * len(fos)
    timing = {
        "images": len(images),
        "queries_per_method": n_queries,
        "seconds": round(seconds, 3),
        "vision_ms_per_image": round(1000 * vision_seconds / len(images), 2),
        "heads_ms_per_query": {m: round(1000 * s / n_queries, 3) for m, s in head_seconds.items()},
        "queries_per_s": round(n_queries * len(methods) / seconds, 2),
        "latency": latency(seg, ts, images[:timing_images], toks, fos, ws),
        "device": str(seg.device),
    }
    overall = {m: summarize(results[m]) for m in methods}
    report = {
        "testset": ts.name,
        "path": str(ts.path),
        "methods": methods,
        "fos": fos,
        "images": len(images),
        "overall": overall,
        "per_fo": {m: per_fo(results[m]) for m in methods},
        "timing": timing,
        "segmenter": {
            "checkpoint": seg.checkpoint,
            "sha256": seg.sha256,
            "image_size": seg.image_size,
        },
        "created": now_iso(),
        "fomtool_version": __version__,
    }
    out_dir = ws.report_dir("eval-seg", ws.testset_dir(name).name)
    with atomic_dir(out_dir) as tmp:
        atomic_write_json(tmp / "report.json", report)
        atomic_write_text(tmp / "table.md", table_markdown(report))
        for m in methods:
            lines = "".join(json.dumps(r.to_dict()) + "\n" for r in results[m])
            atomic_write_text(tmp / f"queries_{m}.jsonl", lines)
            atomic_write_json(tmp / f"predictions_{m}.json", preds[m])
        written = write_overlays(tmp / "overlays", pictures, methods)
    report["report_dir"] = str(out_dir)
    report["overlays"] = [str(out_dir / "overlays" / p.name) for p in written]
    return report


def _gather(images, fos, results, preds, pictures, head_seconds, vision_seconds):
    """Every rank's queries, in image order, on every rank (torch.distributed)."""
    parts = all_gather((results, preds, pictures, head_seconds, vision_seconds))
    order = {im["id"]: n for n, im in enumerate(images)}
    fo_order = {f: k for k, f in enumerate(fos)}
    methods = list(results)
    results = {
        m: sorted(
            (r for p in parts for r in p[0][m]),
            key=lambda r: (order[r.image_id], fo_order[r.fo_id]),
        )
        for m in methods
    }
    preds = {m: sorted((d for p in parts for d in p[1][m]), key=lambda d: order[d["image_id"]])
             for m in methods}  # fmt: skip
    pictures = {k: v for p in parts for k, v in p[2].items()}
    heads = {m: sum(p[3][m] for p in parts) for m in methods}
    return results, preds, pictures, heads, sum(p[4] for p in parts)


def _run_queries(seg: Any, vis: Any, tokens: torch.Tensor, valid: torch.Tensor, size) -> list:
    dets: list = []
    with torch.no_grad():
        for s in range(0, len(tokens), QUERY_BATCH):
            t, v = tokens[s : s + QUERY_BATCH], valid[s : s + QUERY_BATCH]
            out = seg.forward(vis.expand(len(t)), t, v)
            dets += seg.detect(out, out_size=size)
    return dets


def _sync(seg: Any, t0: float) -> float:
    if seg.device.type == "cuda":
        torch.cuda.synchronize(seg.device)
    return time.perf_counter() - t0


def _coco_result(image_id: int, category_id: int, det: Any) -> dict[str, Any]:
    x0, y0, x1, y1 = det.box_xyxy
    return {
        "image_id": image_id,
        "category_id": category_id,
        "segmentation": coco.encode_mask(det.mask),
        "bbox": [round(x0, 2), round(y0, 2), round(x1 - x0, 2), round(y1 - y0, 2)],
        "score": round(det.score, 5),
    }


@torch.no_grad()
def latency(
    seg: Any, ts: TestSet, images: list[dict], toks: dict, fos: list[str], ws: Workspace
) -> dict:
    """Per single query, end to end (preprocess, vision, prompt, heads, post-processing):
    text mode runs the text encoder on the phrase; memory mode uses preloaded tokens."""
    if not images:
        return {}
    fo = fos[0]
    phrase = ws.load_card(fo).phrase
    memory = toks.get("fom")
    if memory is None:
        memory = prompts(ws, seg, "fom", [fo])
    tokens, valid = memory[0][:1], memory[1][:1]
    times: dict[str, list[float]] = {"text": [], "memory": []}
    rgbs = [read_image(ts.path / "images" / im["file_name"]) for im in images]
    for i, rgb in enumerate([rgbs[0], *rgbs]):  # the first pass warms up
        for mode in ("text", "memory"):
            t0 = time.perf_counter()
            vis = seg.vision(seg.preprocess([rgb]))
            if mode == "text":
                t, v = seg.concept_tokens([phrase])
            else:
                t, v = tokens, valid
            seg.detect(seg.forward(vis, t, v), out_size=rgb.shape[:2])
            if i:
                times[mode].append(1000 * _sync(seg, t0))
    return {
        f"{mode}_ms": {
            "mean": round(float(np.mean(v)), 2),
            "std": round(float(np.std(v)), 2),
            "n": len(v),
        }
        for mode, v in times.items()
    }


# ---------------------------------------------------------------------------------------------
# Table and pictures


def table_rows(report: dict[str, Any]) -> list[dict[str, str]]:
    rows = []
    for m in report["methods"]:
        s = report["overall"][m]
        rows.append({"method": m, **{LABELS[k]: percent(s[k]) for k in METRICS}})
    return rows


def table_markdown(report: dict[str, Any]) -> str:
    o = next(iter(report["overall"].values()))
    head = (
        f"FO perception on {report['testset']} (%): {report['images']} images x "
        f"{len(report['fos'])} FOs = {o['queries']} queries ({o['present_queries']} present, "
        f"{o['absent_queries']} absent, {o['similar_queries']} SimilarFO-negative)\n\n"
    )
    cols = ["method", *(LABELS[k] for k in METRICS)]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in table_rows(report):
        lines.append("| " + " | ".join(r[c] for c in cols) + " |")
    lat = report["timing"].get("latency") or {}
    tail = ""
    if lat:
        t, m = lat["text_ms"], lat["memory_ms"]
        tail = (
            f"\nLatency per query ({report['timing']['device']}): text prompt {t['mean']} +- "
            f"{t['std']} ms, preloaded memory {m['mean']} +- {m['std']} ms\n"
        )
    return head + "\n".join(lines) + "\n" + tail


def write_overlays(folder: Path, pictures: dict, methods: list[str]) -> list[Path]:
    """One sheet per query kind: a row per sampled query, ground truth then each method."""
    written = []
    for kind in ("present", "similar", "absent"):
        tiles, labels = [], []
        for (_, fo), pic in sorted(pictures.items()):
            if pic["kind"] != kind:
                continue
            img = pic["image"]
            gt = pic["gt"]
            tile = overlay_mask(img, gt, GT_COLOUR) if gt is not None else img.copy()
            if kind != "present":
                _stamp(tile, "ABSENT" if kind == "absent" else "ABSENT (mate here)")
            tiles.append(tile)
            labels.append(f"{fo}"[:24])
            for m in methods:
                det, iou = pic.get(m, (None, 0.0))
                if det is None:
                    tiles.append(img.copy())
                    labels.append(f"{m}: none")
                else:
                    tiles.append(overlay_mask(img, det.mask, PRED_COLOUR, box=det.box_xyxy))
                    labels.append(
                        f"{m}: {det.score:.2f}" + (f" iou {iou:.2f}" if gt is not None else " FP")
                    )
        if tiles:
            path = folder / f"{kind}.png"
            write_image(path, contact_sheet(tiles, labels, tile=200, cols=len(methods) + 1))
            written.append(path)
    return written


def _stamp(img: np.ndarray, text: str) -> None:
    scale = max(0.4, img.shape[1] / 600)
    org = (6, int(24 * scale) + 4)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 4, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (230, 0, 0), 2, cv2.LINE_AA)
