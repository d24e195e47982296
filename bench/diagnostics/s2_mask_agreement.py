"""What the S2-style DP's mask channel holds on its own demonstrations: the dp-s2 cache (the
union of the segmenter's text-prompt detections of the active and passive FOs' category
phrases, per view, at the policy's image size) against the simulator's exact masks stored in
the recordings.

Per view this prints, over the frames where the FO shows:
- `active_covered`, `passive_covered`: the share of the FO's exact mask inside the channel
  (pixels, mean over frames), and `active_missed`: frames where the channel covers under
  half of it;
- `inside_fos`: the share of the channel's pixels on the two FOs (the rest is the arm, the
  table or another object);
- `empty`: frames with an empty channel.

    .venv/bin/python bench/diagnostics/s2_mask_agreement.py -w WS policies/Collect_Can/dp-s2/RUN \\
        [--episodes 20] [--json]      (or cache/policies/Collect_Can/s2-<key> for the run)
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
from safetensors import safe_open  # noqa: E402

from fomtool.data.episodes import read_episode  # noqa: E402
from fomtool.diagnostics.fsae_mask_agreement import cache_folder  # noqa: E402
from fomtool.policies.dataset import VIEWS, _resize, task_episodes  # noqa: E402
from fomtool.policies.run import Run  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402


def exact(mask: np.ndarray | None, size: int, like: np.ndarray) -> np.ndarray:
    """An exact mask at the channel's size, resized as the channel's own masks are."""
    if mask is None:
        return np.zeros_like(like, bool)
    return _resize(mask.astype(np.uint8) * 255, size) > 127


def agreement(rows: list[dict[str, float]]) -> dict[str, float | None]:
    def mean(key: str) -> float | None:
        vals = [r[key] for r in rows if r.get(key) is not None]
        return round(float(np.mean(vals)), 4) if vals else None

    act = [r for r in rows if r.get("active_covered") is not None]
    return {"frames": len(rows), "active_visible": len(act),
            "active_covered": mean("active_covered"), "passive_covered": mean("passive_covered"),
            "active_missed": round(sum(r["active_covered"] < 0.5 for r in act) / len(act), 4)
            if act else None,
            "inside_fos": mean("inside_fos"),
            "empty": round(sum(r["empty"] for r in rows) / len(rows), 4) if rows else None,
            }  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a dp-s2 run (its cache is read), or its cache folder")
    ap.add_argument("-w", "--workspace", default=".")
    ap.add_argument("--episodes", type=int, default=0, help="the first N cached episodes (0: all)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    ws = Workspace.open(args.workspace)
    run = ws.root / args.run
    if (run / "key.json").is_file():  # the cache folder itself: cache/policies/<task>/s2-*
        folder, task = run, run.parent.name
    else:
        folder, task = cache_folder(ws, run), json.loads(Run(run).info.read_text())["task"]
    recordings = {p.name.split(".")[0]: p for p in task_episodes(ws, task)}
    files = sorted(folder.glob("*.safetensors"))
    if args.episodes:
        files = files[: args.episodes]
    rows: dict[str, list[dict[str, float]]] = {v: [] for v in VIEWS}
    for f in files:
        path = recordings.get(f.name.rsplit("-", 1)[0])
        if path is None:
            continue
        ep = read_episode(path)
        active, passive = ep.meta["active"], ep.meta["passive"]
        with safe_open(f, "pt") as t:
            channel = t.get_tensor("s2mask").numpy() > 127  # (n, views, size, size)
        size = channel.shape[-1]
        for i in range(len(ep)):
            for j, view in enumerate(VIEWS):
                ch = channel[i, j]
                truth = ep.masks(view, i)
                a = exact(truth.get(active), size, ch)
                p = exact(truth.get(passive), size, ch)
                rows[view].append({
                    "active_covered": float((ch & a).sum() / a.sum()) if a.any() else None,
                    "passive_covered": float((ch & p).sum() / p.sum()) if p.any() else None,
                    "inside_fos": float((ch & (a | p)).sum() / ch.sum()) if ch.any() else None,
                    "empty": float(not ch.any())})  # fmt: skip
    if not rows[VIEWS[0]]:
        print(f"error: no cached episode of {folder} matches a recording", file=sys.stderr)
        return 2
    result = {"episodes": len(files), "views": {v: agreement(r) for v, r in rows.items()}}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{result['episodes']} episodes")
        for view, r in result["views"].items():
            print(f"{view:7s} {json.dumps(r)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
