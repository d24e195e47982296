"""The segmenter's recall on the views a policy made for itself: every recorded rollout
tick's FO detections (`/fo/detections/<view>`) scored against the simulator's exact masks
of the same arm pose.

A rollout records what the policy saw (the held detection of each FO and view, its mask
outline) but not the simulator's truth. This bench rebuilds each episode's scene
(rollout/scenario.py: a pure function of seed, episode and setting), puts the arm in the
recorded follower pose of every `--every`-th tick (joints and gripper, set kinematically)
and renders both robot views' object maps. The objects stand where the scene placed them:
the summary's `target_moved_m` (and its `confusers_moved`, the confusers moved over 1 cm)
say how far that is from the truth: a policy that never lifted or pushed anything is
replayed exactly. Per FO role and view:
- `visible`: ticks where the FO shows in the view at all;
- `found`: ticks with a detection (fresh or held);
- `recall`: detections on the FO where it is visible (the outline covers it most);
- `on_lookalike`, `on_other`: detections that cover a group mate / anything else most;
- `missed`: visible but no detection; `false_finds`: a detection where it is not visible.

A policy whose wrist view has no lid in it is off course (policy error); one whose wrist
view has the lid and no detection of it is blind (segmenter error).

    MUJOCO_GL=egl .venv/bin/python bench/diagnostics/segmenter_in_rollouts.py -w WS \\
        rollouts/Lid_Cup/act/demo [rollouts/Lid_Cup/act/similar ...] [--every 5] [--until T]
        [--json]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from fomtool.data.episodes import STATE_TOPIC, read_mcap  # noqa: E402
from fomtool.diagnostics.segmenter_on_scenes import classify  # noqa: E402
from fomtool.policies.dataset import VIEWS  # noqa: E402
from fomtool.rollout.episode import DETECTIONS_TOPIC  # noqa: E402
from fomtool.rollout.scenario import place, scenario_for  # noqa: E402
from fomtool.sim.lab import SimLab  # noqa: E402
from fomtool.sim.tasks import get_task  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402

KEYS = ("ticks", "visible", "found", "recall", "on_lookalike", "on_other", "missed",
        "false_finds")  # fmt: skip


def outline_mask(outline: list[list[float]], shape: tuple[int, int]) -> np.ndarray | None:
    """The filled polygon of a recorded (normalised x, y) outline at `shape`, or None."""
    if len(outline) < 3:
        return None
    h, w = shape
    pts = np.round(np.array(outline) * (w, h)).astype(np.int32)
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [pts], 1)
    return m.astype(bool)


def read_ticks(path: Path) -> dict[int, dict]:
    """tick -> {"state": /robot/state, "static"/"wrist": the /fo/detections message}, from as
    much of the recording as is intact (`read_mcap`)."""
    ticks: dict[int, dict] = collections.defaultdict(dict)
    raw = read_mcap(path)
    for key, topic in (("state", STATE_TOPIC), *((v, DETECTIONS_TOPIC.format(v)) for v in VIEWS)):
        for m in raw.messages.get(topic, []):
            ticks[m.sequence][key] = json.loads(m.data)
    return ticks


def score_folder(lab: SimLab, folder: Path, every: int, until: int | None = None) -> dict:
    summary = json.loads((folder / "summary.json").read_text())
    task = get_task(summary["task"])
    reuse = summary["target"] if summary["setting"] == "reuse" else None
    counts = {(r, v): dict.fromkeys(KEYS, 0) for r in ("active", "passive") for v in VIEWS}
    moved, shifted = [], 0
    for ep in summary["episodes"]:
        sc = scenario_for(task, lab.spec, summary["demo_fo"], summary["passive"],
                          summary["setting"], ep["index"], summary["seed"], reuse)  # fmt: skip
        mates = {m.id for m in lab.spec.mates(sc.target)}
        place(sc, lab.arm)
        moved.append(ep.get("target_moved_m") or 0.0)
        shifted += bool(ep.get("confusers_moved"))
        roles = {"active": sc.target, "passive": sc.passive}
        for tick, rec in sorted(read_ticks(folder / ep["file"]).items()):
            if tick % every or "state" not in rec or (until is not None and tick >= until):
                continue
            lab.arm.reset(rec["state"]["joints_rad"], rec["state"]["gripper_m"])
            mujoco.mj_forward(lab.arm.model, lab.arm.data)
            for v in VIEWS:
                _, objmap = lab.cameras[v].read_segmented()
                ids = lab.cameras[v].renderer.ids
                dets = {d["role"]: d for d in rec.get(v, {}).get("fos", [])}
                for role, fo in roles.items():
                    c = counts[(role, v)]
                    det = dets.get(role)
                    mask = None if det is None else outline_mask(det["outline"], objmap.shape)
                    visible = fo in ids and bool((objmap == ids.index(fo)).any())
                    kind, _ = classify(mask, objmap, ids, fo, mates if role == "active" else set())
                    c["ticks"] += 1
                    c["visible"] += visible
                    c["found"] += mask is not None
                    if visible:
                        c["recall"] += kind == "target"
                        c["missed"] += mask is None
                    elif mask is not None:
                        c["false_finds"] += 1
                    c["on_lookalike"] += kind == "lookalike"
                    c["on_other"] += kind == "other"
    return {"folder": str(folder), "setting": summary["setting"], "policy": summary["policy"],
            "masks": summary.get("masks"), "episodes": len(summary["episodes"]),
            "every": every, "until": until, "target_moved_max_m": round(max(moved, default=0.0), 4),
            "episodes_moving_a_confuser": shifted,
            "fo_views": {f"{r}@{v}": c for (r, v), c in counts.items()}}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path, help="rollouts/<task>/<policy>/<setting>")
    ap.add_argument("-w", "--workspace", default=".")
    ap.add_argument("--every", type=int, default=5, help="score every Nth tick")
    ap.add_argument(
        "--until",
        type=int,
        default=None,
        help="only the ticks before this one (the approach: 20 = the first 2 s)",
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.until is not None and args.until < 1:
        print("error: --until must be 1 or more", file=sys.stderr)
        return 2
    if args.every < 1:
        print("error: --every must be 1 or more", file=sys.stderr)
        return 2
    ws = Workspace.open(args.workspace)
    lab = SimLab.open(ws)
    results = []
    try:
        for folder in args.folders:
            folder = folder if folder.is_absolute() else ws.root / folder
            r = score_folder(lab, folder, args.every, args.until)
            results.append(r)
            if not args.json:
                print(
                    f"{folder} (target moved {100 * r['target_moved_max_m']:.1f} cm at most; "
                    f"a confuser moved in {r['episodes_moving_a_confuser']} episodes)"
                )
                for k, c in r["fo_views"].items():
                    vis = max(1, c["visible"])
                    print(f"  {k:15s} visible {100 * c['visible'] / c['ticks']:5.1f} %  "
                          f"recall {100 * c['recall'] / vis:5.1f} %  missed "
                          f"{100 * c['missed'] / vis:5.1f} %  on look-alike {c['on_lookalike']}"
                          f"  on other {c['on_other']}  false finds {c['false_finds']}"
                          f"  ({c['ticks']} ticks)", flush=True)  # fmt: skip
    finally:
        lab.close()
    if args.json:
        print(json.dumps({"results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
