"""Does a trained FSAE policy read where its target is? Its chunk planned at tick `--tick`
(0: its first) of a demonstration, against the demonstration: where the TCP is at the step
the demonstrator starts closing (mm from the target's placement), and how far that point moves
when the target's static-view box moves by `--shift` of the frame, against how far the target
moves in the demonstrations for the same shift of its box (a linear fit of the placement on
the box centre at tick 0 over the workspace's demonstrations).

    .venv/bin/python bench/diagnostics/policy_box_gain.py -w WS policies/Collect_Can/dp/RUN \\
        --demos DEMO_WS --episodes 270,271,272 [--tick 0] [--shift 0.02] [--samples 4] [--json]

`gain` is the plan's shift projected on the demonstrations' shift, over the latter's length
(1: the plan follows the box as the target would; 0: it ignores it). The chunk is read from
its step 0 (the tick it was planned at), as the demonstration's ticks are, over the whole
predicted horizon (a Diffusion Policy's 24 steps, not only the 16 a rollout executes), so the
closing step is read where the horizon reaches it; `read_step` says which step was read
(the horizon's last where the closing lies beyond it). The plan is the mean of `--samples`
chunks (a Diffusion Policy's draws differ); `sample_spread_mm` is how far one draw's point lies
from their mean. For ACT, `latent`: the plan again with the latent its CVAE encoder gives the
demonstration's own chunk (its mean, where deployment puts zero) and that latent's size
(`mu_norm`, `std_mean`; a collapsed posterior, mu 0 and std 1, carries nothing). Oracle-mask
runs only (the recorded masks are what FSAE reads).
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from fomtool.data.episodes import read_episode  # noqa: E402
from fomtool.diagnostics import print_rows  # noqa: E402
from fomtool.diagnostics.policy_open_loop import load_run  # noqa: E402
from fomtool.errors import FomtoolError  # noqa: E402
from fomtool.policies.dataset import VIEWS, action_vectors  # noqa: E402
from fomtool.policies.fsae import mask_box  # noqa: E402
from fomtool.sim.arm import piper_tcp  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402

STATIC_TARGET = 0  # FO-view 0: the target (active FO) in the static view


def tcp_xy(joints: np.ndarray) -> np.ndarray:
    """The TCP's (x, y) in m for six joint angles."""
    return piper_tcp(joints)[:2]


def first_closing(ep: Any) -> int | None:
    """The tick the demonstrator starts closing the gripper (None: it never does)."""
    closing = np.flatnonzero(ep.action_gripper < ep.action_gripper[0] - 1e-3)
    return int(closing[0]) if len(closing) else None


def start_box(ep: Any) -> np.ndarray | None:
    """The target's static-view box at tick 0 from the recorded masks (None: not seen)."""
    mask = ep.masks("static", 0).get(ep.meta["active"]) if ep.has_masks and len(ep) else None
    box = None if mask is None else mask_box(torch.from_numpy(mask))
    return None if box is None else box.numpy()


def box_slope(demos: Workspace, task: str, limit: int = 100) -> np.ndarray:
    """(2, 2): d(target x, y) / d(box cx, cy) of the target's static-view box at tick 0, fitted
    over the first `limit` demonstrations (their recorded masks)."""
    rows, places = [], []
    for path in sorted(demos.demos_dir(task).glob("episode_*.mcap"))[:limit]:
        ep = read_episode(path)
        box = start_box(ep)
        if box is not None:
            rows.append([1.0, float(box[0]), float(box[1])])
            places.append(ep.meta["placements"][ep.meta["active"]][:2])
    if len(rows) < 10:
        raise FomtoolError(f"{demos.demos_dir(task)}: {len(rows)} demonstrations with the "
                           "target's mask at tick 0; the slope needs at least 10")  # fmt: skip
    coef, *_ = np.linalg.lstsq(np.array(rows), np.array(places), rcond=None)
    return coef[1:].T  # rows: x, y; columns: cx, cy


def read_whole_chunks(policy: Any) -> None:
    """The loaded policy's chunks from step 0 (step k is tick k, as in a demonstration) and,
    for a Diffusion Policy, over its whole horizon rather than its executed steps."""
    cfg = policy.model.config
    cfg.action_offset = 0
    if hasattr(cfg, "horizon"):
        cfg.n_action_steps = cfg.horizon


