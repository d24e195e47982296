"""The AgileX PiPER CAN protocol: every frame fomtool sends or reads, as plain functions.

Facts from the vendor SDK piper_sdk 0.6.2 (see docs/robot-io.md): classic CAN at
1 Mbit/s, 11-bit ids, DLC 8, every multi-byte field big-endian, unused bytes 0. Angles travel
in 0.001 degree, lengths in 0.001 mm (= 1 micrometre). Each frame kind has a frozen dataclass
holding the raw integers the wire carries, with SI properties (rad, m, N m, A, V) beside them;
`decode(msg)` turns any known frame into its dataclass, the `encode_*` functions go the other
way (commands for the host, feedback for the simulated arm and the tests).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import can

from fomtool.errors import FomtoolError

MDEG_PER_RAD = 180_000.0 / math.pi  # angles on the wire: 0.001 degree
UM_PER_M = 1_000_000.0  # lengths on the wire: 0.001 mm

# -- frame ids ---------------------------------------------------------------------------------
ESTOP_ID = 0x150
MOTION_CONTROL_ID = 0x151
END_POSE_TARGET_IDS = (0x152, 0x153, 0x154)
JOINT_TARGET_IDS = (0x155, 0x156, 0x157)
GRIPPER_TARGET_ID = 0x159
LEADER_FOLLOWER_ID = 0x470
MOTOR_ENABLE_ID = 0x471
# Parameter queries and settings (piper_sdk 0.6.2 msg_v2/can_id.py); ConnectPort() sends the
# 0x472 and 0x4AF queries by default (PiperInit).
MOTOR_LIMIT_QUERY_ID = 0x472  # B0 motor 1-6, B1 1 = angle limits / max speed, 2 = max accel
MOTOR_LIMIT_FEEDBACK_ID = 0x473  # answer to 0x472 B1 = 1
MOTOR_LIMIT_SET_ID = 0x474
JOINT_CONFIG_ID = 0x475
MOTOR_ACC_FEEDBACK_ID = 0x47C  # answer to 0x472 B1 = 2
FIRMWARE_ID = 0x4AF  # query (B0 = 1) and the answer (ASCII text), on one id

STATUS_ID = 0x2A1
END_POSE_IDS = (0x2A2, 0x2A3, 0x2A4)
JOINT_FEEDBACK_IDS = (0x2A5, 0x2A6, 0x2A7)
GRIPPER_FEEDBACK_ID = 0x2A8
MOTOR_HIGH_SPEED_IDS = tuple(range(0x251, 0x257))  # joint = id - 0x250
MOTOR_LOW_SPEED_IDS = tuple(range(0x261, 0x267))  # joint = id - 0x260

FEEDBACK_IDS = frozenset(
    (
        STATUS_ID,
        *END_POSE_IDS,
        *JOINT_FEEDBACK_IDS,
        GRIPPER_FEEDBACK_ID,
        *MOTOR_HIGH_SPEED_IDS,
        *MOTOR_LOW_SPEED_IDS,
    )
)
# What a leader (teaching input) arm puts on the bus: the demonstrated action.
LEADER_CONTROL_IDS = frozenset((MOTION_CONTROL_ID, *JOINT_TARGET_IDS, GRIPPER_TARGET_ID))
COMMAND_IDS = frozenset(
    (ESTOP_ID, *END_POSE_TARGET_IDS, LEADER_FOLLOWER_ID, MOTOR_ENABLE_ID, *LEADER_CONTROL_IDS,
     MOTOR_LIMIT_QUERY_ID, MOTOR_LIMIT_SET_ID, JOINT_CONFIG_ID, FIRMWARE_ID)
)  # fmt: skip

# -- limits ------------------------------------------------------------------------------------
JOINT_LIMITS_DEG = ((-150.0, 150.0), (0.0, 180.0), (-170.0, 0.0), (-100.0, 100.0), (-70.0, 70.0),
                    (-120.0, 120.0))  # fmt: skip
JOINT_LIMITS_RAD = tuple((math.radians(lo), math.radians(hi)) for lo, hi in JOINT_LIMITS_DEG)
GRIPPER_MAX_M = 0.070
GRIPPER_EFFORT_MAX_NM = 5.0

# -- enumerations, as text ---------------------------------------------------------------------
CONTROL_MODES = {0: "standby", 1: "CAN", 2: "teach", 3: "ethernet", 4: "wifi", 5: "remote",
                 6: "linkage teach input", 7: "offline trajectory"}  # fmt: skip
ARM_STATUSES = {
    0x00: "normal",
    0x01: "e-stop",
    0x02: "no solution",
    0x03: "singularity",
    0x04: "target over limit",
    0x05: "joint communication error",
    0x06: "joint brake not released",
    0x07: "collision",
    0x08: "drag overspeed",
    0x09: "joint status error",
    0x0A: "other error",
    0x0B: "teach record",
    0x0C: "teach execute",
    0x0D: "teach pause",
    0x0E: "main controller over-temperature",
    0x0F: "release resistor over-temperature",
}
MOVE_MODES = {0: "MOVE P", 1: "MOVE J", 2: "MOVE L", 3: "MOVE C", 4: "MOVE MIT", 5: "MOVE CPV"}
TEACH_STATES = {0: "off", 1: "recording", 2: "recording stopped", 3: "executing", 4: "paused",
                5: "resumed", 6: "terminated", 7: "moving to start"}  # fmt: skip
ESTOP_ACTIONS = {0: "none", 1: "quick stop", 2: "resume (cuts motor power)"}
MOTOR_STATUS_BITS = ("supply voltage low", "motor over-temperature", "driver over-current",
                     "driver over-temperature", "collision protection", "driver error",
                     "enabled", "stall protection")  # fmt: skip
GRIPPER_STATUS_BITS = ("supply voltage low", "motor over-temperature", "driver over-current",
                       "driver over-temperature", "sensor error", "driver error", "enabled",
                       "zeroed")  # fmt: skip
ENABLED_BIT = 6  # in MOTOR_STATUS_BITS and GRIPPER_STATUS_BITS
# Arm statuses after which the host must not keep commanding motion.
FAULT_STATUSES = frozenset((0x01, 0x05, 0x06, 0x07, 0x08, 0x09, 0x0A, 0x0E, 0x0F))

# Nominal torque per ampere, from the SDK (joints 1-3 and 4-6 have different motors).
TORQUE_PER_AMP = (1.18125, 1.18125, 1.18125, 0.95844, 0.95844, 0.95844)

ESTOP_NONE, ESTOP_QUICK_STOP, ESTOP_RESUME = 0, 1, 2
LEADER_ROLE, FOLLOWER_ROLE = 0xFA, 0xFC
# 0x471 B0: 1-6 one joint. The SDK's byte table (msg_v2/transmit/arm_motor_enable_disable.py)
# calls 7 the gripper and 0xFF all motors with the gripper; its EnablePiper() sends 7 and waits
# for all six joints to report enabled, so the firmware takes 7 as "all" as well.
ALL_MOTORS = 7
ALL_MOTORS_AND_GRIPPER = 0xFF
ENABLE_FLAG, DISABLE_FLAG = 0x02, 0x01
UNCHANGED = 0x7FFF  # 0x474 / 0x475 fields: "invalid value", keep the current setting


class ProtocolError(FomtoolError):
    """A frame with a PiPER id whose payload cannot be what that id carries."""


# ---------------------------------------------------------------------------------------------
# Typed frames: feedback, arm to host


@dataclass(frozen=True)
class ArmStatus:
    """0x2A1: modes, arm status and the error-code bits."""

    control_mode: int
    arm_status: int
    move_mode: int
    teach_state: int
    motion_status: int  # 0 target reached, 1 moving
    trajectory_index: int
    error_code: int  # u16: bits 8-13 joint 1-6 angle limit, bits 0-5 joint 1-6 comm error

    @property
    def moving(self) -> bool:
        return self.motion_status == 1

    @property
    def fault(self) -> bool:
        return self.arm_status in FAULT_STATUSES or bool(self.error_code & 0x3F)

    @property
    def angle_limit_joints(self) -> tuple[int, ...]:
        return tuple(j for j in range(1, 7) if self.error_code >> (7 + j) & 1)

    @property
    def comm_error_joints(self) -> tuple[int, ...]:
        return tuple(j for j in range(1, 7) if self.error_code >> (j - 1) & 1)

    def describe(self) -> str:
        return describe_status(self)


@dataclass(frozen=True)
class EndPose:
    """The end-effector pose in SI units: position in m, Euler angles 'sxyz' in rad."""

    x_m: float
    y_m: float
    z_m: float
    rx_rad: float
    ry_rad: float
    rz_rad: float

    def as_tuple(self) -> tuple[float, float, float, float, float, float]:
        return (self.x_m, self.y_m, self.z_m, self.rx_rad, self.ry_rad, self.rz_rad)


END_POSE_FIELDS = (("x", "y"), ("z", "rx"), ("ry", "rz"))


@dataclass(frozen=True)
class EndPosePart:
    """One of the three end-pose frames (feedback 0x2A2-0x2A4 or target 0x152-0x154): two
    fields, raw in 0.001 mm (x, y, z) or 0.001 deg (rx, ry, rz)."""

    fields: tuple[str, str]
    raw: tuple[int, int]
    target: bool  # True for the command frames 0x152-0x154

    @property
    def si(self) -> tuple[float, float]:
        """The two values in m or rad."""
        return tuple(  # type: ignore[return-value]
            r / UM_PER_M if f in ("x", "y", "z") else r / MDEG_PER_RAD
            for f, r in zip(self.fields, self.raw, strict=True)
        )


@dataclass(frozen=True)
class JointPair:
    """One of the three joint frames (feedback 0x2A5-0x2A7 or target 0x155-0x157): two
    joints, raw in 0.001 deg."""

    joints: tuple[int, int]  # 1-based joint numbers: (1, 2), (3, 4) or (5, 6)
    mdeg: tuple[int, int]
    target: bool  # True for the command frames 0x155-0x157

    @property
    def rad(self) -> tuple[float, float]:
        return (self.mdeg[0] / MDEG_PER_RAD, self.mdeg[1] / MDEG_PER_RAD)


@dataclass(frozen=True)
class GripperFeedback:
    """0x2A8: stroke (0.001 mm), effort (0.001 N m) and driver status bits."""

    stroke_um: int
    effort_mnm: int
    status_bits: int

    @property
    def width_m(self) -> float:
        return self.stroke_um / UM_PER_M

    @property
    def effort_nm(self) -> float:
        return self.effort_mnm / 1000.0

    @property
    def enabled(self) -> bool:
        return bool(self.status_bits >> ENABLED_BIT & 1)

    @property
    def zeroed(self) -> bool:
        return bool(self.status_bits >> 7 & 1)

    def describe(self) -> str:
        return describe_bits(self.status_bits, GRIPPER_STATUS_BITS)


@dataclass(frozen=True)
class MotorHighSpeed:
    """0x251-0x256: one joint motor's speed, current and position, fast (~200 Hz)."""

    motor: int  # 1-6
    speed_mrad_s: int  # 0.001 rad/s
    current_ma: int  # 0.001 A
    position_raw: int  # the SDK documents the unit as "rad" on an int32; kept raw

    @property
    def speed_rad_s(self) -> float:
        return self.speed_mrad_s / 1000.0

    @property
    def current_a(self) -> float:
        return self.current_ma / 1000.0

    @property
    def effort_nm(self) -> float:
        """Torque estimate the SDK uses: current times a per-motor constant."""
        return self.current_a * TORQUE_PER_AMP[self.motor - 1]


