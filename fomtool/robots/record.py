"""`fomtool record-demo`: teleoperated demonstrations into MCAP, from the real PiPER or the
simulated lab, with one recording loop for both.

The loop ticks at 10 Hz. Each tick takes the newest follower feedback and leader command from
a `LeaderSniffer` on the CAN bus (the host only listens: the leader arm drives the follower),
the newest frame of each camera, and every raw CAN frame since the last tick, and writes them
to the episode's MCAP file (`fomtool.robots.recording`). What differs is the clock:

- `--robot piper`: `WallClock`; the bus is socketcan `robot.can_channel`, the cameras those of
  the `[cameras]` settings, the operator moves the leader arm. Ticks that start late are
  warned about and counted (overruns); a loop more than a period behind skips the ticks it
  missed (they show as gaps in `demos validate`).
- `--robot sim`: `SimClock`; each tick advances the simulation (physics, the simulated
  follower's 200 Hz feedback, the scripted leader's 50 Hz commands) to the tick's simulated
  time, then waits until the sniffer has received every frame sent. The recording's timeline
  is simulated time at exactly 10 Hz however fast or slow the machine is. Placements are
  randomised per episode (`--seed`, episode number), the demonstrator ends an episode when
  it is done, and the success check is recorded.

Ending: in a terminal `n`/Enter ends the episode, `r` discards and re-records it, `q` ends it
and stops; SIGINT and SIGTERM end the episode cleanly and stop (a second SIGINT aborts).
`--max-seconds` caps every episode.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import select
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import can
import numpy as np

from fomtool import __version__
from fomtool.cameras.base import Camera, Frame
from fomtool.data.images import encode_image
from fomtool.errors import FomtoolError
from fomtool.progress import bar, stderr
from fomtool.robots.piper.driver import LeaderSniffer, PiperState, RobotLost
from fomtool.robots.recording import (
    ACTION_TOPIC,
    FLUSH_EVERY_S,
    PARTIAL,
    RATE_HZ,
    STATE_TOPIC,
    TICK_TOPIC,
    EpisodeWriter,
    claim_episode,
    next_episode_path,
    ns,
)
from fomtool.workspace import Workspace, check_writable, now_iso

PERIOD_S = 1.0 / RATE_HZ
OVERRUN_S = 0.2 * PERIOD_S  # a tick starting this late counts as an overrun
JPEG_QUALITY = 90
POST_ROLL_S = 0.5  # simulation: keep recording this long after the demonstrator is done
DEFAULT_MAX_SECONDS = {"sim": 30.0, "piper": 60.0}
ROBOTS = ("sim", "piper")
CAMERA_NAMES = ("static", "wrist")
KEYS = {"n": "end", "\n": "end", "\r": "end", "r": "redo", "q": "stop"}


# ---------------------------------------------------------------------------------------------
# Clocks: the one difference between recording the real arm and the simulation


class Clock(Protocol):
    simulated: bool

    def start(self) -> None:
        """Time zero of an episode."""

    def now(self) -> float:
        """Seconds since start()."""

    def wait_until(self, t: float) -> None:
        """Return at time t (sleep, or simulate up to it)."""

    def log_ns(self, t: float) -> int:
        """MCAP time of timeline second t."""

    def from_host(self, monotonic_s: float) -> float:
        """The timeline second of a host time.monotonic() stamp."""

    def bus_time(self, t: float) -> float:
        """Timeline second t on the clock of CAN frame timestamps."""


class WallClock:
    """Real time. MCAP times are Unix time."""

    simulated = False

    def __init__(self, sleep: Callable[[float], None] = time.sleep):
        self._sleep = sleep
        self.start()

    def start(self) -> None:
        self.t0, self.epoch0 = time.monotonic(), time.time()

    def now(self) -> float:
        return time.monotonic() - self.t0

    def wait_until(self, t: float) -> None:
        while (left := t - self.now()) > 0:
            self._sleep(min(left, 0.05))  # short naps keep signals and keys responsive

    def log_ns(self, t: float) -> int:
        return ns(self.epoch0 + t)

    def from_host(self, monotonic_s: float) -> float:
        return monotonic_s - self.t0

    def bus_time(self, t: float) -> float:
        return self.epoch0 + t  # socketcan stamps frames with the kernel's CLOCK_REALTIME


class SimClock:
    """Simulated time of a `SimLab`: waiting is simulating. `caught_up()` says whether the
    bus receiver has seen every frame sent so far; wait_until returns only then, so the
    newest state at a tick is the state at that tick's simulated time."""

    simulated = True

    def __init__(self, advance_to: Callable[[float], None], now: Callable[[], float],
                 caught_up: Callable[[], bool], timeout_s: float = 10.0):  # fmt: skip
        self._advance, self._now, self._caught_up = advance_to, now, caught_up
        self.timeout_s = timeout_s

    def start(self) -> None:
        """The simulation's episode reset already set time zero."""

    def now(self) -> float:
        return self._now()

    def wait_until(self, t: float) -> None:
        self._advance(t)
        deadline = time.monotonic() + self.timeout_s
        while not self._caught_up():
            if time.monotonic() > deadline:
                raise FomtoolError(
                    "the CAN receiver did not keep up with the simulated arm within "
                    f"{self.timeout_s:g} s: the machine is overloaded"
                )
            time.sleep(0.0005)

    def log_ns(self, t: float) -> int:
        return ns(t)

    def from_host(self, monotonic_s: float) -> float:
        return self.now()  # simulated sources carry their own (simulated) stamps

    def bus_time(self, t: float) -> float:
        return t


