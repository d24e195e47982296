"""The arm side of the PiPER protocol, for a simulated arm: `PiperFollower(bus, plant)` answers
on a CAN bus the way the real follower arm does, so the host driver cannot tell the difference.

It accepts enable/disable (0x471), quick stop and resume (0x150), motion control (0x151),
joint targets (0x155-0x157) and gripper commands (0x159), and sends the feedback groups
(0x2A1-0x2A8, 0x251-0x256 every tick, 0x261-0x266 every `low_speed_every` ticks) from the
plant's state at `rate_hz`. Like the arm it ignores motion unless all six motors are enabled,
control is CAN and move mode is J, and it rejects a joint target beyond the limits (status
"target over limit"). Not modelled: end-pose targets (no inverse kinematics here), speed
percent, gripper force (effort feedback is 0), real currents and temperatures.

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
    GripperCommand,
    GripperFeedback,
    JointPair,
    LeaderFollower,
    MotionControl,
    MotorEnable,
    MotorHighSpeed,
    MotorLowSpeed,
)

MOVING_TOLERANCE_RAD = math.radians(0.1)  # farther than this from the target = "moving"
LIMIT_TOLERANCE_RAD = 1e-3 / P.MDEG_PER_RAD * 2  # two wire units of rounding


class Plant(Protocol):
    """What the follower drives: joint angles in rad, gripper opening in m, end pose in m/rad."""

    def apply(self, joint_targets: np.ndarray, gripper_target: float) -> None: ...

    def step(self, dt: float) -> None: ...

    def joint_positions(self) -> np.ndarray: ...

    def gripper(self) -> float: ...

    def end_pose(self) -> Sequence[float]:
        """x, y, z (m), rx, ry, rz (rad, Euler 'sxyz')."""
        ...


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
        self.joint_target = np.asarray(plant.joint_positions(), dtype=float).copy()
        self.gripper_target = float(plant.gripper())
        self._pending_mdeg = [0] * 6
        # what the host did, for audits and tests
        self.received: collections.deque[can.Message] = collections.deque(maxlen=10_000)
        self.counts: collections.Counter[int] = collections.Counter()
        self.rejected_targets = 0
        self.power_cuts: list[tuple[float, ...]] = []  # joint angles when power was cut
        self.error: BaseException | None = None
        self._feedback_on = threading.Event()
        self._feedback_on.set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._q_prev = self.joint_target.copy()
        self._tick = 0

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

    def tick(self) -> None:
        """Advance the plant by one period and send one feedback group."""
        self.plant.step(self.period)
        q = np.asarray(self.plant.joint_positions(), dtype=float)
        speeds = (q - self._q_prev) / self.period
        self._q_prev = q.copy()
        if self._feedback_on.is_set():
            for msg in self.feedback_frames(q, speeds, self._tick % self.low_speed_every == 0):
                self.bus.send(msg)
        self._tick += 1

    def feedback_frames(
        self, q: np.ndarray, speeds: np.ndarray, low_speed: bool
    ) -> list[can.Message]:
        moving = bool(np.max(np.abs(self.joint_target - q)) > MOVING_TOLERANCE_RAD)
        lo, hi = np.asarray(P.JOINT_LIMITS_RAD).T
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
        # High-speed position is written in milliradians (the vendor's unit is unclear).
        frames += [
            P.encode_motor_high_speed(
                MotorHighSpeed(j + 1, round(speeds[j] * 1000), 0, round(q[j] * 1000))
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
            return
        self.received.append(msg)
        self.counts[msg.arbitration_id] += 1
        if isinstance(cmd, MotorEnable):
            self._enable(cmd)
        elif isinstance(cmd, EStop):
            self._estop(cmd)
        elif isinstance(cmd, MotionControl):
            self.control_mode, self.move_mode = cmd.control_mode, cmd.move_mode
            self.speed_percent = cmd.speed_percent
        elif isinstance(cmd, JointPair) and cmd.target:
            j = cmd.joints[0] - 1
            self._pending_mdeg[j : j + 2] = cmd.mdeg
            if cmd.joints == (5, 6):  # the last frame of the group
                self._joint_targets(np.asarray(self._pending_mdeg) / P.MDEG_PER_RAD)
        elif isinstance(cmd, GripperCommand):
            self._gripper(cmd)
        elif isinstance(cmd, LeaderFollower):
            self.role = cmd.role

    def _motion_allowed(self) -> bool:
        return all(self.motors_enabled) and self.control_mode == 1 and not self.estopped

    def _cut_power(self) -> None:
        if any(self.motors_enabled):
            self.power_cuts.append(tuple(float(v) for v in self.plant.joint_positions()))
        self.motors_enabled = [False] * 6
        self.gripper_enabled = False

    def _enable(self, cmd: MotorEnable) -> None:
        motors = range(6) if cmd.motor == P.ALL_MOTORS else [cmd.motor - 1]
        if cmd.enable:
            for m in motors:
                self.motors_enabled[m] = True
        elif cmd.motor == P.ALL_MOTORS:
            self._cut_power()
        else:
            if self.motors_enabled[cmd.motor - 1]:
                self.power_cuts.append(tuple(float(v) for v in self.plant.joint_positions()))
            self.motors_enabled[cmd.motor - 1] = False

    def _estop(self, cmd: EStop) -> None:
        if cmd.action == P.ESTOP_QUICK_STOP:
            self.estopped = True
            self.arm_status = 0x01
            self.joint_target = np.asarray(self.plant.joint_positions(), dtype=float).copy()
            self.plant.apply(self.joint_target, self.gripper_target)
        elif cmd.action == P.ESTOP_RESUME:
            self._cut_power()
            self.estopped = False
            self.arm_status = 0x00
            self.control_mode = 0

    def _joint_targets(self, q: np.ndarray) -> None:
        if not (self._motion_allowed() and self.move_mode == 1):
            return
        lo, hi = np.asarray(P.JOINT_LIMITS_RAD).T
        if np.any(q < lo - LIMIT_TOLERANCE_RAD) or np.any(q > hi + LIMIT_TOLERANCE_RAD):
            self.arm_status = 0x04  # target over limit: the arm refuses the move
            self.rejected_targets += 1
            return
        if self.arm_status == 0x04:
            self.arm_status = 0x00
        self.joint_target = q
        self.plant.apply(self.joint_target, self.gripper_target)

    def _gripper(self, cmd: GripperCommand) -> None:
        self.gripper_enabled = cmd.enable
        if cmd.enable and self._motion_allowed():
            self.gripper_target = min(max(cmd.width_m, 0.0), P.GRIPPER_MAX_M)
            self.plant.apply(self.joint_target, self.gripper_target)