@dataclass(frozen=True)
class MotorLowSpeed:
    """0x261-0x266: one joint driver's voltage, temperatures, status bits and bus current."""

    motor: int  # 1-6
    voltage_dv: int  # 0.1 V
    driver_temp_c: int
    motor_temp_c: int
    status_bits: int
    bus_current_ma: int  # 0.001 A

    @property
    def voltage_v(self) -> float:
        return self.voltage_dv / 10.0

    @property
    def bus_current_a(self) -> float:
        return self.bus_current_ma / 1000.0

    @property
    def enabled(self) -> bool:
        return bool(self.status_bits >> ENABLED_BIT & 1)

    @property
    def collision_protection(self) -> bool:
        return bool(self.status_bits >> 4 & 1)

    @property
    def stalled(self) -> bool:
        return bool(self.status_bits >> 7 & 1)

    def describe(self) -> str:
        return describe_bits(self.status_bits, MOTOR_STATUS_BITS)


# ---------------------------------------------------------------------------------------------
# Typed frames: commands, host (or leader arm) to arm


@dataclass(frozen=True)
class EStop:
    """0x150: quick stop (1) or resume/reset (2, cuts motor power at once)."""

    action: int
    trajectory_control: int = 0
    drag_teach: int = 0


@dataclass(frozen=True)
class MotionControl:
    """0x151: control mode, move mode and speed percent."""

    control_mode: int
    move_mode: int
    speed_percent: int
    mit_mode: int = 0  # 0x00 position-velocity, 0xAD high-follow, 0xFF invalid
    dwell_s: int = 0
    mounting: int = 0