# ---------------------------------------------------------------------------------------------
# The raw CAN tap


class CanTap:
    """A sniffer listener keeping every frame (with its host receive time) until the loop
    drains it; counts frames so the simulation can wait for the receiver to catch up."""

    def __init__(self) -> None:
        self.frames: collections.deque[tuple[can.Message, float]] = collections.deque()
        self.count = 0

    def __call__(self, msg: can.Message, host_time: float, sent: bool) -> None:
        self.frames.append((msg, host_time))
        self.count += 1

    def drain(self) -> list[tuple[can.Message, float]]:
        out = []
        while self.frames:
            out.append(self.frames.popleft())
        return out


# ---------------------------------------------------------------------------------------------
# Sessions: what the loop records from


class Session(Protocol):
    robot: str
    clock: Clock
    cameras: dict[str, Camera]
    sniffer: LeaderSniffer
    tap: CanTap

    def begin(self, seed: tuple[int, ...]) -> dict[str, Any]:
        """Set up an episode; returns its metadata."""

    def observe(self, t: float) -> tuple[PiperState, Any]:
        """(follower state, leader action) at tick time t, or RobotLost/FomtoolError."""

    def grab(self, name: str) -> Frame:
        """The camera's newest frame."""

    def episode_over(self) -> str | None:
        """Why the episode is over on its own ("done", ...), or None."""

    def end(self) -> dict[str, Any]:
        """Metadata of the finished episode (success...)."""

    def close(self) -> None: ...


