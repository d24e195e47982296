"""PiPER CAN protocol: the test vectors of notes/piper-can.md byte for byte, and round trips."""

import math

import can
import pytest

from fomtool.errors import FomtoolError
from fomtool.robots.piper import protocol as P


def frame(msg: can.Message) -> tuple[int, str]:
    return msg.arbitration_id, bytes(msg.data).hex(" ")


def test_vector_motion_control_can_move_j_30_percent():
    msg = P.encode_motion_control(control_mode=1, move_mode=1, speed_percent=30)
    assert frame(msg) == (0x151, "01 01 1e 00 00 00 00 00")
    assert msg.dlc == 8 and not msg.is_extended_id


def test_vector_joint_targets():
    msgs = P.encode_joint_targets([10000, -20000, 30000, 0, 0, 0])
    assert [frame(m) for m in msgs] == [
        (0x155, "00 00 27 10 ff ff b1 e0"),
        (0x156, "00 00 75 30 00 00 00 00"),
        (0x157, "00 00 00 00 00 00 00 00"),
    ]


def test_vector_gripper_50mm_effort_1000_enable():
    assert frame(P.encode_gripper(0.050, effort_nm=1.0, enable=True)) == (
        0x159,
        "00 00 c3 50 03 e8 01 00",
    )


def test_vector_enable_all_and_quick_stop():
    assert frame(P.encode_enable(7, True)) == (0x471, "07 02 00 00 00 00 00 00")
    assert frame(P.encode_estop(P.ESTOP_QUICK_STOP)) == (0x150, "01 00 00 00 00 00 00 00")


def test_vector_status_error_bits():
    msg = can.Message(arbitration_id=0x2A1, data=bytes.fromhex("01 00 01 00 01 00 01 02"),
                      is_extended_id=False)  # fmt: skip
    s = P.decode(msg)
    assert isinstance(s, P.ArmStatus)
    assert s.error_code == 0x0102
    assert s.angle_limit_joints == (1,) and s.comm_error_joints == (2,)
    assert P.describe_error_bits(s.error_code) == "joint 1 angle limit, joint 2 communication error"
    assert s.describe() == (
        "control CAN, MOVE J, status normal, moving, teach off, "
        "errors: joint 1 angle limit, joint 2 communication error"
    )
    assert s.fault  # a joint communication error is a fault


def test_decode_joint_vector_in_si():
    pairs = [P.decode(m) for m in P.encode_joint_feedback([10000, -20000, 30000, 0, 0, 0])]
    assert pairs[0] == P.JointPair((1, 2), (10000, -20000), target=False)
    assert pairs[0].rad == pytest.approx((math.radians(10), math.radians(-20)))
    targets = [P.decode(m) for m in P.encode_joint_targets([1, 2, 3, 4, 5, 6])]
    assert [t.joints for t in targets] == [(1, 2), (3, 4), (5, 6)]
    assert all(t.target for t in targets)


def test_rad_to_mdeg_scale():
    assert P.rad_to_mdeg([1.0, -math.pi / 2, 0, 0, 0, 0])[:2] == [57296, -90000]


