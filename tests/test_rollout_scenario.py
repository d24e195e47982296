"""The rollout settings: each places the intended objects, the same for every method (a pure
function of seed, episode and setting), different across episodes; the success checks on
scripted placements (success, target not in goal, wrong object, held, timeout)."""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest

from fomtool.errors import FomtoolError
from fomtool.rollout.scenario import SETTINGS, Scenario, outcome, place, scenario_for
from fomtool.sim import arm as A
from fomtool.sim.tasks import TaskScene, get_task
from fomtool.sim.world import PARK_X

CASES = {  # task -> (DemoFO, passive) in SYN-30; every DemoFO here has 2+ group mates
    "Collect_Can": ("white_can_2", "basket"),
    "Push_Box": ("blue_box_1", "goal_pad"),
    "Lid_Cup": ("white_lid_1", "pink_cup_2"),
}


@pytest.fixture(scope="module")
def world():
    from fomtool.sim.world import build_model, generate_world

    spec = generate_world(0)
    return spec, build_model(spec)


@pytest.fixture
def arm(world):
    return A.Arm(world[1], mujoco.MjData(world[1]))


def scenario(spec, task_name, setting, episode=0, seed=0, **kw) -> Scenario:
    demo_fo, passive = CASES[task_name]
    return scenario_for(get_task(task_name), spec, demo_fo, passive, setting, episode, seed, **kw)


def outline_gap(spec, sc: Scenario, a: str, b: str) -> float:
    (xa, ya, _), (xb, yb, _) = sc.placements[a], sc.placements[b]
    return math.hypot(xa - xb, ya - yb) - spec.get(a).footprint - spec.get(b).footprint


@pytest.mark.parametrize("task_name", list(CASES))
def test_each_setting_places_the_intended_objects(world, task_name):
    spec, _ = world
    demo_fo, passive = CASES[task_name]
    category = spec.get(demo_fo).category
    mates = [m.id for m in spec.mates(demo_fo)]
    for episode in range(5):
        s = {setting: scenario(spec, task_name, setting, episode) for setting in SETTINGS}
        assert s["demo"].confusers == [] and set(s["demo"].placements) == {demo_fo, passive}
        dis = s["distractors"].confusers
        assert len(dis) == 2 and all(spec.get(d).kind == "distractor" for d in dis)
        assert all(spec.get(d).category != category for d in dis)
        sim = s["similar"].confusers
        assert len(sim) == 2 and set(sim) <= set(mates)
        for m in sim:  # right beside the DemoFO: outlines 5-40 mm apart
            assert 0.004 < outline_gap(spec, s["similar"], demo_fo, m) < 0.041
        reuse = s["reuse"]
        assert (reuse.target, reuse.confusers) == (mates[0], [demo_fo])
        assert 0.004 < outline_gap(spec, reuse, reuse.target, demo_fo) < 0.041
        for setting, sc in s.items():
            assert set(sc.placements) == {sc.target, passive, *sc.confusers}
            assert sc.demo_fo == demo_fo and sc.passive == passive and sc.setting == setting
            # the marked spots: target and passive stand where the DemoFO alone stood
            assert sc.placements[sc.target] == s["demo"].placements[demo_fo]
            assert sc.placements[passive] == s["demo"].placements[passive]


def test_reuse_target_is_chosen_among_the_group_mates(world):
    spec, _ = world
    sc = scenario(spec, "Collect_Can", "reuse", reuse_target="white_can_4")
    assert (sc.target, sc.confusers) == ("white_can_4", ["white_can_2"])


