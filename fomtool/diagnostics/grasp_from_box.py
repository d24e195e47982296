"""How precisely could a policy place its grasp from the target's box alone? A polynomial of
the target's static-view box at tick 0 (its centre, or centre and size), fitted by least squares
to the demonstrator's joints at its first closing over the first 80 % of the demonstrations, and
the TCP of the fitted joints on the other 20 %: a floor for a policy that reads the box (the
demonstrator's own closing beside it). A policy whose first plan closes farther from the target
than this (`policy_box_gain.py`) does not use what its box says.

    .venv/bin/python bench/diagnostics/grasp_from_box.py -w WS --task Lid_Cup [--limit 300] \\
        [--degrees 2,3] [--json]
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

from fomtool.data.episodes import read_episode  # noqa: E402
from fomtool.diagnostics import print_rows  # noqa: E402
from fomtool.diagnostics.policy_box_gain import first_closing, start_box  # noqa: E402
from fomtool.errors import FomtoolError  # noqa: E402
from fomtool.sim.arm import piper_tcp  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402

TRAIN_SHARE = 0.8
BOX_PARTS = {"centre": slice(0, 2), "centre+size": slice(0, 4)}


def grasp_rows(paths: list[Path]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(boxes (n, 4), closing joints (n, 6), target x, y (n, 2)) of the demonstrations that
    close and see the target in the static view at tick 0."""
    boxes, joints, targets = [], [], []
    for path in paths:
        ep = read_episode(path)
        closing, box = first_closing(ep), start_box(ep)
        if closing is None or box is None:
            continue
        boxes.append(box)
        joints.append(ep.action_joints[closing])
        targets.append(ep.meta["placements"][ep.meta["active"]][:2])
    return np.array(boxes), np.array(joints), np.array(targets)


def poly_features(x: np.ndarray, degree: int) -> np.ndarray:
    """(n, k) -> every monomial of the standardised columns up to `degree`, 1 first."""
    z = (x - x.mean(0)) / np.where(x.std(0) > 0, x.std(0), 1.0)
    cols = [np.ones(len(z))]
    for d in range(1, degree + 1):
        cols += [np.prod(z[:, c], 1) for c in itertools.combinations_with_replacement(
            range(z.shape[1]), d)]  # fmt: skip
    return np.stack(cols, 1)


def fit(inputs: np.ndarray, joints: np.ndarray, targets: np.ndarray, degree: int
        ) -> dict[str, Any]:  # fmt: skip
    """The fit on the first TRAIN_SHARE of the rows; the fitted joints' TCP from the target."""
    a = poly_features(inputs, degree)
    train = np.arange(len(a)) < int(TRAIN_SHARE * len(a))
    if train.sum() <= a.shape[1] or train.all():
        raise FomtoolError(f"{len(a)} demonstrations are too few for a degree-{degree} fit of "
                           f"{a.shape[1]} terms")  # fmt: skip
    coef, *_ = np.linalg.lstsq(a[train], joints[train], rcond=None)
    err = tcp_error_mm(a @ coef, targets)
    return {"degree": degree, "terms": a.shape[1],
            "train_mm_median": round(float(np.median(err[train])), 2),
            "held_out_mm_median": round(float(np.median(err[~train])), 2)}  # fmt: skip


def tcp_error_mm(joints: np.ndarray, targets: np.ndarray) -> np.ndarray:
    return np.array([np.linalg.norm(piper_tcp(q)[:2] - t) * 1000
                     for q, t in zip(joints, targets, strict=True)])  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-w", "--workspace", default=".")
    ap.add_argument("--task", default="Collect_Can")
    ap.add_argument("--limit", type=int, default=300, help="the first N demonstrations")
    ap.add_argument("--degrees", default="2,3")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    try:
        ws = Workspace.open(args.workspace)
        paths = sorted(ws.demos_dir(args.task).glob("episode_*.mcap"))[: args.limit]
        boxes, joints, targets = grasp_rows(paths)
        rows = [{"box": part, **fit(boxes[:, cols], joints, targets, int(d))}
                for part, cols in BOX_PARTS.items() for d in args.degrees.split(",")]
    except (FomtoolError, ValueError) as e:
        print(f"grasp_from_box: error: {e}", file=sys.stderr)
        return 1
    summary = {"task": args.task, "demonstrations": len(boxes),
               "demonstrator_mm_median": round(float(np.median(
                   tcp_error_mm(joints, targets))), 2)}  # fmt: skip
    print_rows(rows, summary, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
