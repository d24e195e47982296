"""The simulated PiPER as strict as the real one: no legal frame ends it (enable 0xFF, random
frames on every command id), joint speed and acceleration limits and the speed percent, a
quick stop without overshoot, end pose and joints of one instant, the gripper without motion
control, the firmware and limit queries the SDK sends, and a power cut that lets it sink.

Everything runs in simulated time (`SimPiper.advance_to`), so the numbers do not depend on
the machine's load."""

from __future__ import annotations

import math
import time

import can
import mujoco
import numpy as np
import pytest

from fomtool.robots.piper import protocol as P
from fomtool.sim import arm as A
from fomtool.sim.piper import SimPiper


def frame(arbitration_id: int, *data: int) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=bytes(data).ljust(8, b"\0"),
                       is_extended_id=False)  # fmt: skip


class Bench:
    """The MuJoCo arm behind SimPiper in simulated time, a host sender and a receiver that
    keeps every frame the arm sends."""

    def __init__(self, teleop_follower: bool = False, q0=A.READY_Q):
        model = mujoco.MjModel.from_xml_string(A.arm_test_scene_xml())
        self.arm = A.Arm(model, mujoco.MjData(model))
        self.sim = SimPiper(self.arm)
        self.sim.reset(q0, teleop_follower=teleop_follower)
        self.tx = can.Bus(interface="virtual", channel=self.sim.channel)
        self.rx = can.Bus(interface="virtual", channel=self.sim.channel)
        self.frames: list[can.Message] = []

    def send(self, *msgs: can.Message) -> None:
        for m in msgs:
            self.tx.send(m)

    def run(self, seconds: float) -> list[can.Message]:
        """Advance; returns the frames the arm sent meanwhile."""
        self.sim.advance_to(self.sim.now() + seconds)
        got = []
        while (m := self.rx.recv(timeout=0)) is not None:
            got.append(m)
        self.frames += got
        assert self.sim.follower.error is None
        return got

    def enable_can_joint(self, speed_percent: int = 100) -> None:
        self.send(frame(0x471, 7, 2), P.encode_motion_control(1, 1, speed_percent))
        self.run(0.01)

    def move(self, q_rad, speed_percent: int = 100) -> None:
        self.send(P.encode_motion_control(1, 1, speed_percent),
                  *P.encode_joint_targets(P.rad_to_mdeg(q_rad)))  # fmt: skip

    def close(self) -> None:
        self.tx.shutdown()
        self.rx.shutdown()
        self.sim.close()


@pytest.fixture
def bench():
    b = Bench()
    yield b
    b.close()


def decoded(frames, kind):
    out = []
    for m in frames:
        try:
            v = P.decode(m)
        except P.ProtocolError:  # a fuzzed frame the receiver saw on its way to the arm
            continue
        if isinstance(v, kind):
            out.append((m.timestamp, v))
    return out


def joint_track(frames) -> tuple[np.ndarray, np.ndarray]:
    """(times, joint angles) from the joint feedback groups."""
    parts: dict[int, tuple] = {}
    times, qs = [], []
    for t, v in decoded(frames, P.JointPair):
        if v.target:
            continue
        parts[v.joints[0]] = v.rad
        if v.joints == (5, 6) and len(parts) == 3:
            times.append(t)
            qs.append([*parts[1], *parts[3], *parts[5]])
    return np.array(times), np.array(qs)


def speeds(frames, joint: int) -> np.ndarray:
    return np.array([v.speed_rad_s for _, v in decoded(frames, P.MotorHighSpeed)
                     if v.motor == joint])  # fmt: skip


# ---------------------------------------------------------------------------------------------
# 1. No legal frame ends the arm


def test_enable_all_0xff_and_a_bad_motor_number(bench):
    bench.send(frame(0x471, 0xFF, 0x02))  # EnableArm(0xFF): "all motors" in the SDK's table
    got = bench.run(0.1)
    assert bench.sim.follower.motors_enabled == [True] * 6
    assert sum(m.arbitration_id == P.JOINT_FEEDBACK_IDS[0] for m in got) == 20
    bench.send(frame(0x471, 0xFF, 0x01))  # DisableArm(0xFF)
    bench.run(0.1)
    assert bench.sim.follower.motors_enabled == [False] * 6
    bench.send(frame(0x471, 0, 0x02), frame(0x471, 9, 0x02), frame(0x471, 3, 0x07))
    got = bench.run(0.1)
    assert bench.sim.follower.motors_enabled == [False] * 6  # motor 0 is not motor 6
    assert bench.sim.follower.refused[0x471] == 3
    assert sum(m.arbitration_id == P.JOINT_FEEDBACK_IDS[0] for m in got) == 20


# ids the real arm listens to, those fomtool models and those it ignores (MIT, lights...)
FUZZ_IDS = sorted(P.COMMAND_IDS | {0x121, 0x158, *range(0x15A, 0x160), 0x422, 0x476, 0x477,
                                   0x479, 0x47A, 0x47D})  # fmt: skip


