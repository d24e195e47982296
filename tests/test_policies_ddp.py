"""`fomtool train` under torchrun: two CPU processes, gloo backend, one run folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from policy_fixtures import TASK, make_policy_ws

from fomtool.policies.train import read_log


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    return make_policy_ws(tmp_path_factory.mktemp("ddp_ws"), episodes=2, seconds=1.2)


@pytest.mark.slow
def test_torchrun_two_processes_with_gloo(ws):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]),
           "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}  # fmt: skip
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "fomtool.cli", "train", "--policy", "act", "--task", TASK, "--run-name", "ddp",
           "--masks", "oracle", "--steps", "3", "--batch-size", "4", "--log-every", "1",
           "--threads", "1", "--val-episodes", "1", "--set", "dim_model=32", "--set", "n_heads=2",
           "--set", "dim_feedforward=64", "--set", "n_encoder_layers=1",
           "--set", "n_vae_encoder_layers=1", "-w", str(ws), "--json"]  # fmt: skip
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = [line for line in r.stdout.splitlines() if line.startswith("{")]
    assert len(lines) == 1, r.stdout  # one summary, from rank 0
    out = json.loads(lines[0])
    assert out["complete"] and out["step"] == 3
    # two ranks of 4 samples per step
    assert out["samples_per_s"] > 0 and out["train_samples"] == 12
    folder = ws / "policies" / TASK / "act" / "ddp"
    assert [row["step"] for row in read_log(folder / "train_log.jsonl")] == [1, 2, 3]
    assert (folder / "last.pt").is_file()


@pytest.mark.slow
def test_torchrun_bad_input_exits_every_rank(ws):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]),
           "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}  # fmt: skip
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "fomtool.cli", "train", "--policy", "act", "--task", "Nope", "-w", str(ws)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "fomtool: error: unknown task" in r.stderr