def test_feedback_round_trips():
    status = P.ArmStatus(1, 7, 1, 0, 1, 3, 0x3F3F)
    assert P.decode(P.encode_status(status)) == status
    assert "collision" in status.describe() and status.fault

    pose = P.EndPose(0.1, -0.25, 0.3, 0.5, -1.0, math.pi / 2)
    parts = [P.decode(m) for m in P.encode_end_pose_feedback(pose)]
    assert [p.fields for p in parts] == [("x", "y"), ("z", "rx"), ("ry", "rz")]
    assert parts[0].raw == (100_000, -250_000)  # 0.001 mm
    si = [v for p in parts for v in p.si]
    assert si == pytest.approx(pose.as_tuple(), abs=1e-5)
    assert [m.arbitration_id for m in P.encode_end_pose(pose)] == [0x152, 0x153, 0x154]
    assert all(P.decode(m).target for m in P.encode_end_pose(pose))

    g = P.GripperFeedback(stroke_um=35_000, effort_mnm=-1200, status_bits=0b1100_0100)
    back = P.decode(P.encode_gripper_feedback(g))
    assert back == g
    assert back.width_m == pytest.approx(0.035) and back.effort_nm == pytest.approx(-1.2)
    assert back.enabled and back.zeroed
    assert back.describe() == "driver over-current, enabled, zeroed"

    hi = P.MotorHighSpeed(motor=4, speed_mrad_s=-1500, current_ma=2000, position_raw=-7)
    m = P.encode_motor_high_speed(hi)
    assert m.arbitration_id == 0x254 and P.decode(m) == hi
    assert hi.speed_rad_s == -1.5 and hi.effort_nm == pytest.approx(2.0 * 0.95844)

    lo = P.MotorLowSpeed(motor=6, voltage_dv=246, driver_temp_c=-5, motor_temp_c=41,
                         status_bits=0b1101_0000, bus_current_ma=1500)  # fmt: skip
    m = P.encode_motor_low_speed(lo)
    assert m.arbitration_id == 0x266 and P.decode(m) == lo
    assert lo.voltage_v == pytest.approx(24.6) and lo.enabled and lo.stalled
    assert lo.collision_protection
    assert lo.describe() == "collision protection, enabled, stall protection"


def test_command_round_trips():
    assert P.decode(P.encode_motion_control(1, 1, 30)) == P.MotionControl(1, 1, 30, 0, 0, 0)
    g = P.decode(P.encode_gripper(0.07, 5.0, enable=True, clear_errors=True, set_zero=True))
    assert g == P.GripperCommand(70_000, 5000, 3, 0xAE) and g.enable
    assert P.decode(P.encode_gripper(0.0, 0.0, enable=False)).control == 0
    assert P.decode(P.encode_enable(3, False)) == P.MotorEnable(3, False)
    assert P.decode(P.encode_estop(P.ESTOP_RESUME)) == P.EStop(2, 0, 0)
    lf = P.decode(P.encode_leader_follower(leader=True))
    assert lf == P.LeaderFollower(0xFA, 0, 0, 0) and lf.leader
    assert frame(P.encode_leader_follower(leader=False))[1].startswith("fc 00")


def test_every_id_in_the_notes_decodes():
    ids = [0x2A1, *range(0x2A2, 0x2A9), *range(0x251, 0x257), *range(0x261, 0x267),
           0x150, 0x151, *range(0x152, 0x158), 0x159, 0x470, 0x471]  # fmt: skip
    for i in ids:
        msg = can.Message(arbitration_id=i, data=bytes(8), is_extended_id=False)
        assert P.decode(msg) is not None, hex(i)


def test_unknown_and_malformed_frames():
    assert P.decode(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)) is None
    assert P.decode(can.Message(arbitration_id=0x2A1, data=bytes(8), is_extended_id=True)) is None
    with pytest.raises(P.ProtocolError, match="0x2a5 carries 4 bytes, needs 8"):
        P.decode(can.Message(arbitration_id=0x2A5, data=bytes(4), is_extended_id=False))


def test_bad_encoder_inputs_are_clear_errors():
    with pytest.raises(FomtoolError, match="speed percent must be in 0..100"):
        P.encode_motion_control(speed_percent=150)
    with pytest.raises(FomtoolError, match="expected 6 joint values"):
        P.encode_joint_targets([0, 0, 0])
    with pytest.raises(FomtoolError, match="out of range"):
        P.encode_joint_targets([2**31, 0, 0, 0, 0, 0])
    with pytest.raises(FomtoolError, match="gripper effort"):
        P.encode_gripper(0.01, effort_nm=9.0)
    with pytest.raises(FomtoolError, match="motor must be in 1..7"):
        P.encode_enable(0)


def test_unknown_enum_values_still_describe():
    s = P.ArmStatus(9, 0x33, 9, 9, 0, 0, 0)
    assert "unknown 0x09" in s.describe() and "unknown 0x33" in s.describe()
