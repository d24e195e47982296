"""The PiPER driver over python-can: a receiver thread keeping the newest state, the enable
sequence, clamped and step-capped joint/gripper commands, a watchdog, quick stop on signals,
and a passive `LeaderSniffer` for teleoperation.

Safety rules this file keeps (docs/robot-io.md):
- every command is clamped to the joint limits, moves at most `max_step_rad` per call from
  the last command sent (from the *measured* position before the first), and never leads
  the measured position by more than `max_lead_rad`;
- feedback older than `watchdog_s` latches the driver as lost: it sends nothing more and
  raises `RobotLost` until reconnected;
- SIGINT/SIGTERM under `stop_on_signals()` send a quick stop (the arm sinks slowly under
  damping); nothing here cuts motor power (reset or disable) while the arm is raised.
"""

from __future__ import annotations

import contextlib
import errno
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from fomtool.errors import FomtoolError
from fomtool.robots.piper import protocol as P
from fomtool.robots.piper.protocol import ArmStatus, Decoded, EndPose

INTERFACES = ("socketcan", "virtual")
BRING_UP = "sudo ip link set {ch} up type can bitrate 1000000"
# The PiPER's zero pose is its folded rest pose; motor power may only be cut near it.
REST_POSE_RAD = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
# The joint caps of every command. The step caps the command stream's rate (0.05 rad per
# 20 ms command: 2.5 rad/s, under the arm's 3 rad/s); the lead caps how far a target may run
# ahead of the measured arm. A teleoperated leader runs up to 0.19 rad ahead of its follower
# (300 simulated demonstrations), and the arm brakes to stop on its target, so it moves at
# most at sqrt(2 x 5 rad/s^2 x lead): a 0.05 rad lead, the earlier single cap, held a
# rollout to 0.7 rad/s where the demonstrations reach 1.1 (bench/diagnostics/replay_demo.py).
MAX_STEP_RAD = 0.05
MAX_LEAD_RAD = 0.25
REST_TOLERANCE_RAD = math.radians(5.0)

# Feedback groups: a group's time is that of its oldest frame, so a group is only as fresh
# as its stalest part.
GROUPS: dict[str, tuple[int, ...]] = {
    "status": (P.STATUS_ID,),
    "end_pose": P.END_POSE_IDS,
    "joints": P.JOINT_FEEDBACK_IDS,
    "gripper": (P.GRIPPER_FEEDBACK_ID,),
    "motor_high": P.MOTOR_HIGH_SPEED_IDS,
    "motor_low": P.MOTOR_LOW_SPEED_IDS,
}

Listener = Callable[[can.Message, float, bool], None]  # (frame, host time, sent by us)


class RobotLost(FomtoolError):
    """Feedback stopped (watchdog) or the bus failed: the driver no longer sends commands."""


class RobotFault(FomtoolError):
    """The arm reports a fault status (e-stop, collision, joint error...)."""


# ---------------------------------------------------------------------------------------------
# Opening a bus


def open_bus(channel: str, interface: str = "socketcan") -> can.BusABC:
    """A python-can bus; a missing or down interface is a FomtoolError saying how to fix it."""
    if interface not in INTERFACES:
        raise FomtoolError(f"CAN interface type {interface!r} unknown: use one of {INTERFACES}")
    if interface == "socketcan":
        _check_socketcan(channel)
    try:
        return can.Bus(interface=interface, channel=channel)
    except OSError as e:
        if e.errno == errno.EAFNOSUPPORT:
            raise FomtoolError(
                f"cannot open CAN interface {channel}: this system has no SocketCAN support "
                "(load the can and can_raw kernel modules, or use --robot sim)"
            ) from None
        raise FomtoolError(_not_found(channel) if e.errno == errno.ENODEV else
                           f"cannot open CAN interface {channel}: {e}") from None  # fmt: skip
    except can.CanError as e:
        raise FomtoolError(f"cannot open CAN interface {channel}: {e}") from None


def _not_found(channel: str) -> str:
    return (
        f"CAN interface {channel} not found: plug in the USB-CAN adapter and bring it up with "
        f"`{BRING_UP.format(ch=channel)}`"
    )


def _check_socketcan(channel: str, net: Path = Path("/sys/class/net")) -> None:
    if not (net / channel).exists():
        raise FomtoolError(_not_found(channel))
    flags = (net / channel / "flags").read_text().strip()
    if not int(flags, 16) & 0x1:  # IFF_UP
        raise FomtoolError(
            f"CAN interface {channel} is down: bring it up with `{BRING_UP.format(ch=channel)}`"
        )


