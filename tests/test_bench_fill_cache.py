"""fomtool/diagnostics/fill_policy_cache.py: the cache it fills from the last
demonstration backwards is the one `train` reads (same key and files), so a run started after
it builds nothing."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from policy_fixtures import TASK, make_policy_ws

from fomtool.diagnostics import fill_policy_cache
from fomtool.policies.train import TrainOptions, train
from fomtool.workspace import Workspace

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_the_backwards_fill_is_the_cache_train_reads(tmp_path, monkeypatch, capsys):
    root = make_policy_ws(tmp_path / "ws")
    fill = fill_policy_cache
    argv = ["fill_policy_cache.py", "-w", str(root), "--task", TASK, "--policy", "dp",
            "--masks", "oracle"]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    assert fill.main() == 0
    stats = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert stats["episodes"] == 3 and stats["built"] == 3 and stats["hits"] == 0
    files = sorted(Path(stats["folder"]).glob("*.safetensors"))
    assert len(files) == 3
    summary = train(Workspace.open(root), TrainOptions(
        "dp", TASK, masks="oracle",
        overrides={"down_dims": (16, 32, 64), "warmup_steps": 5, "steps": 2, "batch_size": 4}))
    assert summary["cache"]["hits"] == 3 and summary["cache"]["built"] == 0
    capsys.readouterr()  # the progress bars so far
    # bad input: one line on stderr, exit 1
    monkeypatch.setattr(sys, "argv", [*argv[:2], str(tmp_path / "nowhere"), *argv[3:]])
    assert fill.main() == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("fill_policy_cache: error: ") and "\n" not in err