class SimSession:
    """The simulated lab with the scripted leader arm on its virtual CAN bus."""

    robot = "sim"

    def __init__(self, ws: Workspace, task_name: str, active: str, passive: str,
                 distractors: int = 0, camera_size: int | None = None):  # fmt: skip
        from fomtool.sim.lab import SimLab
        from fomtool.sim.robot_camera import ROBOT_CAMERA_SIZE
        from fomtool.sim.tasks import distractors_for, get_task
        from fomtool.sim.world import load_spec

        self.task = get_task(task_name)
        spec = load_spec(ws)
        self.task.check(spec, active, passive)  # bad FO ids fail before any work
        have = len(distractors_for(spec, active))
        if distractors > have:
            raise FomtoolError(f"--distractors {distractors}: the world has {have} beside"
                               f" {active!r} (other categories); ask for at most {have}")
        self.active, self.passive, self.distractors = active, passive, distractors
        self.lab = SimLab.open(ws, camera_size or ROBOT_CAMERA_SIZE)
        self.cameras = dict(self.lab.cameras)
        self.tap = CanTap()
        self._leader_bus = self.lab.piper.open_sender()
        self._rx = can.Bus(interface="virtual", channel=self.lab.channel)
        self._sent0 = self.lab.piper.frames_sent
        self.sniffer = LeaderSniffer(self._rx, "virtual")
        self.sniffer.add_listener(self.tap)
        self.clock = SimClock(self.lab.advance_to, self.lab.now, self._caught_up)
        self.leader: Any = None
        self._done_at: float | None = None
        self._listening = False
        self._objmaps: dict[str, np.ndarray] = {}

    def _caught_up(self) -> bool:
        return self.tap.count >= self.lab.piper.frames_sent - self._sent0

    def begin(self, seed: tuple[int, ...]) -> dict[str, Any]:
        from fomtool.sim.demonstrator import ScriptedLeader
        from fomtool.sim.tasks import Style

        rng = np.random.default_rng(list(seed))
        placements = self.lab.reset_episode(self.task, self.active, self.passive, rng,
                                            self.distractors)  # fmt: skip
        style = Style.draw(rng)
        self.leader = ScriptedLeader(self.task, self.lab.scene, style, self._leader_bus)
        self.lab.piper.hooks.append(self.leader.on_step)
        self._done_at = None
        self.tap.drain()  # frames of an earlier episode
        self.lab.piper.prime()  # feedback and the leader's first command at time 0
        if not self._listening:  # first episode: start listening
            self.sniffer.connect(timeout=5.0)
            self._listening = True
        self.clock.wait_until(0.0)
        return {
            "world_seed": self.lab.spec.seed,
            "placements": placements,
            "distractor_ids": [k for k in placements if k not in (self.active, self.passive)],
            "style": {
                "speed": round(style.speed, 3),
                "tilt_deg": round(style.tilt_deg, 2),
                "yaw_deg": round(style.yaw_deg, 2),
                "offset_m": np.round(style.offset_m, 4).tolist(),
                "pause_scale": round(style.pause_scale, 3),
            },  # fmt: skip
            "task_description": self.task.description,
        }

    def observe(self, t: float) -> tuple[PiperState, Any]:
        state, action = self.sniffer.observation(), self.sniffer.action()
        fresh = state.bus_time.get("joints", -math.inf) >= t - 2 * self.lab.piper.period
        if state.joints_rad is None or not fresh or action is None:
            raise RobotLost(f"the simulated arm sent no feedback for tick time {t:.2f} s")
        return state, action

    def grab(self, name: str) -> Frame:
        frame, self._objmaps[name] = self.cameras[name].read_segmented()
        return frame

    def ground_truth(self, name: str) -> tuple[np.ndarray, list[str]]:
        """The exact object map of the frame `grab(name)` returned last, and its object ids."""
        return self._objmaps[name], self.cameras[name].renderer.ids

    def episode_over(self) -> str | None:
        if self.leader.failure:
            return f"demonstrator failed ({self.leader.failure})"
        if self.leader.done:
            if self._done_at is None:
                self._done_at = self.lab.now()
            if self.lab.now() - self._done_at >= POST_ROLL_S - 1e-9:
                return "done"
        return None

    def end(self) -> dict[str, Any]:
        return {
            "success": bool(self.lab.success()),
            "task_state": self.lab.task_state(),
            "phases": [name for name, _ in self.leader.phases],
            "published_leader_frames": self.leader.published,
        }

    def close(self) -> None:
        self.sniffer.close()
        self._rx.shutdown()
        self.lab.close()


