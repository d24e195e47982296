"""`fomtool train` speed on this machine: the cache pass in frames/s (the embedded segmenter
over both views, FOM-SAM3 masks and simulator masks), training steps/s of every policy with
the `cpu` preset, and inference latency per action chunk against the 100 ms of a 10 Hz loop
(DP: 35 DDIM steps; ACT: one pass plus temporal ensembling; the per-frame segmenter pass of
the policy API separately), and the `cpu-2h` preset's DP and ACT training step with the fused
Adam(W) and the one-call EMA against the per-tensor loops they replaced (2026-12-25) as a
ratio. Everything printed is measured in this run.

    MUJOCO_GL=egl .venv/bin/python bench/benchmarks/bench_train.py [--steps 30] [--threads 1]

The FO memories are random tokens of the segmenter's width: the segmenter's cost does not
depend on their values, so the timing is that of registered memories.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from fomtool.policies.factory import POLICIES  # noqa: E402
from fomtool.progress import set_enabled  # noqa: E402
from fomtool.robots.record import record_demos  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
from policy_fixtures import ACTIVE, PASSIVE, TASK, write_memory  # noqa: E402


def setup(root: Path, seconds: float) -> Workspace:
    from fomtool.seg.sam3 import Segmenter
    from fomtool.sim.world import generate_world, write_world

    ws = Workspace.create(root)
    write_world(ws, generate_world(0))
    record_demos(ws, TASK, ACTIVE, PASSIVE, robot="sim", episodes=3, seed=1,
                 max_seconds=seconds, keys=False)  # fmt: skip
    seg = Segmenter.from_settings(ws.settings["segmenter"])
    for i, fo in enumerate((ACTIVE, PASSIVE)):
        write_memory(ws, seg, fo, i)
    return ws


def bench_cache(ws: Workspace) -> None:
    from fomtool.policies.dataset import CacheBuilder, CacheSpec, task_episodes
    from fomtool.seg.sam3 import Segmenter

    seg = Segmenter.from_settings(ws.settings["segmenter"])
    paths = task_episodes(ws, TASK)
    for spec in (CacheSpec("fsae", "fom"), CacheSpec("fsae", "oracle"),
                 CacheSpec("s2", scene_size=64), CacheSpec("scene", scene_size=64)):  # fmt: skip
        b = CacheBuilder(ws, TASK, spec, seg)
        b.build(paths)
        s = b.stats
        t = time.perf_counter()
        CacheBuilder(ws, TASK, spec, seg).build(paths)
        hit = time.perf_counter() - t
        label = spec.kind + (f" ({spec.masks} masks)" if spec.kind == "fsae" else "")
        print(f"cache pass {label:20s}: {s['frames']} frames (both views) in {s['compute_s']:.2f} s"
              f" = {s['frames'] / s['compute_s']:.1f} frames/s; a second run reads it back in "
              f"{hit:.2f} s  [segmenter {seg.image_size} px, hidden size {seg.hidden_size}]")


def bench_training(ws: Workspace, steps: int, threads: int) -> dict[str, str]:
    from fomtool.policies.train import TrainOptions, train

    runs = {}
    for policy in POLICIES:
        masks = "oracle" if policy in ("dp", "act") else "fom"
        warm = train(ws, TrainOptions(policy, TASK, run=f"bench_warm_{policy}", masks=masks,
                                      checkpoint_every=10**6, log_every=10**6, threads=threads,
                                      overrides={"steps": 3}))  # fmt: skip
        s = train(ws, TrainOptions(policy, TASK, run=f"bench_{policy}", masks=masks,
                                   checkpoint_every=10**6, log_every=10**6, threads=threads,
                                   overrides={"steps": steps}))  # fmt: skip
        del warm
        print(f"train {policy:9s} cpu preset, batch 16: {s['steps_per_s']:.2f} steps/s "
              f"({s['samples_per_s']:.1f} samples/s, {steps} steps, {threads} thread(s))")
        runs[policy] = s["run_dir"]
    return runs


def synthetic_batch(spec: Any, cfg: Any, feature_dim: int, g: torch.Generator
                    ) -> dict[str, torch.Tensor]:  # fmt: skip
    """A training batch of 16 in the cached shapes of an FSAE policy's configuration."""
    t = spec.family.horizon(cfg)
    return {"fsae": torch.randn(16, 4, feature_dim, 16, 16, generator=g).half(),
            "boxes": torch.rand(16, 4, 4, generator=g),
            "present": torch.ones(16, 4, dtype=torch.uint8),
            "state": torch.randn(16, cfg.state_dim, generator=g),
            "action": torch.randn(16, t, cfg.action_dim, generator=g),
            "action_is_pad": torch.zeros(16, t, dtype=torch.bool)}  # fmt: skip