# ---------------------------------------------------------------------------------------------
# The newest frames, and a state snapshot built from them


@dataclass(frozen=True)
class PiperState:
    """A snapshot of the newest feedback. Times: `host_time` is time.monotonic() when the frame
    arrived here, `bus_time` the frame's own timestamp (kernel receive time on socketcan);
    for a group of frames, that of its oldest frame. A value is None until it was received."""

    joints_rad: tuple[float, ...] | None
    joint_speeds_rad_s: tuple[float, ...] | None
    joint_efforts_nm: tuple[float, ...] | None
    gripper_m: float | None
    gripper_effort_nm: float | None
    gripper_enabled: bool
    end_pose: EndPose | None
    status: ArmStatus | None
    motors_enabled: tuple[bool, ...]  # from 0x261-0x266 bit 6; False when not yet reported
    host_time: dict[str, float] = field(default_factory=dict)
    bus_time: dict[str, float] = field(default_factory=dict)
    frames: int = 0

    def age(self, group: str = "joints", now: float | None = None) -> float:
        """Seconds since the group's oldest frame arrived (inf if never)."""
        t = self.host_time.get(group)
        return math.inf if t is None else (time.monotonic() if now is None else now) - t

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values, for recordings and `--json`."""
        return {
            "joints_rad": self.joints_rad,
            "joint_speeds_rad_s": self.joint_speeds_rad_s,
            "joint_efforts_nm": self.joint_efforts_nm,
            "gripper_m": self.gripper_m,
            "gripper_effort_nm": self.gripper_effort_nm,
            "gripper_enabled": self.gripper_enabled,
            "end_pose": None if self.end_pose is None else self.end_pose.as_tuple(),
            "status": None if self.status is None else self.status.describe(),
            "motors_enabled": self.motors_enabled,
            "host_time": dict(self.host_time),
            "bus_time": dict(self.bus_time),
        }


Entry = tuple[Decoded, float, float]  # (typed frame, host time, bus time)


def _group(latest: dict[int, Entry], ids: Sequence[int]) -> list[Entry] | None:
    entries = [latest.get(i) for i in ids]
    return None if any(e is None for e in entries) else entries  # type: ignore[return-value]


def build_state(latest: dict[int, Entry], frames: int = 0) -> PiperState:
    """Assemble a PiperState from the newest typed frame per id."""
    host: dict[str, float] = {}
    bus: dict[str, float] = {}
    groups: dict[str, list[Entry]] = {}
    for name, ids in GROUPS.items():
        g = _group(latest, ids)
        if g is not None:
            groups[name] = g
            host[name] = min(e[1] for e in g)
            bus[name] = min(e[2] for e in g)
    joints = speeds = efforts = None
    if "joints" in groups:
        joints = tuple(q for e in groups["joints"] for q in e[0].rad)  # type: ignore[union-attr]
    if "motor_high" in groups:
        speeds = tuple(e[0].speed_rad_s for e in groups["motor_high"])  # type: ignore[union-attr]
        efforts = tuple(e[0].effort_nm for e in groups["motor_high"])  # type: ignore[union-attr]
    pose = None
    if "end_pose" in groups:
        pose = EndPose(*(v for e in groups["end_pose"] for v in e[0].si))  # type: ignore[union-attr]
    grip = groups.get("gripper", [None])[0]
    status = groups.get("status", [None])[0]
    enabled = tuple(
        bool(latest.get(i) and latest[i][0].enabled)  # type: ignore[union-attr]
        for i in P.MOTOR_LOW_SPEED_IDS
    )
    return PiperState(
        joints_rad=joints,
        joint_speeds_rad_s=speeds,
        joint_efforts_nm=efforts,
        gripper_m=None if grip is None else grip[0].width_m,  # type: ignore[union-attr]
        gripper_effort_nm=None if grip is None else grip[0].effort_nm,  # type: ignore[union-attr]
        gripper_enabled=bool(grip and grip[0].enabled),  # type: ignore[union-attr]
        end_pose=pose,
        status=None if status is None else status[0],  # type: ignore[arg-type]
        motors_enabled=enabled,
        host_time=host,
        bus_time=bus,
        frames=frames,
    )


class BusReader:
    """A daemon thread reading one bus: it keeps the newest typed frame per id and hands every
    frame to the listeners. An exception (bus failure, a failing listener) ends the thread and
    is kept in `error`, which the watchdog reports."""

    def __init__(self, bus: can.BusABC, listeners: list[Listener]):
        self.bus = bus
        self.listeners = listeners
        self.latest: dict[int, Entry] = {}  # one dict assignment per frame: atomic under the GIL
        self.frames = 0
        self.malformed = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="piper-can-rx", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                msg = self.bus.recv(timeout=0.05)
                if msg is None:
                    continue
                host = time.monotonic()
                self.frames += 1
                try:
                    value = P.decode(msg)
                except P.ProtocolError:
                    self.malformed += 1
                    value = None
                if value is not None:
                    self.latest[msg.arbitration_id] = (value, host, msg.timestamp)
                for fn in self.listeners:
                    fn(msg, host, False)
        except BaseException as e:  # noqa: BLE001 - reported through the watchdog
            self.error = e


# ---------------------------------------------------------------------------------------------
# Shared by the driver and the sniffer: a bus, its reader, the state, the watchdog


class _BusClient:
    def __init__(self, bus_or_channel: can.BusABC | str, interface: str, watchdog_s: float):
        if interface not in INTERFACES:
            raise FomtoolError(f"CAN interface type {interface!r} unknown: use one of {INTERFACES}")
        if isinstance(bus_or_channel, str):
            self.channel, self._bus, self._owns_bus = bus_or_channel, None, True
        else:
            self.channel = str(getattr(bus_or_channel, "channel_info", "bus"))
            self._bus, self._owns_bus = bus_or_channel, False
        self.interface = interface
        self.watchdog_s = watchdog_s
        self._listeners: list[Listener] = []
        self._reader: BusReader | None = None
        self._lost: str | None = None

    # -- life cycle -------------------------------------------------------------------------
    def connect(self, timeout: float = 1.0) -> _BusClient:
        """Open the bus, start the receiver, wait for the arm's joint feedback."""
        if self._reader is not None:
            return self
        if self._bus is None:
            self._bus = open_bus(self.channel, self.interface)
        self._reader = BusReader(self._bus, self._listeners)
        self._reader.start()
        self._lost = None
        deadline = time.monotonic() + timeout
        while self.state().joints_rad is None:
            if self._reader.error is not None:
                self._fail_connect(f"reading {self.channel} failed: {self._reader.error}")
            if time.monotonic() > deadline:
                self._fail_connect(
                    f"no feedback from the PiPER on {self.channel} within {timeout:g} s: is the "
                    "arm powered, its CAN cable plugged in, and the bitrate 1 Mbit/s?"
                )
            time.sleep(0.005)
        return self

    def _fail_connect(self, message: str) -> None:
        self.close()
        raise FomtoolError(message)

    def close(self) -> None:
        """Stop the receiver and release the bus. Sends nothing (never a power cut)."""
        if self._reader is not None:
            self._reader.stop()
            self._reader = None
        if self._bus is not None and self._owns_bus:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> _BusClient:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add_listener(self, fn: Listener) -> None:
        """fn(frame, host_time, sent) for every frame received (and sent, by the driver):
        the hook a recorder uses to log raw CAN."""
        self._listeners.append(fn)

    # -- state ------------------------------------------------------------------------------
    def _latest(self) -> dict[int, Entry]:
        if self._reader is None:
            raise FomtoolError("not connected: call connect() first")
        return dict(self._reader.latest)

    def state(self) -> PiperState:
        """The newest feedback (never blocks, never raises for staleness: see check_watchdog)."""
        latest = self._latest()
        return build_state(latest, self._reader.frames if self._reader else 0)

    def check_watchdog(self) -> PiperState:
        """The fresh state, or RobotLost (latched) when feedback is older than watchdog_s."""
        if self._lost is not None:
            raise RobotLost(self._lost)
        if self._reader is None:
            raise FomtoolError("not connected: call connect() first")
        if self._reader.error is not None:
            self._lose(f"reading {self.channel} failed ({self._reader.error})")
        state = self.state()
        age = state.age("joints")
        if age > self.watchdog_s:
            self._lose(f"no feedback from the PiPER on {self.channel} for {age:.2f} s "
                       f"(watchdog {self.watchdog_s:g} s)")  # fmt: skip
        return state

    def _lose(self, why: str) -> None:
        self._lost = (
            f"{why}: stopped sending commands; check the arm's power and CAN cable, then reconnect"
        )
        raise RobotLost(self._lost)


