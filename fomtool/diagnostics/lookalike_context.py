"""How much look-alikes standing beside the target change a trained policy's first plan,
with the target's mask held fixed: the part of the `similar` setting that FSAE's focus does
not remove.

For each episode index the `demo` and `similar` scenes put the target and the passive object
on the same spots (rollout/scenario.py); only the look-alikes beside the target differ. This
renders both scenes at the first tick (the arm at rest), and for a `--masks oracle` run
predicts the first chunk four ways:

- A: the demo scene's images and masks (the reference);
- B: the similar scene's images and masks (what the rollout saw);
- C: the similar scene's images with the demo scene's masks: only the features change (the
  backbone's receptive field sees the neighbours inside the target's box);
- D: the demo scene's images with the similar scene's masks: only the masks change (a
  neighbour in front hides part of the target).

It prints mean |chunk - A| over the six joints (rad) for B, C, D, the same for A of two
different episodes (how much the target's position moves the plan: the signal), the IoU of
the target's mask between the two scenes per view, and how far the look-alikes move the
target's in-mask features (C against A, the RMS of the change over the RMS of A's features,
per view: the scale `feature_noise` trains against) at the FPN level FSAE reads and, by the
same measure, at each of the segmenter's levels (`by_level`). A scene-level run gets B only.

    MUJOCO_GL=egl .venv/bin/python bench/diagnostics/lookalike_context.py -w WS \\
        policies/Collect_Can/act/RUN [--episodes 10] [--seed 0] [--threads 1] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from fomtool.data.episodes import read_episode  # noqa: E402
from fomtool.diagnostics.policy_open_loop import load_run  # noqa: E402
from fomtool.policies.dataset import VIEWS  # noqa: E402
from fomtool.policies.fsae import mask_box, roi_features  # noqa: E402
from fomtool.policies.inference import Policy  # noqa: E402
from fomtool.policies.run import trained_fos  # noqa: E402
from fomtool.rollout.scenario import place, scenario_for  # noqa: E402
from fomtool.sim.lab import SimLab  # noqa: E402
from fomtool.sim.tasks import get_task  # noqa: E402


def render(lab: SimLab, scenario, fos: tuple[str, str]) -> tuple[dict, dict]:
    """Both views of the scenario at rest, and the simulator's masks of `fos` in each."""
    place(scenario, lab.arm)
    images, truth = {}, {}
    for v in VIEWS:
        frame, objmap = lab.cameras[v].read_segmented()
        ids = lab.cameras[v].renderer.ids
        images[v] = frame.image
        truth[v] = {fo: objmap == ids.index(fo) for fo in fos
                    if fo in ids and (objmap == ids.index(fo)).any()}  # fmt: skip
    return images, truth


def first_chunk(policy: Policy, images: dict, rest: Any, truth: dict | None
                ) -> tuple[np.ndarray, dict]:  # fmt: skip
    """The chunk planned from `images` (and masks `truth`) with the arm at rest (`rest`: a
    demonstration's first sample, the ready pose every episode starts in), and the
    observation it was planned from."""
    policy.reset()
    policy.generator.manual_seed(0)  # DP: the same noise for every variant
    obs = policy.observation(images, rest.end_pose, rest.gripper_m, truth, rest.joints_rad)
    return policy.chunk(obs), obs


def feature_change(a: dict, c: dict) -> dict[str, float]:
    """RMS(features of c - features of a) / RMS(features of a) of the active FO in each view
    (FSAE's FO-views are [active@static, passive@static, active@wrist, passive@wrist])."""
    out = {}
    for i, v in enumerate(VIEWS):
        j = 2 * i
        if a["present"][0, j] and c["present"][0, j]:
            ha, hc = a["fsae"][0, j].float(), c["fsae"][0, j].float()
            out[v] = round(relative_change(ha, hc), 4)
    return out


def relative_change(a: torch.Tensor, c: torch.Tensor) -> float:
    return float((c - a).pow(2).mean().sqrt() / a.pow(2).mean().sqrt())


@torch.no_grad()
def change_by_level(seg: Any, image_a: np.ndarray, image_c: np.ndarray, mask: np.ndarray
                    ) -> dict[str, float]:  # fmt: skip
    """The in-mask features' relative change (as `feature_change`) at each FPN level of the
    segmenter, keyed by the level's grid ("48x48"): which level sees the neighbours least."""
    m = torch.from_numpy(mask)
    box = mask_box(m)
    if box is None:
        return {}
    va, vc = (seg.vision(seg.preprocess([im])) for im in (image_a, image_c))
    out = {}
    for fa, fc in zip(va.fpn, vc.fpn, strict=True):
        ha, hc = (roi_features(f[0].float(), m.float(), box) for f in (fa, fc))
        out["x".join(map(str, fa.shape[-2:]))] = round(relative_change(ha, hc), 4)
    return out


