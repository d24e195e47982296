"""`fomtool rollout`: a trained policy drives the simulated PiPER (or a real one), episode by
episode, each recorded to MCAP in the demonstration schema.

Every 10 Hz tick: the follower's state and both cameras' newest frames; the policy API
(`fomtool.policies.inference.Policy`) runs the segmenter with the FO memories on both views
(a lost FO keeps its last detection for `--hold` ticks, then the whole frame is searched
again), FSAE and the policy (DP replans a chunk when its 16 executed actions run out, ACT
executes its temporally ensembled action); the action becomes five 50 Hz commands
(`interpolate.py`) sent through `PiperDriver`, whose safety caps apply (limits, 0.05 rad per
command from the measured position, the watchdog). The same loop serves both robots; what
differs is the clock:

- `--robot sim`: simulated time. Each command steps the simulation 20 ms (physics, the
  follower's 200 Hz feedback) and waits until the driver has received every frame, so the
  recording's timeline is simulated time and the policy's thinking takes none of it. With
  `--paced` the loop is also held to the wall clock, as on a real arm: ticks that start late
  are overruns, a tick a whole period late is skipped, and each tick's commands keep 20 ms
  wall-clock slots from the moment its action is ready (the simulation stands still in
  between, so this measures the loop, not a world moving on).
- `--robot piper`: the wall clock (`record.WallClock`); a tick or command that starts late is
  counted as an overrun and the lateness of the 50 Hz commands is reported.

An episode ends when the task's check holds (simulation), when its time limit runs out (a
failure), or on Ctrl-C / SIGTERM: the arm is stopped where it is (held at its measured
position), the episode file is finished and readable, and the run exits 130 / 143. After any
other ending the arm returns to its initial pose. Output: `rollouts/<task>/<policy>/<setting>/`
(`<policy>-oracle` with `--masks oracle`): `episode_NNNNNN.mcap` and `summary.json`.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
import types
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from fomtool import __version__
from fomtool.data.images import encode_image, write_image
from fomtool.device import resolve_device
from fomtool.errors import FomtoolError
from fomtool.progress import bar, stderr
from fomtool.robots.piper.driver import PiperDriver, PiperState
from fomtool.robots.record import (
    JPEG_QUALITY,
    OVERRUN_S,
    SIGNAL_EXIT_CODES,
    CanTap,
    Controls,
    WallClock,
    _state_json,
    open_robot_cameras,
)
from fomtool.robots.recording import (
    ACTION_TOPIC,
    FLUSH_EVERY_S,
    RATE_HZ,
    STATE_TOPIC,
    TICK_TOPIC,
    EpisodeWriter,
    episode_paths,
    ns,
    read_episode,
    read_episode_meta,
)
from fomtool.rollout.interpolate import COMMAND_HZ, COMMAND_PERIOD_S, COMMANDS_PER_TICK, interpolate
from fomtool.workspace import (
    Workspace,
    atomic_write_json,
    check_writable,
    now_iso,
    read_json,
    remove_path,
)

PERIOD_S = 1.0 / RATE_HZ
ROBOTS = ("sim", "piper")
MASKS = ("segmenter", "oracle")
# Time limits per task (simulated s): about twice a scripted demonstration at the driver's
# capped speed; a policy that has not finished by then has failed.
TIME_LIMIT_S = {"Collect_Can": 40.0, "Push_Box": 40.0, "Lid_Cup": 45.0}
HOLD_TICKS = 3
SPEED_PERCENT = 100  # as the demonstrations' leader; the driver's step cap limits the speed
# Simulated time stands still while the policy thinks, so host-time feedback age says
# nothing about the simulated arm: its watchdog only catches a simulation that stopped.
SIM_WATCHDOG_S = 60.0
SUCCESS_HOLD_S = 0.5  # the task's check holds this long: the episode is over
HOME_TOLERANCE_RAD = 0.01
HOME_TIMEOUT_S = 20.0
STOP_SETTLE_S = 0.5  # simulation: how long the stopped arm is watched (its speed is reported)

CHUNK_TOPIC = "/policy/chunk"
DETECTIONS_TOPIC = "/fo/detections/{}"
COMMANDS_TOPIC = "/robot/commands"
_VEC = {"type": "array", "items": {"type": "number"}}
_DETECTION = {
    "type": "object",
    "properties": {
        "fo": {"type": "string"},
        "role": {"type": "string", "description": "active (the target) or passive"},
        "box_xyxy": {"type": ["array", "null"], "items": {"type": "number"},
                     "description": "normalised to the frame, [0, 1]"},
        "score": {"type": ["number", "null"]},
        "state": {"type": "string", "description": "fresh, held (last detection kept), lost, "
                  "oracle (the simulator's mask), text (dp-s2: one of the "
                  "detections of the FO's category phrase)"},
        "age": {"type": "integer", "description": "ticks since last found (-1 lost)"},
        "outline": {"type": "array", "items": _VEC, "description": "mask contour, normalised"},
    },
}  # fmt: skip
EXTRA_SCHEMAS: dict[str, dict[str, Any]] = {
    CHUNK_TOPIC: {
        "title": "fomtool.PolicyChunk",
        "description": "The chunk the policy predicted at this tick (leader joint targets in "
                       "rad and gripper in m per step): DP its 16 executed steps when it "
                       "replanned, ACT its whole chunk every tick.",
        "type": "object",
        "properties": {"tick": {"type": "integer"}, "replanned": {"type": "boolean"},
                       "actions": {"type": "array", "items": _VEC},
                       "timing_ms": {"type": "object"}},
        "required": ["tick", "replanned", "actions"],
    },
    COMMANDS_TOPIC: {
        "title": "fomtool.RobotCommands",
        "description": "The five 50 Hz commands of one tick: interpolated targets and what the "
                       "driver sent after its caps, with their scheduled and actual times.",
        "type": "object",
        "properties": {"tick": {"type": "integer"},
                       "commands": {"type": "array", "items": {"type": "object"}}},
        "required": ["tick", "commands"],
    },
}  # fmt: skip
for _cam in ("static", "wrist"):
    EXTRA_SCHEMAS[DETECTIONS_TOPIC.format(_cam)] = {
        "title": "fomtool.FODetections",
        "description": "What the policy saw of each FO in one camera at one tick.",
        "type": "object",
        "properties": {"tick": {"type": "integer"}, "camera": {"type": "string"},
                       "fos": {"type": "array", "items": _DETECTION}},
        "required": ["tick", "camera", "fos"],
    }  # fmt: skip


@dataclass
class RolloutOptions:
    policy: str
    task: str
    run: str | None = None  # default: the latest run
    robot: str = "sim"
    setting: str = "demo"
    active: str | None = None  # the target (reuse: the SimilarFO); default the DemoFO
    passive: str | None = None  # default: the demonstrations' passive object
    episodes: int = 10
    seed: int = 0
    masks: str = "segmenter"
    time_limit_s: float | None = None  # default TIME_LIMIT_S[task]
    hold_ticks: int = HOLD_TICKS
    resume: bool = False
    paced: bool = False  # simulation: hold the loop to the wall clock
    device: str = "cpu"
    threads: int = 0


# ---------------------------------------------------------------------------------------------
# The arms: simulated and real, one interface for the loop


class SimArm:
    """The simulated lab with `PiperDriver` on the simulated PiPER's virtual CAN bus."""

    robot = "sim"

    def __init__(self, ws: Workspace, paced: bool = False):
        from fomtool.sim.lab import SimLab

        self.lab = SimLab.open(ws)
        self.cameras = dict(self.lab.cameras)
        self.tap = CanTap()
        self.paced = paced
        self.wall = WallClock()
        self.t0 = 0.0
        # the bus opens before the simulation sends anything, so every frame sent reaches it
        self._bus = can.Bus(interface="virtual", channel=self.lab.channel)
        self._sent0 = self.lab.piper.frames_sent
        self._received = 0
        self.driver = PiperDriver(self._bus, "virtual", watchdog_s=SIM_WATCHDOG_S)
        self.driver.add_listener(self._count)
        self.driver.add_listener(self.tap)
        self._objmaps: dict[str, np.ndarray] = {}
        self.segmented = False  # render the object maps too (--masks oracle)
        self._connected = False
        self.task: Any = None
        self.scene: Any = None
        self.scenario: Any = None

    def _count(self, msg: can.Message, host: float, sent: bool) -> None:
        if not sent:
            self._received += 1

    def _caught_up(self) -> bool:
        return self._received >= self.lab.piper.frames_sent - self._sent0

    def _sync(self, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not self._caught_up():
            if time.monotonic() > deadline:
                raise FomtoolError(
                    "the CAN receiver did not keep up with the simulated arm within "
                    f"{timeout_s:g} s: the machine is overloaded"
                )
            time.sleep(0.0002)

    @contextlib.contextmanager
    def _pumping(self) -> Any:
        """Simulated time runs on its own (small steps) while the driver's handshakes wait
        for the arm's answers on the wall clock."""
        stop = threading.Event()

        def pump() -> None:
            while not stop.is_set():
                self.lab.advance_to(self.lab.now() + self.lab.piper.period)
                time.sleep(0.0005)

        th = threading.Thread(target=pump, name="sim-pump", daemon=True)
        th.start()
        try:
            yield
        finally:
            stop.set()
            th.join()

    def begin(self, task: Any, scenario: Any) -> dict[str, Any]:
        from fomtool.rollout.scenario import place
        from fomtool.sim.tasks import TaskScene

        lab = self.lab
        lab.piper.hooks.clear()
        place(scenario, lab.arm)
        lab.piper.reset()  # sim time 0, a fresh follower (powered, as in record-demo)
        lab.task, self.task, self.scenario = task, task, scenario
        lab.scene = self.scene = TaskScene(lab.arm, lab.spec, scenario.target, scenario.passive)
        self.tap.drain()
        lab.piper.prime()
        with self._pumping():
            if not self._connected:
                self.driver.connect(timeout=5.0)
                self._connected = True
            self.driver.set_mode_can_joint(SPEED_PERCENT, timeout=5.0)
        self._sync()
        self.t0 = lab.now()  # the handshake took a few simulated periods at rest
        self.wall.start()
        return {"world_seed": lab.spec.seed, "scenario": scenario.to_json(),
                "placements": {k: [round(v, 4) for v in p]
                               for k, p in scenario.placements.items()},
                "confusers": list(scenario.confusers),
                "task_description": task.description}  # fmt: skip

    def now(self) -> float:
        """Seconds of this episode: simulated (also when paced: the wall clock only waits)."""
        return self.lab.now() - self.t0

    def wall_now(self) -> float:
        return self.wall.now()

    def wait_until(self, t: float, wall: float | None = None) -> None:
        """Simulate up to episode time t; paced, first wait for wall-clock second `wall`
        (default t) of the episode. The simulation stands still in between: paced runs
        measure whether the loop keeps its wall-clock slots, not a world moving meanwhile."""
        if self.paced:
            self.wall.wait_until(t if wall is None else wall)
        self.lab.advance_to(self.t0 + t)
        self._sync()

    def log_ns(self, t: float) -> int:
        return ns(self.t0 + t)

    def observe(self) -> PiperState:
        return self.driver.check_watchdog()

    def grab(self, name: str) -> np.ndarray:
        if not self.segmented:
            return self.cameras[name].read().image
        frame, self._objmaps[name] = self.cameras[name].read_segmented()
        return frame.image

    def truth(self, name: str, keys: tuple[str, str], objects: tuple[str, str]
              ) -> dict[str, np.ndarray]:  # fmt: skip
        """The simulator's masks of `objects` in the last frame of `name`, under `keys`."""
        ids = self.cameras[name].renderer.ids
        objmap = self._objmaps[name]
        out = {}
        for key, obj in zip(keys, objects, strict=True):
            m = objmap == ids.index(obj) if obj in ids else None
            if m is not None and m.any():
                out[key] = m
        return out

    def command(self, c: np.ndarray) -> tuple[np.ndarray, float]:
        return self.driver.send_joint_targets(c[:6]), self.driver.send_gripper(float(c[6]))

    def outcome(self, timed_out: bool) -> dict[str, Any]:
        from fomtool.rollout.scenario import outcome

        return outcome(self.task, self.scene, self.scenario, timed_out)

    def stop(self) -> dict[str, Any]:
        """Hold the arm where it is; report how fast it still moves after STOP_SETTLE_S."""
        q = np.asarray(self.observe().joints_rad)
        self.driver.send_joint_targets(q)
        t = self.now()
        self.wait_until(t + STOP_SETTLE_S)
        speeds = self.lab.piper.plant.joint_velocities()
        return {"stopped": True, "held_at_rad": np.round(q, 5).tolist(),
                "max_joint_speed_rad_s": round(float(np.abs(speeds).max()), 5),
                "after_s": STOP_SETTLE_S}  # fmt: skip

    def home(self, q0: np.ndarray, g0: float) -> dict[str, Any]:
        return _home(self, q0, g0)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.driver.close()
        self._bus.shutdown()
        self.lab.close()


class PiperArm:
    """The real PiPER on socketcan (`robot.can_channel`) and the `[cameras]` settings, driven
    by `PiperDriver` and paced by the wall clock."""

    robot = "piper"

    def __init__(self, ws: Workspace, keys: bool | None = None):
        from fomtool.robots.piper.driver import open_bus

        self.cameras: dict[str, Any] = {}
        self.tap = CanTap()
        self.wall = WallClock()
        self.paced = True
        self.keys = os.isatty(0) if keys is None else keys
        self._bus = None
        self.driver: PiperDriver | None = None
        try:
            open_robot_cameras(ws, self.cameras)
            self._bus = open_bus(ws.settings["robot"]["can_channel"], "socketcan")
            self.driver = PiperDriver(self._bus, "socketcan")
            self.driver.add_listener(self.tap)
            self.driver.connect(timeout=2.0)
            self.driver.enable()
            self.driver.set_mode_can_joint(SPEED_PERCENT)
        except BaseException:
            self.close()
            raise

    def begin(self, task: Any, scenario: Any) -> dict[str, Any]:
        if self.keys:  # the operator sets the scene (the real desk has no placements to apply)
            stderr.print(f"set up the scene for {task.name} with {scenario['target']} and "
                         f"{scenario['passive']}, then press Enter")  # fmt: skip
            input()
        self.tap.drain()
        self.wall.start()
        return {"can_channel": self.driver.channel, "scenario": scenario}

    def now(self) -> float:
        return self.wall.now()

    wall_now = now

    def wait_until(self, t: float, wall: float | None = None) -> None:
        self.wall.wait_until(t if wall is None else wall)

    def log_ns(self, t: float) -> int:
        return self.wall.log_ns(t)

    def observe(self) -> PiperState:
        return self.driver.check_watchdog()

    def grab(self, name: str) -> np.ndarray:
        return self.cameras[name].latest().image

    def command(self, c: np.ndarray) -> tuple[np.ndarray, float]:
        return self.driver.send_joint_targets(c[:6]), self.driver.send_gripper(float(c[6]))

    def outcome(self, timed_out: bool) -> dict[str, Any]:
        """The operator's verdict in a terminal; unknown (None) without one."""
        if timed_out:
            return {"success": False, "reason": "timeout"}
        if not self.keys:
            return {"success": None, "reason": "not judged (no terminal)"}
        stderr.print("did the arm succeed? [y/n]")
        ok = input().strip().lower().startswith("y")
        return {"success": ok, "reason": "success" if ok else "operator: failed"}

    def stop(self) -> dict[str, Any]:
        q = np.asarray(self.observe().joints_rad)
        self.driver.send_joint_targets(q)
        return {"stopped": True, "held_at_rad": np.round(q, 5).tolist()}

    def home(self, q0: np.ndarray, g0: float) -> dict[str, Any]:
        return _home(self, q0, g0)

    def close(self) -> None:
        if self.driver is not None:
            self.driver.close()
        if self._bus is not None:
            self._bus.shutdown()
        for cam in self.cameras.values():
            cam.close()


def _home(arm: Any, q0: np.ndarray, g0: float) -> dict[str, Any]:
    """Stream the initial pose at 50 Hz (the driver caps each step) until the arm is there."""
    t = start = arm.now()
    target = np.array([*q0, g0])
    while True:
        state = arm.observe()
        err = float(np.abs(np.asarray(state.joints_rad) - q0).max())
        if err < HOME_TOLERANCE_RAD:
            return {"homed": True, "home_s": round(t - start, 3)}
        if t - start > HOME_TIMEOUT_S:
            return {"homed": False, "home_s": round(t - start, 3), "home_error_rad": round(err, 4)}
        arm.command(target)
        t += COMMAND_PERIOD_S
        arm.wait_until(t)


# ---------------------------------------------------------------------------------------------
# Inputs: the run, the FOs, the memories


def find_run(ws: Workspace, task: str, policy: str, run: str | None) -> Path:
    """The run folder: `run` (a run name, as train takes it), or the one whose last.pt is
    newest; its checkpoint must say it is a run of `policy` on `task`."""
    from fomtool.policies.train import checkpoint_header, run_dir

    folder = ws.policy_dir(task, policy)
    hint = f"train one with `fomtool train --policy {policy} --task {task}`"
    if run is not None:
        path = run_dir(ws, task, policy, run)
        if not (path / "last.pt").is_file():
            raise FomtoolError(f"no trained run {path} (no last.pt): {hint}")
    else:
        runs = [p for p in folder.iterdir() if (p / "last.pt").is_file()] if folder.is_dir() else []
        if not runs:
            raise FomtoolError(f"no trained run of {policy} for {task} in {folder}: {hint}")
        path = max(runs, key=lambda p: (p / "last.pt").stat().st_mtime)
    head = checkpoint_header(path / "last.pt")  # the header only: no tensor is read
    if (head["policy"], head["task"]) != (policy, task):
        raise FomtoolError(
            f"{path / 'last.pt'} is a {head['policy']} run on {head['task']}, not {policy} on "
            f"{task} (copied or moved?): roll it out with --policy {head['policy']} --task "
            f"{head['task']}, or train {policy} on {task}"
        )
    return path


def run_fos(ws: Workspace, meta: dict[str, Any]) -> tuple[str | None, str | None]:
    """(active, passive) FO of the run's demonstrations (its first training episode)."""
    from mcap.reader import make_reader

    names = meta.get("train_episodes") or meta.get("episodes") or []
    for name in names:
        path = ws.demos_dir(meta["task"]) / name
        if not path.is_file():
            continue
        with open(path, "rb") as f, contextlib.suppress(Exception):
            for record in make_reader(f).iter_metadata():
                if record.name == "episode":
                    return record.metadata.get("active"), record.metadata.get("passive")
    return None, None


def _fo_handle(ws: Workspace, fo: str, world: Any) -> Any:
    """What dp-s2 needs of an FO without a memory: its id and category phrase."""
    phrase = ws.load_card(fo).phrase if ws.card_path(fo).exists() else ""
    if not phrase and world is not None:
        phrase = getattr(world.get(fo), "phrase", "")
    if not phrase:
        raise FomtoolError(f"FO {fo!r} has no card and no category phrase for the text prompt")
    return types.SimpleNamespace(fo_id=fo, phrase=phrase)


def output_dir(ws: Workspace, task: str, policy: str, masks: str, setting: str) -> Path:
    return ws.rollout_dir(task, f"{policy}-oracle" if masks == "oracle" else policy, setting)


# ---------------------------------------------------------------------------------------------
# One episode


@dataclass
class EpisodeResult:
    ticks: int = 0
    overruns: int = 0
    skipped: int = 0  # paced: ticks skipped after the loop fell a period behind
    span_ticks: int = 0  # the last tick's index + 1: the episode's length in ticks
    can_frames: int = 0
    end_reason: str = ""
    stop: bool = False
    command_lags: list[float] = field(default_factory=list)  # wall s (paced / real arm)
    timing: dict[str, list[float]] = field(default_factory=dict)  # per tick, s
    end: dict[str, Any] = field(default_factory=dict)


def _action_json(tick: int, a: np.ndarray) -> dict[str, Any]:
    return {"tick": tick, "joints_rad": [round(float(v), 6) for v in a[:6]],
            "gripper_m": round(float(a[6]), 6), "speed_percent": SPEED_PERCENT,
            "age_s": 0.0}  # fmt: skip


def _detections_json(policy: Any, tick: int, camera: str,
                     labels: dict[str, tuple[str, str]]) -> dict[str, Any]:  # fmt: skip
    fos = []
    hold = policy.hold
    for key, (role, fo) in labels.items():
        if hold is None:
            continue
        seen = hold.prompted.get((camera, key)) or [hold.seen.get((camera, key))]
        fos += [{"fo": fo, "role": role, "box_xyxy": d.box_xyxy, "score": d.score,
                 "state": d.state, "age": d.age, "outline": d.outline}
                for d in seen if d is not None]  # fmt: skip
    return {"tick": tick, "camera": camera, "fos": fos}


def run_episode(
    arm: Any,
    policy: Any,
    writer: EpisodeWriter,
    time_limit_s: float,
    controls: Controls,
    oracle: tuple[str, str] | None = None,
    labels: dict[str, tuple[str, str]] | None = None,
    on_tick: Callable[[int], None] | None = None,
) -> EpisodeResult:
    """The 10 Hz loop of one episode (the arm already set up by `arm.begin`). `oracle`:
    (target, passive) whose simulator masks feed FSAE; `labels`: the policy's FO keys ->
    (role, FO id) for the detection topics. Returns how it ended; the caller finishes the
    recording."""
    out = EpisodeResult()
    labels = labels or {}
    keys = tuple(policy.fo_ids)
    max_ticks = max(1, round(time_limit_s * RATE_HZ))
    state = arm.observe()
    q0 = np.asarray(state.joints_rad, dtype=np.float64)
    g0 = float(state.gripper_m)
    prev = np.array([*q0, g0])
    wall0 = time.monotonic()
    flushed, since_ok, timed_out = 0, None, False
    flush_ticks = max(1, round(FLUSH_EVERY_S * RATE_HZ))
    k = 0
    while True:
        if k >= max_ticks:
            out.end_reason, timed_out = "time_limit", True
            break
        scheduled = k * PERIOD_S
        arm.wait_until(scheduled)
        lag = (arm.wall_now() if arm.paced else arm.now()) - scheduled
        if arm.paced and lag >= PERIOD_S:  # fell behind: skip the ticks missed, as record-demo
            skip = int(lag // PERIOD_S)
            out.skipped += skip
            k += skip
            continue
        overrun = arm.paced and lag > OVERRUN_S
        out.overruns += int(overrun)
        state = arm.observe()
        if state.end_pose is None or state.gripper_m is None:
            raise FomtoolError("the arm reports no flange pose or gripper opening")
        images = {name: arm.grab(name) for name in arm.cameras}
        truth = None
        if oracle is not None:
            truth = {name: arm.truth(name, keys, oracle) for name in arm.cameras}
        t0 = time.perf_counter()
        action = policy.step(images, state.end_pose.as_tuple(), state.gripper_m, truth)
        step_s = time.perf_counter() - t0
        for key in ("segment", "fsae", "policy"):
            out.timing.setdefault(key, []).append(policy.timings.get(f"{key}_s", 0.0))
        out.timing.setdefault("step", []).append(step_s)
        commands = []
        # paced: the five commands' wall-clock slots start when the action is ready (a late
        # tick shifts them rather than bursting them out), so their lateness is the 50 Hz
        # stream's own jitter; on the timeline they stay 20 ms apart from the tick
        start = max(scheduled, arm.wall_now()) if arm.paced else scheduled
        for j, c in enumerate(interpolate(prev, action, COMMANDS_PER_TICK)):
            t_cmd = scheduled + j * COMMAND_PERIOD_S
            slot = start + j * COMMAND_PERIOD_S
            arm.wait_until(t_cmd, slot)
            c_lag = arm.wall_now() - slot if arm.paced else 0.0
            q_sent, g_sent = arm.command(c)
            if arm.paced:
                out.command_lags.append(c_lag)
            commands.append({"t_s": round(t_cmd, 4), "slot_s": round(slot, 6),
                             "lag_s": round(c_lag, 6),
                             "target": np.round(c, 6).tolist(),
                             "sent_joints_rad": np.round(q_sent, 6).tolist(),
                             "sent_gripper_m": round(float(g_sent), 6)})  # fmt: skip
        prev = action
        # -- record the tick ---------------------------------------------------------------
        t_log = arm.log_ns(scheduled)
        for msg, _host in arm.tap.drain():
            writer.can(msg.arbitration_id, msg.data, msg.timestamp, t_log, ns(msg.timestamp))
            out.can_frames += 1
        writer.json(STATE_TOPIC, k, _state_json(k, state, state.bus_time["joints"]), t_log,
                    ns(state.bus_time["joints"]))  # fmt: skip
        writer.json(ACTION_TOPIC, k, _action_json(k, action), t_log, t_log)
        for name, img in images.items():
            writer.image(name, k, encode_image(img, ".jpg", JPEG_QUALITY), t_log, t_log)
            writer.json(DETECTIONS_TOPIC.format(name), k,
                        _detections_json(policy, k, name, labels), t_log, t_log)  # fmt: skip
        chunk = policy.last_chunk if policy.replanned else None
        timing_ms = {key: round(v[-1] * 1000, 2) for key, v in out.timing.items()}
        writer.json(CHUNK_TOPIC, k, {"tick": k, "replanned": policy.replanned,
                                     "actions": [] if chunk is None else
                                     np.round(chunk, 5).tolist(), "timing_ms": timing_ms},
                    t_log, t_log)  # fmt: skip
        writer.json(COMMANDS_TOPIC, k, {"tick": k, "commands": commands}, t_log, t_log)
        writer.json(TICK_TOPIC, k, {"index": k, "scheduled_s": round(scheduled, 9),
                                    "actual_s": round(scheduled + lag, 9), "lag_s": round(lag, 6),
                                    "overrun": bool(overrun),
                                    "wall_s": round(time.monotonic() - wall0, 4)},
                    t_log, t_log)  # fmt: skip
        out.ticks += 1
        out.span_ticks = k + 1
        if out.ticks - flushed >= flush_ticks:  # a chunk per second: what a crash can lose
            writer.flush()
            flushed = out.ticks
        if on_tick is not None:
            on_tick(k)
        if controls.signal:
            out.end_reason, out.stop = f"signal {controls.signal}", True
            break
        if arm.robot == "sim":
            ok = arm.outcome(False)["success"]
            since_ok = (since_ok if since_ok is not None else arm.now()) if ok else None
            if since_ok is not None and arm.now() - since_ok >= SUCCESS_HOLD_S - 1e-9:
                out.end_reason = "success"
                break
        k += 1
    if out.stop:
        out.end = {"outcome": {"success": False, "reason": out.end_reason}, **arm.stop()}
        return out
    result = arm.outcome(timed_out)
    out.end = {"outcome": result, **arm.home(q0, g0)}
    return out


# ---------------------------------------------------------------------------------------------
# A run of episodes


def _prepare(ws: Workspace, opts: RolloutOptions) -> dict[str, Any]:
    """Every check that needs no model, cheapest first; returns what the run needs."""
    from fomtool.policies.train import POLICIES
    from fomtool.rollout.scenario import SETTINGS
    from fomtool.sim.tasks import get_task

    task = get_task(opts.task)
    if opts.policy not in POLICIES:
        raise FomtoolError(f"unknown policy {opts.policy!r}: use one of {', '.join(POLICIES)}")
    if opts.setting not in SETTINGS:
        raise FomtoolError(f"unknown setting {opts.setting!r}: use one of {', '.join(SETTINGS)}")
    if opts.robot not in ROBOTS:
        raise FomtoolError(f"unknown robot {opts.robot!r}: use one of {', '.join(ROBOTS)}")
    if opts.masks not in MASKS:
        raise FomtoolError(f"unknown --masks {opts.masks!r}: use one of {', '.join(MASKS)}")
    vision = POLICIES[opts.policy][1]
    if opts.masks == "oracle" and (opts.robot != "sim" or vision != "fsae"):
        raise FomtoolError("--masks oracle feeds FSAE the simulator's masks: it needs --robot "
                           f"sim and an FSAE policy (dp, act), not {opts.robot} {opts.policy}")
    if opts.setting == "reuse" and vision == "scene":
        raise FomtoolError(f"{opts.policy} sees the whole scene and cannot be told which FO to "
                           "handle: the reuse setting needs dp, act or dp-s2")  # fmt: skip
    if opts.episodes < 1:
        raise FomtoolError("--episodes must be at least 1")
    if opts.hold_ticks < 0:
        raise FomtoolError("--hold must be 0 or more ticks")
    limit = opts.time_limit_s if opts.time_limit_s is not None else TIME_LIMIT_S[task.name]
    if not (math.isfinite(limit) and limit > 0):
        raise FomtoolError(f"--time-limit {limit}: give a positive number of seconds")
    world = None
    if opts.robot == "sim":
        from fomtool.sim.world import load_spec

        world = load_spec(ws)
        for fo in (opts.active, opts.passive):
            if fo is not None and fo not in {o.id for o in world.objects}:
                raise FomtoolError(f"FO {fo!r} is not in the simulated world")
        if opts.active is not None and opts.setting != "reuse":
            task.check(world, opts.active, opts.passive or _default_passive(task, world))
    resolve_device(opts.device)
    run_dir = find_run(ws, opts.task, opts.policy, opts.run)
    # before the segmenter and the policy load: a folder that cannot be written fails now
    check_writable(output_dir(ws, opts.task, opts.policy, opts.masks, opts.setting),
                   "rollouts folder")  # fmt: skip
    return {"task": task, "vision": vision, "world": world, "run_dir": run_dir,
            "time_limit_s": float(limit)}  # fmt: skip


def _default_passive(task: Any, world: Any) -> str:
    return next(o.id for o in world.objects if o.category == task.passive_category)


def run_rollouts(
    ws: Workspace,
    opts: RolloutOptions,
    segmenter: Any = None,
    keys: bool | None = None,
    arm: Any = None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Run `opts.episodes` episodes; returns (summary, one row per episode). The summary is
    also `rollouts/<task>/<policy>/<setting>/summary.json`, rewritten after every episode."""
    import torch

    from fomtool.memory import bank
    from fomtool.policies.inference import DetectionHold, Policy
    from fomtool.rollout.scenario import scenario_for

    p = _prepare(ws, opts)
    task, world, run_dir = p["task"], p["world"], p["run_dir"]
    if opts.threads:
        torch.set_num_threads(opts.threads)
    if segmenter is None and p["vision"] != "scene":
        from fomtool.seg.sam3 import Segmenter

        segmenter = Segmenter.from_settings(ws.settings["segmenter"])
    policy = Policy.load(ws, run_dir, segmenter if p["vision"] != "scene" else None, opts.device)
    demo_active, demo_passive = run_fos(ws, policy.meta)
    passive = opts.passive or demo_passive
    if opts.setting == "reuse":
        demo_fo, reuse_target = demo_active, opts.active
    else:
        demo_fo, reuse_target = opts.active or demo_active, None
    if demo_fo is None or passive is None:
        raise FomtoolError(f"the demonstrations of {run_dir} are not in {ws.demos_dir(opts.task)}"
                           ": name the FOs with --active and --passive")  # fmt: skip
    scenarios = []
    if world is not None:  # the scenes first: a setting that cannot be placed fails now
        scenarios = [scenario_for(task, world, demo_fo, passive, opts.setting, i, opts.seed,
                                  reuse_target) for i in range(opts.episodes)]  # fmt: skip
        target = scenarios[0].target
    else:
        target = reuse_target or demo_fo
        if opts.setting == "reuse" and reuse_target is None:
            raise FomtoolError("--setting reuse on the real arm: name the SimilarFO with --active")
        for role, fo in (("active", target), ("passive", passive)):
            if ws.card_path(fo).exists():
                card = ws.load_card(fo)
                want = task.active_category if role == "active" else task.passive_category
                if card.category != want:
                    raise FomtoolError(f"{task.name} needs a {want} as the {role} object, but "
                                       f"{fo!r} is a {card.category}")  # fmt: skip
    oracle = opts.masks == "oracle"
    if p["vision"] == "fsae" and not oracle:  # the target's own memory: nothing retrained
        policy.set_fos(bank.load(ws, target, policy.seg), bank.load(ws, passive, policy.seg))
    elif p["vision"] == "s2":
        policy.set_fos(*(bank.load(ws, fo, policy.seg) if bank.exists(ws, fo)
                         else _fo_handle(ws, fo, world) for fo in (target, passive)))  # fmt: skip
    if p["vision"] != "scene":
        policy.hold = DetectionHold(opts.hold_ticks)
    labels = dict(zip(policy.fo_ids, (("active", target), ("passive", passive)), strict=True))
    folder = output_dir(ws, opts.task, opts.policy, opts.masks, opts.setting)
    summary = _start_summary(folder, opts, run_dir, (demo_fo, target, passive),
                             p["time_limit_s"], opts.masks if p["vision"] == "fsae" else None)
    done = {e["index"] for e in summary["episodes"]}
    arm = arm or (SimArm(ws, opts.paced) if opts.robot == "sim" else PiperArm(ws, keys))
    arm.segmented = oracle
    wall0 = time.monotonic()
    rows: list[dict[str, Any]] = []
    lags: list[float] = []
    timing: dict[str, list[float]] = {}
    try:
        with Controls(keys=False) as controls, bar(f"rollout {opts.policy} {opts.setting}",
                                             total=opts.episodes) as b:  # fmt: skip
            b.advance(len(done))
            for i in range(opts.episodes):
                if i in done:
                    continue
                scenario = scenarios[i] if scenarios else {"target": target, "passive": passive}
                res, row = _one_episode(arm, policy, task, scenario, folder, i, opts, summary,
                                        (p["time_limit_s"], controls, oracle, labels))
                lags += res.command_lags
                for key, v in res.timing.items():
                    timing.setdefault(key, []).extend(v)
                if res.stop:
                    summary["stopped_by"] = res.end_reason
                    atomic_write_json(folder / "summary.json", summary)
                    break
                rows.append(row)
                summary["episodes"].append(row)
                _totals(summary)
                atomic_write_json(folder / "summary.json", summary)
                write_image(folder / f"episode_{i:06d}.png",  # for a person to look at
                            read_episode(folder / row["file"]).strip())  # fmt: skip
                b.advance(1, ok=f"{summary['successes']}/{summary['n']}")
    finally:
        arm.close()
    summary["wall_s"] = round(time.monotonic() - wall0, 2)
    summary["complete"] = summary["n"] >= opts.episodes and not summary.get("stopped_by")
    summary["timing_ms"] = {k: round(float(np.mean(v)) * 1000, 2) for k, v in timing.items() if v}
    if lags:
        summary["command_lag_ms"] = {"mean": round(float(np.mean(lags)) * 1000, 3),
                                     "max": round(float(np.max(lags)) * 1000, 3)}  # fmt: skip
    atomic_write_json(folder / "summary.json", summary)
    return summary, rows


def _start_summary(folder: Path, opts: RolloutOptions, run_dir: Path,
                   fos: tuple[str, str, str], limit: float, masks: str | None
                   ) -> dict[str, Any]:  # fmt: skip
    """A fresh summary, or (--resume) the earlier one, whose settings must match. `masks`:
    where FSAE's masks come from (None: a policy without FSAE), as train's summary says."""
    demo_fo, target, passive = fos
    base = {"task": opts.task, "policy": opts.policy, "run": run_dir.name,
            "setting": opts.setting, "masks": masks, "demo_fo": demo_fo,
            "target": target, "passive": passive, "seed": opts.seed, "robot": opts.robot,
            "time_limit_s": limit, "hold_ticks": opts.hold_ticks}  # fmt: skip
    path = folder / "summary.json"
    existing = folder.is_dir() and (path.exists() or episode_paths(folder))
    if existing and not opts.resume:
        raise FomtoolError(f"{folder} holds an earlier rollout: continue it with --resume or "
                           "move it away")  # fmt: skip
    if not existing:
        return {**base, "episodes": [], "successes": 0, "n": 0, "stopped_by": None}
    old = read_json(path, "rollout summary") if path.exists() else {"episodes": []}
    changed = [k for k, v in base.items() if k in old and old[k] != v]
    if changed:
        raise FomtoolError(f"--resume continues {folder} with its own settings; "
                           f"{', '.join(changed)} differ")  # fmt: skip
    episodes = list(old.get("episodes", []))
    listed = {e["file"] for e in episodes}
    unlisted = []  # files of this stage's that the summary does not count
    for f in episode_paths(folder):
        if f.name in listed:
            continue
        end = read_episode_meta(f) if not f.name.endswith(".partial") else None
        if end and end.get("complete") and not str(end.get("end_reason", "")).startswith("signal"):
            # finished, but killed before the summary counted it: counted now, not run again
            episodes.append(episode_row(int(end.get("episode", -1)), f.name, end))
        else:
            unlisted.append(f)  # unfinished, or stopped by a signal: run again
    beyond = sorted(e["index"] for e in episodes if e["index"] >= opts.episodes)
    if beyond:
        raise FomtoolError(
            f"{folder} holds {len(episodes)} finished episodes, {len(beyond)} of them beyond "
            f"--episodes {opts.episodes} (episode_{beyond[0]:06d} on): resume with --episodes "
            f"{max(beyond) + 1} to keep them, or move the folder away to start again"
        )
    for f in unlisted:
        remove_path(f)
    summary = {**base, "episodes": sorted(episodes, key=lambda e: e["index"]), "stopped_by": None}
    _totals(summary)
    return summary


def episode_row(index: int, file: str, end: dict[str, Any]) -> dict[str, Any]:
    """The summary's row of a finished episode, from the end metadata of its file."""
    result = end.get("outcome") or {}
    row = {"index": index, "success": bool(end.get("success")), "reason": end.get("reason"),
           "seconds": end.get("duration_s"), "ticks": end.get("ticks"), "file": file,
           "overruns": end.get("overruns", 0), "skipped_ticks": end.get("skipped_ticks", 0),
           "wall_s": end.get("wall_s")}  # fmt: skip
    if "moved_m" in result:  # simulation: what the arm moved, for the report's failure table
        row["target_moved_m"] = result["moved_m"].get(result["target"])
        row["confusers_moved"] = list(result["confusers_moved"])
    return row


def _totals(summary: dict[str, Any]) -> None:
    eps = summary["episodes"]
    summary["successes"] = sum(1 for e in eps if e["success"])
    summary["n"] = len(eps)
    summary["overruns"] = sum(e.get("overruns", 0) for e in eps)  # paced / real arm only
    summary["skipped_ticks"] = sum(e.get("skipped_ticks", 0) for e in eps)


def _one_episode(arm: Any, policy: Any, task: Any, scenario: Any, folder: Path, index: int,
                 opts: RolloutOptions, summary: dict[str, Any], how: tuple
                 ) -> tuple[EpisodeResult, dict[str, Any]]:  # fmt: skip
    limit, controls, oracle, labels = how
    extra = arm.begin(task, scenario)
    policy.reset()
    target, passive = summary["target"], summary["passive"]
    meta = {
        "task": opts.task, "active": target, "passive": passive, "setting": opts.setting,
        "demo_fo": summary["demo_fo"], "policy": opts.policy, "run": summary["run"],
        "masks": summary["masks"], "robot": arm.robot, "camera_names": list(arm.cameras),
        "cameras": {n: c.info for n, c in arm.cameras.items()}, "rate_hz": RATE_HZ,
        "command_hz": COMMAND_HZ, "seed": opts.seed, "episode": index,
        "time_limit_s": limit, "hold_ticks": opts.hold_ticks, "paced": arm.paced,
        "fomtool_version": __version__, "started": now_iso(), "kind": "rollout", **extra,
    }  # fmt: skip
    path = folder / f"episode_{index:06d}.mcap"
    folder.mkdir(parents=True, exist_ok=True)
    writer = EpisodeWriter(path, meta, list(arm.cameras), extra=EXTRA_SCHEMAS)
    wall0 = time.monotonic()
    detections = {}
    with bar(f"{opts.task} episode {index}", total=round(limit * RATE_HZ)) as b:
        try:
            res = run_episode(arm, policy, writer, limit, controls,
                              (target, passive) if oracle else None, labels,
                              on_tick=lambda k: b.advance())  # fmt: skip
        except BaseException as e:
            if isinstance(e, KeyboardInterrupt):  # a second Ctrl-C: stop the arm, keep the file
                with contextlib.suppress(Exception):
                    arm.driver.quick_stop()
            reason = "interrupted" if isinstance(e, KeyboardInterrupt) else f"error: {e}"
            with contextlib.suppress(Exception):
                writer.finish({"complete": False, "end_reason": reason, "finished": now_iso()})
            raise
    if policy.hold is not None:
        detections = dict(policy.hold.counts)
    result = res.end["outcome"]
    end = {
        "complete": True, "end_reason": res.end_reason, "ticks": res.ticks,
        "duration_s": round(res.span_ticks * PERIOD_S, 3), "overruns": res.overruns,
        "skipped_ticks": res.skipped,
        "can_frames": res.can_frames, "wall_s": round(time.monotonic() - wall0, 3),
        "finished": now_iso(), "success": result["success"], "reason": result["reason"],
        "outcome": result, "detections": detections,
        **{k: v for k, v in res.end.items() if k != "outcome"},
    }  # fmt: skip
    final = writer.finish(end)
    return res, episode_row(index, final.name, end)


def exit_status(summary: dict[str, Any]) -> int:
    """130 / 143 when SIGINT / SIGTERM ended the run (after the episode's clean finish)."""
    stopped = str(summary.get("stopped_by") or "")
    return SIGNAL_EXIT_CODES.get(stopped.removeprefix("signal "), 0)