@dataclass(frozen=True)
class GripperCommand:
    """0x159: stroke target (0.001 mm), effort (0.001 N m, u16), enable/clear code, set zero."""

    stroke_um: int
    effort_mnm: int
    control: int  # 0 disable, 1 enable, 2 disable + clear errors, 3 enable + clear errors
    set_zero: int = 0  # 0 or 0xAE

    @property
    def width_m(self) -> float:
        return self.stroke_um / UM_PER_M

    @property
    def effort_nm(self) -> float:
        return self.effort_mnm / 1000.0

    @property
    def enable(self) -> bool:
        return self.control in (1, 3)


@dataclass(frozen=True)
class LeaderFollower:
    """0x470: make this arm the leader (teaching input, 0xFA) or the follower (0xFC)."""

    role: int
    feedback_id_offset: int = 0
    control_id_offset: int = 0
    linkage_id_offset: int = 0

    @property
    def leader(self) -> bool:
        return self.role == LEADER_ROLE


@dataclass(frozen=True)
class MotorEnable:
    """0x471: enable or disable one motor (1-6) or all (7 or 0xFF)."""

    motor: int
    enable: bool
    # raw B1 as decoded: 0x02 enable, 0x01 disable, anything else is invalid (None: from enable)
    flag: int | None = field(default=None, compare=False)

    @property
    def valid(self) -> bool:
        flag = self.flag
        if flag is None:
            flag = ENABLE_FLAG if self.enable else DISABLE_FLAG
        return flag in (ENABLE_FLAG, DISABLE_FLAG) and (
            1 <= self.motor <= 6 or self.motor in (ALL_MOTORS, ALL_MOTORS_AND_GRIPPER)
        )


