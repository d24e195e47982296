"""Can a segmenter's frozen vision features tell an FO from its look-alikes at all?

An FO memory only re-words the prompt of a frozen SAM3: if the vision features under an FO's
mask carry nothing that tells it from its similar-group mates, no memory can. This probe
answers that before any registration: on rendered test images (exact masks), a linear
classifier over the 30 FOs is trained on the features mask-pooled at the FPN levels x4, x2,
x1 (and, keeping where on the object, the x4 map over the instance's box on a 5 x 3 grid) of
60 % of the images and scored on the rest, counting only the choice among the true
FO's group mates (chance = 1 / group size). Controls on the same instances: the mean RGB
under the mask (colour alone), and a raw 12 x 20 RGB crop of the instance's box, cut from
the test image at its own resolution and from the image resized to the segmenter's input
(what the pixels the model sees hold). The pooled features are also probed one FPN level at a
time (x4, x2, x1).

    .venv/bin/python bench/diagnostics/probe_lookalikes.py -w syn30-ws SYN-30-DEV SYN-30-DEV-C \
        [--checkpoint builtin|DIR] [--size PX] [--raw-cnn PX ...] [--json]

`features_read` is the level SAM3's fusion encoder, decoder and presence read (x1: a grid of
image_size / 14 cells, `read_grid`); `--raw-cnn` adds the packaged CNN's own maps at other
input sizes, the ceiling a read grid of that stride could reach.

Render probe sets with other seeds than the test sets (`fomtool sim testset SYN-30-DEV
--images 150 --seed 11`), so that nothing is read off a test set.
"""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import torch
import torch.nn.functional as F

CROP = (12, 20)  # w, h of the raw-pixel control
TEST_SHARE = 0.4


def _box(mask: np.ndarray, scale: float) -> tuple[slice, slice]:
    """The mask's bounding box, scaled to another resolution (at least one pixel)."""
    ys, xs = np.nonzero(mask)
    y0, x0 = int(ys.min() * scale), int(xs.min() * scale)
    y1 = max(y0 + 1, round((ys.max() + 1) * scale))
    x1 = max(x0 + 1, round((xs.max() + 1) * scale))
    return slice(y0, y1), slice(x0, x1)


def instances(ws, seg, names: list[str]) -> dict:
    """Per annotated instance: pooled features, mean RGB, raw crop, FO index, image key."""
    from fomtool.data.images import read_image
    from fomtool.evaluation.eval_seg import gt_mask, load_testset

    rows: dict[str, list] = {k: [] for k in ("feat", "grid", "rgb", "crop", "seen", "fo", "image")}
    fo_ids: list[str] = []
    groups: dict[str, str | None] = {}
    for name in names:
        ts = load_testset(ws, name)
        fo_ids = fo_ids or ts.fo_ids
        if ts.fo_ids != fo_ids:
            raise SystemExit(f"test set {name} has other FOs than {names[0]}")
        groups.update(ts.groups)
        for im in ts.images:
            rgb = read_image(ts.path / "images" / im["file_name"])
            with torch.no_grad():
                vis = seg.vision(seg.preprocess([rgb]))
            x4 = vis.fpn[0][0]
            # the image as the segmenter sees it (resized to its input), for the crop control
            s = seg.pixel_size
            seen = cv2.resize(rgb, (s, s), interpolation=cv2.INTER_AREA)
            for fo, rles in ts.masks.get(im["id"], {}).items():
                mask = gt_mask(rles)
                rows["feat"].append(vis.mask_pooled(torch.from_numpy(mask)[None], [0])[0])
                # the x4 map over the box on a 5 x 3 grid: where on the object, not just what
                grid = F.adaptive_avg_pool2d(
                    x4[(slice(None), *_box(mask, x4.shape[-1] / rgb.shape[1]))], (5, 3)
                )
                rows["grid"].append(grid.flatten())
                rows["rgb"].append(torch.from_numpy(rgb[mask].mean(0) / 255.0).float())
                small = cv2.resize(rgb[_box(mask, 1.0)], CROP, interpolation=cv2.INTER_AREA)
                rows["crop"].append(torch.from_numpy(small.reshape(-1) / 255.0).float())
                small = cv2.resize(
                    seen[_box(mask, s / rgb.shape[0])], CROP, interpolation=cv2.INTER_AREA
                )
                rows["seen"].append(torch.from_numpy(small.reshape(-1) / 255.0).float())
                rows["fo"].append(fo_ids.index(fo))
                rows["image"].append(f"{name}/{im['id']}")
    return {"rows": rows, "fo_ids": fo_ids, "groups": [groups[f] for f in fo_ids]}


def probe(z: torch.Tensor, y: torch.Tensor, test: torch.Tensor, groups: list, seed: int = 0):
    """Within-group accuracy of a linear probe trained on ~test, scored on test."""
    torch.manual_seed(seed)
    z = (z - z[~test].mean(0)) / (z[~test].std(0) + 1e-6)
    lin = torch.nn.Linear(z.shape[1], len(groups))
    opt = torch.optim.AdamW(lin.parameters(), 1e-2, weight_decay=1e-2)
    for _ in range(500):
        opt.zero_grad()
        F.cross_entropy(lin(z[~test]), y[~test]).backward()
        opt.step()
    with torch.no_grad():
        logits = lin(z[test])
    hits, chance, n = 0, 0.0, 0
    for row, label in zip(logits, y[test].tolist(), strict=True):
        mates = [i for i, g in enumerate(groups) if g is not None and g == groups[label]]
        if len(mates) < 2:
            continue  # an FO without look-alikes says nothing here
        n += 1
        chance += 1 / len(mates)
        hits += int(mates[int(row[mates].argmax())] == label)
    return {"accuracy": round(hits / max(n, 1), 3), "chance": round(chance / max(n, 1), 3), "n": n}


