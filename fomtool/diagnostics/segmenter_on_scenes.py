"""Which object FOM-SAM3 finds for the target in the rollout settings' scenes, against the
category text prompt: the segmenter's recall on the policy's own views, per setting.

Each episode's scene of each setting (rollout/scenario.py: the same scenes every method
meets) is rendered at the first tick, the arm at rest, both robot views. The target's FO
memory (in `reuse` the SimilarFO's own memory: the swap a reused policy relies on) and the
text prompt of its category phrase each give their top detection at the threshold; it is
scored against the simulator's exact masks: `target` when it covers the target most (IoU
with the target also reported), `lookalike` when it covers a group mate of the target most,
`other` another object or the background, `none` when nothing is accepted; `visible`
counts the scenes where the target shows in that view at all. An FSAE policy
sees the FO through this detection, so a `lookalike` row is a policy steered to the wrong can.

    MUJOCO_GL=egl .venv/bin/python bench/diagnostics/segmenter_on_scenes.py -w WS \\
        --task Collect_Can \\
        [--active black_can_1 --passive basket] [--episodes 10] [--seed 0] [--threads 1] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from fomtool.memory import bank  # noqa: E402
from fomtool.policies.dataset import DEFAULT_THRESHOLD, VIEWS  # noqa: E402
from fomtool.rollout.scenario import SETTINGS, place, scenario_for  # noqa: E402
from fomtool.seg.sam3 import Segmenter  # noqa: E402
from fomtool.sim.lab import SimLab  # noqa: E402
from fomtool.sim.tasks import get_task  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402

KINDS = ("target", "lookalike", "other", "none")


def classify(mask: np.ndarray | None, objmap: np.ndarray, ids: list[str], target: str,
             mates: set[str]) -> tuple[str, float]:  # fmt: skip
    """(kind, IoU with the target) of one detection mask against the exact object map."""
    truth = objmap == ids.index(target) if target in ids else np.zeros_like(objmap, bool)
    if mask is None:
        return "none", 0.0
    iou = float((mask & truth).sum() / max(1, (mask | truth).sum()))
    covered = objmap[mask]
    covered = covered[covered >= 0]
    if not covered.size:
        return "other", iou
    best = ids[int(np.bincount(covered).argmax())]
    return ("target" if best == target else "lookalike" if best in mates else "other"), iou


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-w", "--workspace", default=".")
    ap.add_argument("--task", default="Collect_Can")
    ap.add_argument("--active", default=None, help="the DemoFO [default: the demonstrations']")
    ap.add_argument("--passive", default=None)
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ws = Workspace.open(args.workspace)
    task = get_task(args.task)
    active, passive = args.active, args.passive
    if active is None or passive is None:
        from fomtool.data.episodes import read_episode

        meta = read_episode(sorted(ws.demos_dir(args.task).glob("episode_*.mcap"))[0]).meta
        active, passive = active or meta["active"], passive or meta["passive"]
    seg = Segmenter.from_settings(ws.settings["segmenter"])
    lab = SimLab.open(ws)
    results: dict[str, dict] = {}
    memories: dict[str, bank.Memory] = {}
    try:
        for setting in args.settings.split(","):
            counts = {(m, v): dict.fromkeys((*KINDS, "visible"), 0)
                      for m in ("fom", "text") for v in VIEWS}  # fmt: skip
            ious: dict[tuple[str, str], list[float]] = {k: [] for k in counts}
            for e in range(args.episodes):
                sc = scenario_for(task, lab.spec, active, passive, setting, e, args.seed)
                mates = {m.id for m in lab.spec.mates(sc.target)}
                if sc.target not in memories:
                    memories[sc.target] = bank.load(ws, sc.target, seg)
                memory = memories[sc.target]
                tokens, valid = memory.batch(seg.device)
                place(sc, lab.arm)
                for v in VIEWS:
                    frame, objmap = lab.cameras[v].read_segmented()
                    ids = lab.cameras[v].renderer.ids
                    size = objmap.shape
                    visible = sc.target in ids and bool((objmap == ids.index(sc.target)).any())
                    vis = seg.vision(seg.preprocess([frame.image]))
                    with torch.no_grad():
                        fom = seg.detect(seg.forward(vis, tokens, valid), args.threshold,
                                         out_size=size)[0]  # fmt: skip
                        text = seg.detect(seg.segment([frame.image], [memory.phrase]),
                                          args.threshold, out_size=size)[0]  # fmt: skip
                    for m, det in (("fom", fom), ("text", text)):
                        kind, iou = classify(None if det is None else det.mask, objmap, ids,
                                             sc.target, mates)  # fmt: skip
                        counts[(m, v)][kind] += 1
                        counts[(m, v)]["visible"] += int(visible)
                        ious[(m, v)].append(iou)
            results[setting] = {f"{m}@{v}": {**counts[(m, v)],
                                             "target_iou": round(float(np.mean(ious[(m, v)])), 3)}
                                for m, v in counts}  # fmt: skip
            if not args.json:
                for k, r in results[setting].items():
                    print(f"{setting:12s} {k:12s} {json.dumps(r)}", flush=True)
    finally:
        lab.close()
    if args.json:
        print(json.dumps({"task": args.task, "active": active, "passive": passive,
                          "episodes": args.episodes, "seed": args.seed,
                          "threshold": args.threshold, "settings": results}))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
