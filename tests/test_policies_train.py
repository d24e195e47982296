"""`fomtool train` on a tiny recorded dataset (three 1.5 s simulated Collect_Can episodes, a
random tiny segmenter, random FO memories): the cache, overfitting, exact resume, the files
of a run, the baselines, the policy API and bad inputs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_fixtures import ACTIVE, PASSIVE, TASK, make_policy_ws, rewrite_meta, write_memory

from fomtool.policies.checkpoints import load_checkpoint
from fomtool.policies.train import TrainOptions, read_log, train
from fomtool.workspace import Workspace

# narrow networks: the tests check behaviour, not capacity
TINY = {
    "dp": ["--set", "down_dims=[16,32,64]", "--set", "warmup_steps=5"],
    "act": ["--set", "dim_model=32", "--set", "n_heads=2", "--set", "dim_feedforward=64",
            "--set", "n_encoder_layers=1", "--set", "n_vae_encoder_layers=1",
            "--set", "latent_dim=8"],
}  # fmt: skip
TINY_OVERRIDES = {
    "dp": {"down_dims": (16, 32, 64), "warmup_steps": 5},
    "act": {"dim_model": 32, "n_heads": 2, "dim_feedforward": 64, "n_encoder_layers": 1,
            "n_vae_encoder_layers": 1, "latent_dim": 8},
}  # fmt: skip


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    return make_policy_ws(tmp_path_factory.mktemp("policy_ws"))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def seg(ws):
    """The workspace's segmenter, loaded once (loading it is most of a tiny run's time)."""
    from fomtool.seg.sam3 import Segmenter

    return Segmenter.from_settings(Workspace.open(ws).settings["segmenter"])


def lib_train(ws, seg, policy, run, stop_after=None, **kw):
    fam = "dp" if policy.startswith("dp") else "act"
    overrides = {**TINY_OVERRIDES[fam], **kw.pop("overrides", {})}
    opts = TrainOptions(policy, TASK, run=run, overrides=overrides, **kw)
    return train(Workspace.open(ws), opts, stop_after=stop_after, segmenter=seg)


def one_line_error(r) -> str:
    assert r.exit_code == 1, (r.stdout, r.stderr)
    err = r.stderr.strip()
    assert err.startswith("fomtool: error: ") and "\n" not in err, err
    return err


def run_cli(cli, ws, policy, run, *extra):
    fam = "dp" if policy.startswith("dp") else "act"
    r = cli("train", "--policy", policy, "--task", TASK, "--run", run, "-w", ws, "--json",
            *TINY[fam], *extra)  # fmt: skip
    assert r.exit_code == 0, r.stderr
    return json.loads(r.stdout)


def test_oracle_masks_are_recorded_and_old_recordings_still_read(ws, tmp_path):
    from fomtool.data import episodes as R
    from fomtool.data.images import encode_image
    from fomtool.errors import FomtoolError

    ep = R.read_episode(R.episode_paths(Workspace.open(ws).demos_dir(TASK))[0])
    assert ep.has_masks and ACTIVE in ep.masks("static", 0)
    # a recording without the mask topic (an older version, or the real robot) reads as before
    w = R.EpisodeWriter(tmp_path / "episode_000000.mcap", {"task": TASK}, ["static", "wrist"])
    jpeg = encode_image(np.zeros((8, 8, 3), np.uint8), ".jpg")
    w.json(R.STATE_TOPIC, 0, {"tick": 0, "joints_rad": [0.0] * 6, "gripper_m": 0.01}, 0, 0)
    w.json(R.ACTION_TOPIC, 0, {"tick": 0, "joints_rad": [0.0] * 6, "gripper_m": 0.01}, 0, 0)
    for cam in ("static", "wrist"):
        w.image(cam, 0, jpeg, 0, 0)
    w.json(R.TICK_TOPIC, 0, {"index": 0, "scheduled_s": 0.0, "actual_s": 0.0, "overrun": False},
           0, 0)  # fmt: skip
    old = R.read_episode(w.finish({"complete": True}))
    assert len(old) == 1 and not old.has_masks
    with pytest.raises(FomtoolError, match="no ground-truth masks"):
        old.masks("static", 0)


def test_train_writes_a_run_and_hits_the_cache(ws, cli):
    out = run_cli(cli, ws, "dp", "files", "--steps", "4", "--checkpoint-every", "2",
                  "--log-every", "1", "--batch-size", "8")  # fmt: skip
    assert out["complete"] and out["step"] == 4 and out["masks"] == "fom"
    assert out["train_episodes"] == 2 and out["val_episodes"] == 1
    assert out["cache"]["built"] + out["cache"]["hits"] == 3
    assert 0.0 <= out["absent_rate"] <= 1.0
    folder = Path(out["run_dir"])
    assert folder == ws / "policies" / TASK / "dp" / "files"
    names = {p.name for p in folder.iterdir()}
    assert {"last.pt", "checkpoints", "train_log.jsonl", "loss_curve.png",
            "policy.json"} <= names  # fmt: skip
    assert sorted(p.name for p in (folder / "checkpoints").iterdir()) == [
        "step_0000002.pt", "step_0000004.pt"]  # fmt: skip
    rows = read_log(folder / "train_log.jsonl")
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert all(np.isfinite(r["loss"]) and r["lr"] > 0 for r in rows)
    assert rows[-1]["val_loss"] is not None and rows[1]["val_loss"] is not None
    png = (folder / "loss_curve.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    meta = json.loads((folder / "policy.json").read_text())
    assert meta["segmenter"]["sha256"] and set(meta["memories"]) == {ACTIVE, PASSIVE}
    assert meta["config"]["feature_dim"] == 32  # read from the tiny segmenter's features
    # a second run of the same data hits the cache for every episode
    again = lib_train(ws, None, "act", "files2", overrides={"steps": 1})
    assert again["cache"]["hits"] == 3 and again["cache"]["built"] == 0


def test_cache_refused_when_a_memory_or_the_segmenter_changes(ws, seg, cli, tmp_path):
    first = lib_train(ws, seg, "act", "mem_a", overrides={"steps": 1})
    assert first["cache"]["built"] + first["cache"]["hits"] == 3
    w = Workspace.open(ws)
    memory_file = w.memory_path(PASSIVE)
    saved = memory_file.read_bytes()
    try:
        write_memory(w, seg, PASSIVE, seed=99)  # re-registered: another memory
        changed = lib_train(ws, seg, "act", "mem_b", overrides={"steps": 1})
        assert changed["cache"]["hits"] == 0 and changed["cache"]["built"] == 3
        assert changed["cache"]["frames"] == 90  # 3 episodes x 15 ticks x 2 views
    finally:
        memory_file.write_bytes(saved)
    # another segmenter: the memories (and so the cache) are refused with one clear line
    from fomtool.seg.config import tiny_segmenter

    other = tmp_path / "ws2"
    shutil.copytree(ws, other, ignore=shutil.ignore_patterns("policies", "tiny_seg"))
    tiny_segmenter(1).save(other / "tiny_seg2")
    toml = (other / "fomtool.toml").read_text().replace(str(ws / "tiny_seg"),
                                                        str(other / "tiny_seg2"))  # fmt: skip
    (other / "fomtool.toml").write_text(toml)
    r = cli("train", "--policy", "act", "--task", TASK, "-w", other, "--steps", "1", *TINY["act"])
    assert "learned on backbone" in one_line_error(r)


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["dp", "act"])
def test_policies_overfit_a_tiny_dataset(ws, seg, policy):
    """Training loss falls at least tenfold (oracle masks, all three episodes)."""
    steps = {"dp": 400, "act": 150}[policy]
    lr = {"dp": 2e-3, "act": 1e-3}[policy]
    # DP at the cpu preset's width (the tiny one learns too slowly to show it in a test)
    extra = {"dropout": 0.0} if policy == "act" else {"down_dims": (32, 64, 128)}
    s = lib_train(ws, seg, policy, f"overfit_{policy}", masks="oracle", val_episodes=0,
                  checkpoint_every=10**6, log_every=10,
                  overrides={**extra, "steps": steps, "lr": lr})  # fmt: skip
    rows = read_log(Path(s["run_dir"]) / "train_log.jsonl")
    first, last = rows[0]["loss"], rows[-1]["loss"]
    print(f"{policy} overfit: loss {first:.4g} -> {last:.4g} ({first / last:.1f}x)")
    assert last * 10 <= first, [r["loss"] for r in rows]


def test_resume_reproduces_the_uninterrupted_loss_curve(ws, seg):
    common = {"masks": "oracle", "checkpoint_every": 3, "log_every": 1}
    ov = {"steps": 8, "batch_size": 4}
    whole = lib_train(ws, seg, "dp", "whole", overrides=ov, **common)
    part = lib_train(ws, seg, "dp", "parts", stop_after=5, overrides=ov, **common)
    assert part["step"] == 5 and not part["complete"]
    rest = train(Workspace.open(ws), TrainOptions("dp", TASK, run="parts", resume=True, **common),
                 segmenter=seg)  # fmt: skip
    assert rest["complete"] and rest["step"] == 8
    a = read_log(Path(whole["run_dir"]) / "train_log.jsonl")
    b = read_log(Path(rest["run_dir"]) / "train_log.jsonl")
    assert [r["step"] for r in b] == list(range(1, 9))
    assert [r["loss"] for r in a] == [r["loss"] for r in b]
    assert [r.get("val_loss") for r in a] == [r.get("val_loss") for r in b]
    ck_a = load_checkpoint(Path(whole["run_dir"]) / "last.pt")
    ck_b = load_checkpoint(Path(rest["run_dir"]) / "last.pt")
    for k, v in ck_a["ema"]["module"].items():
        torch.testing.assert_close(v, ck_b["ema"]["module"][k])


@pytest.mark.parametrize("policy", ["dp-scene", "act-scene", "dp-s2"])
def test_baselines_train(ws, seg, policy):
    out = lib_train(ws, seg, policy, f"base_{policy}", overrides={"steps": 2, "batch_size": 4})
    assert out["complete"] and np.isfinite(out["last_loss"]) and out["masks"] is None
    ck = load_checkpoint(Path(out["run_dir"]) / "last.pt")
    assert ck["vision"] == ("s2" if policy == "dp-s2" else "scene")
    if policy == "dp-s2":
        key = ck["cache_key"]
        assert key["kind"] == "s2" and key["segmenter"]


def test_policy_api_steps_dp_and_act(ws, seg):
    from fomtool.data.episodes import episode_paths, read_episode
    from fomtool.memory import bank
    from fomtool.policies.inference import Policy

    w = Workspace.open(ws)
    ep = read_episode(episode_paths(w.demos_dir(TASK))[0])
    for policy in ("dp", "act"):
        lib_train(ws, seg, policy, f"api_{policy}", overrides={"steps": 2, "batch_size": 4})
        p = Policy.load(w, f"policies/{TASK}/{policy}/api_{policy}", segmenter=seg)
        p.set_fos(bank.load(w, ACTIVE, p.seg), bank.load(w, PASSIVE, p.seg))
        actions = []
        for i in range(3):
            s = ep[i]
            actions.append(p.step({"static": s.images["static"], "wrist": s.images["wrist"]},
                                  s.end_pose, s.gripper_m))  # fmt: skip
        a = np.stack(actions)
        assert a.shape == (3, 7) and np.isfinite(a).all()
        if policy == "dp":  # the first chunk's 16 actions are executed one per step
            assert len(p.model._queue) == 16 - 3
    # a policy refuses a segmenter other than its own
    from fomtool.errors import FomtoolError
    from fomtool.seg.config import tiny_segmenter

    with pytest.raises(FomtoolError, match="trained on segmenter"):
        Policy.load(w, f"policies/{TASK}/dp/api_dp", segmenter=tiny_segmenter(3))


def test_a_finished_runs_weights_act_as_its_last_pt_and_cannot_be_trained_on(ws, seg, tmp_path):
    from fomtool.data.episodes import episode_paths, read_episode
    from fomtool.errors import FomtoolError
    from fomtool.memory import bank
    from fomtool.policies.checkpoints import save_weights
    from fomtool.policies.inference import Policy

    w = Workspace.open(ws)
    out = lib_train(ws, seg, "dp", "kept", overrides={"steps": 2, "batch_size": 4})
    last = Path(out["run_dir"]) / "last.pt"
    weights = save_weights(last, tmp_path / "weights.safetensors")
    assert weights.stat().st_size < last.stat().st_size / 2  # no optimizer moments
    ck = load_checkpoint(weights)
    assert ck["weights_only"] and ck["ema"] is None and "optimizer" not in ck
    ep = read_episode(episode_paths(w.demos_dir(TASK))[0])
    s = ep[0]
    actions = []
    for source in (last, weights):  # the EMA's weights, sampled from the same seed
        p = Policy.load(w, source, segmenter=seg)
        p.set_fos(bank.load(w, ACTIVE, p.seg), bank.load(w, PASSIVE, p.seg))
        actions.append(p.step({"static": s.images["static"], "wrist": s.images["wrist"]},
                              s.end_pose, s.gripper_m))  # fmt: skip
    np.testing.assert_array_equal(actions[0], actions[1])
    shutil.copy(weights, last)  # put back where a run keeps its state: --resume says no
    with pytest.raises(FomtoolError, match="weights only"):
        train(w, TrainOptions("dp", TASK, run="kept", resume=True), segmenter=seg)


@pytest.mark.parametrize("policy", ["dp", "act"])
def test_state_with_joints_trains_on_the_recorded_joints_and_needs_them_to_act(ws, seg, policy):
    """`--set state=pose+joints`: the state is the 20 pose numbers then the follower's joints
    at t and t - 1 as recorded (32); the cache keeps its 20; acting without joints is one
    error, with them an action; a run of the default state ignores them."""
    from fomtool.data.episodes import episode_paths, read_episode
    from fomtool.errors import FomtoolError
    from fomtool.policies.dataset import state_vectors
    from fomtool.policies.inference import Policy
    from fomtool.policies.train import _cache, get_policy

    w = Workspace.open(ws)
    out = lib_train(ws, seg, policy, f"joints_{policy}",
                    overrides={"steps": 2, "batch_size": 4, "state": "pose+joints"})  # fmt: skip
    ck = load_checkpoint(Path(out["run_dir"]) / "last.pt")
    assert ck["config"]["state"] == "pose+joints" and ck["config"]["state_dim"] == 32
    assert ck["model"]["state_norm.lo"].shape == (32,)
    paths = episode_paths(w.demos_dir(TASK))
    ep = read_episode(paths[0])
    spec = get_policy(policy)
    config = spec.make_config("cpu", {**TINY_OVERRIDES[policy], "state": "pose+joints"})
    opts = TrainOptions(policy, TASK)
    data = _cache(w, spec, opts, config, (paths, {}, {}), seg)
    state = data.episodes[0]["state"].numpy()
    assert state.shape == (len(ep), 32)
    assert np.allclose(state[:, :20], state_vectors(ep))
    assert np.allclose(state[:, 20:26], ep.joints) and np.allclose(state[1:, 26:], ep.joints[:-1])
    assert data.builder.stats["hits"] == len(paths)  # the cache itself unchanged

    p = Policy.load(w, f"policies/{TASK}/{policy}/joints_{policy}", segmenter=seg)
    p.fo_ids = (ep.meta["active"], ep.meta["passive"])
    s = ep[0]
    views = {"static": s.images["static"], "wrist": s.images["wrist"]}
    truth = {v: ep.masks(v, 0) for v in views}
    with pytest.raises(FomtoolError, match="reads the arm's joints"):
        p.step(views, s.end_pose, s.gripper_m, truth)
    p.reset()
    a = p.step(views, s.end_pose, s.gripper_m, truth, s.joints_rad)
    assert a.shape == (7,) and np.isfinite(a).all()
    obs = p.observation(views, s.end_pose, s.gripper_m, truth, s.joints_rad)
    assert np.allclose(obs["state"][0, 20:26].numpy(), s.joints_rad)


@pytest.mark.parametrize("policy", ["dp", "act"])
def test_box_norm_maps_the_found_boxes_of_the_training_episodes_to_minus_one_one(ws, seg,
                                                                                  policy):
    """`--set box_norm=true`: each FO-view's box range over the training episodes' found
    boxes, frozen into the checkpoint; the policy acts with it."""
    from fomtool.data.episodes import episode_paths, read_episode
    from fomtool.policies.inference import Policy
    from fomtool.policies.train import _cache, get_policy

    w = Workspace.open(ws)
    out = lib_train(ws, seg, policy, f"boxes_{policy}",
                    overrides={"steps": 2, "batch_size": 4, "box_norm": True})  # fmt: skip
    ck = load_checkpoint(Path(out["run_dir"]) / "last.pt")
    paths = episode_paths(w.demos_dir(TASK))
    spec = get_policy(policy)
    config = spec.make_config("cpu", {**TINY_OVERRIDES[policy], "box_norm": True})
    data = _cache(w, spec, TrainOptions(policy, TASK), config, (paths, {}, {}), seg)
    train_eps = [data.episodes[i] for i in data.train_idx]
    boxes = torch.cat([e["boxes"] for e in train_eps])
    found = torch.cat([e["present"] for e in train_eps]).bool()
    lo, hi = ck["model"]["box_norm.lo"].reshape(4, 4), ck["model"]["box_norm.hi"].reshape(4, 4)
    for v in range(4):
        if found[:, v].any():
            assert torch.allclose(lo[v], boxes[found[:, v], v].min(0).values)
            assert torch.allclose(hi[v], boxes[found[:, v], v].max(0).values)
    assert "box_norm.lo" not in load_checkpoint(
        Path(lib_train(ws, seg, policy, f"raw_{policy}", overrides={"steps": 1, "batch_size": 4}
                       )["run_dir"]) / "last.pt")["model"]  # fmt: skip
    p = Policy.load(w, f"policies/{TASK}/{policy}/boxes_{policy}", segmenter=seg)
    ep = read_episode(paths[0])
    p.fo_ids = (ep.meta["active"], ep.meta["passive"])
    s = ep[0]
    views = {"static": s.images["static"], "wrist": s.images["wrist"]}
    a = p.step(views, s.end_pose, s.gripper_m, {v: ep.masks(v, 0) for v in views})
    assert a.shape == (7,) and np.isfinite(a).all()


def test_start_repeat_draws_the_first_ticks_windows_more_often_in_training_only(ws, seg):
    """`--set start_repeat=3`: each window of an episode's first 16 ticks is three items of
    the training set (the same window each time); the held-out windows and the rest once."""
    from fomtool.data.episodes import read_episode
    from fomtool.errors import FomtoolError
    from fomtool.policies.dataset import START_TICKS, Windows

    eps = [{"state": torch.arange(n, dtype=torch.float32)[:, None],
            "action": torch.arange(n, dtype=torch.float32)[:, None].repeat(1, 7)}
           for n in (30, 5)]  # fmt: skip
    assert START_TICKS == 16
    plain, repeated = Windows(eps, 4), Windows(eps, 4, start_repeat=3)
    assert len(plain) == 35 and len(repeated) == 35 + 2 * 16 + 2 * 5
    ticks = [int(repeated[i]["state"][0]) for i in range(len(repeated))]
    assert ticks.count(0) == 6 and ticks.count(15) == 3 and ticks.count(16) == 1
    assert torch.equal(repeated[1]["action"], plain[0]["action"])  # the same window again
    with pytest.raises(FomtoolError, match="start_repeat must be at least 1"):
        Windows(eps, 4, start_repeat=0)
    out = lib_train(ws, seg, "dp", "early", overrides={"steps": 1, "batch_size": 4,
                                                       "start_repeat": 3})  # fmt: skip
    base = lib_train(ws, seg, "dp", "flat", overrides={"steps": 1, "batch_size": 4})
    names = json.loads((Path(base["run_dir"]) / "policy.json").read_text())["train_episodes"]
    firsts = sum(min(START_TICKS, len(read_episode(Workspace.open(ws).demos_dir(TASK) / n)))
                 for n in names)  # fmt: skip
    assert out["train_samples"] - base["train_samples"] == 2 * firsts > 0


@pytest.mark.parametrize("policy", ["dp", "act"])
def test_box_fourier_trains_acts_and_is_refused_without_fsae(ws, seg, policy):
    """`--set box_fourier=2` (with box_norm): the run trains and acts, its checkpoint keeps the
    setting; a scene-level policy, which reads no box, refuses it in one line."""
    from fomtool.data.episodes import episode_paths, read_episode
    from fomtool.errors import FomtoolError
    from fomtool.policies.inference import Policy
    from fomtool.policies.train import get_policy

    out = lib_train(ws, seg, policy, f"fourier_{policy}", overrides={
        "steps": 1, "batch_size": 4, "box_norm": True, "box_fourier": 2})  # fmt: skip
    assert load_checkpoint(Path(out["run_dir"]) / "last.pt")["config"]["box_fourier"] == 2
    w = Workspace.open(ws)
    p = Policy.load(w, f"policies/{TASK}/{policy}/fourier_{policy}", segmenter=seg)
    ep = read_episode(episode_paths(w.demos_dir(TASK))[0])
    p.fo_ids = (ep.meta["active"], ep.meta["passive"])
    s = ep[0]
    views = {"static": s.images["static"], "wrist": s.images["wrist"]}
    a = p.step(views, s.end_pose, s.gripper_m, {v: ep.masks(v, 0) for v in views})
    assert a.shape == (7,) and np.isfinite(a).all()
    with pytest.raises(FomtoolError, match="box_fourier codes FSAE's boxes"):
        get_policy(f"{policy}-scene").make_config("cpu", {"box_fourier": 2})


def test_fsae_level_caches_its_own_level_and_the_policy_reads_it_too(ws, seg):
    """`--set fsae_level=x4`: a cache of its own (keyed by the level; the paper's x1 key is
    the one caches had before the setting), H_inFO cropped from the x4 map, and a loaded
    policy encodes a frame exactly as its cache did; a bad level or a scene-level policy is
    one line."""
    from safetensors.torch import load_file

    from fomtool.data.episodes import episode_paths, read_episode
    from fomtool.errors import FomtoolError
    from fomtool.policies.dataset import VIEWS, encode_fsae
    from fomtool.policies.inference import Policy
    from fomtool.policies.train import get_policy

    out = lib_train(ws, seg, "act", "level_x4", masks="oracle", overrides={
        "steps": 1, "batch_size": 4, "fsae_level": "x4"})  # fmt: skip
    meta = json.loads((Path(out["run_dir"]) / "policy.json").read_text())
    assert meta["config"]["fsae_level"] == "x4" and meta["cache_key"]["fsae_level"] == "x4"
    paper = lib_train(ws, seg, "act", "level_x1", masks="oracle",
                      overrides={"steps": 1, "batch_size": 4})  # fmt: skip
    key_x1 = json.loads((Path(paper["run_dir"]) / "policy.json").read_text())["cache_key"]
    assert "fsae_level" not in key_x1  # the key as it was before the setting
    assert {k: v for k, v in meta["cache_key"].items() if k != "fsae_level"} == key_x1

    w = Workspace.open(ws)
    first = episode_paths(w.demos_dir(TASK))[0]
    ep = read_episode(first)
    fos = (ep.meta["active"], ep.meta["passive"])
    images = {v: [ep.image(v, 0)] for v in VIEWS}
    truth = {v: [ep.masks(v, 0)] for v in VIEWS}
    x4 = encode_fsae(seg, images, None, fos, truth=truth, level="x4")
    x1 = encode_fsae(seg, images, None, fos, truth=truth)
    folder = next(k.parent for k in (w.root / "cache" / "policies" / TASK).glob("fsae-*/key.json")
                  if json.loads(k.read_text()) == meta["cache_key"])  # fmt: skip
    cached = load_file(next(folder.glob(f"{first.name.split('.')[0]}-*.safetensors")))
    torch.testing.assert_close(cached["fsae"][:1], x4["fsae"])
    assert not torch.allclose(x4["fsae"].float(), x1["fsae"].float())

    p = Policy.load(w, f"policies/{TASK}/act/level_x4", segmenter=seg)
    p.fo_ids = fos
    s = ep[0]
    obs = p.observation({v: s.images[v] for v in VIEWS}, s.end_pose, s.gripper_m,
                        {v: ep.masks(v, 0) for v in VIEWS}, s.joints_rad)  # fmt: skip
    torch.testing.assert_close(obs["fsae"], x4["fsae"])
    with pytest.raises(FomtoolError, match="fsae_level must be one of x4, x2, x1"):
        get_policy("act").make_config("cpu", {"fsae_level": "x8"})
    with pytest.raises(FomtoolError, match="fsae_level picks FSAE's features"):
        get_policy("dp-scene").make_config("cpu", {"fsae_level": "x4"})


def test_relative_targets_round_trip_and_their_labels_reach_further_ahead():
    """`targets_in` subtracts the joints now (state columns 20-25) from the six joint columns
    and leaves the gripper; `targets_out` undoes it; the normaliser's labels are every step of
    every chunk against the tick that predicts it."""
    import torch

    from fomtool.policies.dataset import model_labels, targets_in, targets_out

    state = torch.zeros(2, 32)
    state[:, 20:26] = torch.tensor([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [1, 1, 1, 1, 1, 1.0]])
    actions = torch.rand(2, 5, 7)
    rel = targets_in("relative", actions, state)
    assert torch.allclose(rel[0, :, :6], actions[0, :, :6] - state[0, 20:26])
    assert torch.equal(rel[..., 6], actions[..., 6])
    assert torch.allclose(targets_out("relative", rel, state), actions)
    assert targets_in("absolute", actions, state) is actions
    # one episode whose joints ramp by 1 a tick and whose targets are the joints: a chunk's
    # step k is k ahead (k = 0..2) until the episode ends, then the last action repeats
    n = 4
    ramp = torch.arange(n, dtype=torch.float32)[:, None]
    ep = {"state": torch.cat([torch.zeros(n, 20), ramp.expand(n, 6), torch.zeros(n, 6)], 1),
          "action": torch.cat([ramp.expand(n, 6), torch.full((n, 1), 0.05)], 1)}  # fmt: skip
    labels = model_labels([ep], 3, "relative")
    assert labels.shape == (n * 3, 7)
    assert sorted(labels[:, 0].tolist()) == [0] * 6 + [1] * 4 + [2] * 2
    assert torch.equal(model_labels([ep], 3, "absolute"), ep["action"])


@pytest.mark.parametrize("policy", ["dp", "act"])
def test_relative_joint_targets_train_and_follow_the_joints_they_are_relative_to(ws, seg, policy):
    """`--set joint_targets=relative` needs state pose+joints; a run predicts offsets, so the
    same predicted offsets from joints 0.1 rad further on give targets 0.1 rad further on."""
    from fomtool.data.episodes import episode_paths, read_episode
    from fomtool.errors import FomtoolError
    from fomtool.policies.dataset import model_labels
    from fomtool.policies.inference import Policy
    from fomtool.policies.train import _cache, get_policy

    with pytest.raises(FomtoolError, match="needs --set state=pose"):
        lib_train(ws, seg, policy, f"relbad_{policy}",
                  overrides={"steps": 1, "batch_size": 4, "joint_targets": "relative"})  # fmt: skip
    out = lib_train(ws, seg, policy, f"rel_{policy}", overrides={
        "steps": 2, "batch_size": 4, "state": "pose+joints", "joint_targets": "relative"})
    ck = load_checkpoint(Path(out["run_dir"]) / "last.pt")
    assert ck["config"]["joint_targets"] == "relative"
    w = Workspace.open(ws)
    p = Policy.load(w, f"policies/{TASK}/{policy}/rel_{policy}", segmenter=seg)
    model = p.model
    # its normaliser spans the offsets of every chunk step of its training episodes
    spec = get_policy(policy)
    config = spec.config_from_dict(ck["config"])
    paths = [w.demos_dir(TASK) / name for name in ck["episodes"]]
    opts = TrainOptions(policy, TASK, val_episodes=ck["options"]["val_episodes"])
    data = _cache(w, spec, opts, config, (paths, {}, {}), seg)
    labels = model_labels([data.episodes[i] for i in data.train_idx], spec.family.horizon(config),
                          "relative")  # fmt: skip
    assert torch.allclose(model.action_norm.lo, labels.min(0).values)
    assert torch.allclose(model.action_norm.hi, labels.max(0).values)
    ep = read_episode(episode_paths(w.demos_dir(TASK))[0])
    p.fo_ids = (ep.meta["active"], ep.meta["passive"])
    s = ep[0]
    views = {"static": s.images["static"], "wrist": s.images["wrist"]}
    truth = {v: ep.masks(v, 0) for v in views}
    batch = p.observation(views, s.end_pose, s.gripper_m, truth, s.joints_rad)
    shifted = {**batch, "state": batch["state"].clone()}
    shifted["state"][:, 20:26] += 0.1
    fixed = torch.zeros(1, 30, 7)  # the same normalised prediction from both
    if policy == "dp":
        model.sample = lambda b, *a, **k: fixed
    else:
        model.forward = lambda b, *a, **k: (fixed, None, None)
    a, b = model.predict_chunk(batch), model.predict_chunk(shifted)
    assert torch.allclose(b[..., :6] - a[..., :6], torch.full_like(a[..., :6], 0.1), atol=1e-6)
    assert torch.equal(a[..., 6], b[..., 6])


def test_bad_inputs_give_one_line(ws, cli, tmp_path):
    base = ["train", "--task", TASK, "--steps", "1", *TINY["dp"]]
    assert "unknown task" in one_line_error(
        cli("train", "--policy", "dp", "--task", "Fly", "-w", ws))
    assert "unknown policy" in one_line_error(
        cli("train", "--policy", "dq", "--task", TASK, "-w", ws))
    # an existing run without --resume (one without any checkpoint is begun again: a run
    # stopped before its first one, tests/test_bad_input.py's full disk)
    (ws / "policies" / TASK / "dp" / "taken").mkdir(parents=True)
    (ws / "policies" / TASK / "dp" / "taken" / "last.pt").write_text("")
    err = one_line_error(cli(*base, "--policy", "dp", "--run", "taken", "-w", ws))
    assert "exists" in err and "--resume" in err
    assert "nothing to resume" in one_line_error(
        cli(*base, "--policy", "dp", "--run", "never", "--resume", "-w", ws))
    assert "applies to dp and act" in one_line_error(
        cli(*base, "--policy", "dp-scene", "--masks", "oracle", "-w", ws))
    # no demonstrations
    empty = tmp_path / "empty"
    Workspace.create(empty)
    assert "no demonstrations" in one_line_error(cli(*base, "--policy", "dp", "-w", empty))
    # an incomplete episode, an unregistered FO
    other = tmp_path / "other"
    shutil.copytree(ws, other, ignore=shutil.ignore_patterns("policies", "cache"))
    toml = (other / "fomtool.toml").read_text().replace(str(ws), str(other))
    (other / "fomtool.toml").write_text(toml)
    demos = other / "demos" / TASK
    (demos / "episode_000002.mcap").rename(demos / "episode_000002.mcap.partial")
    assert "incomplete episode" in one_line_error(cli(*base, "--policy", "dp", "-w", other))
    (demos / "episode_000002.mcap.partial").rename(demos / "episode_000002.mcap")
    (other / "memory" / f"{PASSIVE}.safetensors").unlink()
    err = one_line_error(cli(*base, "--policy", "dp", "-w", other))
    assert f"{PASSIVE!r}" in err and "register" in err and "--masks oracle" in err


def _rewrite_end(path: Path, **end: str) -> None:
    """Rewrite an episode file with its end metadata changed (as if it had ended otherwise)."""
    rewrite_meta(path, "episode_end", **end)


def test_a_demonstration_cut_short_is_left_out_of_a_new_run(ws, seg, tmp_path, cli):
    other = tmp_path / "ws_cut"
    shutil.copytree(ws, other, ignore=shutil.ignore_patterns("policies"))
    demos = other / "demos" / TASK
    _rewrite_end(demos / "episode_000001.mcap", end_reason="signal SIGTERM")
    from fomtool.data.episodes import read_episode

    ep = read_episode(demos / "episode_000001.mcap")
    assert ep.complete and ep.meta["end_reason"] == "signal SIGTERM"  # still a readable file
    from fomtool.data.episodes import read_episode_meta

    assert read_episode_meta(demos / "episode_000001.mcap")["end_reason"] == "signal SIGTERM"
    cut = tmp_path / "cut.mcap"  # no intact summary: nothing to read without the messages
    cut.write_bytes((demos / "episode_000001.mcap").read_bytes()[:-100])
    assert read_episode_meta(cut) is None and read_episode_meta(tmp_path / "none.mcap") is None
    out = lib_train(other, seg, "dp", "cut", overrides={"steps": 1, "batch_size": 4})
    assert out["left_out"] == {"episode_000001.mcap": "signal SIGTERM"}
    meta = json.loads((Path(out["run_dir"]) / "policy.json").read_text())
    assert meta["episodes"] == ["episode_000000.mcap", "episode_000002.mcap"]
    assert meta["left_out"] == out["left_out"]
    # a time-capped demonstration (these 1.5 s ones) is a demonstration: kept
    assert out["train_episodes"] + out["val_episodes"] == 2
    # every demonstration cut short: one line, nothing trained
    for name in ("episode_000000.mcap", "episode_000002.mcap"):
        _rewrite_end(demos / name, end_reason="demonstrator failed (no grasp)")
    err = one_line_error(cli("train", "--policy", "dp", "--task", TASK, "--run", "none", "-w",
                             other, "--steps", "1", *TINY["dp"]))  # fmt: skip
    assert "cut short" in err and "3 demonstrations" in err
    assert not (other / "policies" / TASK / "dp" / "none").exists()
