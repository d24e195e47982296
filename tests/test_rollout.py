"""`fomtool rollout` against the simulated PiPER with tiny trained policies (three 1.5 s
Collect_Can demonstrations, a random tiny segmenter, random FO memories, 2 training steps):
short episodes end to end and their recordings, the 50 Hz interpolator, the detection hold,
reuse, resume, an episode stopped by SIGINT, and bad inputs."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest
from policy_fixtures import ACTIVE, PASSIVE, TASK, make_policy_ws, write_memory

from fomtool.data import episodes as R
from fomtool.data.images import read_image
from fomtool.diagnostics import (
    policy_box_gain,
    policy_open_loop,
    replay_demo,
    segmenter_in_rollouts,
)
from fomtool.errors import FomtoolError
from fomtool.policies.inference import DetectionHold
from fomtool.policies.train import TrainOptions, train
from fomtool.robots.interpolate import COMMANDS_PER_TICK, interpolate
from fomtool.rollout.episode import CHUNK_TOPIC, COMMANDS_TOPIC, DETECTIONS_TOPIC
from fomtool.workspace import Workspace

MATE = "red_can_2"  # red_can_1's SimilarFO in the world of seed 0
TINY = {
    "dp": {"down_dims": (16, 32, 64), "warmup_steps": 5, "steps": 2, "batch_size": 4},
    "act": {"dim_model": 32, "n_heads": 2, "dim_feedforward": 64, "n_encoder_layers": 1,
            "n_vae_encoder_layers": 1, "latent_dim": 8, "steps": 2, "batch_size": 4},
}  # fmt: skip

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    root = make_policy_ws(tmp_path_factory.mktemp("rollout_ws"))
    w = Workspace.open(root)
    from fomtool.seg.sam3 import Segmenter

    seg = Segmenter.from_settings(w.settings["segmenter"])
    for policy in ("dp", "act"):
        train(w, TrainOptions(policy, TASK, overrides=TINY[policy]), segmenter=seg)
    write_memory(w, seg, MATE, 7)
    return root


@pytest.fixture(scope="module")
def seg(ws):
    from fomtool.seg.sam3 import Segmenter

    return Segmenter.from_settings(Workspace.open(ws).settings["segmenter"])


def rollout(ws, seg, **kw):
    from fomtool.rollout.runner import RolloutOptions, run_rollouts

    return run_rollouts(Workspace.open(ws), RolloutOptions(task=TASK, **kw), segmenter=seg)


def one_line_error(r) -> str:
    assert r.exit_code == 1, (r.stdout, r.stderr)
    err = r.stderr.strip()
    assert err.startswith("fomtool: error: ") and "\n" not in err, err
    return err


def _by_tick(ep: R.Episode, topic: str) -> list[dict]:
    raw = R.read_mcap(ep.path)
    return [json.loads(m.data) for m in raw.messages[topic]]


# ---------------------------------------------------------------------------------------------
# The pieces


def test_interpolator_gives_five_commands_ending_at_the_target():
    prev = np.array([0.1, -0.2, 0.3, 0.0, 0.5, -0.1, 0.07])
    new = np.array([0.2, -0.1, 0.1, 0.3, 0.5, 0.4, 0.0])
    c = interpolate(prev, new)
    assert COMMANDS_PER_TICK == 5 and c.shape == (5, 7)
    assert np.array_equal(c[-1], new)  # exactly the target
    np.testing.assert_allclose(c[0], prev + (new - prev) / 5)
    np.testing.assert_allclose(np.diff(c, axis=0), np.tile((new - prev) / 5, (4, 1)), atol=1e-12)
    held = interpolate(new, new)
    assert np.array_equal(held, np.tile(new, (5, 1)))
    with pytest.raises(FomtoolError, match="NaN"):
        interpolate(prev, np.full(7, np.nan))
    with pytest.raises(FomtoolError, match="one size"):
        interpolate(prev, new[:6])


def _det(x: int) -> types.SimpleNamespace:
    mask = np.zeros((20, 20), bool)
    mask[5:10, x : x + 4] = True
    return types.SimpleNamespace(mask=mask, box_xyxy=(x, 5, x + 4, 10), score=0.9)


def test_detection_hold_keeps_a_lost_fo_for_a_few_ticks_then_relocalises():
    hold = DetectionHold(ticks=2)
    first = _det(2)
    assert hold.update("static", "can", first) is first
    seen = hold.seen[("static", "can")]
    assert seen.state == "fresh" and seen.box_xyxy == (0.1, 0.25, 0.3, 0.5) and seen.outline
    assert hold.update("static", "can", None) is first  # held, ages 1 and 2
    assert hold.update("static", "can", None) is first
    assert hold.seen[("static", "can")].state == "held" and hold.seen[("static", "can")].age == 2
    assert hold.update("static", "can", None) is None  # lost after 2 ticks
    assert hold.seen[("static", "can")].state == "lost"
    assert hold.update("wrist", "can", None) is None  # never seen there: nothing to hold
    again = _det(12)
    assert hold.update("static", "can", again) is again  # found anywhere: re-localised
    assert hold.counts["relocalised"] == 1 and hold.counts["held"] == 2
    assert DetectionHold(ticks=0).update("static", "can", None) is None


def test_a_text_prompt_records_every_detection_of_the_phrase():
    """dp-s2's record: all of a category phrase's detections (the look-alike too), none held."""
    hold = DetectionHold(ticks=3)
    hold.prompt("static", "can", [_det(2), _det(12)])
    hold.prompt("wrist", "can", [])
    seen = hold.prompted[("static", "can")]
    assert [d.state for d in seen] == ["text", "text"] and seen[1].box_xyxy == (0.6, 0.25, 0.8, 0.5)
    assert all(d.outline and d.score == 0.9 and d.age == 0 for d in seen)
    lost = hold.prompted[("wrist", "can")]
    assert [(d.state, d.box_xyxy) for d in lost] == [("lost", None)]
    assert hold.counts["text"] == 1 and hold.counts["lost"] == 1 and not hold.seen


# ---------------------------------------------------------------------------------------------
# Rollouts in simulation


def ep_outcome(folder):
    return R.read_episode(folder / "episode_000000.mcap").meta["outcome"]


def test_dp_rollout_runs_an_episode_and_records_it(ws, seg, cli):
    summary, rows = rollout(ws, seg, policy="dp", episodes=1, time_limit_s=1.0)
    folder = Workspace.open(ws).rollout_dir(TASK, "dp", "demo")
    on_disk = json.loads((folder / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    for key in ("task", "policy", "run", "setting", "masks", "demo_fo", "target", "seed",
                "episodes", "successes", "n"):  # fmt: skip
        assert key in on_disk, key
    assert (on_disk["demo_fo"], on_disk["target"], on_disk["n"]) == (ACTIVE, ACTIVE, 1)
    row = on_disk["episodes"][0]
    assert row["index"] == 0 and row["ticks"] == 10 and row["reason"] == "timeout"
    assert row["success"] is False and row["seconds"] == pytest.approx(1.0)
    # what the arm moved, from the simulator's outcome (the report's failure table reads it)
    assert row["target_moved_m"] == ep_outcome(folder)["moved_m"][ACTIVE]
    assert row["confusers_moved"] == []

    ep = R.read_episode(folder / "episode_000000.mcap")
    assert ep.complete and len(ep) == 10 and ep.meta["active"] == ACTIVE
    assert ep.meta["end_reason"] == "time_limit" and ep.meta["homed"] is True
    for topic in (CHUNK_TOPIC, COMMANDS_TOPIC, DETECTIONS_TOPIC.format("static"),
                  DETECTIONS_TOPIC.format("wrist"), "/cam/static/annotations",
                  "/cam/wrist/annotations", "/tf", "/robot/joint_states"):  # fmt: skip
        assert ep.topic_counts[topic] == 10, topic
    chunks = _by_tick(ep, CHUNK_TOPIC)
    # DP plans 16 actions at tick 0 and executes them one per tick: no new plan in 10 ticks
    assert chunks[0]["replanned"] and len(chunks[0]["actions"]) == 16
    assert not any(c["replanned"] for c in chunks[1:])
    actions = _by_tick(ep, R.ACTION_TOPIC)
    for tick, cmds in enumerate(_by_tick(ep, COMMANDS_TOPIC)):
        assert len(cmds["commands"]) == 5
        np.testing.assert_allclose(cmds["commands"][-1]["target"][:6],
                                   actions[tick]["joints_rad"], atol=2e-6)  # fmt: skip
        np.testing.assert_allclose(chunks[0]["actions"][tick][:6], actions[tick]["joints_rad"],
                                   atol=2e-5)  # fmt: skip
        times = [c["t_s"] for c in cmds["commands"]]
        np.testing.assert_allclose(times, tick * 0.1 + np.arange(5) * 0.02, atol=1e-9)
    # the driver's caps: no command more than the lead (0.25 rad) from the joints measured
    # before it, none more than the step (0.05 rad) from the one before
    joints = ep.joints
    sent = np.array([c["sent_joints_rad"] for t in _by_tick(ep, COMMANDS_TOPIC)
                     for c in t["commands"]])  # fmt: skip
    assert np.abs(sent[::5] - joints).max() <= 0.25 + 1e-6
    assert np.abs(np.diff(sent, axis=0)).max() <= 0.05 + 1e-6
    dets = _by_tick(ep, DETECTIONS_TOPIC.format("static"))
    assert {d["role"] for d in dets[0]["fos"]} == {"active", "passive"}
    assert {d["fo"] for d in dets[0]["fos"]} == {ACTIVE, PASSIVE}
    assert all(d["state"] in ("fresh", "held", "lost") for t in dets for d in t["fos"])

    # the episode at a glance: 8 frames of the static view, captioned
    strip = read_image(folder / "episode_000000.png")
    assert strip.shape == (200 + 18, 8 * 200, 3) and strip[:200].std() > 10
    np.testing.assert_array_equal(strip, ep.strip())

    r = cli("demos", "info", str(folder), "-w", ws, "--json")
    assert r.exit_code == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["complete"] == 1 and info["topics"][CHUNK_TOPIC] == 10
    assert info["items"][0]["setting"] == "demo" and info["items"][0]["active"] == ACTIVE


def test_act_oracle_similar_via_the_cli(ws, cli):
    r = cli("rollout", "--policy", "act", "--task", TASK, "--setting", "similar", "--masks",
            "oracle", "--episodes", "1", "--time-limit", "0.5", "-w", ws, "--json")  # fmt: skip
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["masks"] == "oracle" and out["n"] == 1 and "timing_ms" in out
    folder = Workspace.open(ws).rollout_dir(TASK, "act-oracle", "similar")
    assert (folder / "summary.json").is_file()
    ep = R.read_episode(folder / "episode_000000.mcap")
    assert ep.complete and len(ep) == 5
    assert ep.meta["scenario"]["confusers"] == [MATE]  # the SimilarFO beside the target
    chunks = _by_tick(ep, CHUNK_TOPIC)
    # ACT: every tick, the chunk from its step 1 on (the action offset)
    assert all(c["replanned"] and len(c["actions"]) == 29 for c in chunks)
    dets = [d for t in _by_tick(ep, DETECTIONS_TOPIC.format("static")) for d in t["fos"]]
    assert {d["state"] for d in dets} <= {"oracle", "lost"} and any(
        d["state"] == "oracle" and d["box_xyxy"] for d in dets)  # fmt: skip
    report = cli("rollout", "report", "-w", ws, "--json")
    assert report.exit_code == 0, report.stderr
    rows = {row["policy"]: row for row in json.loads(report.stdout)["rows"]}
    assert rows["act-oracle"]["cells"][f"{TASK}/similar"]["text"] == "0/1"


def test_reuse_swaps_in_the_similar_fos_memory(ws, seg, cli):
    summary, _ = rollout(ws, seg, policy="dp", setting="reuse", episodes=1, time_limit_s=0.3)
    assert (summary["demo_fo"], summary["target"]) == (ACTIVE, MATE)
    folder = Workspace.open(ws).rollout_dir(TASK, "dp", "reuse")
    ep = R.read_episode(folder / "episode_000000.mcap")
    assert ep.meta["active"] == MATE and ep.meta["scenario"]["confusers"] == [ACTIVE]
    dets = _by_tick(ep, DETECTIONS_TOPIC.format("static"))
    assert {d["fo"] for d in dets[0]["fos"]} == {MATE, PASSIVE}
    # a scene-level baseline cannot be told which FO: refused before anything loads
    err = one_line_error(cli("rollout", "--policy", "dp-scene", "--task", TASK, "--setting",
                             "reuse", "-w", ws))  # fmt: skip
    assert "cannot be told which FO" in err


@pytest.mark.parametrize("policy", ["dp-s2", "act-scene"])
def test_baseline_rollout_in_the_similar_setting(ws, seg, policy, tmp_path):
    """The baselines of Table II drive the arm too: dp-s2 prompts the segmenter with the FOs'
    category phrases every plan, act-scene sees only the two whole images."""
    fam = "dp" if policy.startswith("dp") else "act"
    ws = shutil.copytree(ws, tmp_path / "ws", ignore=shutil.ignore_patterns("rollouts"))
    train(Workspace.open(ws), TrainOptions(policy, TASK, overrides=TINY[fam]), segmenter=seg)
    summary, _ = rollout(ws, seg, policy=policy, setting="similar", episodes=1, time_limit_s=0.5)
    assert summary["masks"] is None and summary["n"] == 1 and summary["target"] == ACTIVE
    folder = Workspace.open(ws).rollout_dir(TASK, policy, "similar")
    ep = R.read_episode(folder / "episode_000000.mcap")
    assert ep.complete and len(ep) == 5 and ep.meta["scenario"]["confusers"] == [MATE]
    chunks = _by_tick(ep, CHUNK_TOPIC)
    assert chunks[0]["replanned"] and np.isfinite(chunks[0]["actions"]).all()
    assert len(chunks[0]["actions"]) == (16 if fam == "dp" else 29)  # ACT: from step 1
    ticks = _by_tick(ep, DETECTIONS_TOPIC.format("static"))
    if policy == "act-scene":  # whole images: no FO is ever looked for
        assert all(not t["fos"] for t in ticks) and ep.meta["detections"] == {}
        return
    # dp-s2 prompts both FOs' category phrases when it plans (tick 0 of a 16-step chunk) and
    # records each phrase's detections, or one "lost" entry; nothing between plans
    first = ticks[0]["fos"]
    assert {(d["fo"], d["role"]) for d in first} == {(ACTIVE, "active"), (PASSIVE, "passive")}
    assert all(d["state"] in ("text", "lost") for d in first)
    for d in first:
        assert (d["box_xyxy"] is None) == (d["state"] == "lost")
        if d["state"] == "text":
            assert 0 <= d["box_xyxy"][0] < d["box_xyxy"][2] <= 1 and d["outline"]
    assert all(not t["fos"] for t in ticks[1:])
    counts = ep.meta["detections"]
    assert counts["text"] + counts["lost"] == 4 and counts["fresh"] == counts["held"] == 0


def test_an_earlier_rollout_is_continued_only_with_resume(ws, seg, cli):
    args = ("rollout", "--policy", "dp", "--task", TASK, "--setting", "distractors",
            "--time-limit", "0.2", "-w", ws, "--json")  # fmt: skip
    r = cli(*args, "--episodes", "1")
    assert r.exit_code == 0, r.stderr
    assert "--resume" in one_line_error(cli(*args, "--episodes", "2"))
    assert "seed differ" in one_line_error(cli(*args, "--episodes", "2", "--resume",
                                               "--seed", "4"))  # fmt: skip
    r = cli(*args, "--episodes", "2", "--resume")
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout)
    assert [e["index"] for e in out["episodes"]] == [0, 1] and out["n"] == 2
    assert len(R.episode_paths(Workspace.open(ws).rollout_dir(TASK, "dp", "distractors"))) == 2
    assert (out["action_offset"], out["max_lead_rad"]) == (1, 0.25)
    assert out["sampler"] == "ddim-whole-schedule-35"
    # a summary of the runner before the action offset and the lead cap is not continued,
    # nor a DP's sampled before the sampler was mended
    folder = Workspace.open(ws).rollout_dir(TASK, "dp", "distractors")
    summary = json.loads((folder / "summary.json").read_text())
    for gone, message in ((("action_offset", "max_lead_rad"), "action_offset, max_lead_rad differ"),
                          (("sampler",), "sampler differ")):  # fmt: skip
        old = {k: v for k, v in summary.items() if k not in gone}
        (folder / "summary.json").write_text(json.dumps(old))
        assert message in one_line_error(cli(*args, "--episodes", "3", "--resume"))


def test_bad_inputs_give_one_line(ws, seg, cli):
    from fomtool.memory import bank
    from fomtool.seg.config import tiny_segmenter

    base = ("rollout", "--task", TASK, "--episodes", "1", "--time-limit", "0.2", "-w", ws)
    assert "no trained run" in one_line_error(cli(*base, "--policy", "act-scene"))
    assert "no trained run" in one_line_error(cli(*base, "--policy", "dp", "--run", "nope"))
    assert "unknown setting" in one_line_error(cli(*base, "--policy", "dp", "--setting", "x"))
    err = one_line_error(cli(*base, "--policy", "dp", "--active", "pink_cup_1"))
    assert "needs a can" in err and "pink_cup_1" in err
    assert "not a SimilarFO" in one_line_error(cli(*base, "--policy", "dp", "--setting", "reuse",
                                                   "--active", "black_can_1"))  # fmt: skip
    assert "--robot sim" in one_line_error(cli(*base, "--policy", "dp-scene", "--masks",
                                               "oracle"))  # fmt: skip
    # a memory learned on another backbone
    path = bank.memory_path(Workspace.open(ws), PASSIVE)
    good = path.read_bytes()
    try:
        write_memory(Workspace.open(ws), tiny_segmenter(3), PASSIVE, 1)
        err = one_line_error(cli(*base, "--policy", "dp", "--setting", "similar"))
        assert "learned on backbone" in err and PASSIVE in err
    finally:
        path.write_bytes(good)
    assert not Workspace.open(ws).rollout_dir(TASK, "dp", "similar").exists()


# ---------------------------------------------------------------------------------------------
# Ctrl-C


def test_sigint_stops_the_arm_and_leaves_a_readable_episode(ws):
    folder = Workspace.open(ws).rollout_dir(TASK, "act", "demo")
    partial = folder / "episode_000000.mcap.partial"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fomtool.cli", "rollout", "--policy", "act", "--task", TASK,
         "--episodes", "3", "--time-limit", "60", "--threads", "1", "-w", str(ws), "--json"],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )  # fmt: skip
    end = time.monotonic() + 120
    while True:  # the first chunk is flushed after 10 ticks
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < end, "the rollout never flushed its first ticks"
        try:
            if partial.exists() and len(R.read_episode(partial)) >= 10:
                break
        except FomtoolError:  # the file is just being written
            pass
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err.decode()
    assert err.decode().strip().splitlines()[-1] == "fomtool: interrupted"  # as every stage
    summary = json.loads(out)
    assert summary["stopped_by"] == "signal SIGINT" and summary["n"] == 0
    ep = R.read_episode(folder / "episode_000000.mcap")
    assert ep.complete and len(ep) >= 10 and ep.meta["end_reason"] == "signal SIGINT"
    # the arm was held where it stood: still half a second later
    assert ep.meta["stopped"] is True and ep.meta["max_joint_speed_rad_s"] < 0.01
    assert not partial.exists() and "homed" not in ep.meta
    on_disk = json.loads((folder / "summary.json").read_text())
    assert on_disk["stopped_by"] == "signal SIGINT" and on_disk["episodes"] == []


def test_the_open_loop_bench_replans_a_dp_as_often_as_asked(ws):

    open_loop = policy_open_loop
    runs = {p: next((ws / "policies" / TASK / p).glob("*/policy.json")).parent
            for p in ("dp", "act")}  # fmt: skip
    w, policy, oracle = open_loop.load_run(str(ws), str(runs["dp"]), 1)
    episode = sorted(w.demos_dir(TASK).glob("*.mcap"))[0]
    chunked = open_loop.episode_errors(policy, w, episode, oracle)
    assert chunked["plans"] == math.ceil(chunked["ticks"] / policy.model.config.n_action_steps)
    open_loop.set_action_steps(policy, 1)
    every_tick = open_loop.episode_errors(policy, w, episode, oracle)
    assert every_tick["plans"] == every_tick["ticks"] > chunked["plans"]
    with pytest.raises(ValueError, match="1 to 23"):  # a 24-step horizon from its step 1
        open_loop.set_action_steps(policy, 24)
    # ACT: its chunked execution (k of each chunk) instead of the temporal ensemble (0)
    _, act, _ = open_loop.load_run(str(ws), str(runs["act"]), 1)
    open_loop.set_action_steps(act, 10)
    chunked = open_loop.episode_errors(act, w, episode, oracle)
    assert chunked["plans"] == math.ceil(chunked["ticks"] / 10)
    with pytest.raises(ValueError, match="0 .temporal ensembling. or 1 to 29"):
        open_loop.set_action_steps(act, 30)


def test_the_runner_reproduces_a_demonstration_a_perfect_imitator_replays(ws):
    """A demonstration's own actions through the runner: with the action offset and the
    driver's lead cap the flange follows the demonstration tick for tick; the runner before
    them (no offset, 0.05 rad from the measured arm) ran it a tick late and slower."""
    w = Workspace.open(ws)
    path = sorted(w.demos_dir(TASK).glob("*.mcap"))[0]
    now = replay_demo.replay(w, path)
    before = replay_demo.replay(w, path, offset=0, max_step=None, max_lead=0.05)
    assert now["shift_ticks"] == 0 and before["shift_ticks"] == 1
    assert now["mean_mm"] < before["mean_mm"] / 2
    assert now["peak_joint_speed_rad_s"] == pytest.approx(now["demo_peak_joint_speed_rad_s"],
                                                          rel=0.05)  # fmt: skip
    assert before["peak_joint_speed_rad_s"] < now["peak_joint_speed_rad_s"]


def test_a_run_rolls_out_on_the_scenes_of_its_own_demonstrations(ws, seg, tmp_path):
    """`run_rollouts(scenes=...)` (bench/diagnostics/rollout_on_demo_scenes.py): each episode
    stands a demonstration's scene again, its placements exactly; other scenes are refused."""
    from fomtool.diagnostics.rollout_on_demo_scenes import demonstration_scenes
    from fomtool.rollout.runner import RolloutOptions, run_rollouts

    copy = tmp_path / "ws"
    shutil.copytree(ws, copy, ignore=shutil.ignore_patterns("rollouts"))
    w = Workspace.open(copy)
    scenes = demonstration_scenes(w, TASK, [2, 0])
    opts = RolloutOptions(policy="dp", task=TASK, masks="oracle", episodes=2, time_limit_s=0.3,
                          threads=1)  # fmt: skip
    summary, rows = run_rollouts(w, opts, segmenter=seg, keys=False, scenes=scenes)
    assert summary["n"] == 2
    demos = sorted(w.demos_dir(TASK).glob("*.mcap"))
    for row, demo in zip(rows, (demos[2], demos[0]), strict=True):
        ep = R.read_episode(w.rollout_dir(TASK, "dp-oracle", "demo") / row["file"])
        want = R.read_episode(demo).meta["placements"]
        assert {k: pytest.approx(v, abs=1e-4) for k, v in want.items()} == ep.meta["placements"]
    with pytest.raises(FomtoolError, match="scenes for the demo setting"):
        run_rollouts(w, RolloutOptions(policy="dp", task=TASK, masks="oracle", episodes=1,
                                       setting="similar"), segmenter=seg, keys=False,
                     scenes=scenes[:1])  # fmt: skip
    with pytest.raises(FomtoolError, match="holds 3 demonstrations"):
        demonstration_scenes(w, TASK, [3])


