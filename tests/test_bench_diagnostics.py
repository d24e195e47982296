"""The rollout diagnostics in bench/: rollout_grasps.py (the closings of a gripper trace),
segmenter_on_scenes.py (which object a detection lands on), fsae_mask_agreement.py (the
truth it reads from the recordings), segmenter_in_rollouts.py (recorded outlines),
replay_demo.py (a replay against its demonstration) and lookalike_context.py (the plans beside
look-alikes)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fomtool.diagnostics import (
    fill_policy_cache,
    fsae_mask_agreement,
    replay_demo,
    rollout_grasps,
    segmenter_in_rollouts,
    segmenter_on_scenes,
)

OPEN, CAN, EMPTY = 0.070, 0.053, 0.010  # m: open, stopped by a can, closed on nothing


def _events(trace: list[float]) -> dict:
    g = np.array(trace)
    distance = np.linspace(0.3, 0.0, len(g))
    return rollout_grasps.grasp_events(g, distance, 10.0, closing=0.06, held=0.045)


def test_a_closing_stopped_by_an_object_is_a_grasp_at_its_tick_and_distance():
    r = _events([OPEN] * 20 + [0.062, 0.058, CAN] + [CAN] * 17)
    assert r["grasp"] == "grasped" and r["any_grasped"] and r["closings"] == 1
    assert r["t_s"] == 2.1 and r["width_m"] == CAN
    assert r["distance_m"] == round(0.3 - 0.3 * 21 / 39, 4)


def test_the_flange_speed_at_the_first_closing_tells_a_standstill_from_a_closing_on_the_move():
    g = np.array([OPEN] * 20 + [0.062, 0.058, CAN] + [CAN] * 17)
    distance = np.linspace(0.3, 0.0, len(g))
    speed = np.zeros(len(g))
    speed[21] = 0.04  # still moving at 4 cm/s when the fingers pass the threshold
    moving = rollout_grasps.grasp_events(g, distance, 10.0, 0.06, 0.045, speed)
    still = rollout_grasps.grasp_events(g, distance, 10.0, 0.06, 0.045, np.zeros(len(g)))
    assert moving["speed_m_s"] == 0.04 and still["speed_m_s"] == 0.0
    assert "speed_m_s" not in _events(list(g))  # no speed given: none reported
    assert rollout_grasps.summarise([moving, still, moving])["speed_m_s_median"] == 0.04


def test_a_closing_on_nothing_is_a_miss_and_a_later_grasp_counts_as_any():
    r = _events([OPEN] * 10 + [0.03, EMPTY] + [EMPTY] * 8 + [OPEN] * 10 + [CAN] * 12)
    assert r["grasp"] == "missed" and r["width_m"] == EMPTY
    assert r["closings"] == 2 and r["any_grasped"]


def test_a_gripper_that_never_closes_and_the_summary_counts():
    never = _events([OPEN] * 30)
    assert never["grasp"] == "never" and never["closings"] == 0 and not never["any_grasped"]
    missed = _events([OPEN] * 10 + [EMPTY] * 20)
    s = rollout_grasps.summarise([never, missed])
    assert (s["grasped"], s["missed"], s["never"], s["n"], s["any_grasped"]) == (0, 1, 1, 2, 0)
    assert s["distance_m"] == [round(missed["distance_m"], 3)] * 3
    assert "tcp_height_m_median" not in s  # a trace alone has no TCP
    rows = [{**missed, "tcp_distance_m": d, "tcp_height_m": z}
            for d, z in ((0.01, 0.08), (0.02, 0.05), (0.03, 0.06))]  # fmt: skip
    s = rollout_grasps.summarise([never, *rows])
    assert (s["tcp_distance_m_median"], s["tcp_height_m_median"]) == (0.02, 0.06)


def test_the_thresholds_are_the_tasks_so_a_lid_grasp_is_not_read_as_never():
    lid = 0.061  # a SYN-30 lid stops the fingers at 60-64 mm, above a can's closing threshold
    trace = np.array([OPEN] * 20 + [0.064, lid] + [lid] * 18)
    distance = np.linspace(0.3, 0.0, len(trace))
    closing, held = rollout_grasps.thresholds("Lid_Cup", None, None)
    r = rollout_grasps.grasp_events(trace, distance, 10.0, closing, held)
    assert r["grasp"] == "grasped" and r["closings"] == 1 and r["t_s"] == 2.0
    can = rollout_grasps.grasp_events(trace, distance, 10.0,
                                      *rollout_grasps.thresholds("Collect_Can", None, None))
    assert can["grasp"] == "never"
    assert rollout_grasps.thresholds("Lid_Cup", 0.05, None) == (0.05, held)
    with pytest.raises(ValueError, match="Push_Box"):
        rollout_grasps.thresholds("Push_Box", 0.05, None)
    assert rollout_grasps.thresholds("Push_Box", 0.05, 0.04) == (0.05, 0.04)


def test_closings_against_the_demonstrator_pair_each_episode_with_its_scene():
    demonstrator = {"seed": 0, "episodes": [
        {"setting": s, "episode": i, "closing": {"t_s": t}}
        for s, ts in (("demo", (1.8, 3.1, 2.0, 2.4)), ("similar", (9.0, 9.0, 9.0, 9.0)))
        for i, t in enumerate(ts)]}  # fmt: skip
    # a policy that closes by the clock: 1.9 s wherever the demonstrator closes; one never
    rows = [{"index": i, "grasp": g, "t_s": 1.9} for i, g in
            enumerate(("grasped", "missed", "grasped", "never"))]  # fmt: skip
    out = rollout_grasps.against_demonstrator(rows, "demo", 0, demonstrator)
    assert [r["demonstrator_t_s"] for r in rows] == [1.8, 3.1, 2.0, 2.4]
    assert out == {"n": 3, "median_dt_s": -0.1, "correlation": None}  # the policy's is constant
    follows = [{"index": i, "grasp": "grasped", "t_s": t + 0.2} for i, t in
               enumerate((1.8, 3.1, 2.0, 2.4))]  # fmt: skip
    out = rollout_grasps.against_demonstrator(follows, "demo", 0, demonstrator)
    assert out["median_dt_s"] == 0.2 and out["correlation"] == 1.0
    with pytest.raises(ValueError, match="seed"):
        rollout_grasps.against_demonstrator(rows, "demo", 1, demonstrator)
    with pytest.raises(ValueError, match="reuse episode 0"):
        rollout_grasps.against_demonstrator(rows, "reuse", 0, demonstrator)


def test_a_detection_is_named_by_the_object_it_covers_most():
    classify = segmenter_on_scenes.classify
    ids = ["target", "mate", "cup"]
    objmap = np.full((10, 10), -1)
    objmap[0:4, 0:4] = 0  # the target
    objmap[0:4, 5:9] = 1  # its look-alike
    objmap[6:9, 0:3] = 2  # another object
    on = np.zeros((10, 10), bool)
    on[0:4, 0:4] = True
    assert classify(on, objmap, ids, "target", {"mate"}) == ("target", 1.0)
    wrong = np.zeros((10, 10), bool)
    wrong[0:4, 3:9] = True  # one column of the target, all of the mate
    kind, iou = classify(wrong, objmap, ids, "target", {"mate"})
    assert kind == "lookalike" and iou == 4 / (16 + 20)
    other = np.zeros((10, 10), bool)
    other[6:9, 0:3] = True
    assert classify(other, objmap, ids, "target", {"mate"}) == ("other", 0.0)
    background = np.zeros((10, 10), bool)
    background[9, 9] = True
    assert classify(background, objmap, ids, "target", {"mate"}) == ("other", 0.0)
    assert classify(None, objmap, ids, "target", {"mate"}) == ("none", 0.0)


def test_mask_agreement_counts_recall_false_finds_and_box_overlap():
    m = fsae_mask_agreement
    a = torch.tensor([[0.5, 0.5, 0.2, 0.2]])
    assert abs(float(m.box_iou(a, a)) - 1.0) < 1e-6
    shifted = torch.tensor([[0.6, 0.5, 0.2, 0.2]])  # half the width over: 1/3
    assert abs(float(m.box_iou(a, shifted)) - 1 / 3) < 1e-6
    assert float(m.box_iou(a, torch.tensor([[0.9, 0.9, 0.1, 0.1]]))) == 0.0
    # 4 frames, one FO-view column varied, the others copies
    found = torch.tensor([1, 1, 0, 1])[:, None].repeat(1, 4)
    visible = torch.tensor([1, 1, 1, 0])[:, None].repeat(1, 4)
    iou = torch.tensor([0.9, 0.3, 0.0, 0.0])[:, None].repeat(1, 4)
    r = m.agreement(found, visible, iou)["active@static"]
    assert r["visible"] == 0.75 and r["found"] == 0.75
    assert r["recall"] == round(2 / 3, 4) and r["false_finds"] == 1.0
    assert r["box_iou"] == 0.6 and r["box_iou_0.5"] == 0.5


def test_the_truth_read_from_the_recordings_is_what_an_oracle_cache_holds(
        tmp_path, monkeypatch, capsys, one_torch_thread):  # fmt: skip
    import json
    import sys
    from pathlib import Path

    from policy_fixtures import TASK, make_policy_ws
    from safetensors import safe_open

    root = make_policy_ws(tmp_path / "ws")
    monkeypatch.setattr(sys, "argv", ["fill_policy_cache.py", "-w", str(root), "--task", TASK,
                                      "--policy", "dp", "--masks", "oracle"])  # fmt: skip
    assert fill_policy_cache.main() == 0
    folder = Path(json.loads(capsys.readouterr().out.strip().splitlines()[-1])["folder"])
    m = fsae_mask_agreement
    files = sorted(folder.glob("*.safetensors"))
    assert len(files) == 3
    for f in files:
        present, boxes = m.recorded_truth(root / "demos" / TASK / (f.name.rsplit("-", 1)[0]
                                                                   + ".mcap"))  # fmt: skip
        with safe_open(f, "pt") as c:
            assert torch.equal(present, c.get_tensor("present").float())
            assert torch.allclose(boxes, c.get_tensor("boxes"), atol=1e-6)
        assert present[:, 0].all()  # the can stands in the static view throughout


def test_a_recorded_outline_fills_back_to_its_mask():
    m = segmenter_in_rollouts
    square = [[0.2, 0.2], [0.6, 0.2], [0.6, 0.6], [0.2, 0.6]]
    mask = m.outline_mask(square, (10, 20))
    ys, xs = np.nonzero(mask)
    assert (ys.min(), ys.max(), xs.min(), xs.max()) == (2, 6, 4, 12)
    assert m.outline_mask([[0.1, 0.1], [0.2, 0.2]], (10, 10)) is None  # no area: no detection


def test_replay_fidelity_finds_the_ticks_a_replay_runs_late():
    t = np.linspace(0, 1, 40)[:, None]
    demo = np.hstack([0.3 * t**2, 0.1 * t, 0 * t])  # m: a flange path, one sample a tick
    late = np.vstack([demo[:1], demo[:-1]])  # the same path a tick late
    assert replay_demo.fidelity(demo, demo) == {"mean_mm": 0.0, "max_mm": 0.0, "shift_ticks": 0}
    r = replay_demo.fidelity(late, demo)
    assert r["shift_ticks"] == 1 and r["max_mm"] == pytest.approx(
        1000 * np.linalg.norm(demo[-1] - demo[-2]), abs=0.01)
    actions = np.arange(5.0)[:, None]
    replayed = replay_demo.RecordedActions(actions, offset=1)
    assert [float(replayed.step()[0]) for _ in range(6)] == [1, 2, 3, 4, 4, 4]


def test_lookalike_context_plans_from_a_policy_that_reads_the_joints(tmp_path, cli, capsys,
                                                                     one_torch_thread):
    """lookalike_context.py on a tiny Ours-ACT of the cpu-2h recipe (it reads the follower's
    joints): each episode's demo and similar scenes rendered, the four plans compared."""
    import json

    from policy_fixtures import ACTIVE, TASK, make_policy_ws

    from fomtool.diagnostics import lookalike_context

    root = make_policy_ws(tmp_path / "ws", episodes=2, seconds=1.0)
    r = cli("train", "--policy", "act", "--task", TASK, "--preset", "cpu-2h", "--masks",
            "oracle", "--steps", "2", "--batch-size", "4", "--threads", "1", "-w", root,
            "--json")  # fmt: skip
    assert r.exit_code == 0, r.stderr
    capsys.readouterr()
    assert lookalike_context.main(["-w", str(root), f"policies/{TASK}/act/run1",
                                   "--episodes", "2", "--json"]) == 0  # fmt: skip
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["oracle"] and len(out["episodes"]) == 2
    for row in out["episodes"]:
        assert row["confusers"] and all(c.rsplit("_", 1)[0] == ACTIVE.rsplit("_", 1)[0]
                                        for c in row["confusers"])  # its look-alikes
        for k in ("B_similar", "C_features_only", "D_masks_only"):
            assert np.isfinite(row[k]) and row[k] >= 0
        assert all(v is None or 0 < v <= 1 for v in row["target_iou"].values())
        assert all(np.isfinite(x) and x >= 0 for x in row["feature_change"].values())
        assert row["by_level"]  # the target is in view at rest
        for levels in row["by_level"].values():  # the segmenter's four FPN levels
            assert len(levels) == 4 and all(np.isfinite(x) and x >= 0 for x in levels.values())
    assert out["mean"]["A_other_episode"] > 0  # the target elsewhere moves the plan


def test_lookalike_feature_change_is_relative_to_the_active_fos_features():
    """feature_change reads the active FO's view slots (0: static, 2: wrist) only, as the RMS of
    the change over the RMS of the reference, and skips a view where either lacks the FO."""
    import torch

    from fomtool.diagnostics.lookalike_context import feature_change

    h = torch.ones(1, 4, 2, 3, 3)
    a = {"fsae": h, "present": torch.tensor([[1, 1, 1, 1]])}
    moved = h.clone()
    moved[0, 0] += 0.5  # the active FO in the static view, by half its RMS
    moved[0, 1] += 9.0  # the passive one: not counted
    c = {"fsae": moved, "present": torch.tensor([[1, 1, 0, 1]])}
    assert feature_change(a, c) == {"static": 0.5}