def test_same_scene_for_the_same_seed_episode_setting_whatever_else(world):
    spec, model = world
    first = scenario(spec, "Collect_Can", "similar", episode=3, seed=7).to_json()
    # other draws in between (other settings, tasks, the global rng) change nothing
    for setting in SETTINGS:
        scenario(spec, "Push_Box", setting, episode=3, seed=7)
    np.random.seed(123)
    np.random.random(10)
    again = scenario(spec, "Collect_Can", "similar", episode=3, seed=7)
    assert again.to_json() == first
    # and it stands in two simulations identically
    states = []
    for _ in range(2):
        arm = A.Arm(model, mujoco.MjData(model))
        place(again, arm)
        states.append(arm.data.qpos.copy())
    np.testing.assert_array_equal(*states)
    # other episodes and seeds: other scenes
    spots = {tuple(scenario(spec, "Collect_Can", "similar", episode=e, seed=7)
                   .placements["white_can_2"]) for e in range(10)}  # fmt: skip
    assert len(spots) == 10
    assert scenario(spec, "Collect_Can", "similar", 3, seed=8).placements != again.placements


def test_json_round_trip(world):
    sc = scenario(world[0], "Lid_Cup", "distractors", episode=2)
    back = Scenario.from_json(json.loads(json.dumps(sc.to_json())))
    assert back == sc
    with pytest.raises(FomtoolError, match="malformed scenario"):
        Scenario.from_json({"task": "Lid_Cup"})


def test_place_stands_the_scene_and_parks_the_rest(world, arm):
    spec, model = world
    sc = scenario(spec, "Push_Box", "similar", episode=1)
    place(sc, arm)
    scene = TaskScene(arm, spec, sc.target, sc.passive)
    for obj_id, h in scene.handles.items():
        pos = arm.data.xpos[h.body]
        if obj_id in sc.placements:
            np.testing.assert_allclose(pos[:2], sc.placements[obj_id][:2], atol=1e-9)
            assert pos[2] < 0.001 and scene.yaw(obj_id) == pytest.approx(
                math.remainder(sc.placements[obj_id][2], 2 * math.pi), abs=1e-6)  # fmt: skip
        else:
            assert pos[0] >= PARK_X
    np.testing.assert_allclose(arm.data.qpos[arm.qpos_adr], A.READY_Q, atol=1e-9)


def test_bad_inputs_give_one_clear_message(world):
    spec, _ = world
    task = get_task("Collect_Can")
    with pytest.raises(FomtoolError, match="unknown setting 'cluttered'.*demo, distractors"):
        scenario_for(task, spec, "white_can_2", "basket", "cluttered", 0, 0)
    with pytest.raises(FomtoolError, match="needs a can as the active object.*'blue_box_1'"):
        scenario_for(task, spec, "blue_box_1", "basket", "demo", 0, 0)
    with pytest.raises(FomtoolError, match="'red_can_1' is not a SimilarFO.*white_can_1"):
        scenario_for(task, spec, "white_can_2", "basket", "reuse", 0, 0, reuse_target="red_can_1")
    with pytest.raises(FomtoolError, match="only applies to the reuse setting"):
        scenario_for(task, spec, "white_can_2", "basket", "demo", 0, 0, reuse_target="white_can_1")
    with pytest.raises(FomtoolError, match="0 or more"):
        scenario_for(task, spec, "white_can_2", "basket", "demo", -1, 0)


# ---------------------------------------------------------------------------------------------
# Success checks on scripted placements


def put(scene: TaskScene, obj_id: str, x: float, y: float, z: float, yaw: float = 0.0) -> None:
    h = scene.handles[obj_id]
    scene.data.qpos[h.qpos : h.qpos + 7] = (x, y, z, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))
    scene.data.qvel[h.dof : h.dof + 6] = 0.0
    mujoco.mj_forward(scene.model, scene.data)


def settle(scene: TaskScene, seconds: float = 0.4) -> None:
    mujoco.mj_step(scene.model, scene.data, round(seconds / scene.model.opt.timestep))


def staged(world, arm, task_name: str, setting: str) -> tuple:
    sc = scenario(world[0], task_name, setting)
    place(sc, arm)
    return get_task(task_name), TaskScene(arm, world[0], sc.target, sc.passive), sc