def open_robot_cameras(ws: Workspace, into: dict[str, Camera], camera_size: int = 336) -> None:
    """The real static and wrist cameras of the `[cameras]` settings, each in its own reader
    thread, added to `into` as they open (so the caller can close those that did)."""
    from fomtool.cameras.open import open_camera
    from fomtool.cameras.threaded import ThreadedCamera

    cams = ws.settings["cameras"]
    for name in CAMERA_NAMES:
        spec = str(cams[name])
        if spec == "sim":
            raise FomtoolError(
                f"cameras.{name} is 'sim' in {ws.root / 'fomtool.toml'}: set the real "
                "camera there (`fomtool cameras` lists them), or use --robot sim"
            )
        cam = open_camera(spec, width=cams["width"], height=cams["height"],
                          fps=cams["fps"], fourcc=cams["fourcc"])  # fmt: skip
        into[name] = ThreadedCamera(cam, size=camera_size)


class PiperSession:
    """The real PiPER pair on socketcan (`robot.can_channel`) and the `[cameras]` settings."""

    robot = "piper"

    def __init__(self, ws: Workspace, camera_size: int = 336):
        from fomtool.robots.piper.driver import open_bus

        self.cameras: dict[str, Camera] = {}
        self.tap = CanTap()
        self.clock = WallClock()
        self._bus = None
        try:
            open_robot_cameras(ws, self.cameras, camera_size)
            channel = ws.settings["robot"]["can_channel"]
            self._bus = open_bus(channel, "socketcan")
            self.sniffer = LeaderSniffer(self._bus, "socketcan")
            self.sniffer.add_listener(self.tap)
            self.sniffer.connect(timeout=2.0)
        except BaseException:
            self.close()
            raise

    def begin(self, seed: tuple[int, ...]) -> dict[str, Any]:
        self.clock.start()
        self.tap.drain()
        return {"can_channel": self.sniffer.channel}

    def observe(self, t: float) -> tuple[PiperState, Any]:
        return self.sniffer.check_teleop()

    def grab(self, name: str) -> Frame:
        return self.cameras[name].latest()  # type: ignore[attr-defined]

    def episode_over(self) -> str | None:
        return None

    def end(self) -> dict[str, Any]:
        return {}

    def close(self) -> None:
        if getattr(self, "sniffer", None) is not None:
            self.sniffer.close()
        if self._bus is not None:
            self._bus.shutdown()
        for cam in self.cameras.values():
            cam.close()


# ---------------------------------------------------------------------------------------------
# Operator controls: keys in a terminal, signals


class Controls:
    """Keys (`n`/Enter end the episode, `r` re-record, `q` stop; only when stdin is a
    terminal) and SIGINT/SIGTERM (end the episode cleanly, then stop; a second SIGINT aborts).
    Use as a context manager: it restores the terminal and the signal handlers."""

    def __init__(self, keys: bool | None = None):
        self.keys = sys.stdin.isatty() if keys is None else keys
        self.signal: str | None = None
        self._old_term: Any = None
        self._old_handlers: dict[int, Any] = {}

    def __enter__(self) -> Controls:
        if self.keys:
            import termios
            import tty

            fd = sys.stdin.fileno()
            self._old_term = termios.tcgetattr(fd)
            tty.setcbreak(fd)
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old_handlers[s] = signal.signal(s, self._on_signal)
        return self

    def __exit__(self, *exc: object) -> None:
        for s, h in self._old_handlers.items():
            signal.signal(s, h)
        if self._old_term is not None:
            import termios

            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._old_term)

    def _on_signal(self, signum: int, frame: Any) -> None:
        if self.signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal = signal.Signals(signum).name

    def poll(self) -> str | None:
        """'end', 'redo', 'stop' or None, from keys pressed since the last poll."""
        if not self.keys:
            return None
        action = None
        while select.select([sys.stdin], [], [], 0)[0]:
            ch = os.read(sys.stdin.fileno(), 1).decode(errors="ignore").lower()
            if not ch:
                break
            action = KEYS.get(ch, action)
        return action


# ---------------------------------------------------------------------------------------------
# One episode


@dataclass
class EpisodeOutcome:
    ticks: int = 0
    overruns: int = 0
    skipped: int = 0
    can_frames: int = 0
    end_reason: str = ""
    redo: bool = False
    stop: bool = False
    wall_s: float = 0.0
    lags: list[float] = field(default_factory=list)


