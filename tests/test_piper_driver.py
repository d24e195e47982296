"""The PiPER driver against a simulated follower on a virtual CAN bus."""

import math
import os
import signal
import time
import uuid

import can
import numpy as np
import pytest
from polling import wait_for

from fomtool.errors import FomtoolError
from fomtool.robots.piper import protocol as P
from fomtool.robots.piper.driver import (
    LeaderSniffer,
    PiperDriver,
    RobotFault,
    RobotLost,
    limit_joint_targets,
)
from fomtool.robots.piper.follower import PiperFollower

# The suite shares 2 cores with other work; normal-operation tests give the watchdog slack so
# a scheduling hiccup is not a failure. The watchdog test itself uses the default 0.25 s.
RELAXED_WATCHDOG_S = 1.0


class FirstOrderTestPlant:
    """Test double for the follower's plant: each joint moves toward its target with time
    constant tau; the 'end pose' is a fixed linear function of the joints (enough to see it
    travel through the protocol)."""

    def __init__(self, q0=(0.0,) * 6, gripper0=0.0, tau=0.02):
        self.q = np.array(q0, dtype=float)
        self.target = self.q.copy()
        self.g = gripper0
        self.g_target = gripper0
        self.tau = tau

    def apply(self, joint_targets, gripper_target):
        self.target = np.array(joint_targets, dtype=float)
        self.g_target = float(gripper_target)

    def step(self, dt):
        a = 1.0 - math.exp(-dt / self.tau)
        self.q += (self.target - self.q) * a
        self.g += (self.g_target - self.g) * a

    def joint_positions(self):
        return self.q.copy()

    def gripper(self):
        return self.g

    def end_pose(self):
        q = self.q
        return (0.1 * q[0], 0.1 * q[1], 0.2 + 0.1 * q[2], q[3], q[4], q[5])




@pytest.fixture
def arm():
    """(driver, follower, plant) on a fresh virtual channel, follower at 100 Hz."""
    channel = f"piper-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=channel)
    plant = FirstOrderTestPlant()
    follower = PiperFollower(bus, plant, rate_hz=100.0).start()
    driver = PiperDriver(channel, interface="virtual", watchdog_s=RELAXED_WATCHDOG_S)
    driver.connect(timeout=2.0)
    yield driver, follower, plant
    driver.close()
    follower.stop()
    bus.shutdown()
    assert follower.error is None


def ready(driver, speed=50):
    driver.enable(timeout=2.0)
    driver.set_mode_can_joint(speed_percent=speed)


def test_connect_reads_state_with_timestamps(arm):
    driver, follower, plant = arm
    assert wait_for(lambda: driver.state().status is not None)
    s = driver.state()
    assert s.joints_rad == pytest.approx((0.0,) * 6)
    assert s.end_pose.z_m == pytest.approx(0.2, abs=1e-6)
    assert s.motors_enabled == (False,) * 6
    assert s.status.control_mode == 0 and s.status.arm_status == 0
    assert 0 <= s.age("joints") < RELAXED_WATCHDOG_S
    assert s.bus_time["joints"] > 1e9  # the virtual bus stamps wall-clock seconds
    assert set(s.to_dict()) >= {"joints_rad", "gripper_m", "end_pose", "host_time"}


def test_enable_then_move_joints_and_gripper(arm):
    driver, follower, plant = arm
    ready(driver)
    assert follower.motors_enabled == [True] * 6
    assert follower.control_mode == 1 and follower.move_mode == 1
    assert follower.speed_percent == 50
    assert all(driver.state().motors_enabled)
    goal = np.array([0.3, 0.6, -0.5, 0.2, -0.2, 0.4])
    for _ in range(200):
        sent = driver.send_joint_targets(goal)
        driver.send_gripper(0.05)
        time.sleep(0.01)
        if np.allclose(driver.state().joints_rad, goal, atol=2e-3):
            break
    assert np.allclose(sent, goal)
    assert driver.state().joints_rad == pytest.approx(goal, abs=2e-3)
    assert wait_for(lambda: abs(driver.state().gripper_m - 0.05) < 1e-3)
    assert driver.state().gripper_enabled
    assert follower.rejected_targets == 0 and follower.power_cuts == []


