"""Simulated arm: physics steps/s, render ms/frame per camera at 336 and 504, IK solves/s,
servo tracking error. Everything printed is measured in this run.

    MUJOCO_GL=egl .venv/bin/python bench/benchmarks/bench_sim_arm.py
"""

from __future__ import annotations

import math
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from fomtool.sim import arm as A  # noqa: E402


def scene() -> tuple[mujoco.MjModel, mujoco.MjData, A.Arm]:
    cans = "".join(A.can_xml(f"can{i}", (0.22 + 0.06 * i, -0.15 + 0.075 * i)) for i in range(5))
    model = mujoco.MjModel.from_xml_string(A.arm_test_scene_xml(cans))
    data = mujoco.MjData(model)
    arm = A.Arm(model, data)
    arm.reset()
    return model, data, arm


def bench_physics(arm: A.Arm, seconds: float = 2.0) -> float:
    arm.set_joint_targets(A.READY_Q + 0.2, 0.03)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        arm.step(100)
        n += 100
    return n / (time.perf_counter() - t0)


def bench_render(model: mujoco.MjModel, data: mujoco.MjData, size: int, camera: str,
                 frames: int = 30) -> float:
    with mujoco.Renderer(model, size, size) as renderer:
        renderer.update_scene(data, camera=camera)
        renderer.render()  # first frame pays for context and texture upload
        t0 = time.perf_counter()
        for _ in range(frames):
            renderer.update_scene(data, camera=camera)
            renderer.render()
        return (time.perf_counter() - t0) / frames * 1000


def bench_ik(arm: A.Arm) -> tuple[float, int, int]:
    points = [(x, y, z) for x in np.linspace(0.2, 0.5, 4) for y in np.linspace(-0.2, 0.2, 5)
              for z in np.linspace(0.05, 0.2, 4)]
    ok, t0 = 0, time.perf_counter()
    for p in points:
        ok += arm.ik(p, A.approach_quat(30.0, math.atan2(p[1], p[0])), A.READY_Q).success
    return len(points) / (time.perf_counter() - t0), ok, len(points)


def bench_tracking(arm: A.Arm) -> tuple[float, float, float]:
    """A 0.37 m Cartesian move in 2 s sent as 10 Hz targets, interpolated to 50 Hz."""
    start, goal = A.grasp_pose((0.25, -0.15, 0.1)), A.grasp_pose((0.45, 0.15, 0.18))
    q_start = arm.ik(*start).q
    targets = arm.plan_cartesian(start, goal, 20, q_init=q_start)
    arm.reset(q_start)
    prev, worst = q_start, 0.0
    for q in targets:
        for k in range(1, 6):
            arm.set_joint_targets(prev + k / 5 * (q - prev))
            arm.step(10)
            tcp_target = arm.fk(arm.joint_targets())[0]
            worst = max(worst, float(np.linalg.norm(arm.tcp_pose()[0] - tcp_target)))
        prev = q
    at_end = float(np.linalg.norm(arm.tcp_pose()[0] - goal[0]))
    arm.step(100)
    settled = float(np.linalg.norm(arm.tcp_pose()[0] - goal[0]))
    return worst * 1000, at_end * 1000, settled * 1000


def main() -> None:
    model, data, arm = scene()
    print(f"scene: arm + 5 cans, nq={model.nq} nv={model.nv}, dt={model.opt.timestep}")
    sps = bench_physics(arm)
    print(f"physics: {sps:,.0f} steps/s = {sps * model.opt.timestep:.1f}x real time")
    mujoco.mj_forward(model, data)
    for camera in ("static", "arm/wrist"):
        for size in (336, 504):
            ms = bench_render(model, data, size, camera)
            print(f"render {camera:9s} {size}x{size}: {ms:6.1f} ms/frame")
    rate, ok, n = bench_ik(arm)
    print(f"IK (30 deg approach, grid x 0.2-0.5, y +-0.2, z 0.05-0.2): {rate:,.0f} solves/s, "
          f"{ok}/{n} solved")
    worst, at_end, settled = bench_tracking(arm)
    print(f"tracking 0.19 m/s: max TCP lag {worst:.1f} mm, {at_end:.1f} mm at the last target, "
          f"{settled:.2f} mm 0.2 s later")


if __name__ == "__main__":
    main()
