"""record-demo --noise (DART recovery data): the follower executes the demonstrator's command
plus Gaussian noise, `/robot/action` keeps the clean command as the label of every tick and
`/robot/action_executed` the executed one; the seed makes the noise reproducible, and the same
seed sets the same scene with and without noise."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fomtool.data import episodes as R
from fomtool.robots.piper import protocol as P
from fomtool.robots.record import EXECUTED_TOPIC, NOISE_STREAM
from fomtool.workspace import Workspace

TASK = ["--task", "Collect_Can", "--active", "red_can_1", "--passive", "basket"]
SIGMA = 0.03
SECONDS = "1.0"


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    from fomtool.sim.world import generate_world, write_world

    root = tmp_path_factory.mktemp("noise_world")
    write_world(Workspace.create(root), generate_world(0))
    return root


def record(world: Path, dest: Path, *extra: str) -> dict:
    """One 1 s episode (seed 4) in a copy of the world's workspace."""
    import shutil

    from typer.testing import CliRunner

    from fomtool.cli import app

    shutil.copytree(world, dest)
    r = CliRunner().invoke(app, ["record-demo", *TASK, "--robot", "sim", "--episodes", "1",
                                 "--max-seconds", SECONDS, "--seed", "4", "--json", "-w",
                                 str(dest), *extra], catch_exceptions=False)  # fmt: skip
    assert r.exit_code == 0, r.stderr
    return json.loads(r.stdout)


def executed(path: Path) -> tuple[np.ndarray, np.ndarray]:
    msgs = [json.loads(m.data) for m in R.read_mcap(path).messages[EXECUTED_TOPIC]]
    assert [m["tick"] for m in msgs] == list(range(len(msgs)))
    return (np.array([m["joints_rad"] for m in msgs]),
            np.array([m["gripper_m"] for m in msgs]))  # fmt: skip


@pytest.fixture(scope="module")
def recordings(world, tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("noise_runs")
    out = {}
    for name, extra in (("clean", ()), ("noisy", ("--noise", str(SIGMA))),
                        ("again", ("--noise", str(SIGMA))), ("zero", ("--noise", "0"))):
        summary = record(world, base / name, *extra)
        assert summary["noise_rad"] == (SIGMA if name in ("noisy", "again") else None)
        out[name] = R.episode_paths(Workspace.open(base / name).demos_dir("Collect_Can"))[0]
    return out


def test_each_tick_labelled_with_the_clean_command_and_the_executed_one_recorded(recordings):
    path = recordings["noisy"]
    ep = R.read_episode(path)
    assert ep.meta["noise"]["sigma_rad"] == SIGMA and ep.meta["noise"]["gripper"] == "clean"
    assert ep.topic_counts[EXECUTED_TOPIC] == len(ep) == 10
    q_exec, g_exec = executed(path)
    # the executed command is the label plus this episode's noise draws, keyframe by keyframe
    # (seed 4, episode 0, attempt 0, the noise's own stream), to the wire's 0.001 degree
    eps = np.random.default_rng([4, 0, 0, NOISE_STREAM]).normal(0.0, SIGMA, (len(ep), 6))
    np.testing.assert_allclose(q_exec - ep.action_joints, eps, atol=2 / P.MDEG_PER_RAD)
    assert np.abs(q_exec - ep.action_joints).mean() > SIGMA / 2  # the noise is really there
    np.testing.assert_array_equal(g_exec, ep.action_gripper)  # the gripper left clean
    assert R.validate_episode(ep)["problems"] == []


def test_the_follower_goes_where_the_noisy_command_takes_it(recordings):
    clean, noisy = (R.read_episode(recordings[k]) for k in ("clean", "noisy"))
    # the follower tracks its command one tick behind: within the noise of the clean plan
    # without noise, off it with noise, and the executed command is what it follows
    q_exec, _ = executed(recordings["noisy"])
    off_clean = np.abs(clean.joints[1:] - clean.action_joints[:-1]).mean()
    off_noisy = np.abs(noisy.joints[1:] - noisy.action_joints[:-1]).mean()
    to_exec = np.abs(noisy.joints[1:] - q_exec[:-1]).mean()
    assert off_noisy > 3 * off_clean and to_exec < off_noisy


def test_the_seed_makes_it_reproducible_and_sets_the_same_scene(recordings):
    noisy, again, clean = (R.read_episode(recordings[k]) for k in ("noisy", "again", "clean"))
    np.testing.assert_array_equal(noisy.action_joints, again.action_joints)
    np.testing.assert_array_equal(executed(recordings["noisy"])[0],
                                  executed(recordings["again"])[0])  # fmt: skip
    np.testing.assert_array_equal(noisy.joints, again.joints)
    assert noisy.meta["placements"] == clean.meta["placements"]
    assert noisy.meta["style"] == clean.meta["style"]


def test_no_noise_records_as_before(recordings):
    for name in ("clean", "zero"):
        ep = R.read_episode(recordings[name])
        assert EXECUTED_TOPIC not in ep.topic_counts and "noise" not in ep.meta
    a, b = (R.read_episode(recordings[k]) for k in ("clean", "zero"))
    np.testing.assert_array_equal(a.action_joints, b.action_joints)


def test_training_leaves_out_a_noisy_demonstration_whose_task_failed(recordings):
    from fomtool.policies.dataset import screen_demos

    # a 1 s episode never finishes the task: noisy, it is left out (its clean labels never
    # show the task done); without noise it is kept, as before (a cut-short recording)
    left_out, kept = screen_demos([recordings["noisy"], recordings["clean"]], "Collect_Can")
    assert list(left_out) == [recordings["noisy"].name] and "noise" in left_out[
        recordings["noisy"].name]  # fmt: skip
    assert list(kept) == [recordings["clean"]]