def test_the_grasp_diagnostic_reads_the_chunks_a_rollout_planned(ws, seg, tmp_path):
    """rollout_grasps.planned_closings: each replanned chunk's closing tick (none here: the
    tiny policy never closes) and the TCP's distance from the target at its last action."""
    from fomtool.diagnostics import rollout_grasps
    from fomtool.rollout.runner import RolloutOptions, run_rollouts
    from fomtool.sim.arm import piper_tcp

    copy = tmp_path / "ws"
    shutil.copytree(ws, copy, ignore=shutil.ignore_patterns("rollouts"))
    w = Workspace.open(copy)
    opts = RolloutOptions(policy="dp", task=TASK, masks="oracle", episodes=1, time_limit_s=2.0,
                          threads=1)  # fmt: skip
    _, rows = run_rollouts(w, opts, segmenter=seg, keys=False)
    path = w.rollout_dir(TASK, "dp-oracle", "demo") / rows[0]["file"]
    ep = R.read_episode(path)
    target = np.asarray(ep.meta["placements"][ep.meta["active"]][:2])
    plans = rollout_grasps.planned_closings(path, target, 19, closing=-1.0, offset=1)
    chunks = [c for c in _by_tick(ep, CHUNK_TOPIC) if c["replanned"]]
    assert [p["tick"] for p in plans] == [c["tick"] for c in chunks] == [0, 16]
    last = np.asarray(chunks[1]["actions"][-1][:6])
    assert plans[1]["tcp_distance_m"] == pytest.approx(
        float(np.linalg.norm(piper_tcp(last)[:2] - target)), abs=1e-4)
    assert all(p["closes_at_tick"] is None for p in plans)
    opened = rollout_grasps.planned_closings(path, target, 19, closing=1.0, offset=1)
    assert [p["closes_at_tick"] for p in opened] == [1, 17]  # every action "closed": step 0


