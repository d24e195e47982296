"""The arm side of the PiPER protocol, for a simulated arm: `PiperFollower(bus, plant)` answers
on a CAN bus the way the real follower arm does, so the host driver (or the vendor's SDK)
cannot tell the difference.

Handled, as the firmware does (piper_sdk 0.6.2 documents every frame):
- enable/disable (0x471: motor 1-6, 7 or 0xFF for all); a disabled joint has no power and
  sinks under gravity, so does the whole arm after a reset (0x150 B0 = 2);
- quick stop (0x150 B0 = 1): the joints hold where they are and motion is refused;
- motion control (0x151): control mode, move mode and the speed percent, which scales the
  per-joint maximum speeds;
- joint targets (0x155-0x157, MOVE J in CAN control, all six motors enabled): the joints go
  there at most at their maximum speed and acceleration (`JointLimiter`); a target beyond the
  angle limits is refused with status "target over limit";
- the gripper (0x159): moves once enabled by its own control code, without motion control,
  as the vendor's `piper_ctrl_gripper.py` demo drives it (enable the arm, then GripperCtrl);
- parameter queries and settings: 0x472 is answered on 0x473 (angle limits, max speed) or
  0x47C (max acceleration), 0x474 sets angle limits and max speed, 0x475 max acceleration
  and clears errors, 0x4AF is answered with the firmware version text.
A frame the arm would refuse (unknown motor number, enable flag, control code, a setting out
of range) changes nothing and is counted in `refused`; no frame ends the follower.
Not modelled: end-pose targets (MOVE P/L/C), MIT control, gripper force (effort feedback is
0), real currents and temperatures, collision detection.

`plant` is anything with the `Plant` methods: a kinematic model in the tests, the MuJoCo arm
in the simulator.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Sequence
from typing import Protocol

import can
import numpy as np

from fomtool.robots.piper import protocol as P
from fomtool.robots.piper.protocol import (
    ArmStatus,
    EndPose,
    EStop,
    FirmwareFrame,
    GripperCommand,
    GripperFeedback,
    JointConfig,
    JointPair,
    LeaderFollower,
    MotionControl,
    MotorEnable,
    MotorHighSpeed,
    MotorLimitQuery,
    MotorLimits,
    MotorLowSpeed,
    MotorMaxAcc,
)

MOVING_TOLERANCE_RAD = math.radians(0.1)  # farther than this from the target = "moving"
LIMIT_TOLERANCE_RAD = 1e-3 / P.MDEG_PER_RAD * 2  # two wire units of rounding

# Per-joint maximum speed (rad/s) and acceleration (rad/s^2) at 100 % speed. piper_sdk 0.6.2,
# interface/piper_interface_v2.py: MotorMaxSpdSet(max_joint_spd=3000), "range 0-3000,
# 0-3 rad/s" (MotorAngleLimitMaxSpdSet: [0, 3.0] rad/s for every joint; the demo
# V2_piper_ctrl_motor_max_spd.py sets 3000 "3rad/s"); JointMaxAccConfig(max_joint_acc=500),
# "range 0-500, 0-5 rad/s^2" (the demo piper_set_motor_max_acc_limit.py sets 500).
MAX_JOINT_SPEED_RAD_S = (3.0,) * 6
MAX_JOINT_ACC_RAD_S2 = (5.0,) * 6
SPEED_SETTING_MAX = 3000  # 0x474 max speed field, 0.001 rad/s
ACC_SETTING_MAX = 500  # 0x475 max acceleration field, 0.01 rad/s^2
# What the simulated arm answers to the firmware query: the SDK's GetPiperFirmwareVersion()
# takes 'S-V' and the 7 characters after it (versions named in the SDK: V1.5-2, V1.8-1).
FIRMWARE_TEXT = "S-V1.8-1"
CONTROL_MODES = frozenset((0x00, 0x01, 0x03, 0x04, 0x07))  # MotionCtrl_2's ctrl_mode values
MIT_MODES = frozenset((0x00, 0xAD, 0xFF))
SET = 0xAE  # "valid" marker of the 0x475 and 0x159 flag bytes


class Plant(Protocol):
    """What the follower drives: joint angles in rad, gripper opening in m, end pose in m/rad.
    A plant may also have `set_power(joints, gripper)` (motor power per joint and for the
    gripper; without it a power cut only freezes the servo targets) and `joint_velocities()`
    (rad/s; without it the feedback speeds are finite differences)."""

    def apply(self, joint_targets: np.ndarray, gripper_target: float) -> None: ...

    def step(self, dt: float) -> None: ...

    def joint_positions(self) -> np.ndarray: ...

    def gripper(self) -> float: ...

    def end_pose(self) -> Sequence[float]:
        """x, y, z (m), rx, ry, rz (rad, Euler 'sxyz'), at the instant of joint_positions()."""
        ...


class JointLimiter:
    """The controller's trajectory toward a joint target: each joint moves at most at its
    speed limit (max speed x speed percent) and its acceleration limit, and brakes so that
    it stops on the target. `step(target, dt)` returns the next servo reference."""

    def __init__(self, q0: Sequence[float], max_speed: Sequence[float],
                 max_acc: Sequence[float]):  # fmt: skip
        self.q = np.asarray(q0, dtype=float).copy()
        self.v = np.zeros(len(self.q))
        self.max_speed = np.asarray(max_speed, dtype=float).copy()
        self.max_acc = np.asarray(max_acc, dtype=float).copy()

    def hold(self, q: Sequence[float]) -> None:
        """Stand still at q (after a power cut or a quick stop)."""
        self.q = np.asarray(q, dtype=float).copy()
        self.v[:] = 0.0

    def step(self, target: np.ndarray, dt: float, speed_fraction: float) -> np.ndarray:
        # plain floats: six joints cost less this way than a dozen small numpy calls, and this
        # runs 200 times a second beside the physics
        frac = min(max(speed_fraction, 0.0), 1.0)
        q, v = self.q.tolist(), self.v.tolist()
        for j, (t, v_max, a) in enumerate(zip(target.tolist(), self.max_speed.tolist(),
                                              self.max_acc.tolist(), strict=True)):  # fmt: skip
            e = t - q[j]
            a = max(a, 1e-9)
            # the speed from which the joint can still stop at the target, capped by the
            # limit and by what reaches the target in this step
            v_goal = math.copysign(min(v_max * frac, math.sqrt(2 * a * abs(e)), abs(e) / dt), e)
            v[j] = min(max(v_goal, v[j] - a * dt), v[j] + a * dt)
            q[j] += v[j] * dt
        self.q, self.v = np.array(q), np.array(v)
        return self.q.copy()


def _int16(x: float) -> int:
    return int(min(max(round(x), -32768), 32767))


class PiperFollower:
    """A simulated follower arm on `bus`. start()/stop(), or use as a context manager."""

    def __init__(
        self,
        bus: can.BusABC,
        plant: Plant,
        rate_hz: float = 200.0,
        low_speed_every: int = 4,
        voltage_v: float = 24.0,
        temperature_c: int = 30,
    ):
        self.bus, self.plant = bus, plant
        self.period = 1.0 / rate_hz
        self.low_speed_every = low_speed_every
        self.voltage_dv = round(voltage_v * 10)
        self.temperature_c = temperature_c
        # arm state, as the real controller keeps it
        self.motors_enabled = [False] * 6
        self.gripper_enabled = False
        self.control_mode = 0
        self.move_mode = 0
        self.speed_percent = 0
        self.arm_status = 0
        self.estopped = False
        self.role: int | None = None
        self.angle_limits_rad = [tuple(lim) for lim in P.JOINT_LIMITS_RAD]
        q0 = np.asarray(plant.joint_positions(), dtype=float)
        self.joint_target = q0.copy()
        self.limiter = JointLimiter(q0, MAX_JOINT_SPEED_RAD_S, MAX_JOINT_ACC_RAD_S2)
        self.gripper_target = float(plant.gripper())
        self._pending_mdeg = [0] * 6
        # what the host did, for audits and tests
        self.received: collections.deque[can.Message] = collections.deque(maxlen=10_000)
        self.counts: collections.Counter[int] = collections.Counter()
        self.rejected_targets = 0
        self.refused: collections.Counter[int] = collections.Counter()  # frames refused, by id
        self.power_cuts: list[tuple[float, ...]] = []  # joint angles when power was cut
        self.error: BaseException | None = None
        self._feedback_on = threading.Event()
        self._feedback_on.set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._q_prev = q0.copy()
        self._tick = 0
        # Motor power as last given to the plant; None: as the plant was reset (holding), so
        # a simulated arm reset in a raised pose stays there until its first power cut.
        self._joint_power: list[bool] | None = None
        self._gripper_power: bool | None = None

    # -- life cycle -------------------------------------------------------------------------
    def start(self) -> PiperFollower:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="piper-follower", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> PiperFollower:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def pause_feedback(self) -> None:
        """Go silent (a pulled cable, as far as the host can tell); commands still arrive."""
        self._feedback_on.clear()

    def resume_feedback(self) -> None:
        self._feedback_on.set()

    # -- the loop ---------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            next_tick = time.monotonic()
            while not self._stop.is_set():
                wait = next_tick - time.monotonic()
                if wait > 0:
                    msg = self.bus.recv(timeout=wait)
                    if msg is not None:
                        self.handle(msg)
                    continue
                self.tick()
                next_tick += self.period
                if next_tick < time.monotonic() - self.period:  # fell behind: do not burst
                    next_tick = time.monotonic()
        except BaseException as e:  # noqa: BLE001 - kept for the test or simulator to report
            self.error = e

    def _send(self, msgs: Sequence[can.Message]) -> None:
        if self._feedback_on.is_set():
            for msg in msgs:
                self.bus.send(msg)

    def tick(self) -> None:
        """Advance the plant by one period and send one feedback group."""
        if all(self.motors_enabled) and not self.estopped:
            ref = self.limiter.step(self.joint_target, self.period, self.speed_percent / 100)
        else:  # unpowered joints go where gravity takes them; powered ones hold
            powered = self._joint_power if self._joint_power is not None else [True] * 6
            q_meas = np.asarray(self.plant.joint_positions(), dtype=float)
            hold = np.where(powered, self.limiter.q, q_meas)
            self.limiter.hold(hold)
            ref = hold
        self.plant.apply(ref, self.gripper_target)
        self.plant.step(self.period)
        q = np.asarray(self.plant.joint_positions(), dtype=float)
        velocities = getattr(self.plant, "joint_velocities", None)
        # the motors measure their speed; a finite difference over the period is the fallback
        # (in MuJoCo a period is 2 or 3 physics steps, so it would be off by up to 20 %)
        speeds = (q - self._q_prev) / self.period if velocities is None else velocities()
        self._q_prev = q.copy()
        self._send(self.feedback_frames(q, speeds, self._tick % self.low_speed_every == 0))
        self._tick += 1

    def feedback_frames(
        self, q: np.ndarray, speeds: np.ndarray, low_speed: bool
    ) -> list[can.Message]:
        moving = bool(np.max(np.abs(self.joint_target - q)) > MOVING_TOLERANCE_RAD)
        lo, hi = np.asarray(self.angle_limits_rad).T
        beyond = (q < lo - LIMIT_TOLERANCE_RAD) | (q > hi + LIMIT_TOLERANCE_RAD)
        error_code = sum(1 << (8 + j) for j in range(6) if beyond[j])
        status = ArmStatus(self.control_mode, self.arm_status, self.move_mode, 0, int(moving),
                           0, error_code)  # fmt: skip
        grip_bits = (1 << P.ENABLED_BIT if self.gripper_enabled else 0) | 1 << 7  # zeroed
        frames = [
            P.encode_status(status),
            *P.encode_end_pose_feedback(EndPose(*map(float, self.plant.end_pose()))),
            *P.encode_joint_feedback(P.rad_to_mdeg(q)),
            P.encode_gripper_feedback(
                GripperFeedback(round(self.plant.gripper() * P.UM_PER_M), 0, grip_bits)
            ),
        ]
        # High-speed position is written in milliradians (the vendor's unit is unclear); the
        # int16 speed field saturates rather than fail (an arm falling after a power cut).
        frames += [
            P.encode_motor_high_speed(
                MotorHighSpeed(j + 1, _int16(speeds[j] * 1000), 0, round(q[j] * 1000))
            )
            for j in range(6)
        ]
        if low_speed:
            frames += [
                P.encode_motor_low_speed(
                    MotorLowSpeed(
                        j + 1,
                        self.voltage_dv,
                        self.temperature_c,
                        self.temperature_c,
                        (1 << P.ENABLED_BIT) if self.motors_enabled[j] else 0,
                        0,
                    )
                )  # fmt: skip
                for j in range(6)
            ]
        return frames

    # -- commands ---------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> None:
        """Act on one frame from the bus (feedback from other arms is ignored)."""
        if msg.arbitration_id not in P.COMMAND_IDS:
            return
        try:
            cmd = P.decode(msg)
        except P.ProtocolError:
            cmd = None
        self.received.append(msg)
        self.counts[msg.arbitration_id] += 1
        if cmd is None or not self._dispatch(cmd):
            self.refused[msg.arbitration_id] += 1

    def _dispatch(self, cmd: P.Decoded) -> bool:
        """Carry out one command; False when the arm refuses it."""
        if isinstance(cmd, MotorEnable):
            return self._enable(cmd) is not False
        if isinstance(cmd, EStop):
            return self._estop(cmd)
        if isinstance(cmd, MotionControl):
            return self._motion_control(cmd)
        if isinstance(cmd, JointPair) and cmd.target:
            j = cmd.joints[0] - 1
            self._pending_mdeg[j : j + 2] = cmd.mdeg
            if cmd.joints == (5, 6):  # the last frame of the group
                return self._joint_targets(np.asarray(self._pending_mdeg) / P.MDEG_PER_RAD)
            return True
        if isinstance(cmd, GripperCommand):
            return self._gripper(cmd)
        if isinstance(cmd, LeaderFollower):
            if cmd.role not in (P.LEADER_ROLE, P.FOLLOWER_ROLE):
                return False
            self.role = cmd.role
            return True
        if isinstance(cmd, MotorLimitQuery):
            return self._answer_query(cmd)
        if isinstance(cmd, MotorLimits) and cmd.target:
            return self._set_limits(cmd)
        if isinstance(cmd, JointConfig):
            return self._joint_config(cmd)
        if isinstance(cmd, FirmwareFrame):
            if cmd.query:
                self._send(P.encode_firmware_text(FIRMWARE_TEXT))
            return cmd.query
        return False  # end-pose targets: not modelled

    def _motion_allowed(self) -> bool:
        return all(self.motors_enabled) and self.control_mode == 1 and not self.estopped

    def _set_power(self, joints: bool = True, gripper: bool = True) -> None:
        """Give the plant the motor power of the joints and/or the gripper as they are now."""
        if joints:
            self._joint_power = list(self.motors_enabled)
        if gripper:
            self._gripper_power = self.gripper_enabled
        set_power = getattr(self.plant, "set_power", None)
        if set_power is not None:
            set_power(self._joint_power if self._joint_power is not None else [True] * 6,
                      self._gripper_power is not False)  # fmt: skip

    def _cut_power(self) -> None:
        if any(self.motors_enabled):
            self.power_cuts.append(tuple(float(v) for v in self.plant.joint_positions()))
        self.motors_enabled = [False] * 6
        self.gripper_enabled = False
        self._set_power()

    def _enable(self, cmd: MotorEnable) -> bool:
        if not cmd.valid:
            return False
        every = cmd.motor in (P.ALL_MOTORS, P.ALL_MOTORS_AND_GRIPPER)
        motors = range(6) if every else [cmd.motor - 1]
        if cmd.enable:
            q = np.asarray(self.plant.joint_positions(), dtype=float)
            for m in motors:
                if not self.motors_enabled[m]:  # a motor switched on holds where it is
                    self.limiter.q[m], self.limiter.v[m] = q[m], 0.0
                    self.joint_target[m] = q[m]
                self.motors_enabled[m] = True
            if every:
                self.gripper_enabled = True
            self._set_power(gripper=every)
        elif every:
            self._cut_power()
        else:
            if self.motors_enabled[cmd.motor - 1]:
                self.power_cuts.append(tuple(float(v) for v in self.plant.joint_positions()))
            self.motors_enabled[cmd.motor - 1] = False
            self._set_power(gripper=False)
        return True

    def _estop(self, cmd: EStop) -> bool:
        if cmd.action == P.ESTOP_QUICK_STOP:
            self.estopped = True
            self.arm_status = 0x01
            self.joint_target = np.asarray(self.plant.joint_positions(), dtype=float).copy()
            self.limiter.hold(self.joint_target)
            self.plant.apply(self.joint_target, self.gripper_target)
        elif cmd.action == P.ESTOP_RESUME:
            self._cut_power()
            self.estopped = False
            self.arm_status = 0x00
            self.control_mode = 0
        elif cmd.action != P.ESTOP_NONE:
            return False
        return True

    def _motion_control(self, cmd: MotionControl) -> bool:
        valid = (cmd.control_mode in CONTROL_MODES and cmd.move_mode in P.MOVE_MODES
                 and 0 <= cmd.speed_percent <= 100 and cmd.mit_mode in MIT_MODES)  # fmt: skip
        if not valid:
            return False
        self.control_mode, self.move_mode = cmd.control_mode, cmd.move_mode
        self.speed_percent = cmd.speed_percent
        return True

    def _joint_targets(self, q: np.ndarray) -> bool:
        if not (self._motion_allowed() and self.move_mode == 1):
            return False
        lo, hi = np.asarray(self.angle_limits_rad).T
        if np.any(q < lo - LIMIT_TOLERANCE_RAD) or np.any(q > hi + LIMIT_TOLERANCE_RAD):
            self.arm_status = 0x04  # target over limit: the arm refuses the move
            self.rejected_targets += 1
            return False
        if self.arm_status == 0x04:
            self.arm_status = 0x00
        self.joint_target = q
        return True

    def _gripper(self, cmd: GripperCommand) -> bool:
        if cmd.control > 3 or cmd.set_zero not in (0, SET) or cmd.effort_mnm > 5000:
            return False
        self.gripper_enabled = cmd.enable
        self._set_power(joints=False)
        if cmd.enable and not self.estopped:
            self.gripper_target = min(max(cmd.width_m, 0.0), P.GRIPPER_MAX_M)
        return True

    def _answer_query(self, cmd: MotorLimitQuery) -> bool:
        if not 1 <= cmd.motor <= 6 or cmd.content not in (1, 2):
            return False
        j = cmd.motor - 1
        if cmd.content == 1:
            lo, hi = self.angle_limits_rad[j]
            msg = P.encode_motor_limits(MotorLimits(
                cmd.motor, round(math.degrees(hi) * 10), round(math.degrees(lo) * 10),
                round(self.limiter.max_speed[j] * 1000)))  # fmt: skip
        else:
            msg = P.encode_motor_max_acc(
                MotorMaxAcc(cmd.motor, round(self.limiter.max_acc[j] * 100))
            )
        self._send([msg])
        return True

    def _set_limits(self, cmd: MotorLimits) -> bool:
        if not 1 <= cmd.motor <= 6:
            return False
        j = cmd.motor - 1
        lo, hi = self.angle_limits_rad[j]
        if cmd.max_angle_ddeg != P.UNCHANGED:
            hi = math.radians(cmd.max_angle_ddeg / 10)
        if cmd.min_angle_ddeg != P.UNCHANGED:
            lo = math.radians(cmd.min_angle_ddeg / 10)
        hw_lo, hw_hi = P.JOINT_LIMITS_RAD[j]
        speed_ok = cmd.max_speed_mrad_s == P.UNCHANGED or cmd.max_speed_mrad_s <= SPEED_SETTING_MAX
        # the mechanical range bounds any setting (the SDK's joint table)
        if not (speed_ok and hw_lo - 1e-3 <= lo < hi <= hw_hi + 1e-3):
            return False
        self.angle_limits_rad[j] = (lo, hi)
        if cmd.max_speed_mrad_s != P.UNCHANGED:
            self.limiter.max_speed[j] = cmd.max_speed_mrad_s / 1000
        return True

    def _joint_config(self, cmd: JointConfig) -> bool:
        if not 1 <= cmd.joint <= 7 or any(
            f not in (0, SET) for f in (cmd.set_zero, cmd.acc_effective, cmd.clear_error)
        ):
            return False  # fmt: skip
        if cmd.set_zero == SET:
            return False  # re-zeroing an encoder: not modelled
        joints = range(6) if cmd.joint == 7 else [cmd.joint - 1]
        if cmd.acc_effective == SET and cmd.max_acc_crad_s2 != P.UNCHANGED:
            if cmd.max_acc_crad_s2 > ACC_SETTING_MAX:
                return False
            for j in joints:
                self.limiter.max_acc[j] = cmd.max_acc_crad_s2 / 100
        if cmd.clear_error == SET and self.arm_status == 0x04:
            self.arm_status = 0x00
        return True