# ---------------------------------------------------------------------------------------------
# The driver


def limit_joint_targets(
    target_rad: Sequence[float],
    measured_rad: Sequence[float],
    max_step_rad: float | None,
    limits_rad: Sequence[tuple[float, float]] = P.JOINT_LIMITS_RAD,
    previous_rad: Sequence[float] | None = None,
    max_lead_rad: float | None = None,
) -> np.ndarray:
    """Clamp to the joint limits, then move at most max_step_rad from the previous command
    (the measured position when there is none) and lead the measured position by at most
    max_lead_rad."""
    t = np.asarray(target_rad, dtype=float)
    if t.shape != (6,) or not np.all(np.isfinite(t)):
        raise FomtoolError(f"joint targets must be 6 finite numbers (rad), got {target_rad!r}")
    lo, hi = np.asarray(limits_rad, dtype=float).T
    t = np.clip(t, lo, hi)
    q = np.asarray(measured_rad, dtype=float)
    if max_step_rad is not None:
        start = q if previous_rad is None else np.asarray(previous_rad, dtype=float)
        t = start + np.clip(t - start, -max_step_rad, max_step_rad)
    if max_lead_rad is not None:
        t = q + np.clip(t - q, -max_lead_rad, max_lead_rad)
    return np.clip(t, lo, hi)


