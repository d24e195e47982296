"""A simulated demonstration's recorded actions run back through the rollout's runner: how
faithfully a policy that imitated the demonstrator perfectly would reproduce it.

The runner moves the arm to each action over the tick after it (five interpolated 50 Hz
commands through the driver's joint caps); the demonstrator's leader arm drove its follower
directly. Per episode: whether the replay does the task, how far the flange is from where the
demonstration had it at the same tick (mean and largest, mm), the time shift that fits best
(ticks: 1 = the replay runs a tick late), and the fastest joint speed of each (rad/s).

    .venv/bin/python bench/diagnostics/replay_demo.py -w WS [--episodes 0,1,2] \\
        [--offset 1] [--max-step 0.05] [--max-lead 0.25] [--json]

`--offset K` executes the recorded action of tick t + K at tick t, as a run's `action_offset`
does with its chunk (1, the default of every run; 0 the runner before it). `--max-step` and
`--max-lead` set the driver's caps (fomtool/robots/piper/driver.py; `none` lifts one): the
runner before the lead cap is `--max-step none --max-lead 0.05` (0.05 rad from the measured
arm per command).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

from fomtool.data.episodes import EpisodeWriter, read_episode  # noqa: E402
from fomtool.diagnostics import print_rows  # noqa: E402
from fomtool.errors import FomtoolError  # noqa: E402
from fomtool.robots.controls import Controls  # noqa: E402
from fomtool.robots.open import open_robot  # noqa: E402
from fomtool.robots.piper.driver import MAX_LEAD_RAD, MAX_STEP_RAD  # noqa: E402
from fomtool.rollout.episode import EXTRA_SCHEMAS, SimScene, run_episode  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402

MAX_SHIFT_TICKS = 3


class RecordedActions:
    """What the runner asks of a policy, answering with a recording's actions: the action of
    tick t + offset at tick t (the last one past the end)."""

    fo_ids: tuple[str, ...] = ()
    hold = None

    def __init__(self, actions: np.ndarray, offset: int):
        self.actions, self.offset, self.tick = actions, offset, 0
        self.timings: dict[str, float] = {}
        self.last_chunk, self.replanned = None, False

    def reset(self) -> None:
        self.tick = 0

    def step(self, *observation: Any) -> np.ndarray:
        action = self.actions[min(self.tick + self.offset, len(self.actions) - 1)]
        self.tick += 1
        return action


def fidelity(replay: np.ndarray, demo: np.ndarray) -> dict[str, Any]:
    """How far the flange positions `replay` (T, 3) are from `demo` (T', 3) tick by tick, and
    the shift of the replay (ticks, within MAX_SHIFT_TICKS) that brings them closest."""
    n = min(len(replay), len(demo))
    gap = np.linalg.norm(replay[:n] - demo[:n], axis=1)
    by_shift = {}
    for s in range(-MAX_SHIFT_TICKS, MAX_SHIFT_TICKS + 1):
        a, b = (replay[s:n], demo[: n - s]) if s >= 0 else (replay[: n + s], demo[-s:n])
        by_shift[s] = float(np.linalg.norm(a - b, axis=1).mean())
    return {"mean_mm": round(float(gap.mean()) * 1000, 2),
            "max_mm": round(float(gap.max()) * 1000, 2),
            "shift_ticks": min(by_shift, key=by_shift.get)}  # fmt: skip


def peak_joint_speed(joints: np.ndarray, rate_hz: float = 10.0) -> float:
    return round(float(np.abs(np.diff(joints, axis=0)).max() * rate_hz), 3)


def replay(ws: Workspace, path: Path, offset: int = 1, max_step: float | None = MAX_STEP_RAD,
           max_lead: float | None = MAX_LEAD_RAD) -> dict[str, Any]:  # fmt: skip
    """Replay the simulated demonstration at `path` on its own scene; returns its row."""
    from fomtool.rollout.scenario import Scenario
    from fomtool.sim.tasks import get_task

    demo = read_episode(path)
    try:
        scenario = Scenario.of_demonstration(demo.meta)
    except FomtoolError as e:
        raise FomtoolError(f"{path.name}: {e}") from None
    task = get_task(scenario.task)
    arm = open_robot(ws, "sim", drive=True)
    arm.connect()
    arm.client.max_step_rad, arm.client.max_lead_rad = max_step, max_lead
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "replay.mcap"
        try:
            scene = SimScene(arm, task, scenario)
            scene.set()
            arm.begin()
            writer = EpisodeWriter(out, {"kind": "replay", "of": path.name}, list(arm.cameras),
                                   extra=EXTRA_SCHEMAS)  # fmt: skip
            actions = np.c_[demo.action_joints, demo.action_gripper]
            with Controls(keys=False) as controls:
                # the demonstration's length and a margin: a late replay may still get there
                res = run_episode(arm, RecordedActions(actions, offset), writer,
                                  len(demo) / 10.0 + 5.0, controls, scene)  # fmt: skip
            writer.finish({"complete": True})
        finally:
            arm.disconnect()
        ep = read_episode(out)
    return {"episode": path.name, "success": bool(res.end["outcome"]["success"]),
            **fidelity(ep.end_pose[:, :3], demo.end_pose[:, :3]),
            "peak_joint_speed_rad_s": peak_joint_speed(ep.joints),
            "demo_peak_joint_speed_rad_s": peak_joint_speed(demo.joints)}  # fmt: skip


def _cap(text: str) -> float | None:
    return None if text == "none" else float(text)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-w", "--workspace", default=".")
    ap.add_argument("--task", default="Collect_Can")
    ap.add_argument("--episodes", default="0,1,2", help="demonstration indices")
    ap.add_argument("--offset", type=int, default=1, choices=(0, 1))
    ap.add_argument("--max-step", type=_cap, default=MAX_STEP_RAD, help="rad or none")
    ap.add_argument("--max-lead", type=_cap, default=MAX_LEAD_RAD, help="rad or none")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    try:
        ws = Workspace.open(args.workspace)
        paths = sorted(ws.demos_dir(args.task).glob("episode_*.mcap"))
        picked = [int(i) for i in args.episodes.split(",") if i.strip()]
        if not paths or max(picked, default=0) >= len(paths):
            raise FomtoolError(f"{ws.demos_dir(args.task)} holds {len(paths)} demonstrations")
        rows = [replay(ws, paths[i], args.offset, args.max_step, args.max_lead) for i in picked]
    except FomtoolError as e:
        print(f"replay_demo: error: {e}", file=sys.stderr)
        return 1
    summary = {"offset": args.offset, "max_step_rad": args.max_step,
               "max_lead_rad": args.max_lead, "n": len(rows),
               "successes": sum(r["success"] for r in rows),
               "mean_mm": round(float(np.mean([r["mean_mm"] for r in rows])), 2),
               "max_mm": max(r["max_mm"] for r in rows),
               "shift_ticks": [r["shift_ticks"] for r in rows]}  # fmt: skip
    print_rows(rows, summary, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
