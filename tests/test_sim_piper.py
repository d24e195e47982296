"""The simulated PiPER on a virtual CAN bus: the host driver against the MuJoCo arm (enable,
move, clamp at limits, watchdog on silence, quick stop), simulated-time feedback, and the
scripted demonstrator doing each task."""

from __future__ import annotations

import math
import time

import mujoco
import numpy as np
import pytest
from polling import wait_for

from fomtool.errors import FomtoolError
from fomtool.robots.piper import protocol as P
from fomtool.robots.piper.driver import LeaderSniffer, PiperDriver, RobotLost
from fomtool.sim import arm as A
from fomtool.sim.piper import SimPiper

RELAXED_WATCHDOG_S = 1.0  # the suite shares 2 cores: normal operation gets slack




@pytest.fixture
def live():
    """(driver, sim piper, arm): the MuJoCo arm answering on a fresh virtual channel in real
    time, motors off as after power-up; the driver connected."""
    model = mujoco.MjModel.from_xml_string(A.arm_test_scene_xml())
    arm = A.Arm(model, mujoco.MjData(model))
    sim = SimPiper(arm)
    sim.reset(teleop_follower=False)
    sim.start()
    driver = PiperDriver(sim.channel, "virtual", watchdog_s=RELAXED_WATCHDOG_S)
    driver.connect(timeout=3.0)
    yield driver, sim, arm
    driver.close()
    sim.close()


def drive(driver, q, seconds=2.0):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        driver.send_joint_targets(q)
        time.sleep(0.02)


def test_feedback_reports_the_mujoco_arm(live):
    driver, _, arm = live
    state = driver.state()
    np.testing.assert_allclose(state.joints_rad, arm.joint_positions(), atol=2e-5)  # 0.001 deg
    xyz_mm, rpy_deg = A.piper_fk(arm.joint_positions())
    np.testing.assert_allclose(state.end_pose.as_tuple()[:3], xyz_mm / 1000, atol=2e-6)
    assert state.gripper_m == pytest.approx(A.GRIPPER_MAX_M, abs=1e-5)
    assert state.motors_enabled == (False,) * 6


def test_enable_and_move(live):
    driver, sim, arm = live
    driver.enable()
    assert all(sim.follower.motors_enabled)
    driver.set_mode_can_joint(speed_percent=30)
    goal = A.READY_Q + np.array([0.3, 0.1, -0.15, 0.2, 0.1, 0.3])
    drive(driver, goal, 2.5)
    assert wait_for(lambda: np.abs(arm.joint_positions() - goal).max() < 5e-3)
    np.testing.assert_allclose(driver.state().joints_rad, arm.joint_positions(), atol=5e-3)
    assert driver.send_gripper(0.03) == pytest.approx(0.05, abs=1e-4)  # capped per call
    assert wait_for(lambda: driver.send_gripper(0.03) and abs(arm.gripper_opening() - 0.03) < 2e-3)


def test_targets_clamped_at_the_limits(live):
    driver, sim, arm = live
    driver.enable()
    # J1 travels 150 deg: the arm brakes onto every target, so a target at most max_lead_rad
    # ahead moves it at sqrt(2 x 5 rad/s^2 x max_lead_rad), 1.6 rad/s with 0.25 rad
    driver.set_mode_can_joint(speed_percent=100)
    wild = np.array([3.5, 3.6, 0.5, -2.5, 2.0, 9.0])  # every joint beyond its range
    sent = driver.send_joint_targets(wild)
    q0 = np.array(driver.state().joints_rad)
    assert np.abs(sent - q0).max() <= driver.max_step_rad + 1e-9  # step cap
    lo, hi = np.asarray(P.JOINT_LIMITS_RAD).T
    end = time.monotonic() + 10.0  # a bounded wait: a loaded machine slows the live loop
    while time.monotonic() < end:
        drive(driver, wild, 0.2)
        q = arm.joint_positions()
        if abs(q[0] - hi[0]) < 0.01 and abs(q[2] - hi[2]) < 0.01:
            break
    drive(driver, wild, 0.3)
    q = arm.joint_positions()
    assert np.all(q >= lo - 0.02) and np.all(q <= hi + 0.02)
    # the joints that can get there end at their limit, and the follower never had to refuse
    assert q[0] == pytest.approx(hi[0], abs=0.02) and q[2] == pytest.approx(hi[2], abs=0.02)
    assert sim.follower.rejected_targets == 0


def test_watchdog_trips_on_silence(live):
    driver, sim, _ = live
    driver.enable()
    driver.set_mode_can_joint()
    sim.follower.pause_feedback()
    time.sleep(RELAXED_WATCHDOG_S + 0.3)
    sent = sim.follower.counts[P.JOINT_TARGET_IDS[0]]
    with pytest.raises(RobotLost, match="no feedback"):
        driver.send_joint_targets(A.READY_Q)
    sim.follower.resume_feedback()
    with pytest.raises(RobotLost):  # latched until reconnected
        driver.check_watchdog()
    assert sim.follower.counts[P.JOINT_TARGET_IDS[0]] == sent  # nothing went out


