"""fomtool/diagnostics/grasp_from_box.py: a polynomial of the box that recovers the grasp."""

import numpy as np
import pytest

from fomtool.diagnostics import grasp_from_box as G
from fomtool.errors import FomtoolError
from fomtool.sim.arm import piper_tcp


def test_a_cubic_of_the_box_recovers_joints_made_by_a_cubic_and_a_line_does_not():
    rng = np.random.default_rng(0)
    boxes = rng.uniform(0.2, 0.8, (120, 2))
    q0 = np.array([0.0, 1.4, -0.5, 0.0, 0.3, 0.0])
    c = boxes - 0.5
    joints = q0 + np.stack([c[:, 0] ** 3 * 4, c[:, 1] * 0.5, c[:, 0] * c[:, 1], 0 * c[:, 0],
                            c[:, 1] ** 2, c[:, 0]], 1)  # fmt: skip
    targets = np.array([piper_tcp(q)[:2] for q in joints])
    cubic, line = G.fit(boxes, joints, targets, 3), G.fit(boxes, joints, targets, 1)
    assert cubic["terms"] == 10 and line["terms"] == 3
    assert cubic["held_out_mm_median"] < 1e-6 < line["held_out_mm_median"]
    np.testing.assert_allclose(G.tcp_error_mm(joints, targets), 0, atol=1e-9)
    with pytest.raises(FomtoolError, match="too few"):
        G.fit(boxes[:8], joints[:8], targets[:8], 3)