def test_targets_clamped_at_limits_and_capped_per_step(arm):
    driver, follower, plant = arm
    ready(driver)
    q0 = np.array(driver.state().joints_rad)
    wild = np.array([10.0, -1.0, 1.0, -10.0, 10.0, -10.0])  # far beyond every limit
    sent = driver.send_joint_targets(wild)
    assert np.all(np.abs(sent - q0) <= driver.max_step_rad + 1e-12)
    lo, hi = np.array(P.JOINT_LIMITS_RAD).T
    expected = np.clip(wild, lo, hi)
    for _ in range(1000):  # J1 travels 150 deg at the arm's speed limit (1.5 rad/s at 50 %)
        sent = driver.send_joint_targets(wild)
        time.sleep(0.005)
        if np.allclose(sent, expected):
            break
    assert np.allclose(sent, expected)
    assert wait_for(lambda: np.allclose(driver.state().joints_rad, expected, atol=2e-3))
    # the follower rejects over-limit targets: none ever reached it
    assert follower.rejected_targets == 0
    assert driver.state().status.arm_status == 0


def test_follower_rejects_raw_over_limit_target():
    """The follower models the arm's own refusal, which the driver's clamp avoids."""
    bus = can.Bus(interface="virtual", channel=f"raw-{uuid.uuid4().hex[:8]}")
    follower = PiperFollower(bus, FirstOrderTestPlant())
    for msg in [P.encode_enable(), P.encode_motion_control(1, 1, 30),
                *P.encode_joint_targets([200_000, 0, 0, 0, 0, 0])]:  # fmt: skip
        follower.handle(msg)
    assert follower.rejected_targets == 1 and follower.arm_status == 0x04
    bus.shutdown()


def test_limit_joint_targets_pure():
    q = np.zeros(6)
    t = limit_joint_targets([1, 1, 1, 1, 1, 1], q, max_step_rad=0.1)
    assert t == pytest.approx([0.1, 0.1, 0.0, 0.1, 0.1, 0.1])  # J3 upper limit is 0
    assert limit_joint_targets([-9] * 6, q, None)[1] == 0.0  # J2 lower limit is 0
    with pytest.raises(FomtoolError, match="6 finite numbers"):
        limit_joint_targets([0, 0, float("nan"), 0, 0, 0], q, 0.1)
    with pytest.raises(FomtoolError, match="6 finite numbers"):
        limit_joint_targets([0, 0], q, 0.1)


def test_joint_caps_step_from_the_last_command_and_bound_the_lead():
    """The step caps the command stream (from the last command), the lead how far a target
    runs ahead of the measured arm: a stream can run ahead of a lagging arm, as a
    teleoperator's leader does, but never further than the lead."""
    q = np.zeros(6)
    previous = np.array([0.2, 0.2, 0.0, 0.2, 0.2, 0.2])
    t = limit_joint_targets([1] * 6, q, 0.05, previous_rad=previous, max_lead_rad=0.25)
    assert t == pytest.approx([0.25, 0.25, 0.0, 0.25, 0.25, 0.25])  # 0.2 + 0.05, J3 limit 0
    t = limit_joint_targets([1] * 6, q, 0.05, previous_rad=previous + 0.1, max_lead_rad=0.25)
    assert t == pytest.approx([0.25, 0.25, 0.0, 0.25, 0.25, 0.25])  # the lead binds
    t = limit_joint_targets([0.1] * 6, q, 0.05, previous_rad=previous, max_lead_rad=0.25)
    assert t == pytest.approx([0.15, 0.15, 0.0, 0.15, 0.15, 0.15])  # back down at the step
    # without a previous command the step counts from the measured position
    assert limit_joint_targets([1] * 6, q, 0.05, max_lead_rad=0.25)[0] == pytest.approx(0.05)


def test_gripper_clamped_and_capped(arm):
    driver, follower, plant = arm
    ready(driver)
    assert driver.send_gripper(0.5) == pytest.approx(0.02)  # capped: 0.02 m per call from 0
    for _ in range(100):
        w = driver.send_gripper(0.5)
        time.sleep(0.01)
        if w == P.GRIPPER_MAX_M:
            break
    assert w == pytest.approx(P.GRIPPER_MAX_M)
    assert wait_for(lambda: abs(driver.state().gripper_m - P.GRIPPER_MAX_M) < 1e-3)