def test_random_frames_on_every_command_id_keep_feedback_coming(bench):
    rng = np.random.default_rng(0)
    sent = 0
    for step in range(400):
        if step % 50 == 0:  # keep the arm enabled and in CAN / MOVE J now and then
            bench.enable_can_joint()
        for _ in range(6):
            n = int(rng.integers(0, 9))
            bench.send(can.Message(arbitration_id=int(rng.choice(FUZZ_IDS)),
                                   data=rng.integers(0, 256, n).astype(np.uint8).tobytes(),
                                   is_extended_id=False))  # fmt: skip
            sent += 1
        got = bench.run(bench.sim.period)
        assert sum(m.arbitration_id == P.JOINT_FEEDBACK_IDS[0] for m in got) == 1, step
    assert sent == 2400 and sum(bench.sim.follower.counts.values()) > 1000
    assert np.isfinite(bench.arm.joint_positions()).all()
    assert max(np.abs(speeds(bench.frames, j)).max() for j in range(1, 7)) <= 3.0 * 1.05


def test_random_frames_do_not_end_the_live_thread():
    b = Bench()
    b.sim.start()
    try:
        rng = np.random.default_rng(1)
        for _ in range(400):
            b.send(can.Message(arbitration_id=int(rng.choice(FUZZ_IDS)),
                               data=rng.integers(0, 256, 8).astype(np.uint8).tobytes(),
                               is_extended_id=False))  # fmt: skip
        b.send(frame(0x471, 0xFF, 0x02), P.encode_motion_control(1, 1, 100),
               *P.encode_joint_targets([-150_000, *P.rad_to_mdeg(A.READY_Q[1:])]))  # fmt: skip
        time.sleep(0.5)
        while b.rx.recv(timeout=0) is not None:  # what came before
            pass
        time.sleep(0.3)
        n = 0
        while (m := b.rx.recv(timeout=0)) is not None:
            n += m.arbitration_id == P.JOINT_FEEDBACK_IDS[0]
        assert b.sim.follower.error is None
        assert n > 10  # feedback keeps coming (200 Hz nominal; the suite shares 2 cores)
        assert b.sim.follower.alive
    finally:
        b.close()


# ---------------------------------------------------------------------------------------------
# 2. Speed and acceleration limits, the speed percent, the quick stop


def test_one_step_to_the_j1_limit_moves_at_the_max_speed(bench):
    bench.enable_can_joint()
    goal = A.READY_Q.copy()
    goal[0] = math.radians(-150.0)  # JointCtrl(J1=-150000): legal, the limit itself
    bench.move(goal)
    got = bench.run(2.5)
    v1 = speeds(got, 1)
    assert np.abs(v1).max() <= 3.0 * 1.03 and np.abs(v1).max() > 2.8  # 3 rad/s, the default
    t, q = joint_track(got)
    reached = t[np.argmax(np.abs(q[:, 0] - goal[0]) < math.radians(0.5))] - t[0]
    # 2.618 rad at 3 rad/s with 5 rad/s^2 ramps: 0.87 s + 0.6 s
    assert 1.3 < reached < 1.8
    ramp_s = np.argmax(np.abs(v1) > 2.8) * bench.sim.period
    assert ramp_s > 0.5  # 5 rad/s^2: 0.56 s to 2.8 rad/s (a step used to take 0.02 s)


def _time_to_move(percent: int, delta: float = 0.9) -> tuple[float, float]:
    b = Bench()
    try:
        b.enable_can_joint(percent)
        goal = A.READY_Q.copy()
        goal[0] += delta
        b.move(goal, percent)
        got = b.run(4.0)
        t, q = joint_track(got)
        i = np.argmax(np.abs(q[:, 0] - goal[0]) < math.radians(1.0))
        return float(t[i] - t[0]), float(np.abs(speeds(got, 1)).max())
    finally:
        b.close()


def test_speed_percent_scales_the_joint_speed():
    t100, v100 = _time_to_move(100)
    t10, v10 = _time_to_move(10)
    assert v10 <= 0.3 * 1.05 and v100 > 1.5
    assert t10 > 3 * t100


def test_quick_stop_stops_without_overshoot(bench):
    bench.enable_can_joint()
    goal = A.READY_Q.copy()
    goal[0] = 2.0
    bench.move(goal)
    bench.run(0.5)
    q_stop = bench.arm.joint_positions()[0]
    assert abs(speeds(bench.frames[-200:], 1)[-1]) > 2.0  # at speed when stopped
    bench.send(P.encode_estop(P.ESTOP_QUICK_STOP))
    _, q = joint_track(bench.run(1.0))
    assert np.abs(q[:, 0] - q_stop).max() < math.radians(1.5)  # was 4.6 deg at 31 rad/s
    assert abs(q[-1, 0] - q_stop) < math.radians(0.2)  # and holds there


# ---------------------------------------------------------------------------------------------
# 3. One instant per feedback group


