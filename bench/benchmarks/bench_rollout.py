"""`fomtool rollout` speed on this machine: the latency of one 10 Hz tick split into the
segmenter (both views, FO memories), FSAE (mask boxes + ROIAlign) and the policy, against the
100 ms of a tick; the 50 Hz command timing when the simulated loop is held to the wall clock
(`--paced`, as a real arm would be); and rollouts per hour. Everything printed is measured in
this run, from the episodes' own recordings (`/policy/chunk` timings, `/robot/commands` lags).

    MUJOCO_GL=egl .venv/bin/python bench/benchmarks/bench_rollout.py [--seconds 5] [--threads 1] \
        [--checkpoint builtin --checkpoint DIR ...]

The policies are trained for a few steps only (their speed does not depend on their quality)
with the `cpu` preset on FOM-SAM3 masks of the workspace's default segmenter (the embedded
one); the FO memories are random tokens of the segmenter's width, which cost what registered
memories cost.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from fomtool.progress import set_enabled  # noqa: E402
from fomtool.robots.record import record_demos  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
from policy_fixtures import ACTIVE, PASSIVE, TASK, write_memory  # noqa: E402

TICK_MS = 100.0


def setup(root: Path, threads: int, checkpoint: str = "builtin") -> tuple[Workspace, object]:
    from fomtool.policies.train import TrainOptions, train
    from fomtool.seg.sam3 import Segmenter
    from fomtool.sim.world import generate_world, write_world
    from fomtool.workspace import atomic_write_text, settings_toml

    ws = Workspace.create(root)
    settings = ws.settings
    settings["segmenter"]["checkpoint"] = checkpoint
    settings["segmenter"]["image_size"] = 0  # the checkpoint's own input size
    atomic_write_text(ws.root / "fomtool.toml", settings_toml(settings))
    ws = Workspace.open(root)
    write_world(ws, generate_world(0))
    record_demos(ws, TASK, ACTIVE, PASSIVE, robot="sim", episodes=2, seed=1, max_seconds=2.0,
                 keys=False)  # fmt: skip
    seg = Segmenter.from_settings(ws.settings["segmenter"])
    for i, fo in enumerate((ACTIVE, PASSIVE)):
        write_memory(ws, seg, fo, i)
    for policy in ("dp", "act"):
        train(ws, TrainOptions(policy, TASK, threads=threads, overrides={"steps": 3}),
              segmenter=seg)  # fmt: skip
    return ws, seg


def _topic(path: Path, topic: str) -> list[dict]:
    from fomtool.data.episodes import read_mcap

    return [json.loads(m.data) for m in read_mcap(path).messages[topic]]


def _pct(v: list[float]) -> str:
    a = np.asarray(v)
    return f"mean {a.mean():.1f}, p50 {np.median(a):.1f}, p95 {np.percentile(a, 95):.1f} ms"


def bench_ticks(ws: Workspace, seg: object, seconds: float, threads: int) -> None:
    from fomtool.rollout.episode import CHUNK_TOPIC
    from fomtool.rollout.runner import TIME_LIMIT_S, RolloutOptions, run_rollouts

    for policy in ("dp", "act"):
        t0 = time.perf_counter()
        s, rows = run_rollouts(ws, RolloutOptions(policy, TASK, episodes=1, time_limit_s=seconds,
                                                  threads=threads), segmenter=seg)  # fmt: skip
        wall = time.perf_counter() - t0
        folder = ws.rollout_dir(TASK, policy, "demo")
        chunks = _topic(folder / rows[0]["file"], CHUNK_TOPIC)
        t = {k: [c["timing_ms"][k] for c in chunks] for k in ("segment", "fsae", "policy", "step")}
        plans = [c["timing_ms"]["policy"] for c in chunks if c["replanned"]]
        step = np.asarray(t["step"])
        print(f"rollout tick {policy:3s} ({len(chunks)} ticks, segmenter {seg.image_size} px): "
              f"segmentation both views {_pct(t['segment'])}; FSAE {_pct(t['fsae'])}; "
              f"policy {_pct(t['policy'])} ({len(plans)} new chunks, "
              f"{np.mean(plans):.1f} ms each); whole step {_pct(t['step'])} = "
              f"{step.mean() / TICK_MS:.2f}x the {TICK_MS:.0f} ms of a 10 Hz tick "
              f"({(step > TICK_MS).mean() * 100:.0f} % of ticks over)")
        per_sim_s = rows[0]["wall_s"] / rows[0]["seconds"]
        print(f"rollout wall time {policy:3s}: {rows[0]['wall_s']:.1f} s for "
              f"{rows[0]['seconds']:.1f} simulated s ({per_sim_s:.2f} wall s per simulated s; "
              f"the call {wall:.1f} s with loading)")  # fmt: skip
        limit = TIME_LIMIT_S[TASK]
        per_episode = per_sim_s * limit
        print(f"rollouts per hour {policy:3s}: {3600 / per_episode:.1f} episodes of {limit:.0f} "
              f"simulated s (the {TASK} limit every failed episode runs to; "
              f"{per_episode:.0f} wall s each)")  # fmt: skip


def bench_paced(ws: Workspace, seg: object, seconds: float, threads: int) -> None:
    from fomtool.rollout.episode import COMMANDS_TOPIC
    from fomtool.rollout.runner import RolloutOptions, run_rollouts

    for policy in ("dp", "act"):
        s, rows = run_rollouts(ws, RolloutOptions(policy, TASK, setting="similar", episodes=1,
                                                  time_limit_s=seconds, paced=True,
                                                  threads=threads), segmenter=seg)  # fmt: skip
        folder = ws.rollout_dir(TASK, policy, "similar")
        ticks = _topic(folder / rows[0]["file"], COMMANDS_TOPIC)
        lag = np.array([c["lag_s"] for t in ticks for c in t["commands"]]) * 1000
        # within a tick the commands are due 20 ms apart: the stream's own jitter
        gaps = np.concatenate([np.diff([c["slot_s"] + c["lag_s"] for c in t["commands"]])
                               for t in ticks]) * 1000  # fmt: skip
        starts = np.array([t["commands"][0]["slot_s"] for t in ticks])
        print(f"50 Hz commands, {policy:3s} paced by the wall clock ({lag.size} commands in "
              f"{len(ticks)} ticks): lateness mean {lag.mean():.2f}, p95 "
              f"{np.percentile(lag, 95):.2f}, max {lag.max():.2f} ms; interval "
              f"{gaps.mean():.2f} ms mean (20 nominal), std {gaps.std():.2f} ms, "
              f"{gaps.min():.2f}-{gaps.max():.2f} ms; ticks: {rows[0]['overruns']} overran "
              f"(> 20 ms late), {rows[0]['skipped_ticks']} skipped (a period behind), so the "
              f"policy acted every {np.diff(starts).mean() * 1000:.0f} ms on average")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per episode")
    ap.add_argument("--paced-seconds", type=float, default=3.0, help="the paced episodes")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--checkpoint", action="append", metavar="DIR",
                    help="segmenter(s) to time, each in its own workspace, in this one run "
                    "(repeat; default: builtin)")  # fmt: skip
    args = ap.parse_args()
    set_enabled(False)
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), {os.cpu_count()} CPUs, load "
          f"average {os.getloadavg()[0]:.1f}")
    for k, checkpoint in enumerate(args.checkpoint or ["builtin"]):
        with tempfile.TemporaryDirectory() as tmp:
            ws, seg = setup(Path(tmp), args.threads, checkpoint)
            print(f"segmenter {checkpoint} ({seg.sha256[:12]})")
            bench_ticks(ws, seg, args.seconds, args.threads)
            if k == 0:  # the command timing does not depend on the segmenter
                bench_paced(ws, seg, args.paced_seconds, args.threads)


if __name__ == "__main__":
    main()
