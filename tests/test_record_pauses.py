"""record-demo --pauses: the scripted demonstrator's pauses multiplied, everything else of its
style and the scene as the seed draws them, so its hold at the grasp before closing grows."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from fomtool.cli import app
from fomtool.data import episodes as R
from fomtool.workspace import Workspace

TASK = ["--task", "Collect_Can", "--active", "red_can_1", "--passive", "basket"]
SECONDS = "3.5"  # past the closing (~2 s into a Collect_Can demonstration)
HOLD_S = 0.15  # the Collect_Can script's pause after arriving at the grasp, before the style


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> dict[str, tuple[dict, R.Episode]]:
    from fomtool.sim.world import generate_world, write_world

    world = tmp_path_factory.mktemp("pauses_world")
    write_world(Workspace.create(world), generate_world(0))
    out = {}
    for name, extra in (("drawn", ()), ("tripled", ("--pauses", "3"))):
        dest = tmp_path_factory.mktemp("pauses") / name
        shutil.copytree(world, dest)
        r = CliRunner().invoke(app, ["record-demo", *TASK, "--robot", "sim", "--episodes", "1",
                                     "--max-seconds", SECONDS, "--seed", "4", "--json", "-w",
                                     str(dest), *extra], catch_exceptions=False)  # fmt: skip
        assert r.exit_code == 0, r.stderr
        path = R.episode_paths(Workspace.open(dest).demos_dir("Collect_Can"))[0]
        out[name] = (json.loads(r.stdout), R.read_episode(path))
    return out


def closing_starts_s(ep: R.Episode) -> float:
    """When the leader's gripper command first leaves the open end."""
    return float(ep.times[np.argmax(ep.action_gripper < ep.action_gripper[0] - 1e-4)])


def test_the_pauses_grow_by_the_factor_and_nothing_else_of_the_style_or_scene(recordings):
    (s1, drawn), (s3, tripled) = recordings["drawn"], recordings["tripled"]
    assert (s1["pauses"], s3["pauses"]) == (1.0, 3.0)
    assert "pauses" not in drawn.meta and tripled.meta["pauses"] == 3.0
    assert tripled.meta["placements"] == drawn.meta["placements"]
    a, b = dict(drawn.meta["style"]), dict(tripled.meta["style"])
    scale = a.pop("pause_scale")
    assert b.pop("pause_scale") == pytest.approx(3 * scale, abs=2e-3) and a == b
    # the approach and the descent take as long; the hold after them, before the gripper
    # starts closing, is three times the drawn one (to the 10 Hz tick)
    extra = closing_starts_s(tripled) - closing_starts_s(drawn)
    assert extra == pytest.approx(2 * HOLD_S * scale, abs=0.11)
    assert np.allclose(drawn.action_joints[:5], tripled.action_joints[:5], atol=1e-3)