@dataclass(frozen=True)
class MotorLimitQuery:
    """0x472: ask for one motor's angle limits and max speed (content 1, answered on 0x473) or
    its max acceleration (content 2, answered on 0x47C)."""

    motor: int
    content: int


@dataclass(frozen=True)
class MotorLimits:
    """0x473 (feedback) and 0x474 (setting): angle limits in 0.1 deg (int16), max joint speed
    in 0.001 rad/s (u16, 0-3000). In a setting 0x7FFF means "unchanged"."""

    motor: int
    max_angle_ddeg: int
    min_angle_ddeg: int
    max_speed_mrad_s: int
    target: bool = False  # True for the setting frame 0x474

    @property
    def max_speed_rad_s(self) -> float:
        return self.max_speed_mrad_s / 1000.0


@dataclass(frozen=True)
class MotorMaxAcc:
    """0x47C: one motor's max acceleration in 0.01 rad/s^2 (u16, 0-500)."""

    motor: int
    max_acc_crad_s2: int

    @property
    def max_acc_rad_s2(self) -> float:
        return self.max_acc_crad_s2 / 100.0


@dataclass(frozen=True)
class JointConfig:
    """0x475: per joint (1-6, 7 = all): set zero (0xAE), make max_acc effective (0xAE), the
    max acceleration in 0.01 rad/s^2 (0-500, 0x7FFF unchanged), clear errors (0xAE)."""

    joint: int
    set_zero: int
    acc_effective: int
    max_acc_crad_s2: int
    clear_error: int