def goal_spot(task_name: str, scene: TaskScene, obj_id: str, dx: float = 0.0) -> tuple:
    """(x, y, z) that puts obj_id in the task's goal: in the basket, on the pad, on the cup."""
    x, y, _ = scene.position(scene.passive) + np.array([dx, 0.0, 0.0])
    z = {"Collect_Can": 0.01, "Push_Box": 0.004, "Lid_Cup": scene.passive.height + 0.002}
    return x, y, z[task_name]


@pytest.mark.parametrize("task_name", list(CASES))
def test_outcome_success_not_in_goal_and_timeout(world, arm, task_name):
    task, scene, sc = staged(world, arm, task_name, "similar")
    settle(scene, 0.1)
    o = outcome(task, scene, sc, timed_out=False)
    assert (o["success"], o["reason"]) == (False, "target_not_in_goal")
    assert o["confusers_moved"] == [] and max(o["moved_m"].values()) < 0.002
    assert outcome(task, scene, sc, timed_out=True)["reason"] == "timeout"
    put(scene, sc.target, *goal_spot(task_name, scene, sc.target))
    settle(scene)
    o = outcome(task, scene, sc, timed_out=False)
    assert (o["success"], o["reason"], o["target_in_goal"]) == (True, "success", True), o
    assert o["moved_m"][sc.target] > 0.05
    json.dumps(o)  # the summary's episode entry takes it as it is
    # the time ran out first: a failure whatever the objects show
    assert outcome(task, scene, sc, timed_out=True)["reason"] == "timeout"


@pytest.mark.parametrize("task_name", list(CASES))
@pytest.mark.parametrize("setting", ["similar", "reuse"])
def test_a_look_alike_in_the_goal_is_the_wrong_object(world, arm, task_name, setting):
    task, scene, sc = staged(world, arm, task_name, setting)
    wrong = sc.confusers[0]  # a group mate (similar) or the DemoFO (reuse)
    put(scene, wrong, *goal_spot(task_name, scene, wrong))
    settle(scene)
    o = outcome(task, scene, sc, timed_out=False)
    assert (o["success"], o["reason"], o["wrong_in_goal"]) == (False, "wrong_object", [wrong])
    assert o["confusers_moved"] == [wrong] and not o["target_in_goal"]
    # wrong even with the target in the goal too: "no other can in the basket"
    if task_name == "Collect_Can":
        put(scene, sc.target, *goal_spot(task_name, scene, sc.target, dx=-0.035))
        put(scene, wrong, *goal_spot(task_name, scene, wrong, dx=0.035))
        settle(scene)
        o = outcome(task, scene, sc, timed_out=False)
        assert o["target_in_goal"] and o["reason"] == "wrong_object", o


def test_a_distractor_in_the_goal_is_not_a_look_alike(world, arm):
    task, scene, sc = staged(world, arm, "Collect_Can", "distractors")
    put(scene, sc.target, *goal_spot("Collect_Can", scene, sc.target, dx=-0.035))
    put(scene, sc.confusers[0], *goal_spot("Collect_Can", scene, sc.confusers[0], dx=0.04))
    settle(scene)
    o = outcome(task, scene, sc, timed_out=False)
    assert o["reason"] == "success" and o["confusers_moved"] == [sc.confusers[0]], o


def test_target_still_in_the_gripper(world, arm):
    task, scene, sc = staged(world, arm, "Collect_Can", "demo")
    can = scene.position(sc.target)
    p = can + np.array([0.0, 0.0, scene.active.height - 0.025])
    q = arm.ik(*A.grasp_pose(tuple(p))).q
    arm.reset(q, A.GRIPPER_MAX_M)  # teleported around the can, fingers open
    arm.set_joint_targets(q, 0.0)
    arm.step(300)
    o = outcome(task, scene, sc, timed_out=False)
    assert (o["reason"], o["held"]) == ("target_held", True), o


def test_outcome_refuses_another_scene(world, arm):
    task, scene, sc = staged(world, arm, "Collect_Can", "reuse")
    other = TaskScene(arm, world[0], sc.demo_fo, sc.passive)
    with pytest.raises(FomtoolError, match="is not the scenario's"):
        outcome(task, other, sc, timed_out=False)