def test_the_box_gain_probe_reads_the_plan_where_the_arm_is(ws):
    """policy_box_gain.py: the TCP of a joint vector is the recorded flange's, moved along its
    approach axis; a probe needs a closing demonstration and ten masks for its slope."""
    from scipy.spatial.transform import Rotation

    from fomtool.sim.arm import TCP_OFFSET_M

    w = Workspace.open(ws)
    demos = sorted(w.demos_dir(TASK).glob("*.mcap"))
    ep = R.read_episode(demos[0])
    for i in (0, len(ep) - 1):
        approach = Rotation.from_euler("xyz", ep.end_pose[i, 3:]).as_matrix()[:, 2]
        flange = ep.end_pose[i, :3] + approach * TCP_OFFSET_M
        assert policy_box_gain.tcp_xy(ep.joints[i]) == pytest.approx(flange[:2], abs=2e-4)
    with pytest.raises(FomtoolError, match="the slope needs at least 10"):
        policy_box_gain.box_slope(w, TASK)
    runs = {p: next((ws / "policies" / TASK / p).glob("*/policy.json")).parent
            for p in ("dp",)}  # fmt: skip
    _, policy, _ = policy_open_loop.load_run(str(ws), str(runs["dp"]), 1)
    policy_box_gain.read_whole_chunks(policy)
    obs = policy.observation({v: ep.image(v, 0) for v in ("static", "wrist")}, ep[0].end_pose,
                             ep[0].gripper_m, {v: ep.masks(v, 0) for v in ("static", "wrist")},
                             ep[0].joints_rad)  # fmt: skip
    assert len(policy.model.predict_chunk(obs)[0]) == policy.model.config.horizon
    if (ep.action_gripper < ep.action_gripper[0] - 1e-3).any():
        r = policy_box_gain.probe(policy, demos[0], 0.02, np.eye(2), 1)
        assert r["plan_from_target_mm"] >= 0 and np.isfinite(r["gain"])
        assert r["sample_spread_mm"] == 0.0  # one draw: no spread
        assert r["latent"] is None  # a DP has no CVAE latent
        assert r["read_step"] == min(r["closing_step"], policy.model.config.horizon - 1)
    else:  # 1.5 s demonstrations end before the grasp
        with pytest.raises(FomtoolError, match="never closes"):
            policy_box_gain.probe(policy, demos[0], 0.02, np.eye(2), 1)