def mask_iou(a: np.ndarray | None, b: np.ndarray | None) -> float | None:
    if a is None or b is None:
        return None
    return float((a & b).sum() / max(1, (a | b).sum()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a trained run folder (relative to the workspace or absolute)")
    ap.add_argument("-w", "--workspace", default=".")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    ws, policy, oracle = load_run(args.workspace, args.run, args.threads)
    meta = policy.meta
    if policy.vision.segmenter and not oracle:
        print("error: a --masks oracle run or a scene-level run (the masks are held fixed from "
              "the simulator)", file=sys.stderr)  # fmt: skip
        return 2
    task = get_task(meta["task"])
    first = read_episode(sorted(ws.demos_dir(meta["task"]).glob("episode_*.mcap"))[0])
    active, passive = trained_fos(meta)
    if active is None:  # a run trained before its policy.json named its FOs
        active, passive = first.meta["active"], first.meta["passive"]
    fos = (active, passive)
    policy.fo_ids = fos
    rest = first[0]
    lab = SimLab.open(ws)
    rows, plans = [], []
    try:
        for e in range(args.episodes):
            scenes = {s: scenario_for(task, lab.spec, active, passive, s, e, args.seed)
                      for s in ("demo", "similar")}  # fmt: skip
            (img_a, tr_a), (img_b, tr_b) = (render(lab, scenes[s], fos) for s in scenes)
            if not policy.vision.segmenter:
                tr_a = tr_b = None
            a, obs_a = first_chunk(policy, img_a, rest, tr_a)
            b, _ = first_chunk(policy, img_b, rest, tr_b)
            row = {"episode": e, "confusers": scenes["similar"].confusers,
                   "B_similar": float(np.abs(b - a)[:, :6].mean())}  # fmt: skip
            if policy.vision.segmenter:
                c, obs_c = first_chunk(policy, img_b, rest, tr_a)
                d, _ = first_chunk(policy, img_a, rest, tr_b)
                row["C_features_only"] = float(np.abs(c - a)[:, :6].mean())
                row["D_masks_only"] = float(np.abs(d - a)[:, :6].mean())
                row["target_iou"] = {v: mask_iou(tr_a[v].get(active), tr_b[v].get(active))
                                     for v in VIEWS}  # fmt: skip
                row["feature_change"] = feature_change(obs_a, obs_c)
                row["by_level"] = {v: change_by_level(policy.seg, img_a[v], img_b[v],
                                                      tr_a[v][active])
                                   for v in VIEWS if active in tr_a[v]}  # fmt: skip
            rows.append(row)
            plans.append(a)
            if not args.json:
                print(json.dumps(row), flush=True)
    finally:
        lab.close()
    signal = [float(np.abs(plans[i] - plans[j])[:, :6].mean())
              for i in range(len(plans)) for j in range(len(plans)) if i != j]  # fmt: skip
    keys = [k for k in ("B_similar", "C_features_only", "D_masks_only") if k in rows[0]]
    mean = {k: round(float(np.mean([r[k] for r in rows])), 5) for k in keys}
    mean["A_other_episode"] = round(float(np.mean(signal)), 5) if signal else None
    for v in VIEWS:
        ious = [r["target_iou"][v] for r in rows if r.get("target_iou", {}).get(v) is not None]
        if ious:
            mean[f"target_iou_{v}"] = round(float(np.mean(ious)), 4)
        changes = [r["feature_change"][v] for r in rows if v in r.get("feature_change", {})]
        if changes:
            mean[f"feature_change_{v}"] = round(float(np.mean(changes)), 4)
        levels = [r["by_level"][v] for r in rows if v in r.get("by_level", {})]
        if levels:
            mean[f"by_level_{v}"] = {k: round(float(np.mean([lv[k] for lv in levels])), 4)
                                     for k in levels[0]}  # fmt: skip
    out = {"run": str(args.run), "policy": meta["policy"], "oracle": oracle,
           "episodes": rows, "mean": mean}  # fmt: skip
    print(json.dumps(out) if args.json else "mean: " + json.dumps(mean))
    return 0


if __name__ == "__main__":
    sys.exit(main())