def raw_cnn_probe(ws, names: list[str], sizes: list[int], images: list[str], held: set) -> dict:
    """Within-group accuracy of the frozen packaged CNN's stride-8 and stride-16 maps,
    mask-pooled, with the image resized to each size (same instances and split as above)."""
    from fomtool.data.images import read_image
    from fomtool.evaluation.eval_seg import gt_mask, load_testset
    from fomtool.seg.efficientnet_lite import EfficientNetLite0

    net = EfficientNetLite0.pretrained()
    out = {}
    for px in sizes:
        rows: dict[str, list] = {"s8": [], "s16": [], "fo": [], "image": []}
        groups: dict[str, str | None] = {}
        fo_ids: list[str] = []
        for name in names:
            ts = load_testset(ws, name)
            fo_ids = fo_ids or ts.fo_ids
            groups.update(ts.groups)
            for im in ts.images:
                rgb = cv2.resize(read_image(ts.path / "images" / im["file_name"]), (px, px),
                                 interpolation=cv2.INTER_AREA)  # fmt: skip
                x = (torch.from_numpy(rgb).permute(2, 0, 1)[None].float() - 127.0) / 128.0
                with torch.no_grad():
                    _, s8, s16, _ = net(x)
                for fo, rles in ts.masks.get(im["id"], {}).items():
                    m = torch.from_numpy(gt_mask(rles)).float()[None, None]
                    for key, f in (("s8", s8), ("s16", s16)):
                        w = F.interpolate(m, size=f.shape[-2:], mode="area")
                        rows[key].append((f * w).sum((0, 2, 3)) / w.sum().clamp_min(1e-6))
                    rows["fo"].append(fo_ids.index(fo))
                    rows["image"].append(f"{name}/{im['id']}")
        y = torch.tensor(rows["fo"])
        test = torch.tensor([i in held for i in rows["image"]])
        g = [groups[f] for f in fo_ids]
        out[str(px)] = {f"{k}_grid{px // int(k[1:])}": probe(torch.stack(rows[k]), y, test, g)
                        for k in ("s8", "s16")}  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("testsets", nargs="+")
    ap.add_argument("-w", "--workspace", default=".")
    ap.add_argument("--checkpoint", default=None, help="default: the workspace's segmenter")
    ap.add_argument("--size", type=int, default=0, help="image size (0: the checkpoint's own)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--raw-cnn", type=int, nargs="*", default=[], metavar="PX",
                    help="also probe the packaged CNN's own maps (strides 8 and 16, "
                    "mask-pooled) with the image at each PX: what a grid of that stride at "
                    "that input could see before any training")  # fmt: skip
    a = ap.parse_args()
    from fomtool.seg.sam3 import Segmenter
    from fomtool.workspace import Workspace

    ws = Workspace.open(a.workspace)
    settings = dict(ws.settings["segmenter"], device="cpu")
    if a.checkpoint:
        settings["checkpoint"] = a.checkpoint
    if a.size:
        settings["image_size"] = a.size
    seg = Segmenter.from_settings(settings)
    data = instances(ws, seg, a.testsets)
    r = data["rows"]
    y = torch.tensor(r["fo"])
    images = sorted(set(r["image"]))
    rng = np.random.default_rng(0)
    held = set(rng.choice(images, round(len(images) * TEST_SHARE), replace=False).tolist())
    test = torch.tensor([i in held for i in r["image"]])
    z = torch.stack(r["feat"])
    d = z.shape[1] // 3  # mask_pooled puts the x4, x2 and x1 levels side by side
    out = {
        "checkpoint": settings["checkpoint"],
        "sha256": seg.sha256[:12],
        "image_size": seg.image_size,
        "instances": {"train": int((~test).sum()), "test": int(test.sum())},
        "features": probe(torch.stack(r["feat"]), y, test, data["groups"]),
        "features_box_grid": probe(torch.stack(r["grid"]), y, test, data["groups"]),
        **{
            f"features_{level}": probe(z[:, k * d : (k + 1) * d], y, test, data["groups"])
            for k, level in enumerate(("x4", "x2", "x1"))
        },
        # SAM3's fusion encoder, decoder and presence read the x1 level only
        "read_grid": seg.image_size // 14,
        "mean_rgb": probe(torch.stack(r["rgb"]), y, test, data["groups"]),
        "raw_crop": probe(torch.stack(r["crop"]), y, test, data["groups"]),
        "raw_crop_model_input": probe(torch.stack(r["seen"]), y, test, data["groups"]),
    }
    out["features_read"] = {**out["features_x1"], "level": "x1"}
    if a.raw_cnn:
        out["raw_cnn"] = raw_cnn_probe(ws, a.testsets, a.raw_cnn, images, held)
    if a.json:
        print(json.dumps(out))
        return
    print(f"{out['checkpoint']} ({out['sha256']}) at {out['image_size']} px, {out['instances']}"
          f"; the heads read a {out['read_grid']} x {out['read_grid']} grid")  # fmt: skip
    raw = {f"raw_cnn_{px}px_{k}": v for px, levels in out.get("raw_cnn", {}).items()
           for k, v in levels.items()}  # fmt: skip
    for k, p in [*((k, out[k]) for k in (
            "features", "features_read", "features_x4", "features_x2", "features_x1",
            "features_box_grid", "mean_rgb", "raw_crop", "raw_crop_model_input")),
            *raw.items()]:  # fmt: skip
        print(f"  {k:20s} within-group accuracy {p['accuracy']:.3f} (chance {p['chance']:.3f}, "
              f"n={p['n']})")  # fmt: skip


if __name__ == "__main__":
    main()
