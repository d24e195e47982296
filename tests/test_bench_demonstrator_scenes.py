"""fomtool/diagnostics/demonstrator_on_rollout_scenes.py: the scripted demonstrator on
rollout's own scenes does the task, and reports the confusers of the scene it was given."""

from __future__ import annotations

import json
import sys

from fomtool.diagnostics import demonstrator_on_rollout_scenes
from fomtool.rollout.scenario import scenario_for
from fomtool.sim.tasks import get_task
from fomtool.sim.world import generate_world, write_world
from fomtool.workspace import Workspace


def test_the_demonstrator_pushes_the_box_in_rollouts_similar_scene(tmp_path, monkeypatch, capsys):
    ws = Workspace.create(tmp_path / "ws")
    spec = generate_world(0)
    write_world(ws, spec)
    bench = demonstrator_on_rollout_scenes
    argv = ["demonstrator_on_rollout_scenes.py", "-w", str(ws.root), "--task", "Push_Box",
            "--active", "blue_box_1", "--passive", "goal_pad", "--settings", "similar",
            "--episodes", "1", "--json"]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    assert bench.main() == 0
    out = json.loads(capsys.readouterr().out)
    (row,) = out["episodes"]
    scene = scenario_for(get_task("Push_Box"), spec, "blue_box_1", "goal_pad", "similar", 0, 0)
    assert row["target"] == "blue_box_1" and sorted(row["moved_m"]) == sorted(scene.confusers)
    assert row["success"] and row["reason"] == "success" and row["failure"] is None
    assert set(row["confusers_moved"]) <= set(scene.confusers)
    assert "closing" not in row  # a push has no grasp
    assert out["totals"]["similar"]["success"] == 1 and out["wall_s"] > 0
    # bad input: one line on stderr, exit 1
    monkeypatch.setattr(sys, "argv", [*argv[:6], "pink_cup_1", *argv[7:]])
    assert bench.main() == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("demonstrator_on_rollout_scenes: error: ") and "\n" not in err


def test_the_demonstrators_first_closing_is_at_the_can(tmp_path, monkeypatch, capsys):
    ws = Workspace.create(tmp_path / "ws")
    write_world(ws, generate_world(0))
    argv = ["demonstrator_on_rollout_scenes.py", "-w", str(ws.root), "--task", "Collect_Can",
            "--active", "black_can_1", "--passive", "basket", "--settings", "demo",
            "--episodes", "1", "--json"]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    assert demonstrator_on_rollout_scenes.main() == 0
    (row,) = json.loads(capsys.readouterr().out)["episodes"]
    closing = row["closing"]
    # it closes once it has arrived: over the can's centre, at grasp height, after the reach
    assert 0.5 < closing["t_s"] < row["seconds"]
    assert closing["tcp_distance_m"] < 0.01 and 0.0 < closing["tcp_height_m"] < 0.15