def test_end_pose_and_joints_describe_the_same_instant(bench):
    bench.enable_can_joint()
    bench.move(A.READY_Q + np.array([0.8, -0.3, 0.3, 0.5, -0.4, 0.6]))
    got = bench.run(0.8)
    poses: dict[int, tuple] = {}
    worst_mm = worst_deg = 0.0
    _, qs = joint_track(got)
    k = 0
    for m in got:
        v = P.decode(m)
        if isinstance(v, P.EndPosePart) and not v.target:
            poses[m.arbitration_id] = v.si
        if m.arbitration_id == P.JOINT_FEEDBACK_IDS[2] and len(poses) == 3:
            xyz, rpy = A.piper_fk(qs[k])
            pose = [*poses[0x2A2], *poses[0x2A3], *poses[0x2A4]]
            worst_mm = max(worst_mm, float(np.abs(np.array(pose[:3]) * 1000 - xyz).max()))
            d_deg = (np.degrees(pose[3:]) - rpy + 180) % 360 - 180
            worst_deg = max(worst_deg, float(np.abs(d_deg).max()))
            k += 1
    assert k > 100
    assert worst_mm < 0.02 and worst_deg < 0.01  # rounding of the wire units only


# ---------------------------------------------------------------------------------------------
# 4. What the vendor's demos expect


def test_gripper_moves_without_motion_control(bench):
    """piper_ctrl_gripper.py: EnablePiper(), then GripperCtrl(0, 1000, 0x02, 0),
    GripperCtrl(0, 1000, 0x01, 0) and GripperCtrl(range, 1000, 0x01, 0), no MotionCtrl_2."""
    bench.send(frame(0x471, 7, 2))
    bench.send(P.encode_gripper(0.0, 1.0, enable=False, clear_errors=True),
               P.encode_gripper(0.0, 1.0, enable=True), P.encode_gripper(0.02, 1.0))
    got = bench.run(1.0)
    fb = decoded(got, P.GripperFeedback)[-1][1]
    assert fb.width_m == pytest.approx(0.02, abs=1e-3) and fb.enabled
    assert bench.sim.follower.control_mode == 0  # still standby


def test_firmware_and_limit_queries_are_answered(bench):
    """ConnectPort() sends 0x472 (motor 1-6, angle/speed and acceleration) and 0x4AF."""
    for motor in range(1, 7):
        bench.send(P.encode_motor_limit_query(motor, 1), P.encode_motor_limit_query(motor, 2))
    bench.send(P.encode_firmware_query())
    got = bench.run(0.02)
    limits = {v.motor: v for _, v in decoded(got, P.MotorLimits)}
    acc = {v.motor: v for _, v in decoded(got, P.MotorMaxAcc)}
    assert sorted(limits) == sorted(acc) == [1, 2, 3, 4, 5, 6]
    for j in range(6):
        lo, hi = P.JOINT_LIMITS_DEG[j]
        assert (limits[j + 1].min_angle_ddeg, limits[j + 1].max_angle_ddeg) == (lo * 10, hi * 10)
        assert limits[j + 1].max_speed_rad_s == 3.0 and acc[j + 1].max_acc_rad_s2 == 5.0
    text = b"".join(m.data for m in got if m.arbitration_id == P.FIRMWARE_ID
                    and not P.decode(m).query)  # the receiver sees the query too  # fmt: skip
    assert text.startswith(b"S-V") and len(text) >= 8
    # a max-speed setting (MotorMaxSpdSet(1, 1000)) is reported back and obeyed
    bench.send(P.encode_motor_limits(P.MotorLimits(1, P.UNCHANGED, P.UNCHANGED, 1000, True)),
               P.encode_motor_limit_query(1, 1))  # fmt: skip
    got = bench.run(0.02)
    assert decoded(got, P.MotorLimits)[-1][1].max_speed_mrad_s == 1000
    bench.enable_can_joint()
    goal = A.READY_Q.copy()
    goal[0] = 1.5
    bench.move(goal)
    assert np.abs(speeds(bench.run(1.0), 1)).max() <= 1.0 * 1.03


@pytest.mark.parametrize("cut", [frame(0x471, 7, 1), frame(0x150, 2)], ids=["disable", "reset"])
def test_power_cut_lets_the_arm_sink(cut):
    b = Bench(teleop_follower=True)  # enabled, holding the raised ready pose
    try:
        b.run(0.3)
        z0 = b.arm.tcp_pose()[0][2]
        q0 = b.arm.joint_positions()
        b.send(cut)
        b.run(0.6)
        q = b.arm.joint_positions()
        assert not any(b.sim.follower.motors_enabled)
        assert np.abs(q - q0).max() > 0.1  # no longer holding its pose
        assert b.arm.tcp_pose()[0][2] < z0 - 0.03  # down under gravity
        assert b.sim.follower.power_cuts and np.allclose(b.sim.follower.power_cuts[0], q0,
                                                         atol=1e-3)  # fmt: skip
    finally:
        b.close()