def test_quick_stop_holds_the_arm_and_refuses_motion(live):
    driver, sim, arm = live
    driver.enable()
    driver.set_mode_can_joint()
    goal = A.READY_Q + np.array([0.4, 0.0, 0.0, 0.0, 0.0, 0.0])
    for _ in range(5):  # start a move, then stop in the middle of it
        driver.send_joint_targets(goal)
        time.sleep(0.02)
    driver.quick_stop()
    assert wait_for(lambda: sim.follower.estopped)
    assert wait_for(lambda: driver.state().status.arm_status == 0x01)  # e-stop reported
    held = arm.joint_positions()
    time.sleep(0.5)
    assert np.abs(arm.joint_positions() - held).max() < 0.02  # stays (no power cut, no fall)
    assert sim.follower.power_cuts == []
    with pytest.raises(FomtoolError, match="quick stop"):
        driver.send_joint_targets(goal)


def test_simulated_time_feedback_at_200_hz():
    """advance_to: feedback groups every 5 ms of simulated time, stamped with it."""
    model = mujoco.MjModel.from_xml_string(A.arm_test_scene_xml())
    arm = A.Arm(model, mujoco.MjData(model))
    with SimPiper(arm) as sim:
        import can

        rx = can.Bus(interface="virtual", channel=sim.channel)
        sim.reset()
        sim.advance_to(0.5)
        stamps = []
        while (msg := rx.recv(timeout=0)) is not None:
            if msg.arbitration_id == P.JOINT_FEEDBACK_IDS[0]:
                stamps.append(msg.timestamp)
        rx.shutdown()
    assert len(stamps) == 100
    np.testing.assert_allclose(np.diff(stamps), 0.005, atol=1e-9)
    assert stamps[-1] == pytest.approx(0.5)
    assert sim.frames_sent == 100 * 14 + 25 * 6  # 14 frames per group, low speed every 4th


# ---------------------------------------------------------------------------------------------
# The scripted demonstrator: leader frames on the bus, the follower tracks them


@pytest.fixture(scope="module")
def world():
    from fomtool.sim.scenes import footprints
    from fomtool.sim.world import build_model, generate_world

    spec = generate_world(0)
    model = build_model(spec)
    return spec, model, footprints(model)


@pytest.mark.parametrize(
    "task_name,active,passive",
    [
        ("Collect_Can", "white_can_2", "basket"),
        ("Push_Box", "yellow_box_1", "goal_pad"),
        ("Lid_Cup", "white_lid_1", "pink_cup_2"),
    ],  # fmt: skip
)
def test_demonstrator_does_the_task(world, task_name, active, passive):
    import can

    from fomtool.sim.demonstrator import ScriptedLeader
    from fomtool.sim.tasks import Style, TaskScene, get_task, place_episode

    spec, model, radii = world
    arm = A.Arm(model, mujoco.MjData(model))
    task = get_task(task_name)
    rng = np.random.default_rng(3)
    place_episode(task, arm, spec, active, passive, rng, distractors=2, radii=radii)
    with SimPiper(arm) as sim:
        sim.reset()
        scene = TaskScene(arm, spec, active, passive)
        assert not task.success(scene)
        rx = can.Bus(interface="virtual", channel=sim.channel)
        sniffer = LeaderSniffer(rx, "virtual", watchdog_s=math.inf)
        seen = []
        sniffer.add_listener(lambda msg, host, sent: seen.append(msg.arbitration_id))
        leader = ScriptedLeader(task, scene, Style.draw(rng), sim.open_sender())
        sim.hooks.append(leader.on_step)
        sim.prime()
        sniffer.connect(timeout=3.0)
        t = 0.0
        actions = []
        while not leader.done and t < 25:
            t = round(t + 0.1, 6)
            sim.advance_to(t)
            assert wait_for(lambda: len(seen) >= sim.frames_sent, 5.0)
            actions.append((leader.keyframe(round(t * 10))[0], sniffer.action()))
        sim.advance_to(t + 0.5)
        sniffer.close()
        rx.shutdown()
    assert leader.failure is None
    assert task.success(scene), task.describe(scene)
    # at every tick the newest leader frame on the bus is that tick's keyframe (to 0.001 deg)
    for keyframe, action in actions[1:]:
        np.testing.assert_allclose(action.joints_rad, np.clip(keyframe, *np.asarray(
            P.JOINT_LIMITS_RAD).T), atol=2e-5)  # fmt: skip
    assert [name for name, _ in leader.phases][0] == "approach"
    # the demonstration stays within the arm's joint speed limit (3 rad/s), with margin
    from fomtool.sim.demonstrator import LIMIT_SHARE

    keys = np.array([keyframe for keyframe, _ in actions])
    assert np.abs(np.diff(keys, axis=0)).max() * 10 <= 3.0 * LIMIT_SHARE * 1.05
