"""fomtool/diagnostics/grasp_tolerance.py: the demonstrator grasping at the can's centre
succeeds, a grasp moved past the can's radius does not, and bad input is one line."""

from __future__ import annotations

from fomtool.diagnostics import grasp_tolerance


def test_a_grasp_at_the_centre_holds_and_one_past_the_rim_does_not(capsys):
    rows, summary = grasp_tolerance.grasp_tolerance([0, 45], seeds=1)
    assert [(r["radius_mm"], r["success"]) for r in rows] == [(0, True), (45, False)]
    assert rows[0]["angle_deg"] == rows[1]["angle_deg"]  # one direction per scene
    assert summary["by_radius_mm"]["0"]["successes"] == 1
    assert summary["by_radius_mm"]["45"] == {"successes": 0, "n": 1, "wilson95": [0.0, 0.793]}
    assert grasp_tolerance.main(["--radii", "10,-5"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("grasp_tolerance: error: ") and "\n" not in err