class PiperDriver(_BusClient):
    """Host side of one PiPER arm.

    `PiperDriver("can0")` for a real arm (socketcan), `PiperDriver("sim0", "virtual")` or an
    open python-can bus for the simulator and tests. Typical use:

        with PiperDriver("can0") as arm, arm.stop_on_signals():
            arm.enable()
            arm.set_mode_can_joint(speed_percent=30)
            arm.send_joint_targets(q)     # clamped, capped, watchdog-checked
    """

    def __init__(
        self,
        bus_or_channel: can.BusABC | str = "can0",
        interface: str = "socketcan",
        max_step_rad: float | None = MAX_STEP_RAD,
        max_lead_rad: float | None = MAX_LEAD_RAD,
        max_gripper_step_m: float | None = 0.02,
        watchdog_s: float = 0.25,
        limits_rad: Sequence[tuple[float, float]] = P.JOINT_LIMITS_RAD,
    ):
        super().__init__(bus_or_channel, interface, watchdog_s)
        self.max_step_rad, self.max_lead_rad = max_step_rad, max_lead_rad
        self._last_sent: np.ndarray | None = None  # the joint targets of the last command
        self.max_gripper_step_m = max_gripper_step_m
        self.limits_rad = tuple(limits_rad)
        self.speed_percent: int | None = None
        self._stopped = False  # a quick stop was sent: motion is refused until reset()

    def __enter__(self) -> PiperDriver:
        self.connect()
        return self

    # -- sending ----------------------------------------------------------------------------
    def _send(self, msg: can.Message) -> None:
        if self._bus is None:
            raise FomtoolError("not connected: call connect() first")
        try:
            self._bus.send(msg, timeout=0.05)
        except (can.CanError, OSError) as e:
            code = getattr(e, "error_code", None) or getattr(e, "errno", None)
            if code == errno.ENOBUFS:
                raise FomtoolError(
                    f"no CAN acknowledgement on {self.channel}: is the arm powered and the "
                    "bitrate 1 Mbit/s?"
                ) from None
            if code == errno.ENETDOWN:
                raise FomtoolError(
                    f"CAN interface {self.channel} is down: bring it up with "
                    f"`{BRING_UP.format(ch=self.channel)}`"
                ) from None
            raise FomtoolError(f"sending on {self.channel} failed: {e}") from None
        host = time.monotonic()
        for fn in self._listeners:
            fn(msg, host, True)

    def _ready_for_motion(self) -> PiperState:
        if self._stopped:
            raise FomtoolError(
                "a quick stop was sent: the arm ignores motion until reset(), which cuts motor "
                "power and is only allowed at the rest pose"
            )
        state = self.check_watchdog()
        if state.status is not None and state.status.fault:
            raise RobotFault(f"the arm reports a fault, not sending: {state.status.describe()}")
        return state

    # -- start-up ---------------------------------------------------------------------------
    def enable(self, timeout: float = 5.0) -> None:
        """Send 'enable all' (0x471) until all six motors report enabled (0x261-0x266 bit 6)."""
        self.check_watchdog()
        start = time.monotonic()
        while True:
            self._send(P.encode_enable(P.ALL_MOTORS, True))
            time.sleep(0.02)
            latest = self._latest()
            on = [
                i - P.MOTOR_LOW_SPEED_IDS[0] + 1
                for i in P.MOTOR_LOW_SPEED_IDS
                if i in latest and latest[i][1] > start and latest[i][0].enabled  # type: ignore[union-attr]
            ]
            if len(on) == 6:
                return
            self.check_watchdog()
            if time.monotonic() - start > timeout:
                off = sorted(set(range(1, 7)) - set(on))
                raise FomtoolError(
                    f"the PiPER did not report all motors enabled within {timeout:g} s "
                    f"(not enabled: {', '.join(map(str, off))}): release the e-stop button and "
                    "check the arm's power"
                )

    def set_mode_can_joint(self, speed_percent: int = 30, timeout: float = 1.0) -> None:
        """CAN control, MOVE J at speed_percent (1-100); waits until the status confirms it."""
        if not 1 <= speed_percent <= 100:
            raise FomtoolError(f"speed percent must be in 1..100, got {speed_percent}")
        self._ready_for_motion()
        msg = P.encode_motion_control(control_mode=1, move_mode=1, speed_percent=speed_percent)
        start = time.monotonic()
        while True:
            self._send(msg)
            time.sleep(0.02)
            entry = self._latest().get(P.STATUS_ID)
            s = entry[0] if entry and entry[1] > start else None
            if s is not None and s.control_mode == 1 and s.move_mode == 1:  # type: ignore[union-attr]
                self.speed_percent = speed_percent
                self._last_sent = None  # the first command steps from where the arm is
                return
            self.check_watchdog()
            if time.monotonic() - start > timeout:
                now = "no status" if s is None else s.describe()  # type: ignore[union-attr]
                raise FomtoolError(
                    f"the PiPER did not switch to CAN control / MOVE J within {timeout:g} s "
                    f"({now}): is a teach pendant or leader arm in control?"
                )

    # -- motion -----------------------------------------------------------------------------
    def send_joint_targets(self, q_rad: Sequence[float]) -> np.ndarray:
        """Send six joint targets (rad): clamped to the limits, at most max_step_rad from the
        last command sent and max_lead_rad from the measured position. Returns what was sent
        (rad)."""
        if self.speed_percent is None:
            raise FomtoolError("call set_mode_can_joint() before sending joint targets")
        state = self._ready_for_motion()
        sent = limit_joint_targets(q_rad, state.joints_rad, self.max_step_rad,  # type: ignore[arg-type]
                                   self.limits_rad, self._last_sent, self.max_lead_rad)
        # Motion control goes with every joint group, as the vendor's examples do.
        self._send(P.encode_motion_control(1, 1, self.speed_percent))
        for msg in P.encode_joint_targets(P.rad_to_mdeg(sent)):
            self._send(msg)
        self._last_sent = sent
        return sent

    def send_gripper(self, width_m: float, effort_nm: float = 1.0) -> float:
        """Open the gripper to width_m (clamped to 0..0.07 m, capped per call), effort in N m
        (clamped to 0..5). Returns the width sent."""
        if not (math.isfinite(width_m) and math.isfinite(effort_nm)):
            raise FomtoolError(f"gripper width/effort must be finite, got {width_m}, {effort_nm}")
        state = self._ready_for_motion()
        w = min(max(width_m, 0.0), P.GRIPPER_MAX_M)
        if self.max_gripper_step_m is not None and state.gripper_m is not None:
            g = state.gripper_m
            w = min(max(w, g - self.max_gripper_step_m), g + self.max_gripper_step_m)
            w = min(max(w, 0.0), P.GRIPPER_MAX_M)
        effort = min(max(effort_nm, 0.0), P.GRIPPER_EFFORT_MAX_NM)
        self._send(P.encode_gripper(w, effort, enable=True))
        return w

    # -- stopping ---------------------------------------------------------------------------
    def quick_stop(self) -> None:
        """0x150 quick stop: the arm sinks slowly under damping. Sent even when the watchdog
        has tripped (it is the one frame that can only help); further motion is refused."""
        self._stopped = True
        if self._bus is not None:
            with contextlib.suppress(FomtoolError):
                self._send(P.encode_estop(P.ESTOP_QUICK_STOP))

    def _at_rest(self, action: str) -> None:
        state = self.check_watchdog()
        q = state.joints_rad
        off = [
            f"joint {j + 1} at {math.degrees(v):.1f} deg"
            for j, (v, r) in enumerate(zip(q, REST_POSE_RAD, strict=True))  # type: ignore[arg-type]
            if abs(v - r) > REST_TOLERANCE_RAD
        ]
        if off:
            raise FomtoolError(
                f"refusing to {action}: it cuts motor power and the arm is raised "
                f"({', '.join(off)}); move it to the rest pose (all joints 0) first"
            )

    def reset(self) -> None:
        """0x150 resume after a quick stop. Cuts motor power: only at the rest pose."""
        self._at_rest("reset the arm")
        self._send(P.encode_estop(P.ESTOP_RESUME))
        self._stopped = False
        self.speed_percent = None

    def disable(self) -> None:
        """0x471 disable all motors. Cuts motor power: only at the rest pose."""
        self._at_rest("disable the motors")
        self._send(P.encode_enable(P.ALL_MOTORS, False))
        self.speed_percent = None

    @contextlib.contextmanager
    def stop_on_signals(self) -> Iterator[PiperDriver]:
        """While inside: SIGINT or SIGTERM sends a quick stop, then raises KeyboardInterrupt
        (SIGINT) or SystemExit(143) (SIGTERM). Never a reset or disable."""
        if threading.current_thread() is not threading.main_thread():
            raise FomtoolError("stop_on_signals() must be used from the main thread")

        def handler(signum: int, frame: Any) -> None:
            self.quick_stop()
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            raise SystemExit(128 + signum)

        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield self
        finally:
            for s, h in old.items():
                signal.signal(s, h)


