"""How well FOM-SAM3 sees the FOs on the policy's own views: the FSAE cache of a run trained
with segmenter masks against the cache of a `--masks oracle` run on the same demonstrations.

Both caches hold, per frame and FO-view ([active@static, passive@static, active@wrist,
passive@wrist]), whether the FO was found and its mask's box. The oracle's "found" is the
simulator's "visible". Per FO-view this prints:
- `visible`: the share of frames where the FO shows at all;
- `found`: the share where FOM-SAM3 accepts a detection;
- `recall`: found where visible;
- `false_finds`: found where not visible;
- the box IoU with the exact mask's box where both have one (mean, and the share >= 0.5).

A policy trained on segmenter masks learns from exactly these detections.

    .venv/bin/python bench/diagnostics/fsae_mask_agreement.py -w WS policies/Collect_Can/dp/RUN \\
        policies/Collect_Can/dp/RUN-oracle [--json]
    .venv/bin/python bench/diagnostics/fsae_mask_agreement.py -w WS policies/Lid_Cup/act/RUN \
        --recorded

`--until T` counts only each episode's first T frames (20: the first 2 s, the approach).
`--recorded` takes the truth from the demonstrations' own `/sim/masks` (what an oracle cache
would be built from) instead of an oracle run's cache: no oracle cache needed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from safetensors import safe_open  # noqa: E402

from fomtool.data.episodes import read_episode  # noqa: E402
from fomtool.policies.dataset import VIEWS, CacheBuilder, CacheSpec  # noqa: E402
from fomtool.policies.fsae import mask_box  # noqa: E402
from fomtool.policies.run import Run  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402

FO_VIEWS = ("active@static", "passive@static", "active@wrist", "passive@wrist")


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of normalised [cx, cy, w, h] boxes, elementwise over the leading dimensions."""
    def corners(x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return (x[..., 0] - x[..., 2] / 2, x[..., 1] - x[..., 3] / 2,
                x[..., 0] + x[..., 2] / 2, x[..., 1] + x[..., 3] / 2)  # fmt: skip

    ax0, ay0, ax1, ay1 = corners(a)
    bx0, by0, bx1, by1 = corners(b)
    inter = (torch.minimum(ax1, bx1) - torch.maximum(ax0, bx0)).clamp(min=0) * \
        (torch.minimum(ay1, by1) - torch.maximum(ay0, by0)).clamp(min=0)
    union = a[..., 2] * a[..., 3] + b[..., 2] * b[..., 3] - inter
    return inter / union.clamp(min=1e-9)


def cache_folder(ws: Workspace, run: Path) -> Path:
    meta = json.loads(Run(run).info.read_text())
    key = meta["cache_key"]
    return CacheBuilder(ws, meta["task"], CacheSpec(kind=key["kind"])).folder(key)


def recorded_truth(path: Path) -> tuple[torch.Tensor, torch.Tensor]:
    """(frames, 4) visible flags and [cx, cy, w, h] boxes from a demonstration's recorded masks,
    in the cache's FO-view order."""
    ep = read_episode(path)
    fos = (ep.meta["active"], ep.meta["passive"])
    present = torch.zeros(len(ep), len(VIEWS) * len(fos))
    boxes = torch.zeros(len(ep), len(VIEWS) * len(fos), 4)
    for i in range(len(ep)):
        for a, view in enumerate(VIEWS):
            masks = ep.masks(view, i)
            for b, fo in enumerate(fos):
                box = mask_box(torch.from_numpy(masks[fo])) if fo in masks else None
                if box is not None:
                    present[i, a * len(fos) + b] = 1
                    boxes[i, a * len(fos) + b] = box
    return present, boxes


def agreement(found: torch.Tensor, visible: torch.Tensor, iou: torch.Tensor
              ) -> dict[str, dict[str, float | None]]:  # fmt: skip
    """Per FO-view figures from (frames, 4) found / visible flags and box IoUs."""
    out = {}
    for j, name in enumerate(FO_VIEWS):
        f, v, i = found[:, j].bool(), visible[:, j].bool(), iou[:, j]
        both = f & v

        def share(x: torch.Tensor, of: torch.Tensor) -> float | None:
            return round(float(x.sum() / of.sum()), 4) if of.any() else None

        out[name] = {"visible": share(v, torch.ones_like(v)), "found": share(f, torch.ones_like(f)),
                     "recall": share(both, v), "false_finds": share(f & ~v, ~v),
                     "box_iou": round(float(i[both].mean()), 4) if both.any() else None,
                     "box_iou_0.5": share(i[both] >= 0.5, both)}  # fmt: skip
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("segmenter_run", help="a run trained with segmenter masks")
    ap.add_argument("oracle_run", nargs="?", help="a --masks oracle run on the same demos")
    ap.add_argument("--recorded", action="store_true",
                    help="truth from the demos' recorded masks, not an oracle run")  # fmt: skip
    ap.add_argument("--until", type=int, default=None,
                    help="only each episode's frames before this one (20 = the first 2 s)")
    ap.add_argument("-w", "--workspace", default=".")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.until is not None and args.until < 1:
        print("error: --until must be 1 or more", file=sys.stderr)
        return 2
    if (args.oracle_run is None) != args.recorded:
        print("error: give an oracle run or --recorded (one of them)", file=sys.stderr)
        return 2
    ws = Workspace.open(args.workspace)
    seg_dir = cache_folder(ws, ws.root / args.segmenter_run)
    ora_dir = None if args.recorded else cache_folder(ws, ws.root / args.oracle_run)
    task = json.loads(Run(ws.root / args.segmenter_run).info.read_text())["task"]
    found, visible, ious, episodes = [], [], [], 0
    for f in sorted(seg_dir.glob("*.safetensors")):
        # named by episode and file checksum: the same recording
        if ora_dir is not None and not (ora_dir / f.name).is_file():
            continue
        if ora_dir is None:
            recording = ws.demos_dir(task) / (f.name.rsplit("-", 1)[0] + ".mcap")
            truth, truth_boxes = recorded_truth(recording)
        else:
            with safe_open(ora_dir / f.name, "pt") as b:
                truth, truth_boxes = b.get_tensor("present"), b.get_tensor("boxes")
        with safe_open(f, "pt") as a:
            present, boxes = a.get_tensor("present"), a.get_tensor("boxes")
        if len(present) != len(truth):
            print(f"error: {f.name} caches {len(present)} frames, its truth has {len(truth)}",
                  file=sys.stderr)  # fmt: skip
            return 2
        found.append(present[: args.until])
        ious.append(box_iou(boxes, truth_boxes)[: args.until])
        visible.append(truth[: args.until])
        episodes += 1
    if not episodes:
        print(f"error: no episode cached in both {seg_dir} and {ora_dir or 'the demos'}",
              file=sys.stderr)  # fmt: skip
        return 2
    result = {"episodes": episodes, "frames": int(sum(len(x) for x in found)),
              "fo_views": agreement(torch.cat(found), torch.cat(visible), torch.cat(ious))}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{result['episodes']} episodes, {result['frames']} frames")
        for name, r in result["fo_views"].items():
            print(f"{name:15s} {json.dumps(r)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
