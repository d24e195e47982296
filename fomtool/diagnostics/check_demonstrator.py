"""The scripted demonstrator on every task over several seeds, through the simulated PiPER on
its CAN bus (no cameras): success, episode duration (simulated s), the follower's peak joint
speed and the leader's peak commanded joint speed. Everything printed is measured in this run.

    MUJOCO_GL=egl .venv/bin/python bench/diagnostics/check_demonstrator.py [--seeds 5] [--json]

`episode` is also how `grasp_tolerance` runs the demonstrator with its grasp moved.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from fomtool.sim.arm import Arm  # noqa: E402
from fomtool.sim.demonstrator import PUBLISH_HZ, ScriptedLeader  # noqa: E402
from fomtool.sim.piper import SimPiper  # noqa: E402
from fomtool.sim.scenes import footprints  # noqa: E402
from fomtool.sim.tasks import Style, TaskScene, get_task, place_episode  # noqa: E402
from fomtool.sim.world import build_model, generate_world  # noqa: E402

CASES = (("Collect_Can", "white_can_2", "basket"), ("Push_Box", "yellow_box_1", "goal_pad"),
         ("Lid_Cup", "white_lid_1", "pink_cup_2"))  # fmt: skip
MAX_S = 40.0


def episode(spec, model, radii, task_name: str, active: str, passive: str, seed: int,
            distractors: int = 2, offset_xy_m: np.ndarray | None = None) -> dict:
    """One demonstration of `task_name` on the scene of `seed`, measured. `offset_xy_m`
    replaces the horizontal part of the style's grasp-point offset (the style's own is within
    4 mm)."""
    arm = Arm(model, mujoco.MjData(model))
    task = get_task(task_name)
    rng = np.random.default_rng(seed)
    place_episode(task, arm, spec, active, passive, rng, distractors=distractors, radii=radii)
    style = Style.draw(rng)
    if offset_xy_m is not None:
        style.offset_m = np.array([*offset_xy_m, style.offset_m[2]])
    with SimPiper(arm) as sim:
        sim.reset()
        scene = TaskScene(arm, spec, active, passive)
        leader = ScriptedLeader(task, scene, style, sim.open_sender())
        commands: list[np.ndarray] = []
        speeds: list[float] = []
        q_prev = arm.joint_positions()

        def hook(t: float) -> None:
            nonlocal q_prev
            q = arm.joint_positions()
            speeds.append(float(np.abs(q - q_prev).max() / sim.period))
            q_prev = q
            n = t * PUBLISH_HZ
            if abs(n - round(n)) < 1e-6:
                commands.append(leader.command(t)[0])

        sim.hooks += [leader.on_step, hook]
        sim.prime()
        t = 0.0
        while not leader.done and not leader.failure and t < MAX_S:
            t = round(t + 0.1, 6)
            sim.advance_to(t)
        done_at = t
        sim.advance_to(t + 0.5)
        cmd = np.array(commands)
        cmd_speed = np.abs(np.diff(cmd, axis=0)).max(axis=0) * PUBLISH_HZ
        return {"task": task_name, "seed": seed, "success": bool(task.success(scene)),
                "failure": leader.failure, "duration_s": round(done_at, 1),
                "follower_peak_rad_s": round(max(speeds), 3),
                "command_peak_rad_s": [round(float(v), 2) for v in cmd_speed]}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description="The scripted demonstrator on every task.")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    spec = generate_world(0)
    model = build_model(spec)
    radii = footprints(model)
    rows, t0 = [], time.perf_counter()
    for task_name, active, passive in CASES:
        for seed in range(args.seeds):
            row = episode(spec, model, radii, task_name, active, passive, seed)
            rows.append(row)
            if not args.json:
                print(row, flush=True)
    if args.json:
        print(json.dumps(rows))
        return
    for task_name, _, _ in CASES:
        r = [x for x in rows if x["task"] == task_name]
        d = [x["duration_s"] for x in r]
        print(f"{task_name}: {sum(x['success'] for x in r)}/{len(r)} succeeded, duration "
              f"{np.mean(d):.1f} s (min {min(d):.1f}, max {max(d):.1f}), follower peak "
              f"{max(x['follower_peak_rad_s'] for x in r):.2f} rad/s")  # fmt: skip
    print(f"wall {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
