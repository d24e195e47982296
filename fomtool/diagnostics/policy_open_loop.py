"""A trained policy stepped through its own recorded demonstrations (open loop): how far its
action is from the demonstrator's, on training and on held-out episodes, against the
trivial policy that holds the arm where it is (action = the follower's current joints).

A policy that cannot beat holding still on held-out demonstrations has not learnt where to
go; one that beats it in open loop and still fails in rollouts fails by compounding error.
Both are "policy error" in the sense of the rollout issue, as opposed to the segmenter or
the runner. The inputs are built exactly as a rollout builds them (`Policy.step`, the same
temporal ensembling; the simulator's recorded masks for a `--masks oracle` run).

    .venv/bin/python bench/diagnostics/policy_open_loop.py -w WS policies/Collect_Can/act/RUN \\
        [--train 3] [--val 3] [--episodes NAME,NAME] [--action-steps K] [--samples N] \\
        [--threads 1] [--json]

`--episodes` replaces the run's own split with episode files of the workspace's demos (to
compare runs trained on different demonstrations on episodes none of them saw).
`--action-steps K` executes K of each predicted chunk instead of the run's (DP 16) before it
replans: K=1 replans at every tick, which separates what the model gets wrong at the tick it
plans from how far a chunk drifts from the demonstrator while it runs. For ACT, K >= 1 is its
chunked execution instead of the temporal ensemble (0), as `rollout --action-steps`.
`--samples N` also draws N chunks at every 8th tick from the same observation, which splits
the error into the sampler's spread and the model's own, and gives the error of the chunk's
first action (where the arm already is).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from fomtool.data.episodes import read_episode  # noqa: E402
from fomtool.memory import bank  # noqa: E402
from fomtool.policies.dataset import VIEWS  # noqa: E402
from fomtool.policies.inference import Policy  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402


def episode_errors(policy: Policy, ws: Workspace, path, oracle: bool) -> dict[str, float]:
    """Mean |action - demonstrator's| of the policy and of holding still, over one episode.
    The demonstrator's action of tick i + the run's action offset is the one the policy's
    action at tick i stands for (the chunk's step the arm heads for over the tick)."""
    ep = read_episode(path)
    offset = policy.model.config.action_offset
    labels = np.c_[ep.action_joints, ep.action_gripper]
    active, passive = ep.meta["active"], ep.meta["passive"]
    if policy.vision.told_fos:
        if oracle:
            policy.fo_ids = (active, passive)
        else:
            policy.set_fos(bank.load(ws, active, policy.seg), bank.load(ws, passive, policy.seg))
    policy.reset()
    err, hold, plans = [], [], 0
    for i, s in enumerate(ep):
        truth = {v: ep.masks(v, i) for v in VIEWS} if oracle else None
        a = policy.step({v: ep.image(v, i) for v in VIEWS}, s.end_pose, s.gripper_m, truth,
                        s.joints_rad)
        plans += policy.replanned
        want = labels[min(i + offset, len(ep) - 1)]
        err.append(np.abs(a - want))
        hold.append(np.abs(np.r_[s.joints_rad, s.gripper_m] - want))
    e, h = np.mean(err, 0), np.mean(hold, 0)
    return {"episode": path.name, "ticks": len(ep), "policy_joints_rad": float(e[:6].mean()),
            "policy_gripper_m": float(e[6]), "hold_joints_rad": float(h[:6].mean()),
            "hold_gripper_m": float(h[6]), "plans": plans}  # fmt: skip


@torch.no_grad()
def chunk_spread(policy: Policy, ws: Workspace, path, oracle: bool, samples: int,
                 every: int = 8) -> dict[str, float]:  # fmt: skip
    """What of the error is the sampler's: at every `every`-th tick, `samples` chunks
    predicted from the same observation (each its own seed), joints only: their spread (std
    across samples), the error of their mean and of one sample against the demonstrator's
    next actions, and of the chunk's first action (which holding still nearly matches: the arm
    is there). ACT's chunk has no noise: spread 0."""
    ep = read_episode(path)
    policy.fo_ids = (ep.meta["active"], ep.meta["passive"])
    if policy.vision.told_fos and not oracle:
        policy.set_fos(bank.load(ws, ep.meta["active"], policy.seg),
                       bank.load(ws, ep.meta["passive"], policy.seg))  # fmt: skip
    policy.reset()
    offset = policy.model.config.action_offset
    want = np.asarray(ep.action_joints)[offset:]  # label k of a chunk is tick i + offset + k
    rows = []
    for i, s in enumerate(ep):
        truth = {v: ep.masks(v, i) for v in VIEWS} if oracle else None
        obs = policy.observation({v: ep.image(v, i) for v in VIEWS}, s.end_pose, s.gripper_m,
                                 truth, s.joints_rad)  # fmt: skip
        chunks = [policy.model.predict_chunk(obs, generator=torch.Generator().manual_seed(k))
                  [0, :, :6].cpu().numpy() for k in range(samples) if i % every == 0]  # fmt: skip
        if not chunks:
            continue
        c = np.stack(chunks)[:, : len(want) - i]  # near the end: the part with labels
        if not c.shape[1]:
            continue
        labels = want[i : i + c.shape[1]]
        rows.append([c.std(0).mean(), np.abs(c.mean(0) - labels).mean(),
                     np.abs(c - labels).mean(), np.abs(c[:, 0] - labels[0]).mean()])  # fmt: skip
    m = np.mean(rows, 0) if rows else [float("nan")] * 4
    return {"spread_rad": float(m[0]), "mean_error_rad": float(m[1]),
            "sample_error_rad": float(m[2]), "first_action_error_rad": float(m[3]),
            "ticks_sampled": len(rows)}  # fmt: skip


def set_action_steps(policy: Policy, k: int) -> None:
    """Make the run execute `k` actions of each chunk before it predicts the next (DP: 1 to
    its horizon; ACT: 1 to its chunk, or 0 for temporal ensembling), as `rollout
    --action-steps` does. ValueError (one line) for a value the run cannot take."""
    from fomtool.errors import FomtoolError
    from fomtool.rollout.runner import set_action_steps as set_steps

    try:
        set_steps(policy, k)
    except FomtoolError as e:
        raise ValueError(str(e)) from None


def load_run(workspace: str, run: str, threads: int) -> tuple[Workspace, Policy, bool]:
    """(workspace, the trained policy, whether it was trained on oracle masks), torch on
    `threads` threads: how the policy benches in bench/ open a run."""
    torch.set_num_threads(threads)
    ws = Workspace.open(workspace)
    policy = Policy.load(ws, run)
    return ws, policy, (policy.meta.get("options") or {}).get("masks") == "oracle"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a trained run folder (relative to the workspace or absolute)")
    ap.add_argument("-w", "--workspace", default=".")
    ap.add_argument("--train", type=int, default=3, help="training episodes (the first N)")
    ap.add_argument("--val", type=int, default=3, help="held-out episodes (the first N)")
    ap.add_argument("--episodes", default="", help="episode files (comma-separated) instead")
    ap.add_argument("--action-steps", type=int, default=None,
                    help="actions executed per chunk (default: the run's; ACT 0: ensembled)")
    ap.add_argument("--samples", type=int, default=0,
                    help="also draw N chunks per sampled tick from the same observation: the "
                    "sampler's spread, the first action's error (chunk_spread)")  # fmt: skip
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    ws, policy, oracle = load_run(args.workspace, args.run, args.threads)
    meta = policy.meta
    if args.action_steps is not None:
        try:
            set_action_steps(policy, args.action_steps)
        except ValueError as e:
            print(f"policy_open_loop: {e}", file=sys.stderr)
            return 2
    demos = ws.demos_dir(meta["task"])
    rows = []
    splits = [("train", meta["train_episodes"][: args.train]),
              ("val", meta["val_episodes"][: args.val])]  # fmt: skip
    if args.episodes:
        splits = [("given", args.episodes.split(","))]
    for split, names in splits:
        for name in names:
            row = {"split": split, **episode_errors(policy, ws, demos / name, oracle)}
            if args.samples:
                row.update(chunk_spread(policy, ws, demos / name, oracle, args.samples))
            rows.append(row)
            if not args.json:
                print(f"{split:5s} {name}  policy {row['policy_joints_rad']:.4f} rad "
                      f"{row['policy_gripper_m'] * 1000:.1f} mm   hold still "
                      f"{row['hold_joints_rad']:.4f} rad {row['hold_gripper_m'] * 1000:.1f} mm",
                      flush=True)  # fmt: skip
    means = {}
    for split in ("train", "val", "given"):
        part = [r for r in rows if r["split"] == split]
        if part:
            means[split] = {k: round(float(np.mean([r[k] for r in part])), 5)
                            for k in ("policy_joints_rad", "policy_gripper_m",
                                      "hold_joints_rad", "hold_gripper_m", "spread_rad",
                                      "mean_error_rad", "sample_error_rad",
                                      "first_action_error_rad") if k in part[0]}  # fmt: skip
    out = {"run": str(args.run), "policy": meta["policy"], "oracle": oracle,
           "steps": meta["config"]["steps"], "episodes": rows, "mean": means}  # fmt: skip
    if hasattr(policy.model.config, "n_action_steps"):
        out["action_steps"] = policy.model.config.n_action_steps
    if args.json:
        print(json.dumps(out))
    else:
        for split, m in means.items():
            print(f"mean {split}: policy {m['policy_joints_rad']:.4f} rad, hold still "
                  f"{m['hold_joints_rad']:.4f} rad ({m['policy_joints_rad'] / m['hold_joints_rad']:.2f}x)")  # noqa: E501
            if "spread_rad" in m:
                print(f"  {args.samples} samples a tick: spread {m['spread_rad']:.4f} rad, their "
                      f"mean off by {m['mean_error_rad']:.4f}, one sample by "
                      f"{m['sample_error_rad']:.4f}, the first action by "
                      f"{m['first_action_error_rad']:.4f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
