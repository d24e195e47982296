"""The scripted demonstrator on the rollout settings' own scenes: can the task be done there
at all, and does doing it right move a look-alike?

Each episode places `fomtool rollout`'s scene of (setting, episode, seed) (`scenario_for`, the
same scenes every policy meets), then runs the scripted demonstrator for the episode's target
through the simulated PiPER on its CAN bus (no cameras), and applies rollout's outcome check
(`scenario.outcome`, the same success, wrong-object and "moved more than 1 cm" rules) after
the script ends or the task's time limit runs out. The demonstrator knows where the target is,
so a failure here is a scene the task cannot be done in by the demonstrations' motions, and a
confuser it moves is moved by the right motion, not by a wrong choice: the reference for a
policy's "moved a confuser" column. Where the task grasps (Collect_Can, Lid_Cup), each episode
also gives its first closing (`closing`: the time, the TCP's horizontal distance from the
target's placement and its height above the table, by `rollout_grasps.py`'s thresholds), to
set beside a policy's first closing on the same scene.

    MUJOCO_GL=egl .venv/bin/python bench/diagnostics/demonstrator_on_rollout_scenes.py -w WS \\
        --task Push_Box --active blue_box_1 --passive goal_pad [--settings demo similar] \\
        [--episodes 10] [--seed 0] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from fomtool.diagnostics.rollout_grasps import THRESHOLDS_M  # noqa: E402
from fomtool.errors import FomtoolError  # noqa: E402
from fomtool.robots.record import POST_ROLL_S  # noqa: E402
from fomtool.rollout.runner import TIME_LIMIT_S  # noqa: E402
from fomtool.rollout.scenario import SETTINGS, outcome, place, scenario_for  # noqa: E402
from fomtool.sim.arm import Arm  # noqa: E402
from fomtool.sim.demonstrator import ScriptedLeader  # noqa: E402
from fomtool.sim.piper import SimPiper  # noqa: E402
from fomtool.sim.tasks import Style, TaskScene, get_task  # noqa: E402
from fomtool.sim.world import load_world  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402


def episode(spec, model, task, scenario, style_seed: int, limit_s: float) -> dict:
    arm = Arm(model, mujoco.MjData(model))
    place(scenario, arm)
    with SimPiper(arm) as sim:
        sim.reset()
        scene = TaskScene(arm, spec, scenario.target, scenario.passive)
        style = Style.draw(np.random.default_rng(style_seed))
        leader = ScriptedLeader(task, scene, style, sim.open_sender())
        sim.hooks.append(leader.on_step)
        sim.prime()
        t, closing = 0.0, None
        closing_m = THRESHOLDS_M.get(task.name, (None,))[0]
        while not leader.done and not leader.failure and t < limit_s:
            t = round(t + 0.1, 6)
            sim.advance_to(t)
            if closing is None and closing_m is not None and arm.gripper_opening() < closing_m:
                tcp = arm.tcp_pose()[0]
                gap = np.hypot(*(tcp[:2] - np.asarray(scenario.placements[scenario.target][:2])))
                # sim/world.py's table top is z = 0
                closing = {"t_s": t, "tcp_distance_m": round(float(gap), 4),
                           "tcp_height_m": round(float(tcp[2]), 4)}  # fmt: skip
        sim.advance_to(t + POST_ROLL_S)  # settle as record-demo does before its check
        timed_out = not leader.done and not leader.failure
        got = outcome(task, scene, scenario, timed_out)
    return {"setting": scenario.setting, "episode": scenario.episode, "target": scenario.target,
            "success": got["success"], "reason": got["reason"], "failure": leader.failure,
            "seconds": round(t, 1), "confusers_moved": got["confusers_moved"],
            "moved_m": {c: got["moved_m"][c] for c in scenario.confusers},
            **({} if closing_m is None else {"closing": closing})}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-w", "--workspace", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--active", required=True, help="the DemoFO")
    ap.add_argument("--passive", required=True)
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=SETTINGS)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0, help="rollout's --seed (the scenes)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    try:
        if args.episodes < 1:
            raise FomtoolError("--episodes must be at least 1")
        spec, model = load_world(Workspace.open(args.workspace))
        task = get_task(args.task)
        scenes = [scenario_for(task, spec, args.active, args.passive, s, i, args.seed)
                  for s in args.settings for i in range(args.episodes)]  # fmt: skip
    except FomtoolError as e:
        print(f"demonstrator_on_rollout_scenes: error: {e}", file=sys.stderr)
        return 1
    rows, t0 = [], time.perf_counter()
    for sc in scenes:
        # one motion style per episode index, whatever the setting: only the scene changes
        row = episode(spec, model, task, sc, style_seed=1000 * args.seed + sc.episode,
                      limit_s=TIME_LIMIT_S[task.name])  # fmt: skip
        rows.append(row)
        if not args.json:
            print(row, flush=True)
    totals = {}
    for s in args.settings:
        r = [x for x in rows if x["setting"] == s]
        totals[s] = {"n": len(r), "success": sum(x["success"] for x in r),
                     "moved_a_confuser": sum(bool(x["confusers_moved"]) for x in r),
                     "median_seconds": float(np.median([x["seconds"] for x in r]))}  # fmt: skip
    if args.json:
        print(json.dumps({"task": task.name, "demo_fo": args.active, "seed": args.seed,
                          "wall_s": round(time.perf_counter() - t0, 1), "totals": totals,
                          "episodes": rows}))  # fmt: skip
        return 0
    for s, t in totals.items():
        print(f"{task.name} {s}: the demonstrator succeeded {t['success']}/{t['n']}, moved a "
              f"confuser in {t['moved_a_confuser']}/{t['n']}, median {t['median_seconds']:.1f} "
              "simulated s")  # fmt: skip
    print(f"wall {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