# ---------------------------------------------------------------------------------------------
# Teleoperation: listen only


@dataclass(frozen=True)
class LeaderAction:
    """The newest complete command from a leader arm (0x155-0x157, plus 0x159 and 0x151)."""

    joints_rad: tuple[float, ...]
    gripper_m: float | None
    gripper_effort_nm: float | None
    speed_percent: int | None
    host_time: float  # time.monotonic() of the oldest joint frame
    bus_time: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "joints_rad": self.joints_rad,
            "gripper_m": self.gripper_m,
            "gripper_effort_nm": self.gripper_effort_nm,
            "speed_percent": self.speed_percent,
            "host_time": self.host_time,
            "bus_time": self.bus_time,
        }


class LeaderSniffer(_BusClient):
    """Teleop on a shared bus: the leader arm's control frames are the action, the follower's
    feedback the observation. The sniffer has no way to send: the host must stay silent while
    a leader drives the follower."""

    def __init__(
        self,
        bus_or_channel: can.BusABC | str = "can0",
        interface: str = "socketcan",
        watchdog_s: float = 0.25,
    ):
        super().__init__(bus_or_channel, interface, watchdog_s)

    def __enter__(self) -> LeaderSniffer:
        self.connect()
        return self

    def observation(self) -> PiperState:
        return self.state()

    def action(self) -> LeaderAction | None:
        """None until the leader has sent all three joint frames."""
        latest = self._latest()
        joints = _group(latest, P.JOINT_TARGET_IDS)
        if joints is None:
            return None
        grip = latest.get(P.GRIPPER_TARGET_ID)
        mode = latest.get(P.MOTION_CONTROL_ID)
        return LeaderAction(
            joints_rad=tuple(q for e in joints for q in e[0].rad),  # type: ignore[union-attr]
            gripper_m=None if grip is None else grip[0].width_m,  # type: ignore[union-attr]
            gripper_effort_nm=None if grip is None else grip[0].effort_nm,  # type: ignore[union-attr]
            speed_percent=None if mode is None else mode[0].speed_percent,  # type: ignore[union-attr]
            host_time=min(e[1] for e in joints),
            bus_time=min(e[2] for e in joints),
        )

    def check_teleop(self) -> tuple[PiperState, LeaderAction]:
        """Fresh observation and action, or RobotLost naming the silent arm."""
        state = self.check_watchdog()
        action = self.action()
        age = math.inf if action is None else time.monotonic() - action.host_time
        if age > self.watchdog_s:
            silent = "yet" if action is None else f"for {age:.2f} s"
            raise RobotLost(
                f"no control frames from the leader arm on {self.channel} {silent}: is it set "
                "as the leader (teaching input) arm and switched on?"
            )
        return state, action  # type: ignore[return-value]