def test_watchdog_on_silence_stops_sending():
    channel = f"wd-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=channel)
    follower = PiperFollower(bus, FirstOrderTestPlant(), rate_hz=100.0).start()
    driver = PiperDriver(channel, interface="virtual")  # default watchdog 0.25 s
    assert driver.watchdog_s == 0.25
    try:
        driver.connect(timeout=2.0)
        driver.watchdog_s = RELAXED_WATCHDOG_S
        ready(driver)
        driver.watchdog_s = 0.25
        follower.pause_feedback()
        time.sleep(0.4)
        sent_before = follower.counts[0x155]
        with pytest.raises(RobotLost, match=r"no feedback .* for 0\.\d+ s \(watchdog 0.25 s\)"):
            driver.send_joint_targets(np.zeros(6))
        # latched: feedback coming back does not resume sending without a reconnect
        follower.resume_feedback()
        time.sleep(0.1)
        with pytest.raises(RobotLost, match="stopped sending commands"):
            driver.send_gripper(0.01)
        with pytest.raises(RobotLost):
            driver.send_joint_targets(np.zeros(6))
        time.sleep(0.05)
        assert follower.counts[0x155] == sent_before
        assert follower.counts[0x159] == 0
        driver.close()
        driver.connect(timeout=2.0)  # a reconnect clears the latch
        assert driver.check_watchdog().joints_rad is not None
    finally:
        driver.close()
        follower.stop()
        bus.shutdown()


def test_quick_stop_and_power_cut_only_at_rest(arm):
    driver, follower, plant = arm
    ready(driver)
    raised = np.array([0.0, 0.4, -0.4, 0.0, 0.0, 0.0])
    for _ in range(200):
        driver.send_joint_targets(raised)
        time.sleep(0.01)
        if np.allclose(driver.state().joints_rad, raised, atol=2e-3):
            break
    driver.quick_stop()
    assert wait_for(lambda: follower.estopped)
    assert wait_for(lambda: driver.state().status.arm_status == 0x01)
    with pytest.raises(FomtoolError, match="quick stop was sent"):
        driver.send_joint_targets(raised)
    with pytest.raises(FomtoolError, match=r"refusing to reset .* raised \(joint 2 at 2\d\.\d deg"):
        driver.reset()
    with pytest.raises(FomtoolError, match="refusing to disable the motors"):
        driver.disable()
    time.sleep(0.05)
    assert follower.counts[0x150] == 1  # the quick stop only, never a resume
    assert follower.power_cuts == []
    assert all(follower.motors_enabled)


def test_power_cut_allowed_at_rest(arm):
    driver, follower, plant = arm
    ready(driver)
    driver.quick_stop()
    assert wait_for(lambda: follower.estopped)
    driver.reset()
    assert wait_for(lambda: follower.power_cuts)
    assert follower.power_cuts[0] == pytest.approx((0.0,) * 6, abs=1e-6)
    assert not follower.estopped and follower.motors_enabled == [False] * 6


def test_fault_status_stops_motion(arm):
    driver, follower, plant = arm
    ready(driver)
    follower.arm_status = 0x07  # the arm reports a collision
    assert wait_for(lambda: driver.state().status.arm_status == 0x07)
    with pytest.raises(RobotFault, match="status collision"):
        driver.send_joint_targets(np.zeros(6))


@pytest.mark.parametrize(
    ("sig", "exc"), [(signal.SIGTERM, SystemExit), (signal.SIGINT, KeyboardInterrupt)]
)
def test_signal_sends_quick_stop(arm, sig, exc):
    driver, follower, plant = arm
    ready(driver)
    before = signal.getsignal(sig)
    with pytest.raises(exc), driver.stop_on_signals():
        os.kill(os.getpid(), sig)
        time.sleep(1.0)  # the handler raises before this ends
    assert signal.getsignal(sig) is before
    assert wait_for(lambda: follower.estopped)
    assert [bytes(m.data)[0] for m in follower.received if m.arbitration_id == 0x150] == [1]
    assert follower.power_cuts == [] and all(follower.motors_enabled)