def test_the_open_loop_bench_splits_a_dps_error_into_the_samplers_spread(ws):

    open_loop = policy_open_loop
    runs = {p: next((ws / "policies" / TASK / p).glob("*/policy.json")).parent
            for p in ("dp", "act")}  # fmt: skip
    w, dp, oracle = open_loop.load_run(str(ws), str(runs["dp"]), 1)
    episode = sorted(w.demos_dir(TASK).glob("*.mcap"))[0]
    r = open_loop.chunk_spread(dp, w, episode, oracle, samples=3, every=2)
    assert r["ticks_sampled"] >= 1
    # a DP's chunks are drawn from noise: each seed its own, so they spread
    assert r["spread_rad"] > 0
    # one sample is at least as far off as the mean of three (|.| is convex)
    assert r["sample_error_rad"] >= r["mean_error_rad"] - 1e-9
    # ACT predicts its chunk without noise: every sample is the same
    _, act, _ = open_loop.load_run(str(ws), str(runs["act"]), 1)
    r = open_loop.chunk_spread(act, w, episode, oracle, samples=2, every=2)
    assert r["spread_rad"] == pytest.approx(0.0, abs=1e-7)
    assert r["sample_error_rad"] == pytest.approx(r["mean_error_rad"], abs=1e-7)