def bench_update(feature_dim: int, steps: int) -> None:
    """The `cpu-2h` DP's and ACT's training step, batch 16 of the cached shapes (the time does
    not depend on their values): the whole step with the library's update (fused Adam(W),
    the EMA in one call), and the update alone against the per-tensor loops it replaced
    (2026-12-25), the two alternated so both see the same machine."""
    from unittest import mock

    from fomtool.policies import factory
    from fomtool.policies.train import EMA

    def per_tensor_ema(self: EMA, model: torch.nn.Module) -> None:
        self.step += 1
        decay = min(self.max_decay, max(0.0, 1 - (1 + self.step) ** -self.power))
        with torch.no_grad():
            for e, p in zip(self.module.parameters(), model.parameters(), strict=True):
                e.mul_(decay).add_(p.detach(), alpha=1 - decay)

    g = torch.Generator().manual_seed(0)
    for name in ("dp", "act"):
        spec = factory.get_policy(name)
        cfg = spec.make_config("cpu-2h", {})
        cfg.feature_dim = feature_dim
        model = spec.build_model(cfg)
        batch = synthetic_batch(spec, cfg, feature_dim, g)
        fast = spec.family.optimizer(model, cfg)
        with mock.patch.object(factory, "fused", lambda params: {}):
            loop = spec.family.optimizer(model, cfg)
        ema = EMA(model, cfg.ema_power, cfg.ema_max_decay) if spec.family.ema else None
        whole, update = [], {"fused": [], "per-tensor": []}
        for i in range(steps + 1):
            t0 = time.perf_counter()
            loss = model.loss(batch)
            fast.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            t1 = time.perf_counter()
            fast.step()
            if ema is not None:
                ema.update(model)
            t2 = time.perf_counter()
            loop.step()
            if ema is not None:
                per_tensor_ema(ema, model)
            t3 = time.perf_counter()
            if i:  # the first step pays for allocation
                whole.append(t2 - t0)
                update["fused"].append(t2 - t1)
                update["per-tensor"].append(t3 - t2)
        ms = {k: 1000 * float(np.median(v)) for k, v in update.items()}
        step = 1000 * float(np.median(whole))
        before = step - ms["fused"] + ms["per-tensor"]
        print(f"train {name:3s} cpu-2h preset, batch 16: {step:.0f} ms a step; its update "
              f"{ms['fused']:.1f} ms (fused Adam(W){', one-call EMA' if ema else ''}) against "
              f"{ms['per-tensor']:.1f} ms per tensor: {before / step:.2f}x the steps/s "
              f"({steps} steps, medians)")