@dataclass(frozen=True)
class FirmwareFrame:
    """0x4AF: the host's firmware query (B0 = 1) or a piece of the arm's ASCII answer, which
    the SDK concatenates and searches for 'S-V' plus 8 characters."""

    data: bytes

    @property
    def query(self) -> bool:
        return len(self.data) > 0 and self.data[0] == 0x01


Decoded = (ArmStatus | EndPosePart | JointPair | GripperFeedback | MotorHighSpeed | MotorLowSpeed
           | EStop | MotionControl | GripperCommand | LeaderFollower | MotorEnable
           | MotorLimitQuery | MotorLimits | MotorMaxAcc | JointConfig | FirmwareFrame)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Readable text


def describe_bits(bits: int, names: Sequence[str]) -> str:
    """Names of the set bits, comma separated ("none" when no bit is set)."""
    on = [name for i, name in enumerate(names) if bits >> i & 1]
    return ", ".join(on) if on else "none"


def describe_error_bits(error_code: int) -> str:
    """The 0x2A1 error code as text: 'joint 1 angle limit, joint 2 communication error'."""
    parts = [f"joint {j} angle limit" for j in range(1, 7) if error_code >> (7 + j) & 1]
    parts += [f"joint {j} communication error" for j in range(1, 7) if error_code >> (j - 1) & 1]
    return ", ".join(parts) if parts else "none"


def describe_status(status: ArmStatus) -> str:
    """One line: 'control CAN, MOVE J, status normal, moving, errors: none'."""

    def name(table: dict[int, str], value: int) -> str:
        return table.get(value, f"unknown 0x{value:02x}")

    return (
        f"control {name(CONTROL_MODES, status.control_mode)}, "
        f"{name(MOVE_MODES, status.move_mode)}, "
        f"status {name(ARM_STATUSES, status.arm_status)}, "
        f"{'moving' if status.moving else 'at target'}, "
        f"teach {name(TEACH_STATES, status.teach_state)}, "
        f"errors: {describe_error_bits(status.error_code)}"
    )


# ---------------------------------------------------------------------------------------------
# Encoding