def test_the_rollout_segmenter_bench_finds_oracle_detections_on_target(ws, seg):

    from fomtool.sim.lab import SimLab

    bench = segmenter_in_rollouts
    # resume: the CLI test above may have run this cell already (the same one episode)
    rollout(ws, seg, policy="act", setting="similar", masks="oracle", episodes=1,
            time_limit_s=0.5, resume=True)  # fmt: skip
    w = Workspace.open(ws)
    lab = SimLab.open(w)
    try:
        r = bench.score_folder(lab, w.rollout_dir(TASK, "act-oracle", "similar"), 1)
        approach = bench.score_folder(lab, w.rollout_dir(TASK, "act-oracle", "similar"), 1,
                                      until=2)  # fmt: skip
    finally:
        lab.close()
    # the recorded detections are the simulator's own masks: every visible tick on target
    can = r["fo_views"]["active@static"]
    assert can["ticks"] == 5 and can["visible"] == 5
    assert can["recall"] == 5 and can["missed"] == can["false_finds"] == can["on_lookalike"] == 0
    for c in r["fo_views"].values():
        assert c["recall"] + c["missed"] <= c["visible"] and c["false_finds"] == 0
    assert approach["fo_views"]["active@static"]["ticks"] == 2


# ---------------------------------------------------------------------------------------------
# The old layout


