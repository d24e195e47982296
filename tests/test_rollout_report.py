"""Table II from hand-written rollout summaries: the paper's rows and columns, totals, the
oracle and reuse rows, missing cells shown as missing, unreadable files skipped with a line."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
from rich.console import Console

from fomtool.errors import FomtoolError
from fomtool.rollout.report import load_summaries, render, table2, to_json, wilson

TASKS = ("Collect_Can", "Push_Box", "Lid_Cup")
SETTINGS = ("demo", "distractors", "similar")


def summary(task: str, policy: str, setting: str, k: int, n: int = 10, masks: str = "segmenter",
            target: str = "white_can_2") -> dict:  # fmt: skip
    return {"task": task, "policy": policy, "run": f"policies/{task}/{policy}/run1",
            "setting": setting, "masks": masks, "demo_fo": "white_can_2", "target": target,
            "seed": 0, "successes": k, "n": n,
            "episodes": [{"index": i, "success": i < k, "reason": "success" if i < k else
                          "timeout", "seconds": 12.3, "ticks": 123} for i in range(n)]}  # fmt: skip


def write(ws: Path, s: dict) -> Path:
    folder = s["policy"] + ("-oracle" if s["masks"] == "oracle" else "")
    path = ws / "rollouts" / s["task"] / folder / s["setting"] / "summary.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(s))
    return path


@pytest.fixture
def ws(tmp_path) -> Path:
    """Ours-DP and DP in every cell (DP 3 successes fewer in `similar`), Ours-ACT on Collect_Can
    only, an oracle Ours-DP cell, and reuse for Ours-DP on two tasks."""
    for t in TASKS:
        for st in SETTINGS:
            write(tmp_path, summary(t, "dp", st, 8))
            write(tmp_path, summary(t, "dp-scene", st, 4 if st == "similar" else 7))
    write(tmp_path, summary("Collect_Can", "act", "demo", 9))
    write(tmp_path, summary("Push_Box", "dp", "similar", 10, masks="oracle"))
    write(tmp_path, summary("Collect_Can", "dp", "reuse", 6, target="white_can_1"))
    write(tmp_path, summary("Lid_Cup", "dp", "reuse", 5, n=8, target="white_lid_2"))
    return tmp_path


def test_layout_rows_columns_and_totals(ws):
    problems: list[str] = []
    table = table2(load_summaries(ws, problems))
    assert problems == [] and table["problems"] == []
    assert [(c["task"], c["setting"]) for c in table["columns"]] == [
        (t, st) for t in TASKS for st in SETTINGS]  # fmt: skip
    rows = {r["method"]: r for r in table["rows"]}
    assert list(rows) == ["Ours-DP", "Ours-ACT", "DP", "ACT", "S2-style DP",
                          "Ours-DP (oracle masks, upper bound)"]  # fmt: skip
    assert [r["policy"] for r in table["rows"]] == ["dp", "act", "dp-scene", "act-scene",
                                                    "dp-s2", "dp-oracle"]  # fmt: skip
    dp, scene = rows["Ours-DP"], rows["DP"]
    assert {c["text"] for c in dp["cells"].values()} == {"8/10"}
    assert scene["cells"]["Lid_Cup/similar"]["text"] == "4/10"
    assert scene["cells"]["Lid_Cup/demo"]["run"] == "policies/Lid_Cup/dp-scene/run1"
    assert dp["total"] == {"successes": 72, "n": 90, "cells": 9, "of_cells": 9, "text": "72/90",
                           "wilson95": [0.706, 0.87]}  # fmt: skip
    assert scene["total"]["text"] == "54/90"  # 6 x 7 + 3 x 4


def test_missing_cells_are_missing_never_a_number(ws):
    table = table2(load_summaries(ws))
    rows = {r["method"]: r for r in table["rows"]}
    act = rows["Ours-ACT"]
    assert act["cells"]["Collect_Can/demo"]["text"] == "9/10"
    assert [k for k, c in act["cells"].items() if c is None] == [
        f"{t}/{st}" for t in TASKS for st in SETTINGS][1:]  # fmt: skip
    assert act["total"] == {"successes": 9, "n": 10, "cells": 1, "of_cells": 9, "text": "9/10*",
                            "wilson95": [0.596, 0.982]}  # fmt: skip
    assert rows["ACT"]["total"] is None and set(rows["ACT"]["cells"].values()) == {None}
    oracle = rows["Ours-DP (oracle masks, upper bound)"]
    assert oracle["cells"]["Push_Box/similar"]["text"] == "10/10"
    assert oracle["total"]["text"] == "10/10*"
    back = json.loads(to_json(table))
    assert back["rows"][3]["cells"]["Collect_Can/demo"] is None  # null, not 0


def test_reuse_table(ws):
    reuse = table2(load_summaries(ws))["reuse"]
    assert reuse["columns"] == list(TASKS)
    rows = {r["method"]: r for r in reuse["rows"]}
    assert list(rows) == ["Ours-DP", "Ours-ACT"]
    dp = rows["Ours-DP"]
    assert [None if c is None else c["text"] for c in dp["cells"].values()] == ["6/10", None,
                                                                                 "5/8"]  # fmt: skip
    assert dp["cells"]["Lid_Cup"]["target"] == "white_lid_2"
    assert dp["total"]["text"] == "11/18*"
    assert rows["Ours-ACT"]["total"] is None


def test_render_fits_100_columns(ws):
    console = Console(width=100, record=True)
    tables = render(table2(load_summaries(ws)))
    assert len(tables) == 3
    for t in tables:
        console.print(t)
    text = console.export_text()
    assert max(len(line.rstrip()) for line in text.splitlines()) <= 100
    assert "…" not in text  # nothing cut off
    main, reuse = text.split("Reuse:")
    reuse, ended = reuse.split("How the episodes ended")
    assert "Ours-DP oracle" in ended and "reuse" in ended and "distr." in ended
    assert "72/90" in main and "54/90" in main and "9/10*" in main and "—" in main
    assert "oracle" in main and "upper bound" in main
    assert "6/10" in reuse and "5/8" in reuse and "white_can_2 -> white_can_1" in reuse


def test_unreadable_and_inconsistent_files_are_skipped_with_a_line(ws, caplog):
    bad_json = ws / "rollouts" / "Push_Box" / "act" / "demo" / "summary.json"
    bad_json.parent.mkdir(parents=True)
    bad_json.write_text('{"task": "Push_Box", ')
    wrong_count = write(ws, summary("Push_Box", "act", "similar", 3))
    d = json.loads(wrong_count.read_text())
    d["successes"] = 5
    wrong_count.write_text(json.dumps(d))
    moved = ws / "rollouts" / "Lid_Cup" / "act" / "demo" / "summary.json"
    moved.parent.mkdir(parents=True)
    moved.write_text(json.dumps(summary("Lid_Cup", "act-scene", "demo", 2)))
    problems: list[str] = []
    loaded = load_summaries(ws, problems)
    assert len(loaded) == 9 + 9 + 1 + 1 + 2
    assert len(problems) == 3 and all(p.endswith(": skipped") for p in problems)
    text = "\n".join(problems)
    assert "rollouts/Push_Box/act/demo/summary.json: unreadable (JSONDecodeError" in text
    assert "says 5/10 but its episodes are 3/10" in text
    assert "holds Lid_Cup/act-scene/demo, not what its folder says" in text
    with caplog.at_level(logging.WARNING, logger="fomtool.rollout.report"):
        load_summaries(ws)
    assert len(caplog.records) == 3
    rows = {r["method"]: r for r in table2(loaded)["rows"]}
    assert rows["Ours-ACT"]["cells"]["Push_Box/demo"] is None


def test_duplicates_and_bad_summaries(ws):
    loaded = load_summaries(ws)
    again = dict(loaded[0], _file="elsewhere/summary.json")
    table = table2([*loaded, again])
    assert len(table["problems"]) == 1 and "a second summary for" in table["problems"][0]
    with pytest.raises(FomtoolError, match="unknown setting 'cluttered'"):
        table2([summary("Collect_Can", "dp", "cluttered", 1)])
    with pytest.raises(FomtoolError, match="no episodes"):
        table2([{"task": "Collect_Can", "policy": "dp", "setting": "demo", "successes": 1,
                 "n": 1}])  # fmt: skip
    assert table2([])["rows"][0]["total"] is None  # an empty workspace: all missing


def test_how_episodes_ended_counts_reasons_and_what_the_arm_moved(tmp_path):
    s = summary("Collect_Can", "act-scene", "similar", 1, n=4)
    s["episodes"][1]["reason"] = "wrong_object"
    for e, moved, confusers in zip(s["episodes"], (0.2, 0.0, 0.004, 0.05),
                                   ([], ["white_can_1"], [], []), strict=True):  # fmt: skip
        e["target_moved_m"], e["confusers_moved"] = moved, confusers
    write(tmp_path, s)
    write(tmp_path, summary("Collect_Can", "dp", "demo", 2, n=3))  # no motion recorded
    ended = table2(load_summaries(tmp_path))["ended"]
    assert [(r["method"], r["setting"]) for r in ended] == [("Ours-DP", "demo"), ("ACT", "similar")]
    dp, act = ended
    assert dp["reasons"] == {"success": 2, "timeout": 1} and dp["touched_target"] is None
    assert act["reasons"] == {"success": 1, "wrong_object": 1, "timeout": 2}
    assert (act["touched_target"], act["moved_confuser"], act["judged"]) == (2, 1, 4)
    console = Console(width=100, record=True)
    console.print(render(table2(load_summaries(tmp_path)))[2])
    text = console.export_text()
    assert "2/4" in text and "1/4" in text and "—" in text


@pytest.mark.parametrize(("k", "n", "low", "high"), [
    (8, 10, 0.4902, 0.9433),  # by hand: centre 0.7167, half-width 0.2266
    (0, 10, 0.0, 0.2775),  # z^2 / (n + z^2)
    (10, 10, 0.7225, 1.0),
    (5, 10, 0.2366, 0.7634),
    (3, 10, 0.1078, 0.6032),
    (72, 90, 0.7059, 0.8696),
])  # fmt: skip
def test_wilson_interval_matches_hand_computed_values(k, n, low, high):
    lo, hi = wilson(k, n)
    assert lo == pytest.approx(low, abs=1e-4) and hi == pytest.approx(high, abs=1e-4)


def test_wilson_rejects_impossible_counts():
    for k, n in ((1, 0), (-1, 10), (11, 10)):
        with pytest.raises(ValueError):
            wilson(k, n)


def test_every_cell_carries_its_interval_in_json_and_text(ws):
    table = table2(load_summaries(ws))
    back = json.loads(to_json(table))
    dp = back["rows"][0]
    assert dp["cells"]["Collect_Can/demo"]["wilson95"] == [0.49, 0.943]  # 8/10
    scene = {r["method"]: r for r in back["rows"]}["DP"]
    assert scene["cells"]["Lid_Cup/similar"]["wilson95"] == [0.168, 0.687]  # 4/10
    assert back["reuse"]["rows"][0]["cells"]["Lid_Cup"]["wilson95"] == [0.306, 0.863]  # 5/8
    console = Console(width=100, record=True)
    for t in render(table):
        console.print(t)
    text = console.export_text()
    assert "49-94" in text and "17-69" in text and "Wilson" in text
