"""The vendor's SDK (piper_sdk 0.6.2, `C_PiperInterface_V2`) drives the simulated arm on a
python-can virtual channel in this process: ConnectPort's firmware and limit queries are
answered, EnablePiper enables, JointCtrl/GripperCtrl move it, and the SDK's readings (joints,
end pose, gripper, status, its own FK) agree with the simulation."""

from __future__ import annotations

import math
import time

import mujoco
import numpy as np
import pytest
from polling import wait_for

piper_sdk = pytest.importorskip(
    "piper_sdk",
    reason="the vendor SDK piper_sdk is not installed (pip install piper_sdk==0.6.2, "
    "in the dev extra): the SDK parity test needs it",
)

from fomtool.sim import arm as A  # noqa: E402
from fomtool.sim.piper import SimPiper  # noqa: E402

# the SDK opens its bus with python-can's deprecated `bustype=`
pytestmark = pytest.mark.filterwarnings("ignore:.*bustype.*:DeprecationWarning")




@pytest.fixture
def sdk_and_sim():
    model = mujoco.MjModel.from_xml_string(A.arm_test_scene_xml())
    arm = A.Arm(model, mujoco.MjData(model))
    sim = SimPiper(arm)
    sim.reset(teleop_follower=False)
    sim.start()
    piper = piper_sdk.C_PiperInterface_V2(can_name=sim.channel, judge_flag=False,
                                          can_auto_init=False)  # fmt: skip
    piper.CreateCanBus(can_name=sim.channel, bustype="virtual", judge_flag=False)
    piper.ConnectPort()  # piper_init=True: the limit and firmware queries
    yield piper, sim, arm
    piper.DisconnectPort()
    sim.close()


def test_vendor_sdk_drives_the_simulated_arm(sdk_and_sim):
    piper, sim, arm = sdk_and_sim
    assert wait_for(lambda: piper.GetPiperFirmwareVersion() != -0x4AF)
    assert piper.GetPiperFirmwareVersion().startswith("S-V")
    # ConnectPort's queries are answered (GetAllMotorAngleLimitMaxSpd holds the last answer in
    # every slot: the SDK stores one shared message object), then motor by motor
    every = piper.GetAllMotorAngleLimitMaxSpd().all_motor_angle_limit_max_spd.motor
    assert wait_for(lambda: every[1].max_joint_spd == 3000)
    hi_lo = []
    for j in range(1, 7):
        piper.SearchMotorMaxAngleSpdAccLimit(j, 0x01)
        piper.SearchMotorMaxAngleSpdAccLimit(j, 0x02)
        lim = piper.GetCurrentMotorAngleLimitMaxVel().current_motor_angle_limit_max_vel
        acc = piper.GetCurrentMotorMaxAccLimit().current_motor_max_acc_limit
        assert wait_for(lambda: lim.motor_num == j and acc.joint_motor_num == j)  # noqa: B023
        assert lim.max_joint_spd == 3000 and acc.max_joint_acc == 500
        hi_lo.append((lim.max_angle_limit, lim.min_angle_limit))
    assert hi_lo == [(1500, -1500), (1800, 0), (0, -1700), (1000, -1000), (700, -700),
                     (1200, -1200)]  # fmt: skip

    assert wait_for(piper.EnablePiper, 3.0)
    assert all(sim.follower.motors_enabled)
    piper.MotionCtrl_2(0x01, 0x01, 100, 0x00)
    goal = A.READY_Q + np.array([0.3, -0.1, 0.15, 0.2, -0.2, 0.3])
    mdeg = [round(math.degrees(v) * 1000) for v in goal]
    piper.GripperCtrl(30_000, 1000, 0x01, 0)  # 30 mm
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        piper.JointCtrl(*mdeg)
        time.sleep(0.01)
        if np.abs(arm.joint_positions() - goal).max() < 1e-3:
            break
    time.sleep(0.3)  # at rest: every reading describes the same still arm
    q = arm.joint_positions()
    assert np.abs(q - goal).max() < 2e-3

    js = piper.GetArmJointMsgs().joint_state
    sdk_q = np.radians([js.joint_1, js.joint_2, js.joint_3, js.joint_4, js.joint_5,
                        js.joint_6]) / 1000  # fmt: skip
    np.testing.assert_allclose(sdk_q, q, atol=2e-5)  # 0.001 deg units
    ep = piper.GetArmEndPoseMsgs().end_pose
    xyz_mm, rpy_deg = A.piper_fk(q)
    np.testing.assert_allclose(np.array([ep.X_axis, ep.Y_axis, ep.Z_axis]) / 1000, xyz_mm,
                               atol=0.01)  # fmt: skip
    sdk_rpy = np.array([ep.RX_axis, ep.RY_axis, ep.RZ_axis]) / 1000
    np.testing.assert_allclose((sdk_rpy - rpy_deg + 180) % 360 - 180, 0, atol=0.01)
    # the SDK's own forward kinematics (EnableFkCal would run it on every frame, slower than
    # the 3000 frames/s the arm sends on a loaded machine)
    from piper_sdk.kinematics.piper_fk import C_PiperForwardKinematics

    fk = C_PiperForwardKinematics(0x01).CalFK(list(sdk_q))[-1]
    np.testing.assert_allclose(fk[:3], xyz_mm, atol=0.05)
    g = piper.GetArmGripperMsgs().gripper_state
    assert g.grippers_angle / 1e6 == pytest.approx(arm.gripper_opening(), abs=2e-5)
    assert g.grippers_angle == pytest.approx(30_000, abs=1000) and g.foc_status.driver_enable_status
    st = piper.GetArmStatus().arm_status
    assert int(st.ctrl_mode) == 1 and int(st.mode_feed) == 1 and int(st.arm_status) == 0
    assert int(st.motion_status) == 0  # target reached
    assert piper.GetArmEnableStatus() == [True] * 6
    hs = piper.GetArmHighSpdInfoMsgs()
    assert abs(hs.motor_1.motor_speed) < 50  # 0.001 rad/s: at rest
    assert sim.follower.error is None and not sim.follower.refused