def test_a_run_trained_before_policy_json_named_its_fos_still_loads(ws, seg, cli):
    """train writes into policy.json (and every checkpoint) what a rollout needs: the task, the
    trained FOs, the masks source; the rollout reads them there, never the demonstrations. A
    run in the old layout (neither names its FOs) still loads, and rolls out with the FOs
    named on the command line, or is refused in one line saying why."""
    from fomtool.policies.checkpoints import load_checkpoint, save_checkpoint
    from fomtool.policies.inference import Policy

    w = Workspace.open(ws)
    new = w.policy_dir(TASK, "dp") / "run1"
    meta = json.loads((new / "policy.json").read_text())
    assert meta["task"] == TASK and meta["masks"] == "fom"
    assert meta["fos"] == {"active": ACTIVE, "passive": PASSIVE}
    assert load_checkpoint(new / "last.pt")["fos"] == meta["fos"]
    old = w.policy_dir(TASK, "dp") / "old"
    out = w.rollout_dir(TASK, "dp", "similar")
    try:
        shutil.copytree(new, old)
        ck = load_checkpoint(old / "last.pt")
        for key in ("fos", "masks"):
            ck.pop(key)
            meta.pop(key)
        save_checkpoint(old / "last.pt", ck)
        (old / "policy.json").write_text(json.dumps(meta))
        stamp = (new / "last.pt").stat().st_mtime - 60  # never the latest run of another test
        os.utime(old / "last.pt", (stamp, stamp))
        assert "fos" not in Policy.load(w, old, segmenter=seg).meta
        base = ("rollout", "--policy", "dp", "--task", TASK, "--run", "old", "--setting",
                "similar", "--episodes", "1", "--time-limit", "0.2", "-w", ws, "--json")
        err = one_line_error(cli(*base))
        assert "older fomtool" in err and "--active and --passive" in err
        moved = w.demos_dir(TASK).with_name("moved")
        w.demos_dir(TASK).rename(moved)  # the rollout does not need the demonstrations
        try:
            r = cli(*base[:6], "run1", *base[7:])  # the new run: its FOs from policy.json
            assert r.exit_code == 0, r.stderr
            assert (json.loads(r.stdout)["demo_fo"], json.loads(r.stdout)["n"]) == (ACTIVE, 1)
            shutil.rmtree(out)
            r = cli(*base, "--active", ACTIVE, "--passive", PASSIVE)  # the old one: named
        finally:
            moved.rename(w.demos_dir(TASK))
        assert r.exit_code == 0, r.stderr
        summary = json.loads(r.stdout)
        assert (summary["run"], summary["demo_fo"], summary["n"]) == ("old", ACTIVE, 1)
    finally:
        shutil.rmtree(old, ignore_errors=True)
        shutil.rmtree(out, ignore_errors=True)