def _message(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(
        arbitration_id=arbitration_id, data=data.ljust(8, b"\0"), is_extended_id=False, dlc=8
    )


def _pack(fmt: str, *values: int, what: str) -> bytes:
    try:
        return struct.pack(fmt, *values)
    except struct.error:
        raise FomtoolError(f"{what}: value out of range for the CAN field ({values})") from None


def _check(value: int, lo: int, hi: int, what: str) -> int:
    if not lo <= value <= hi:
        raise FomtoolError(f"{what} must be in {lo}..{hi}, got {value}")
    return value


def rad_to_mdeg(q_rad: Sequence[float]) -> list[int]:
    """Joint angles in rad to the wire's 0.001 degree (rounded)."""
    return [round(q * MDEG_PER_RAD) for q in q_rad]


def _six(values: Sequence[int], what: str) -> list[int]:
    values = [int(v) for v in values]
    if len(values) != 6:
        raise FomtoolError(f"{what}: expected 6 joint values, got {len(values)}")
    return values


def _joint_frames(ids: Sequence[int], q_mdeg: Sequence[int], what: str) -> list[can.Message]:
    q = _six(q_mdeg, what)
    return [_message(i, _pack(">ii", q[2 * k], q[2 * k + 1], what=what)) for k, i in enumerate(ids)]


def encode_joint_targets(q_mdeg: Sequence[int]) -> list[can.Message]:
    """0x155-0x157: six joint targets in 0.001 deg (needs MOVE J)."""
    return _joint_frames(JOINT_TARGET_IDS, q_mdeg, "joint targets")


def encode_joint_feedback(q_mdeg: Sequence[int]) -> list[can.Message]:
    """0x2A5-0x2A7: six measured joint angles in 0.001 deg."""
    return _joint_frames(JOINT_FEEDBACK_IDS, q_mdeg, "joint feedback")


def _pose_raw(pose: EndPose) -> list[int]:
    pos = [round(v * UM_PER_M) for v in (pose.x_m, pose.y_m, pose.z_m)]
    ang = [round(v * MDEG_PER_RAD) for v in (pose.rx_rad, pose.ry_rad, pose.rz_rad)]
    return [*pos, *ang]


def _pose_frames(ids: Sequence[int], pose: EndPose, what: str) -> list[can.Message]:
    r = _pose_raw(pose)  # x, y, z, rx, ry, rz
    pairs = ((r[0], r[1]), (r[2], r[3]), (r[4], r[5]))
    return [_message(i, _pack(">ii", *p, what=what)) for i, p in zip(ids, pairs, strict=True)]


def encode_end_pose(pose: EndPose) -> list[can.Message]:
    """0x152-0x154: an end-pose target (needs MOVE P or MOVE L)."""
    return _pose_frames(END_POSE_TARGET_IDS, pose, "end-pose target")


def encode_end_pose_feedback(pose: EndPose) -> list[can.Message]:
    """0x2A2-0x2A4: the measured end pose."""
    return _pose_frames(END_POSE_IDS, pose, "end-pose feedback")


def encode_motion_control(
    control_mode: int = 1,
    move_mode: int = 1,
    speed_percent: int = 30,
    mit_mode: int = 0,
    dwell_s: int = 0,
    mounting: int = 0,
) -> can.Message:
    """0x151: the defaults are CAN control, MOVE J, 30 % speed."""
    _check(speed_percent, 0, 100, "speed percent")
    data = _pack(">6B", control_mode, move_mode, speed_percent, mit_mode, dwell_s, mounting,
                 what="motion control")  # fmt: skip
    return _message(MOTION_CONTROL_ID, data)


def encode_gripper(
    width_m: float,
    effort_nm: float = 1.0,
    enable: bool = True,
    clear_errors: bool = False,
    set_zero: bool = False,
) -> can.Message:
    """0x159: gripper opening in m (0..0.07), effort in N m (0..5)."""
    stroke_um = round(width_m * UM_PER_M)
    effort_mnm = _check(round(effort_nm * 1000), 0, 5000, "gripper effort (0.001 N m)")
    control = (1 if enable else 0) + (2 if clear_errors else 0)
    data = _pack(">iHBB", stroke_um, effort_mnm, control, 0xAE if set_zero else 0,
                 what="gripper")  # fmt: skip
    return _message(GRIPPER_TARGET_ID, data)


def encode_enable(motor: int = ALL_MOTORS, enable: bool = True) -> can.Message:
    """0x471: enable (or disable) motor 1-6, or all of them with motor=7 (or 0xFF)."""
    if motor != ALL_MOTORS_AND_GRIPPER:
        _check(motor, 1, 7, "motor")
    return _message(MOTOR_ENABLE_ID, bytes((motor, ENABLE_FLAG if enable else DISABLE_FLAG)))


def encode_motor_limit_query(motor: int, content: int = 1) -> can.Message:
    """0x472: content 1 = angle limits and max speed (answer 0x473), 2 = max accel (0x47C)."""
    _check(motor, 1, 6, "motor")
    _check(content, 1, 2, "query content")
    return _message(MOTOR_LIMIT_QUERY_ID, bytes((motor, content)))


def encode_motor_limits(m: MotorLimits) -> can.Message:
    """0x473 (the arm's answer) or, with m.target, the setting 0x474."""
    data = _pack(">BhhH", m.motor, m.max_angle_ddeg, m.min_angle_ddeg, m.max_speed_mrad_s,
                 what="motor limits")  # fmt: skip
    return _message(MOTOR_LIMIT_SET_ID if m.target else MOTOR_LIMIT_FEEDBACK_ID, data)


def encode_motor_max_acc(m: MotorMaxAcc) -> can.Message:
    """0x47C: the arm's answer to an acceleration query."""
    data = _pack(">BH", m.motor, m.max_acc_crad_s2, what="motor max acceleration")
    return _message(MOTOR_ACC_FEEDBACK_ID, data)


def encode_joint_config(c: JointConfig) -> can.Message:
    """0x475."""
    data = _pack(">BBBHB", c.joint, c.set_zero, c.acc_effective, c.max_acc_crad_s2,
                 c.clear_error, what="joint config")  # fmt: skip
    return _message(JOINT_CONFIG_ID, data)


def encode_firmware_query() -> can.Message:
    """0x4AF B0 = 1, as the SDK's SearchPiperFirmwareVersion() sends it."""
    return _message(FIRMWARE_ID, b"\x01")


def encode_firmware_text(text: str) -> list[can.Message]:
    """0x4AF: the arm's ASCII answer in 8-byte pieces."""
    raw = text.encode("ascii")
    return [_message(FIRMWARE_ID, raw[i : i + 8]) for i in range(0, len(raw), 8)]


def encode_estop(
    action: int = ESTOP_QUICK_STOP, trajectory_control: int = 0, drag_teach: int = 0
) -> can.Message:
    """0x150: 1 = quick stop (the arm sinks under damping); 2 = resume, which cuts power."""
    _check(action, 0, 2, "e-stop action")
    return _message(ESTOP_ID, _pack(">3B", action, trajectory_control, drag_teach, what="e-stop"))


def encode_leader_follower(
    leader: bool,
    feedback_id_offset: int = 0,
    control_id_offset: int = 0,
    linkage_id_offset: int = 0,
) -> can.Message:
    """0x470: configure an arm as the leader (teaching input) or the follower."""
    role = LEADER_ROLE if leader else FOLLOWER_ROLE
    data = _pack(">4B", role, feedback_id_offset, control_id_offset, linkage_id_offset,
                 what="leader/follower")  # fmt: skip
    return _message(LEADER_FOLLOWER_ID, data)


def encode_status(status: ArmStatus) -> can.Message:
    """0x2A1."""
    s = status
    data = _pack(">6BH", s.control_mode, s.arm_status, s.move_mode, s.teach_state,
                 s.motion_status, s.trajectory_index, s.error_code, what="status")  # fmt: skip
    return _message(STATUS_ID, data)


def encode_gripper_feedback(g: GripperFeedback) -> can.Message:
    """0x2A8."""
    data = _pack(">ihB", g.stroke_um, g.effort_mnm, g.status_bits, what="gripper feedback")
    return _message(GRIPPER_FEEDBACK_ID, data)


def encode_motor_high_speed(m: MotorHighSpeed) -> can.Message:
    """0x251-0x256."""
    _check(m.motor, 1, 6, "motor")
    data = _pack(">hhi", m.speed_mrad_s, m.current_ma, m.position_raw, what="motor high speed")
    return _message(MOTOR_HIGH_SPEED_IDS[m.motor - 1], data)


def encode_motor_low_speed(m: MotorLowSpeed) -> can.Message:
    """0x261-0x266."""
    _check(m.motor, 1, 6, "motor")
    data = _pack(">HhbBH", m.voltage_dv, m.driver_temp_c, m.motor_temp_c, m.status_bits,
                 m.bus_current_ma, what="motor low speed")  # fmt: skip
    return _message(MOTOR_LOW_SPEED_IDS[m.motor - 1], data)


# ---------------------------------------------------------------------------------------------
# Decoding

_STATUS = struct.Struct(">6BH")
_PAIR = struct.Struct(">ii")
_GRIPPER_FB = struct.Struct(">ihB")
_GRIPPER_CMD = struct.Struct(">iHBB")
_HIGH = struct.Struct(">hhi")
_LOW = struct.Struct(">HhbBH")
_LIMITS = struct.Struct(">BhhH")
_ACC = struct.Struct(">BH")
_JOINT_CONFIG = struct.Struct(">BBBHB")


def _pose_part(index: int, target: bool) -> Callable[[bytes], EndPosePart]:
    return lambda d: EndPosePart(END_POSE_FIELDS[index], _PAIR.unpack_from(d), target)


def _joint_pair(index: int, target: bool) -> Callable[[bytes], JointPair]:
    joints = (2 * index + 1, 2 * index + 2)
    return lambda d: JointPair(joints, _PAIR.unpack_from(d), target)


def _high(motor: int) -> Callable[[bytes], MotorHighSpeed]:
    return lambda d: MotorHighSpeed(motor, *_HIGH.unpack_from(d))


def _low(motor: int) -> Callable[[bytes], MotorLowSpeed]:
    return lambda d: MotorLowSpeed(motor, *_LOW.unpack_from(d))


# (payload bytes needed, decoder) per id
_DECODERS: dict[int, tuple[int, Callable[[bytearray], Decoded]]] = {
    STATUS_ID: (8, lambda d: ArmStatus(*_STATUS.unpack_from(d))),
    GRIPPER_FEEDBACK_ID: (7, lambda d: GripperFeedback(*_GRIPPER_FB.unpack_from(d))),
    ESTOP_ID: (3, lambda d: EStop(d[0], d[1], d[2])),
    MOTION_CONTROL_ID: (6, lambda d: MotionControl(d[0], d[1], d[2], d[3], d[4], d[5])),
    GRIPPER_TARGET_ID: (8, lambda d: GripperCommand(*_GRIPPER_CMD.unpack_from(d))),
    LEADER_FOLLOWER_ID: (4, lambda d: LeaderFollower(d[0], d[1], d[2], d[3])),
    MOTOR_ENABLE_ID: (2, lambda d: MotorEnable(d[0], d[1] == ENABLE_FLAG, d[1])),
    MOTOR_LIMIT_QUERY_ID: (2, lambda d: MotorLimitQuery(d[0], d[1])),
    MOTOR_LIMIT_FEEDBACK_ID: (7, lambda d: MotorLimits(*_LIMITS.unpack_from(d))),
    MOTOR_LIMIT_SET_ID: (7, lambda d: MotorLimits(*_LIMITS.unpack_from(d), target=True)),
    MOTOR_ACC_FEEDBACK_ID: (3, lambda d: MotorMaxAcc(*_ACC.unpack_from(d))),
    JOINT_CONFIG_ID: (6, lambda d: JointConfig(*_JOINT_CONFIG.unpack_from(d))),
    FIRMWARE_ID: (0, lambda d: FirmwareFrame(bytes(d))),
}
for _k in range(3):
    _DECODERS[END_POSE_IDS[_k]] = (8, _pose_part(_k, False))
    _DECODERS[END_POSE_TARGET_IDS[_k]] = (8, _pose_part(_k, True))
    _DECODERS[JOINT_FEEDBACK_IDS[_k]] = (8, _joint_pair(_k, False))
    _DECODERS[JOINT_TARGET_IDS[_k]] = (8, _joint_pair(_k, True))
for _k in range(6):
    _DECODERS[MOTOR_HIGH_SPEED_IDS[_k]] = (8, _high(_k + 1))
    _DECODERS[MOTOR_LOW_SPEED_IDS[_k]] = (8, _low(_k + 1))


def decode(msg: can.Message) -> Decoded | None:
    """The typed content of one PiPER frame; None for ids this protocol does not define
    (other devices, or PiPER frames fomtool does not use). A known id with too short a
    payload raises ProtocolError."""
    if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
        return None
    entry = _DECODERS.get(msg.arbitration_id)
    if entry is None:
        return None
    need, fn = entry
    if len(msg.data) < need:
        raise ProtocolError(
            f"CAN frame 0x{msg.arbitration_id:03x} carries {len(msg.data)} bytes, needs {need}"
        )
    return fn(msg.data)