def bench_inference(ws: Workspace, runs: dict[str, str], repeats: int) -> None:
    from fomtool.data.episodes import episode_paths, read_episode
    from fomtool.memory import bank
    from fomtool.policies.inference import Policy

    ep = read_episode(episode_paths(ws.demos_dir(TASK))[0])
    s = ep[0]
    images = {"static": s.images["static"], "wrist": s.images["wrist"]}
    for policy in ("dp", "act"):
        p = Policy.load(ws, runs[policy])
        p.set_fos(bank.load(ws, ACTIVE, p.seg), bank.load(ws, PASSIVE, p.seg))
        obs = p.observation(images, s.end_pose, s.gripper_m)
        t = time.perf_counter()
        for _ in range(repeats):
            p.observation(images, s.end_pose, s.gripper_m)
        enc = (time.perf_counter() - t) / repeats
        t = time.perf_counter()
        for _ in range(repeats):
            if policy == "dp":
                p.chunk(obs)
            else:
                p.model.select_action(obs)
        dt = (time.perf_counter() - t) / repeats
        what = "35 DDIM steps" if policy == "dp" else "one pass + ensembling"
        print(f"inference {policy:3s} cpu preset: {dt * 1000:.1f} ms per chunk ({what}) + "
              f"{enc * 1000:.1f} ms FSAE (segmenter, both views) = {(dt + enc) * 1000:.1f} ms "
              f"of the 100 ms of a 10 Hz loop")
    from fomtool.policies.act.configuration_act import preset as act_preset
    from fomtool.policies.act.modeling_act import ACTPolicy
    from fomtool.policies.diffusion import DiffusionPolicy
    from fomtool.policies.diffusion.configuration_diffusion import preset as dp_preset

    d = int(obs["fsae"].shape[2])
    for name, model in (("dp", DiffusionPolicy(dp_preset("paper", feature_dim=d))),
                        ("act", ACTPolicy(act_preset("paper", feature_dim=d)))):  # fmt: skip
        model.eval()
        t = time.perf_counter()
        n = max(1, repeats // 3)
        for _ in range(n):
            model.predict_chunk(obs)
        print(f"inference {name:3s} paper preset on this CPU: "
              f"{(time.perf_counter() - t) / n * 1000:.0f} ms per chunk")


def bench_paper_training(feature_dim: int, steps: int) -> None:
    """Paper-preset training steps/s on this CPU, batch 16 (inputs of the cached shapes; the
    time does not depend on their values)."""
    from fomtool.policies.factory import get_policy

    g = torch.Generator().manual_seed(0)
    for name in ("dp", "act"):
        spec = get_policy(name)
        cfg = spec.make_config("paper", {})
        cfg.feature_dim = feature_dim
        model = spec.build_model(cfg)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        batch = synthetic_batch(spec, cfg, feature_dim, g)
        for i in range(steps + 1):
            if i == 1:  # the first step pays for allocation
                t0 = time.perf_counter()
            loss = model.loss(batch)
            opt.zero_grad()
            loss.backward()
            opt.step()
        rate = steps / (time.perf_counter() - t0)
        print(f"train {name:9s} paper preset, batch 16: {rate:.3f} steps/s on this CPU "
              f"({sum(p.numel() for p in model.parameters()) / 1e6:.1f} M parameters)")


def feature_dim() -> int:
    """D of the workspace default segmenter's FPN map, read from one vision pass."""
    from fomtool.seg.sam3 import Segmenter
    from fomtool.workspace import DEFAULT_SETTINGS

    seg = Segmenter.from_settings(DEFAULT_SETTINGS["segmenter"])
    vis = seg.vision(seg.preprocess([np.zeros((64, 64, 3), np.uint8)]))
    return int(seg.fpn_features(vis, level=2).shape[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=30, help="training steps timed per policy")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--seconds", type=float, default=3.0, help="length of each of 3 episodes")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--paper-steps", type=int, default=2, help="paper-preset steps timed")
    ap.add_argument("--only-paper", action="store_true", help="only the paper-preset timing")
    ap.add_argument("--only-update", action="store_true",
                    help="only the cpu-2h update's fused against per-tensor ratio")
    args = ap.parse_args()
    set_enabled(False)
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), {os.cpu_count()} CPUs")
    if args.only_paper:
        bench_paper_training(feature_dim(), args.paper_steps)
        return
    if args.only_update:
        bench_update(feature_dim(), args.steps)
        return
    d = feature_dim()
    with tempfile.TemporaryDirectory() as tmp:
        ws = setup(Path(tmp), args.seconds)
        bench_cache(ws)
        runs = bench_training(ws, args.steps, args.threads)
        bench_inference(ws, runs, args.repeats)
    bench_update(d, args.steps)
    bench_paper_training(d, args.paper_steps)


if __name__ == "__main__":
    main()