def _vendor_gripper_phase(piper, width_um: int, seconds: float) -> list[int]:
    """piper_ctrl_gripper.py's loop body for `seconds`: GripperCtrl(range, 1000, 0x01, 0)
    every 5 ms (200 Hz, no MotionCtrl_2); returns the SDK's gripper readings (0.001 mm)."""
    seen = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        piper.GripperCtrl(width_um, 1000, 0x01, 0)
        seen.append(piper.GetArmGripperMsgs().gripper_state.grippers_angle)
        time.sleep(0.005)
    return seen


@pytest.mark.parametrize("clear_first", [True, False], ids=["vendor-demo", "enable-only"])
def test_the_vendors_gripper_demo_moves_the_jaws(sdk_and_sim, clear_first):
    """piper_sdk 0.6.2's demo/V2/piper_ctrl_gripper.py, line for line: EnablePiper until it
    says so, GripperCtrl(0, 1000, 0x02, 0) and (0, 1000, 0x01, 0), then 1.5 s of closing and
    1.5 s of opening to 50 mm at 200 Hz, with no MotionCtrl_2 ("enable-only": without the
    clear-and-enable pair). The jaws move as they move a real arm's, and the SDK reads them."""
    piper, sim, arm = sdk_and_sim
    end = time.monotonic() + 5.0
    while not piper.EnablePiper():
        assert time.monotonic() < end, "EnablePiper never saw the motors enabled"
        time.sleep(0.01)
    if clear_first:
        piper.GripperCtrl(0, 1000, 0x02, 0)
        piper.GripperCtrl(0, 1000, 0x01, 0)
    start = arm.gripper_opening()
    assert start > 0.06  # reset fully open (70 mm)
    closing = _vendor_gripper_phase(piper, 0, 1.5)
    closed = arm.gripper_opening()
    opening = _vendor_gripper_phase(piper, 50_000, 1.5)
    opened = arm.gripper_opening()
    assert closed < 0.002, closed  # shut: the jaws travelled 70 mm in 1.5 s
    assert opened == pytest.approx(0.05, abs=1e-3), opened
    # the SDK's own reading followed: below 2 mm at the end of closing, 50 mm when open
    assert closing[-1] < 2000 and opening[-1] == pytest.approx(50_000, abs=1000)
    g = piper.GetArmGripperMsgs().gripper_state
    assert g.foc_status.driver_enable_status
    assert sim.follower.control_mode == 0  # no motion control was ever asked for
    assert not sim.follower.refused and sim.follower.error is None