def _state_json(tick: int, s: PiperState, now_bus: float) -> dict[str, Any]:
    pose = s.end_pose
    return {
        "tick": tick,
        "joints_rad": list(s.joints_rad or ()),
        "joint_speeds_rad_s": None if s.joint_speeds_rad_s is None else list(s.joint_speeds_rad_s),
        "gripper_m": s.gripper_m,
        "end_pose": None if pose is None else dict(zip(
            ("x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad"), pose.as_tuple(), strict=True)),
        "status": None if s.status is None else s.status.describe(),
        "age_s": round(now_bus - s.bus_time["joints"], 6),
    }  # fmt: skip


def _action_json(tick: int, a: Any, now_bus: float) -> dict[str, Any]:
    return {
        "tick": tick,
        "joints_rad": list(a.joints_rad),
        "gripper_m": a.gripper_m,
        "speed_percent": a.speed_percent,
        "age_s": round(now_bus - a.bus_time, 6),
    }


def record_episode(
    session: Session,
    writer: EpisodeWriter,
    max_seconds: float,
    controls: Controls,
    on_tick: Callable[[int, EpisodeOutcome], None] | None = None,
) -> EpisodeOutcome:
    """Run the 10 Hz loop until the episode ends; everything recorded goes to `writer` (which
    the caller finishes or discards). Raises what the robot or a camera raises."""
    clock, out = session.clock, EpisodeOutcome()
    # simulation only: the simulator's instance masks of each frame (`train --masks oracle`)
    ground_truth = getattr(session, "ground_truth", None) if writer.masks_enabled else None
    wall0 = time.monotonic()
    max_ticks = max(1, round(max_seconds * RATE_HZ))
    flushed, last_warn = 0, -math.inf
    flush_ticks = max(1, round(FLUSH_EVERY_S * RATE_HZ))
    k = 0
    while k < max_ticks:
        scheduled = k * PERIOD_S
        clock.wait_until(scheduled)
        actual = clock.now()
        lag = actual - scheduled
        if not clock.simulated and lag >= PERIOD_S:  # fell behind: skip the missed ticks
            skip = int(lag // PERIOD_S)
            out.skipped += skip
            k += skip
            continue
        overrun = lag > OVERRUN_S
        if overrun:
            out.overruns += 1
            if time.monotonic() - last_warn > 1.0:
                last_warn = time.monotonic()
                stderr.print(f"[yellow]warning: tick {k} started {lag * 1000:.0f} ms late "
                             f"({out.overruns} overruns so far)[/yellow]")  # fmt: skip
        state, action = session.observe(actual)
        frames = {name: session.grab(name) for name in session.cameras}
        for msg, host in session.tap.drain():  # raw CAN since the last tick, oldest first
            t_log = msg.timestamp if clock.simulated else clock.from_host(host)
            writer.can(msg.arbitration_id, msg.data, msg.timestamp, clock.log_ns(t_log),
                       ns(msg.timestamp))  # fmt: skip
            out.can_frames += 1
        now_bus = clock.bus_time(actual)
        t_state = actual if clock.simulated else clock.from_host(state.host_time["joints"])
        writer.json(STATE_TOPIC, k, _state_json(k, state, now_bus), clock.log_ns(t_state),
                    ns(state.bus_time["joints"]))  # fmt: skip
        t_action = actual if clock.simulated else clock.from_host(action.host_time)
        writer.json(ACTION_TOPIC, k, _action_json(k, action, now_bus), clock.log_ns(t_action),
                    ns(action.bus_time))  # fmt: skip
        for name, frame in frames.items():
            receive = frame.meta.get("receive_time")
            t_img = actual if clock.simulated or receive is None else clock.from_host(receive)
            jpeg = encode_image(frame.image, ".jpg", JPEG_QUALITY)
            writer.image(name, k, jpeg, clock.log_ns(t_img), clock.log_ns(t_img))
            if ground_truth is not None:
                writer.masks(name, k, *ground_truth(name), clock.log_ns(t_img))
        wall = time.monotonic() - wall0
        writer.json(TICK_TOPIC, k, {"index": k, "scheduled_s": round(scheduled, 9),
                                    "actual_s": round(actual, 9), "lag_s": round(lag, 6),
                                    "overrun": overrun, "wall_s": round(wall, 4)},
                    clock.log_ns(actual), clock.log_ns(actual))  # fmt: skip
        out.ticks += 1
        out.lags.append(lag)
        if out.ticks - flushed >= flush_ticks:  # a chunk per second: what a crash can lose
            writer.flush()
            flushed = out.ticks
        if on_tick is not None:
            on_tick(k, out)
        k += 1
        key = controls.poll()
        if key == "redo":
            out.redo, out.end_reason = True, "re-record"
            break
        if key in ("end", "stop"):
            out.end_reason, out.stop = "key", key == "stop"
            break
        if controls.signal:
            out.end_reason, out.stop = f"signal {controls.signal}", True
            break
        reason = session.episode_over()
        if reason:
            out.end_reason = reason
            break
    else:
        out.end_reason = "max_seconds"
    out.wall_s = time.monotonic() - wall0
    return out


# ---------------------------------------------------------------------------------------------
# A run of episodes


SIGNAL_EXIT_CODES = {"SIGINT": 130, "SIGTERM": 143}  # 128 + the signal number, as shells do


def exit_status(summary: dict[str, Any]) -> int:
    """The exit status of a record-demo run: 130 / 143 when SIGINT / SIGTERM ended it (after
    the clean finish of the episode), else 0."""
    stopped = str(summary.get("stopped_by") or "")
    return SIGNAL_EXIT_CODES.get(stopped.removeprefix("signal "), 0)


def open_session(ws: Workspace, robot: str, task: str, active: str, passive: str,
                 distractors: int = 0) -> Session:  # fmt: skip
    if robot not in ROBOTS:
        raise FomtoolError(f"unknown robot {robot!r}: use one of {', '.join(ROBOTS)}")
    if robot == "sim":
        return SimSession(ws, task, active, passive, distractors)
    from fomtool.sim.tasks import get_task

    get_task(task)
    for role, fo in (("active", active), ("passive", passive)):
        if not (ws.card_path(fo).exists() or fo in _passive_props(ws)):
            known = ", ".join(ws.fo_ids()) or "none"
            raise FomtoolError(f"unknown {role} FO {fo!r} in {ws.root} (known: {known})")
    return PiperSession(ws)


def _passive_props(ws: Workspace) -> set[str]:
    """Passive task props of a simulated world (basket, goal pad...), which have no FO card."""
    from fomtool.sim.world import load_spec, world_exists

    return {o.id for o in load_spec(ws).passives} if world_exists(ws) else set()


def record_demos(
    ws: Workspace,
    task: str,
    active: str,
    passive: str,
    robot: str = "sim",
    episodes: int = 1,
    seed: int = 0,
    distractors: int = 0,
    max_seconds: float | None = None,
    keys: bool | None = None,
    session: Session | None = None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Record `episodes` episodes into demos/<task>/ (added after those already there).
    Returns (summary, one row per recorded episode)."""
    if episodes < 1:
        raise FomtoolError("--episodes must be at least 1")
    if distractors < 0:
        raise FomtoolError("--distractors must be 0 or more")
    check_writable(ws.demos_dir(task), "demos folder")  # before the robot is opened
    session = session or open_session(ws, robot, task, active, passive, distractors)
    max_seconds = max_seconds or DEFAULT_MAX_SECONDS[session.robot]
    folder = ws.demos_dir(task)
    rows: list[dict[str, Any]] = []
    wall0 = time.monotonic()
    stopped_by = None
    try:
        with Controls(keys) as controls:
            attempt = 0
            while len(rows) < episodes:
                # another recording on this folder may take the same number meanwhile:
                # claiming it (O_EXCL) moves this one to the next free number
                path, file = claim_episode(folder, next_episode_path(folder))
                index = int(path.name.split(".")[0].removeprefix("episode_"))
                row, outcome = _one_episode(
                    session, ws, (path, file), index, (task, active, passive, distractors),
                    (seed, index, attempt), max_seconds, controls,
                )  # fmt: skip
                if outcome.redo:
                    attempt += 1
                    stderr.print(f"episode {index}: discarded, recording it again")
                    continue
                attempt = 0
                rows.append(row)
                if outcome.stop:
                    stopped_by = outcome.end_reason
                    break
    finally:
        session.close()
    ok = [r["success"] for r in rows if r["success"] is not None]
    summary = {
        "task": task,
        "robot": session.robot,
        "episodes": len(rows),
        "folder": str(folder),
        "ticks": sum(r["ticks"] for r in rows),
        "simulated_s": round(sum(r["duration_s"] for r in rows), 2),
        "wall_s": round(time.monotonic() - wall0, 2),
        "success_rate": round(sum(ok) / len(ok), 3) if ok else None,
        "overruns": sum(r["overruns"] for r in rows),
        "stopped_by": stopped_by,
    }
    if session.robot != "sim":
        summary.pop("simulated_s")
    return summary, rows


def _one_episode(
    session: Session,
    ws: Workspace,
    claimed: tuple[Any, Any],
    index: int,
    what: tuple[str, str, str, int],
    episode_seed: tuple[int, int, int],
    max_seconds: float,
    controls: Controls,
) -> tuple[dict[str, Any], EpisodeOutcome]:
    task, active, passive, distractors = what
    seed = episode_seed[0]
    path, file = claimed
    try:
        extra = session.begin(episode_seed)
    except BaseException:  # give the claimed number back: no empty partial file stays
        file.close()
        path.with_name(path.name + PARTIAL).unlink(missing_ok=True)
        raise
    meta = {
        "task": task,
        "active": active,
        "passive": passive,
        "setting": "demo" if distractors == 0 else "distractors",
        "distractors": distractors,
        "robot": session.robot,
        "camera_names": list(session.cameras),
        "cameras": {n: c.info for n, c in session.cameras.items()},
        "rate_hz": RATE_HZ,
        "seed": seed,
        "episode_seed": list(episode_seed),
        "episode": index,
        "fomtool_version": __version__,
        "started": now_iso(),
        "workspace": str(ws.root),
        **extra,
    }
    writer = EpisodeWriter(path, meta, list(session.cameras), file,
                           masks=hasattr(session, "ground_truth"))  # fmt: skip
    with bar(f"{task} episode {index}", total=round(max_seconds * RATE_HZ)) as b:
        try:
            outcome = record_episode(session, writer, max_seconds, controls,
                                     on_tick=lambda k, o: b.advance())  # fmt: skip
        except BaseException as e:
            reason = "interrupted" if isinstance(e, KeyboardInterrupt) else f"error: {e}"
            with contextlib.suppress(Exception):
                writer.finish({"complete": False, "end_reason": reason, "finished": now_iso()})
            raise
    if outcome.redo:
        writer.discard()
        return {}, outcome
    end = {
        "complete": True,
        "end_reason": outcome.end_reason,
        "ticks": outcome.ticks,
        "duration_s": round(outcome.ticks * PERIOD_S, 3),
        "overruns": outcome.overruns,
        "skipped_ticks": outcome.skipped,
        "can_frames": outcome.can_frames,
        "wall_s": round(outcome.wall_s, 3),
        "finished": now_iso(),
        **session.end(),
    }
    final = writer.finish(end)
    row = {
        "episode": final.name,
        "ticks": outcome.ticks,
        "duration_s": end["duration_s"],
        "success": end.get("success"),
        "end": outcome.end_reason,
        "overruns": outcome.overruns,
        "can_frames": outcome.can_frames,
        "mb": round(final.stat().st_size / 1e6, 2),
    }
    return row, outcome