def probe(policy: Any, path: Any, shift: float, slope: np.ndarray, samples: int,
          tick: int = 0) -> dict[str, Any]:  # fmt: skip
    """One demonstration's row: the chunk planned at `tick` from its recorded observation."""
    ep = read_episode(path)
    meta = ep.meta
    target = np.asarray(meta["placements"][meta["active"]][:2])
    closing = first_closing(ep)
    if closing is None:
        raise FomtoolError(f"{path.name}: the demonstrator never closes")
    policy.fo_ids = (meta["active"], meta["passive"])
    if not 0 <= tick < min(closing, len(ep)):
        raise FomtoolError(f"{path.name}: --tick {tick} is not before the demonstrator's "
                           f"closing (tick {closing})")  # fmt: skip
    policy.reset()
    s = ep[tick]
    obs = policy.observation({v: ep.image(v, tick) for v in VIEWS}, s.end_pose, s.gripper_m,
                             {v: ep.masks(v, tick) for v in VIEWS}, s.joints_rad)  # fmt: skip
    step = closing - tick

    def planned(o: dict[str, torch.Tensor]) -> tuple[np.ndarray, torch.Tensor]:
        """(steps, 2): the TCP's (x, y) at each step of the mean of `samples` chunks, and
        the chunks (samples, steps, action_dim)."""
        chunks = torch.stack([
            policy.model.predict_chunk(o, generator=torch.Generator().manual_seed(k))[0]
            for k in range(samples)])  # fmt: skip
        return np.array([tcp_xy(a[:6]) for a in chunks.mean(0).numpy()]), chunks

    plan, chunks = planned(obs)
    read = min(step, len(plan) - 1)
    here = plan[read]
    # how far one sample's point lies from the samples' mean (0 for a deterministic ACT)
    points = np.array([tcp_xy(c[read, :6]) for c in chunks.numpy()])
    spread = float(np.linalg.norm(points - points.mean(0), axis=1).mean())
    moved = {k: v.clone() for k, v in obs.items()}
    moved["boxes"][0, STATIC_TARGET, 0] += shift
    delta = planned(moved)[0][read] - here
    want = slope[:, 0] * shift
    demonstrator = tcp_xy(ep.action_joints[tick + read])
    latent = None
    if hasattr(policy.model, "posterior"):  # ACT: what its CVAE latent would carry
        steps = np.minimum(np.arange(tick, tick + len(plan)), len(ep) - 1)
        labels = torch.from_numpy(action_vectors(ep)[steps])[None]
        mu, logvar = policy.model.posterior(obs, labels)
        with_mu = policy.model.predict_chunk(obs, latent=mu)[0, read, :6].numpy()
        latent = {"plan_from_target_mm": round(float(np.linalg.norm(
                      tcp_xy(with_mu) - target)) * 1000, 1),
                  "mu_norm": round(float(mu.norm()), 3),
                  "std_mean": round(float((0.5 * logvar).exp().mean()), 3)}  # fmt: skip
    return {"episode": path.name, "closing_step": step, "read_step": read,
            "plan_from_target_mm": round(float(np.linalg.norm(here - target)) * 1000, 1),
            "plan_minus_target_mm": np.round((here - target) * 1000, 1).tolist(),  # x, y
            "demonstrator_from_target_mm": round(float(np.linalg.norm(
                demonstrator - target)) * 1000, 1),
            "plan_from_demonstrator_mm": round(float(np.linalg.norm(
                here - demonstrator)) * 1000, 1),
            "sample_spread_mm": round(spread * 1000, 1),
            "plan_shift_mm": np.round(delta * 1000, 1).tolist(),
            "target_shift_mm": np.round(want * 1000, 1).tolist(),
            "gain": round(float(delta @ want / (want @ want)), 3), "latent": latent}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a trained run folder or checkpoint (relative to -w)")
    ap.add_argument("-w", "--workspace", default=".")
    ap.add_argument("--demos", help="the workspace of the demonstrations [-w]")
    ap.add_argument("--task", default="Collect_Can")
    ap.add_argument("--episodes", required=True, help="demonstration indices, 270,271")
    ap.add_argument("--tick", type=int, default=0, help="the tick the chunk is planned at")
    ap.add_argument("--shift", type=float, default=0.02)
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    try:
        ws, policy, oracle = load_run(args.workspace, args.run, args.threads)
        if not (oracle and policy.vision.fsae):
            raise FomtoolError("the probe reads recorded masks: an FSAE run trained on oracle "
                               "masks")  # fmt: skip
        read_whole_chunks(policy)
        demos = Workspace.open(args.demos) if args.demos else ws
        paths = sorted(demos.demos_dir(args.task).glob("episode_*.mcap"))
        picked = [int(i) for i in args.episodes.split(",") if i.strip()]
        if not picked or max(picked) >= len(paths):
            raise FomtoolError(f"{demos.demos_dir(args.task)} holds {len(paths)} "
                               "demonstrations")  # fmt: skip
        slope = box_slope(demos, args.task)
        rows = [probe(policy, paths[i], args.shift, slope, args.samples, args.tick)
                for i in picked]
    except FomtoolError as e:
        print(f"policy_box_gain: error: {e}", file=sys.stderr)
        return 1
    summary = {"run": args.run, "tick": args.tick, "shift": args.shift, "n": len(rows),
               "gain_median": round(float(np.median([r["gain"] for r in rows])), 3),
               "plan_from_target_mm_median": round(float(np.median(
                   [r["plan_from_target_mm"] for r in rows])), 1)}  # fmt: skip
    print_rows(rows, summary, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
