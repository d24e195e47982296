"""How far from the can's centre may a grasp close and still succeed? The scripted demonstrator
on Collect_Can with its grasp point moved horizontally by each `--radii` distance, in a
direction drawn per episode, over `--seeds` scenes: the success rate at each distance. The
demonstrator closes at a standstill, so this is the tolerance of a grasp made well, an upper
bound for a policy that closes while moving (docs/rollout.md, why a policy fails).

    MUJOCO_GL=egl .venv/bin/python bench/diagnostics/grasp_tolerance.py \\
        [--radii 0,10,15,20,25,30] [--seeds 10] [--json]

The offset moves the basket's drop point by as much (the task's script adds the style's
offset to both); the basket is 10 times wider than that.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from fomtool.diagnostics import print_rows  # noqa: E402
from fomtool.diagnostics.check_demonstrator import episode  # noqa: E402
from fomtool.errors import FomtoolError  # noqa: E402
from fomtool.rollout.report import wilson  # noqa: E402
from fomtool.sim.scenes import footprints  # noqa: E402
from fomtool.sim.world import build_model, generate_world  # noqa: E402

TASK, ACTIVE, PASSIVE = "Collect_Can", "black_can_1", "basket"  # the policy study's


def grasp_tolerance(radii_mm: list[float], seeds: int, first_seed: int = 0
                    ) -> tuple[list[dict[str, Any]], dict[str, Any]]:  # fmt: skip
    """One row per (distance, seed) and the success rate per distance."""
    if not radii_mm or min(radii_mm) < 0:
        raise FomtoolError("--radii: distances in mm, at least one, none negative")
    if seeds < 1:
        raise FomtoolError("--seeds must be at least 1")
    spec = generate_world(0)
    model = build_model(spec)
    radii = footprints(model)
    rows, t0 = [], time.perf_counter()
    for r in radii_mm:
        for seed in range(first_seed, first_seed + seeds):
            # the direction depends on the seed only: every distance moves the grasp the same way
            angle = np.random.default_rng([seed, 7]).uniform(0, 2 * np.pi)
            offset = r / 1000 * np.array([np.cos(angle), np.sin(angle)])
            out = episode(spec, model, radii, TASK, ACTIVE, PASSIVE, seed, distractors=0,
                          offset_xy_m=offset)  # fmt: skip
            rows.append({"radius_mm": r, "seed": seed, "angle_deg": round(np.degrees(angle), 1),
                         "success": out["success"], "failure": out["failure"]})  # fmt: skip
    per = {}
    for r in radii_mm:
        k = sum(x["success"] for x in rows if x["radius_mm"] == r)
        lo, hi = wilson(k, seeds)
        per[f"{r:g}"] = {"successes": k, "n": seeds, "wilson95": [round(lo, 3), round(hi, 3)]}
    summary = {"task": TASK, "active": ACTIVE, "by_radius_mm": per,
               "wall_s": round(time.perf_counter() - t0, 1)}  # fmt: skip
    return rows, summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--radii", default="0,10,15,20,25,30", help="grasp offsets, mm")
    ap.add_argument("--seeds", type=int, default=10, help="scenes per distance")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        radii = [float(x) for x in args.radii.split(",") if x.strip()]
        rows, summary = grasp_tolerance(radii, args.seeds, args.first_seed)
    except (FomtoolError, ValueError) as e:
        print(f"grasp_tolerance: error: {e}", file=sys.stderr)
        return 1
    print_rows(rows, summary, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
