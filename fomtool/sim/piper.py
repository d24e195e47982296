"""The simulated PiPER on a CAN bus: `PiperFollower` (the arm side of the protocol) driving
the MuJoCo arm of `fomtool.sim.arm` through `MujocoPlant`.

The host code cannot tell it from the real arm: the same `PiperDriver` or `LeaderSniffer`
opens the same kind of python-can bus (`interface="virtual"`, channel `SimPiper.channel`) and
sees 200 Hz feedback groups, status frames and the effect of its commands.

Two ways to run it:
- `start()`: the follower's own thread steps physics on the wall clock (about real time),
  for driving it live (the driver tests, an interactive session);
- `advance_to(t)`: the caller steps simulated time synchronously (record-demo, rollouts): the
  sim runs as fast as it can, and every feedback frame carries its simulated timestamp
  (`Message.timestamp`, seconds since the episode began), so a recording's timeline is
  simulated time however slow the machine is.
"""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Callable, Sequence

import can
import mujoco
import numpy as np
from can.interfaces.virtual import VirtualBus

from fomtool.robots.piper.follower import PiperFollower
from fomtool.robots.piper.protocol import FOLLOWER_ROLE
from fomtool.sim.arm import GRIPPER_MAX_M, READY_Q, Arm

FEEDBACK_HZ = 200.0  # the real arm's feedback groups come at about 200 Hz


class MujocoPlant:
    """The follower's `Plant` on a MuJoCo `Arm`: targets go to its position servos, `step(dt)`
    advances physics by dt (whole physics steps; the remainder is carried to the next call)."""

    def __init__(self, arm: Arm):
        self.arm = arm
        self._carry = 0.0

    def apply(self, joint_targets: np.ndarray, gripper_target: float) -> None:
        self.arm.set_joint_targets(joint_targets, gripper_target)

    def set_power(self, joints: Sequence[bool], gripper: bool) -> None:
        self.arm.set_power(joints, gripper)

    def step(self, dt: float) -> None:
        ts = self.arm.model.opt.timestep
        n = int((self._carry + dt) / ts + 1e-9)
        self._carry += dt - n * ts
        if n:
            self.arm.step(n)

    def joint_positions(self) -> np.ndarray:
        return self.arm.joint_positions()

    def joint_velocities(self) -> np.ndarray:
        return self.arm.data.qvel[self.arm.dof_adr].copy()

    def gripper(self) -> float:
        return self.arm.gripper_opening()

    def end_pose(self) -> Sequence[float]:
        """The flange pose the real arm reports: x, y, z (m), rx, ry, rz (rad, 'sxyz'), of the
        joint positions after the last step (`Arm.step` refreshes the poses)."""
        xyz_mm, rpy_deg = self.arm.flange_pose()
        return (*(xyz_mm / 1000.0), *np.radians(rpy_deg))