def test_enable_times_out_clearly():
    channel = f"en-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=channel)
    follower = PiperFollower(bus, FirstOrderTestPlant(), rate_hz=100.0)
    follower._enable = lambda cmd: None  # an arm whose e-stop button is pressed
    follower.start()
    try:
        with PiperDriver(channel, interface="virtual", watchdog_s=RELAXED_WATCHDOG_S) as d:
            with pytest.raises(FomtoolError, match=r"not enabled: 1, 2, 3, 4, 5, 6\): release"):
                d.enable(timeout=0.3)
    finally:
        follower.stop()
        bus.shutdown()


def test_mode_required_before_joint_targets(arm):
    driver, _, _ = arm
    driver.enable(timeout=2.0)
    with pytest.raises(FomtoolError, match="set_mode_can_joint"):
        driver.send_joint_targets(np.zeros(6))
    with pytest.raises(FomtoolError, match="speed percent must be in 1..100"):
        driver.set_mode_can_joint(0)


def test_listener_sees_rx_and_tx(arm):
    driver, _, _ = arm
    seen = []
    driver.add_listener(lambda msg, t, sent: seen.append((msg.arbitration_id, sent)))
    ready(driver)
    time.sleep(0.05)
    assert (0x471, True) in seen and (0x151, True) in seen
    assert (0x2A5, False) in seen and (0x261, False) in seen


def test_no_can_interface_is_one_clear_error():
    d = PiperDriver("fomtoolcan9", interface="socketcan")
    with pytest.raises(FomtoolError, match=r"CAN interface fomtoolcan9 not found: .*sudo ip link"):
        d.connect()
    with pytest.raises(FomtoolError, match="unknown: use one of"):
        PiperDriver("can0", interface="slcan")


def test_no_feedback_on_connect_is_clear():
    channel = f"quiet-{uuid.uuid4().hex[:8]}"
    with pytest.raises(FomtoolError, match="no feedback from the PiPER on .* within 0.2 s"):
        PiperDriver(channel, interface="virtual").connect(timeout=0.2)


def test_leader_sniffer_action_and_observation():
    channel = f"teleop-{uuid.uuid4().hex[:8]}"
    follower_bus = can.Bus(interface="virtual", channel=channel)
    leader_bus = can.Bus(interface="virtual", channel=channel)
    plant = FirstOrderTestPlant()
    follower = PiperFollower(follower_bus, plant, rate_hz=100.0).start()
    sniffer = LeaderSniffer(channel, interface="virtual", watchdog_s=RELAXED_WATCHDOG_S)
    try:
        sniffer.connect(timeout=2.0)
        assert sniffer.action() is None
        with pytest.raises(RobotLost, match="no control frames from the leader arm .* yet"):
            sniffer.check_teleop()
        # the leader drives the follower: enable it first as its controller would
        leader_bus.send(P.encode_enable())
        q = [0.2, 0.5, -0.3, 0.0, 0.1, -0.1]
        for _ in range(100):
            leader_bus.send(P.encode_motion_control(1, 1, 80))
            for m in P.encode_joint_targets(P.rad_to_mdeg(q)):
                leader_bus.send(m)
            leader_bus.send(P.encode_gripper(0.03, 1.5))
            time.sleep(0.01)
        state, action = sniffer.check_teleop()
        assert action.joints_rad == pytest.approx(q, abs=1e-4)
        assert action.gripper_m == pytest.approx(0.03) and action.gripper_effort_nm == 1.5
        assert action.speed_percent == 80
        assert wait_for(lambda: np.allclose(sniffer.observation().joints_rad, q, atol=2e-3))
        # the host sent nothing: everything the follower received came from the leader
        leader_ids = {0x471} | P.LEADER_CONTROL_IDS
        # the follower's thread may still be reading the last frames on a loaded machine
        assert wait_for(lambda: follower.counts[0x157] == 100)
        assert {m.arbitration_id for m in list(follower.received)} <= leader_ids
    finally:
        sniffer.close()
        follower.stop()
        follower_bus.shutdown()
        leader_bus.shutdown()
