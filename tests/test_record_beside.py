"""record-demo --beside N: N objects of other categories 5-40 mm beside the active FO (where the
similar setting stands its look-alikes), never a look-alike; the task's objects stay on the
spots the same seed gives without them, and without the option the draws are as before."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from fomtool.data import episodes as R
from fomtool.sim.tasks import distractors_for, draw_placements, get_task
from fomtool.sim.world import generate_world, write_world
from fomtool.workspace import Workspace

ACTIVE, PASSIVE = "red_can_1", "basket"


@pytest.fixture(scope="module")
def spec():
    return generate_world(0)


def gap_m(placed: dict, radii: dict, a: str, b: str) -> float:
    """Edge-to-edge distance of two placed objects (their footprints)."""
    (xa, ya, _), (xb, yb, _) = placed[a], placed[b]
    return math.hypot(xa - xb, ya - yb) - radii[a] - radii[b]


@pytest.mark.parametrize("seed", range(6))
def test_others_stand_beside_the_active_fo_and_the_task_keeps_its_spots(spec, seed):
    task, radii = get_task("Collect_Can"), {o.id: o.footprint for o in spec.objects}
    plain = draw_placements(task, spec, ACTIVE, PASSIVE, np.random.default_rng(seed), radii)
    near = draw_placements(task, spec, ACTIVE, PASSIVE, np.random.default_rng(seed), radii,
                           others_beside=2)  # fmt: skip
    assert set(plain) == {ACTIVE, PASSIVE}
    assert near[ACTIVE] == plain[ACTIVE] and near[PASSIVE] == plain[PASSIVE]
    extra = [k for k in near if k not in (ACTIVE, PASSIVE)]
    assert len(extra) == 2
    allowed = set(distractors_for(spec, ACTIVE))  # other coarse categories: no look-alike
    mates = {m.id for m in spec.mates(ACTIVE)}
    for k in extra:
        assert k in allowed and k not in mates
        assert 0.005 - 1e-9 <= gap_m(near, radii, ACTIVE, k) <= 0.04 + 1e-9
    # beside distractors that stand clear: the two kinds are different objects
    both = draw_placements(task, spec, ACTIVE, PASSIVE, np.random.default_rng(seed), radii,
                           distractors=2, others_beside=2)  # fmt: skip
    assert len(both) == 6
    clear = [k for k in both if k not in (ACTIVE, PASSIVE)
             and gap_m(both, radii, ACTIVE, k) > 0.04 + 1e-9]  # fmt: skip
    assert len(clear) >= 2  # the distractors keep 3 cm and more from the task's objects


def test_without_it_the_draws_are_as_before(spec):
    task, radii = get_task("Collect_Can"), {o.id: o.footprint for o in spec.objects}
    for d in (0, 2):
        a = draw_placements(task, spec, ACTIVE, PASSIVE, np.random.default_rng(3), radii, d)
        b = draw_placements(task, spec, ACTIVE, PASSIVE, np.random.default_rng(3), radii, d,
                            others_beside=0)  # fmt: skip
        assert a == b


def test_a_recording_with_beside_stands_them_and_says_so(tmp_path, cli):
    root = tmp_path / "ws"
    write_world(Workspace.create(root), generate_world(0))
    plain = tmp_path / "plain"
    shutil.copytree(root, plain)
    args = ["record-demo", "--task", "Collect_Can", "--active", ACTIVE, "--passive", PASSIVE,
            "--robot", "sim", "--episodes", "1", "--max-seconds", "0.5", "--seed", "4",
            "--json"]  # fmt: skip
    r = cli(*args, "--beside", "2", "-w", root)
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["beside"] == 2
    ep = R.read_episode(R.episode_paths(Workspace.open(root).demos_dir("Collect_Can"))[0])
    assert ep.meta["beside"] == 2
    placed = {k: tuple(v) for k, v in ep.meta["placements"].items()}
    extra = [k for k in placed if k not in (ACTIVE, PASSIVE)]
    assert len(extra) == 2 and ep.meta["distractor_ids"] == extra
    radii = {o.id: o.footprint for o in generate_world(0).objects}
    # recorded to 4 decimals; the compiled footprints are the spec's
    assert all(gap_m(placed, radii, ACTIVE, k) <= 0.041 for k in extra)
    r = cli(*args, "-w", plain)
    assert r.exit_code == 0, r.stderr
    base = R.read_episode(R.episode_paths(Workspace.open(plain).demos_dir("Collect_Can"))[0])
    assert "beside" not in base.meta
    assert base.meta["placements"][ACTIVE] == ep.meta["placements"][ACTIVE]
    assert base.meta["placements"][PASSIVE] == ep.meta["placements"][PASSIVE]


def test_training_leaves_out_a_demonstration_finished_with_the_task_failed(tmp_path, cli):
    """A neighbour can get in the scripted grasp's way: the demonstrator finishes its script
    and the task's check fails. train leaves that recording out (it shows the task done
    wrong); one cut off by its time cap is kept, as before."""
    from policy_fixtures import rewrite_meta

    from fomtool.policies.dataset import screen_demos

    root = tmp_path / "ws"
    write_world(Workspace.create(root), generate_world(0))
    r = cli("record-demo", "--task", "Collect_Can", "--active", ACTIVE, "--passive", PASSIVE,
            "--robot", "sim", "--episodes", "2", "--max-seconds", "0.5", "--beside", "1",
            "-w", root, "--json")  # fmt: skip
    assert r.exit_code == 0, r.stderr
    capped, failed = R.episode_paths(Workspace.open(root).demos_dir("Collect_Can"))
    rewrite_meta(failed, end_reason="done", success="false")
    left_out, kept = screen_demos([capped, failed], "Collect_Can")
    assert list(kept) == [capped] and list(left_out) == [failed.name]
    assert "the task failed" in left_out[failed.name]