class StampedBus:
    """A python-can bus whose sent frames carry `clock()` as their timestamp (the virtual bus
    must be opened with preserve_timestamps=True), so receivers see simulated time."""

    def __init__(self, bus: can.BusABC, clock: Callable[[], float]):
        self.bus, self.clock = bus, clock
        self.sent = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        msg.timestamp = self.clock()
        self.bus.send(msg, timeout)
        self.sent += 1

    def send_all(self, msgs: Sequence[can.Message]) -> None:
        for msg in msgs:
            self.send(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.bus.recv(timeout)

    def shutdown(self) -> None:
        self.bus.shutdown()


class SenderBus:
    """A sender on a virtual channel that reads nothing, as a leader arm: its connection
    exists only while it sends a burst, so no receive queue fills up with the follower's
    3000 frames/s (on a virtual bus every connection gets a copy of every frame)."""

    def __init__(self, channel: str, clock: Callable[[], float]):
        self.channel, self.clock = channel, clock
        self.sent = 0

    def send_all(self, msgs: Sequence[can.Message]) -> None:
        bus = VirtualBus(channel=self.channel, preserve_timestamps=True)
        try:
            for msg in msgs:
                msg.timestamp = self.clock()
                bus.send(msg)
                self.sent += 1
        finally:
            bus.shutdown()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.send_all([msg])

    def shutdown(self) -> None:
        """Nothing stays open."""


def new_channel(prefix: str = "sim-piper") -> str:
    """A virtual CAN channel name no other bus in this process uses."""
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


class SimPiper:
    """The simulated arm on virtual CAN channel `channel` (a fresh one by default).

    `hooks` are called after every follower period in `advance_to` mode with the simulated
    time (e.g. the scripted leader publishing its frames through `open_sender()`)."""

    def __init__(
        self,
        arm: Arm,
        channel: str | None = None,
        rate_hz: float = FEEDBACK_HZ,
        low_speed_every: int = 4,
    ):
        self.arm = arm
        self.channel = channel or new_channel()
        self.rate_hz, self.low_speed_every = rate_hz, low_speed_every
        self.period = 1.0 / rate_hz
        self.plant = MujocoPlant(arm)
        self.steps = 0  # follower periods simulated in advance_to mode
        self._live = False
        self._bus = can.Bus(interface="virtual", channel=self.channel, preserve_timestamps=True)
        self.bus = StampedBus(self._bus, self._stamp)
        self.hooks: list[Callable[[float], None]] = []
        self._senders: list[SenderBus] = []
        self.follower = self._new_follower()

    def _new_follower(self) -> PiperFollower:
        return PiperFollower(self.bus, self.plant, self.rate_hz, self.low_speed_every)  # type: ignore[arg-type]

    def reset(
        self,
        q: Sequence[float] = READY_Q,
        gripper_m: float = GRIPPER_MAX_M,
        teleop_follower: bool = True,
    ) -> None:
        """A new episode: the arm at rest at q, sim time 0, a fresh follower controller.
        teleop_follower: the arm's state in leader/follower mode (role follower, motors
        enabled by its firmware), so a leader arm's control frames move it at once. Without
        it the motors are off, as after power-up, yet the arm holds q until the first power
        cut (disable, reset) lets it sink: a real arm would start folded at rest."""
        if self._live:
            raise RuntimeError("stop() the live follower before reset()")
        self.arm.reset(q, gripper_m)
        self.plant = MujocoPlant(self.arm)
        self.steps = 0
        self.follower = self._new_follower()
        if teleop_follower:
            self.follower.role = FOLLOWER_ROLE
            self.follower.motors_enabled = [True] * 6
        while self._bus.recv(timeout=0) is not None:  # frames of the previous episode
            pass

    # -- time -------------------------------------------------------------------------------
    def now(self) -> float:
        """Simulated seconds since the start (or the last `reset_time`)."""
        return self.steps * self.period

    def _stamp(self) -> float:
        return time.time() if self._live else self.now()

    def open_sender(self) -> SenderBus:
        """Another sender on this channel (a simulated leader arm), stamped in sim time."""
        sender = SenderBus(self.channel, self._stamp)
        self._senders.append(sender)
        return sender

    @property
    def frames_sent(self) -> int:
        """Frames put on the channel by the follower and the senders: what a receiver opened
        before them must have received once it caught up."""
        return self.bus.sent + sum(b.sent for b in self._senders)

    def step(self) -> None:
        """One follower period of simulated time: act on the commands that arrived, advance
        physics, send the feedback group stamped with the new time, run the hooks."""
        while (msg := self._bus.recv(timeout=0)) is not None:
            self.follower.handle(msg)
        self.steps += 1
        self.follower.tick()
        t = self.now()
        for hook in self.hooks:
            hook(t)

    def prime(self) -> None:
        """At the current time, without advancing: send one feedback group (the arm at rest)
        and run the hooks, so a receiver has the state of time 0 before the first step."""
        q = np.asarray(self.plant.joint_positions(), dtype=float)
        for msg in self.follower.feedback_frames(q, np.zeros(6), low_speed=True):
            self.bus.send(msg)
        t = self.now()
        for hook in self.hooks:
            hook(t)

    def advance_to(self, t: float) -> None:
        """Simulate until sim time t (whole follower periods)."""
        target = math.floor(t / self.period + 1e-6)
        while self.steps < target:
            self.step()

    # -- live mode --------------------------------------------------------------------------
    def start(self) -> SimPiper:
        """Run the follower in its own thread on the wall clock (physics in real time);
        frames are stamped with time.time() like socketcan's kernel timestamps."""
        self._live = True
        self.follower.start()
        return self

    def stop(self) -> None:
        self.follower.stop()
        self._live = False

    def close(self) -> None:
        self.stop()
        self._senders.clear()
        self._bus.shutdown()

    def __enter__(self) -> SimPiper:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def settle(arm: Arm, seconds: float = 0.3) -> None:
    """Let objects come to rest (physics only, no bus)."""
    arm.step(max(1, round(seconds / arm.model.opt.timestep)))
    mujoco.mj_forward(arm.model, arm.data)
