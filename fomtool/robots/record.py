"""`fomtool record-demo`: teleoperated demonstrations into MCAP, from the real PiPER or the
simulated lab, through the one tick loop (fomtool/robots/loop.py) on a listening `Robot`.

Each 10 Hz tick takes the newest follower feedback and leader command from the robot (the host
only listens: the leader arm drives the follower), the newest frame of each camera, and every
raw CAN frame since the last tick, and writes them to the episode's MCAP file
(`fomtool.data.episodes`). What differs is the robot and its clock:

- `--robot piper`: the wall clock; the bus is socketcan `robot.can_channel`, the cameras those
  of the `[cameras]` settings, the operator moves the leader arm. Ticks that start late are
  warned about and counted (overruns); a loop more than a period behind skips the ticks it
  missed (they show as gaps in `demos validate`).
- `--robot sim`: simulated time; the scene (`ScriptedDemo`) places the objects, randomised per
  episode (`--seed`, episode number), and a scripted leader arm does the task on the virtual
  CAN bus; the demonstrator ends an episode when it is done, and the success check is recorded.

Ending: in a terminal `n`/Enter ends the episode, `r` discards and re-records it, `q` ends it
and stops; SIGINT and SIGTERM end the episode cleanly and stop (a second SIGINT aborts).
`--max-seconds` caps every episode.

Recovery data (`--noise SIGMA`, simulation): DART (Laskey et al. 2017) injects Gaussian noise
into the supervisor's control while recording its clean control as the label, so that the
demonstrations visit the states a learner's own errors lead to and show how the supervisor
comes back from them. Here the noise is added to the scripted leader's six joint targets, one
draw N(0, SIGMA^2) per joint and 10 Hz keyframe (the 50 Hz frames interpolate between the
noisy keyframes, as a rollout interpolates a policy's actions); the gripper is left clean. The
follower executes the noisy command, `/robot/state` records where that took it, and
`/robot/action` holds the demonstrator's clean command of the same tick (the label); the
executed one is `/robot/action_executed`. The demonstrator's closed loop does the recovering:
its keyframes chain from its own clean plan, each motion is planned from the scene when the
last is done, and it waits for the arm to settle (within the noise) before the next one.

The demonstrator's pacing (`--pauses F`, simulation): its pauses (after arriving at a grasp,
after closing, over the goal before releasing...) last F times as long as its style draws
them. The scripted demonstrator closes 0.08-0.24 s after it arrives; a longer hold there shows
a learner that a grasp closes at a standstill, where it has arrived.

Clutter beside the target (`--beside N`, simulation): N objects of other coarse categories
stand 5-40 mm beside the active FO, where the `similar` rollout setting stands its
look-alikes, drawn after the task's positions (the same seed puts the task's objects on the
same spots). The backbone's features inside the target's mask see its neighbours
(bench/diagnostics/lookalike_context.py), so a policy trained only on the target alone meets
neighbours for the first time beside its look-alikes; these demonstrations show it
neighbours, never look-alikes (`--distractors` stands other categories clear of the task's
objects).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from fomtool import __version__
from fomtool.data.episodes import (
    ACTION_TOPIC,
    JPEG_QUALITY,
    PARTIAL,
    RATE_HZ,
    STATE_TOPIC,
    EpisodeWriter,
    action_message,
    claim_episode,
    next_episode_path,
    ns,
    state_message,
)
from fomtool.data.episodes.format import SCHEMAS
from fomtool.data.images import encode_image
from fomtool.errors import FomtoolError
from fomtool.progress import bar, stderr
from fomtool.robots.controls import Controls
from fomtool.robots.loop import PERIOD_S, Tick, TickCount, run_ticks
from fomtool.robots.open import open_robot
from fomtool.robots.robot import ROBOTS, Robot
from fomtool.workspace import Workspace, check_writable, now_iso

POST_ROLL_S = 0.5  # simulation: keep recording this long after the demonstrator is done
EXECUTED_TOPIC = "/robot/action_executed"  # --noise: the command the follower was sent
NOISE_STREAM = 0xDA27  # the noise's own random stream: the same seed places the same scene
# --noise: the demonstrator counts the arm as settled within this many sigmas of its clean
# target (its own 0.01 rad tolerance would wait out every motion's 1.5 s cap under noise)
SETTLE_SIGMAS = 3.0
MAX_PAUSES = 10.0  # --pauses: beyond this a demonstration is mostly standing still
MAX_NOISE_RAD = 0.5  # beyond this the follower's speed limits, not the noise, shape the motion
EXECUTED_SCHEMA = {**SCHEMAS[ACTION_TOPIC], "title": "fomtool.RobotActionExecuted",
                   "description": "--noise: the leader's command the follower executed at one "
                                  "tick (the clean label is /robot/action)."}  # fmt: skip
DEFAULT_MAX_SECONDS = {"sim": 30.0, "piper": 60.0}


# ---------------------------------------------------------------------------------------------
# Scenes: what an episode is about


def noisy_leader(sigma_rad: float, rng: np.random.Generator, *args: Any) -> Any:
    """A `ScriptedLeader` (its arguments `args`) whose published joint targets carry DART noise:
    keyframe k's six targets + eps_k, eps_k ~ N(0, sigma_rad^2) per joint, drawn in keyframe
    order (so a keyframe's noise depends on the seed and k only); the gripper stays clean.
    `clean(t)` is the noiseless 50 Hz command at t; `last_clean` that of the newest frames
    published (what the tick's label is)."""
    from fomtool.robots.piper import protocol as P
    from fomtool.sim.demonstrator import SETTLE_TOL_RAD, ScriptedLeader

    lo, hi = np.asarray(P.JOINT_LIMITS_RAD).T

    # defined here, as ScriptedDemo imports the simulator: only a simulated recording loads it
    class NoisyLeader(ScriptedLeader):
        def __init__(self) -> None:
            super().__init__(*args)
            self.sigma, self._rng = sigma_rad, rng
            self._eps: list[np.ndarray] = []
            self.last_clean: tuple[np.ndarray, float] | None = None

        def noise(self, k: int) -> np.ndarray:
            while len(self._eps) <= k:
                self._eps.append(self._rng.normal(0.0, self.sigma, 6))
            return self._eps[k]

        def keyframe(self, k: int) -> tuple[np.ndarray, float]:
            q, g = super().keyframe(k)
            return q + self.noise(k), g

        def clean(self, t: float) -> tuple[np.ndarray, float]:
            k = int(math.floor(t / self.dt + 1e-9))
            s = t / self.dt - k
            qa, ga = ScriptedLeader.keyframe(self, k)
            if s >= 1e-6:
                qb, gb = ScriptedLeader.keyframe(self, k + 1)
                qa, ga = qa + s * (qb - qa), ga + s * (gb - ga)
            # as the wire carries it (0.001 degree, 1 um), so that the label and the executed
            # command differ by the noise alone, never by the rounding of one of them
            q = np.asarray(P.rad_to_mdeg(np.clip(qa, lo, hi))) / P.MDEG_PER_RAD
            g = round(min(max(ga, 0.0), P.GRIPPER_MAX_M) * P.UM_PER_M) / P.UM_PER_M
            return q, g

        def frames(self, t: float) -> list:
            self.last_clean = self.clean(t)
            return super().frames(t)

        def _settled(self) -> bool:
            # settled within the noise of the clean target: the noisy arm is never within the
            # demonstrator's own 0.01 rad, and would wait out every motion's cap instead
            err = np.abs(self.arm.joint_positions() - self._q[-1]).max()
            if err < max(SETTLE_TOL_RAD, SETTLE_SIGMAS * self.sigma):
                return True
            return super()._settled()

    return NoisyLeader()


class ScriptedDemo:
    """The simulated lab's episode: the objects placed for the task, a scripted leader arm doing
    it on the robot's bus; over once the demonstrator is done (and POST_ROLL_S later).
    `noise` > 0: the leader's joint targets carry DART noise of that sigma (rad), the label
    stays clean (`clean_action`); `pauses` multiplies the style's pauses."""

    def __init__(self, robot: Any, task_name: str, active: str, passive: str,
                 distractors: int = 0, noise: float = 0.0, pauses: float = 1.0,
                 beside: int = 0):  # fmt: skip
        from fomtool.sim.tasks import get_task

        self.robot, self.lab = robot, robot.lab
        self.task = get_task(task_name)
        self.active, self.passive, self.distractors = active, passive, distractors
        self.noise, self.pauses, self.beside = noise, pauses, beside
        self._leader_bus = robot.open_leader()
        self.leader: Any = None
        self._done_at: float | None = None

    def set(self, seed: tuple[int, ...]) -> dict[str, Any]:
        from fomtool.sim.demonstrator import ScriptedLeader
        from fomtool.sim.tasks import Style

        rng = np.random.default_rng(list(seed))
        placements = self.lab.reset_episode(self.task, self.active, self.passive, rng,
                                            self.distractors, beside=self.beside)  # fmt: skip
        style = Style.draw(rng)  # drawn as without --pauses: the same seed, the same style
        style = replace(style, pause_scale=style.pause_scale * self.pauses)
        args = (self.task, self.lab.scene, style, self._leader_bus)
        if self.noise > 0:
            # its own stream: with and without --noise the same seed sets the same scene
            noise_rng = np.random.default_rng([*seed, NOISE_STREAM])
            self.leader = noisy_leader(self.noise, noise_rng, *args)
        else:
            self.leader = ScriptedLeader(*args)
        self.lab.piper.hooks.append(self.leader.on_step)
        self._done_at = None
        noise_meta = {} if self.noise <= 0 else {"noise": {
            "sigma_rad": self.noise, "model": "gaussian, per 10 Hz keyframe and joint",
            "gripper": "clean", "label": ACTION_TOPIC, "executed": EXECUTED_TOPIC}}  # fmt: skip
        return {
            **noise_meta,
            **({} if self.pauses == 1.0 else {"pauses": self.pauses}),
            **({} if not self.beside else {"beside": self.beside}),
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

    def clean_action(self) -> tuple[np.ndarray, float] | None:
        """With noise: the clean command of the newest frames the leader published (the
        label of the tick); None without noise (the observed command is the label)."""
        return getattr(self.leader, "last_clean", None) if self.noise > 0 else None

    def over(self) -> str | None:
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


class OperatorDemo:
    """The real desk: the operator sets the scene and moves the leader arm."""

    def set(self, seed: tuple[int, ...]) -> dict[str, Any]:
        return {}

    def over(self) -> str | None:
        return None

    def end(self) -> dict[str, Any]:
        return {}


# ---------------------------------------------------------------------------------------------
# One episode


@dataclass
class EpisodeOutcome(TickCount):
    redo: bool = False


class _DemoTicks:
    """The step of one record-demo tick: observe, grab the frames, record."""

    def __init__(self, robot: Robot, writer: EpisodeWriter, controls: Controls, scene: Any,
                 out: EpisodeOutcome):  # fmt: skip
        self.robot, self.writer, self.controls, self.scene, self.out = (robot, writer, controls,
                                                                         scene, out)  # fmt: skip
        # simulation only: the simulator's instance masks of each frame (`train --masks oracle`)
        self.ground_truth = robot.ground_truth if writer.masks_enabled else None
        self.last_warn = -math.inf

    def step(self, tick: Tick) -> int:
        robot, writer, out, k = self.robot, self.writer, self.out, tick.index
        clock = robot.clock
        if tick.overrun and time.monotonic() - self.last_warn > 1.0:
            self.last_warn = time.monotonic()
            stderr.print(f"[yellow]warning: tick {k} started {tick.lag * 1000:.0f} ms late "
                         f"({out.overruns} overruns so far)[/yellow]")  # fmt: skip
        state, action = robot.observe(tick.actual)
        frames = {name: robot.grab(name) for name in robot.cameras}
        for msg, host in robot.tap.drain():  # raw CAN since the last tick, oldest first
            t_log = msg.timestamp if clock.simulated else clock.from_host(host)
            writer.can(msg.arbitration_id, msg.data, msg.timestamp, clock.log_ns(t_log),
                       ns(msg.timestamp))  # fmt: skip
            out.can_frames += 1
        now_bus = clock.bus_time(tick.actual)
        t_state = tick.actual if clock.simulated else clock.from_host(state.host_time["joints"])
        writer.json(STATE_TOPIC, k, state_message(k, state, now_bus), clock.log_ns(t_state),
                    ns(state.bus_time["joints"]))  # fmt: skip
        t_action = tick.actual if clock.simulated else clock.from_host(action.host_time)
        age = round(now_bus - action.bus_time, 6)
        body = action_message(k, action.joints_rad, action.gripper_m, action.speed_percent, age)
        clean = getattr(self.scene, "clean_action", lambda: None)()
        if clean is not None:  # --noise: the executed command apart, the clean one the label
            writer.json(EXECUTED_TOPIC, k, body, clock.log_ns(t_action), ns(action.bus_time))
            body = action_message(k, [float(v) for v in clean[0]], float(clean[1]),
                                  action.speed_percent, age)  # fmt: skip
        writer.json(ACTION_TOPIC, k, body, clock.log_ns(t_action), ns(action.bus_time))
        for name, frame in frames.items():
            receive = frame.meta.get("receive_time")
            t_img = (tick.actual if clock.simulated or receive is None
                     else clock.from_host(receive))  # fmt: skip
            jpeg = encode_image(frame.image, ".jpg", JPEG_QUALITY)
            writer.image(name, k, jpeg, clock.log_ns(t_img), clock.log_ns(t_img))
            if self.ground_truth is not None:
                writer.masks(name, k, *self.ground_truth(name), clock.log_ns(t_img))
        return clock.log_ns(tick.actual)

    def over(self, tick: Tick) -> str | None:
        out, key = self.out, self.controls.poll()
        if key == "redo":
            out.redo = True
            return "re-record"
        if key in ("end", "stop"):
            out.stop = key == "stop"
            return "key"
        if self.controls.signal:
            out.stop = True
            return f"signal {self.controls.signal}"
        return self.scene.over() if self.scene is not None else None


def record_episode(
    robot: Robot,
    writer: EpisodeWriter,
    max_seconds: float,
    controls: Controls,
    scene: Any = None,
    on_tick: Callable[[int], None] | None = None,
) -> EpisodeOutcome:
    """Run the 10 Hz loop until the episode ends (`scene.over()`, a key, a signal, or
    `max_seconds`); everything recorded goes to `writer` (which the caller finishes or
    discards). Raises what the robot or a camera raises."""
    out = EpisodeOutcome()
    ticks = _DemoTicks(robot, writer, controls, scene, out)
    max_ticks = max(1, round(max_seconds * RATE_HZ))
    run_ticks(robot.clock, writer, max_ticks, ticks, out, "max_seconds", on_tick)
    return out


# ---------------------------------------------------------------------------------------------
# A run of episodes


def _open(ws: Workspace, robot: str, task: str, active: str, passive: str,
          distractors: int, beside: int = 0) -> Robot:  # fmt: skip
    """The robot, its inputs checked first (bad FO ids fail before any work)."""
    from fomtool.sim.tasks import distractors_for, get_task

    if robot not in ROBOTS:
        raise FomtoolError(f"unknown robot {robot!r}: use one of {', '.join(ROBOTS)}")
    t = get_task(task)
    if robot == "sim":
        from fomtool.sim.world import load_spec

        spec = load_spec(ws)
        t.check(spec, active, passive)
        have = len(distractors_for(spec, active))
        if distractors + beside > have:
            asked = (f"--distractors {distractors}" if not beside else
                     f"--distractors {distractors} with --beside {beside}")  # fmt: skip
            raise FomtoolError(f"{asked}: the world has {have} beside {active!r} (other "
                               f"categories); ask for at most {have} in all")  # fmt: skip
    else:
        for role, fo in (("active", active), ("passive", passive)):
            if not (ws.card_path(fo).exists() or fo in _passive_props(ws)):
                known = ", ".join(ws.fo_ids()) or "none"
                raise FomtoolError(f"unknown {role} FO {fo!r} in {ws.root} (known: {known})")
    return open_robot(ws, robot, drive=False, segmented=True)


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
    arm: Robot | None = None,
    noise: float = 0.0,
    pauses: float = 1.0,
    beside: int = 0,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Record `episodes` episodes into demos/<task>/ (added after those already there).
    Returns (summary, one row per recorded episode). `arm`: an unconnected robot to use
    instead of the one `robot` names. `noise`: DART noise (rad, simulation), `pauses`: the
    demonstrator's pauses multiplied (simulation; both in the module docstring); `beside`:
    objects of other categories standing 5-40 mm beside the active FO (simulation)."""
    if episodes < 1:
        raise FomtoolError("--episodes must be at least 1")
    if distractors < 0 or beside < 0:
        raise FomtoolError("--distractors and --beside must be 0 or more")
    if not (math.isfinite(noise) and 0.0 <= noise <= MAX_NOISE_RAD):
        raise FomtoolError(f"--noise {noise}: give a sigma in rad between 0 and {MAX_NOISE_RAD}"
                           " (e.g. 0.02)")  # fmt: skip
    if not (math.isfinite(pauses) and 0.0 <= pauses <= MAX_PAUSES):
        raise FomtoolError(f"--pauses {pauses}: give a factor between 0 and {MAX_PAUSES:g} "
                           "(1: as drawn)")  # fmt: skip
    simulated = (arm.name if arm is not None else robot) == "sim"
    if noise > 0 and not simulated:
        raise FomtoolError("--noise needs --robot sim: on the real arm the operator's leader "
                           "arm is the command, and nothing here may move it")  # fmt: skip
    if beside and not simulated:
        raise FomtoolError("--beside needs --robot sim: on the real arm the operator sets "
                           "the table")  # fmt: skip
    if pauses != 1.0 and not simulated:
        raise FomtoolError("--pauses needs --robot sim: on the real arm the operator paces "
                           "the demonstration")  # fmt: skip
    check_writable(ws.demos_dir(task), "demos folder")  # before the robot is opened
    arm = arm or _open(ws, robot, task, active, passive, distractors, beside)
    max_seconds = max_seconds or DEFAULT_MAX_SECONDS[arm.name]
    folder = ws.demos_dir(task)
    rows: list[dict[str, Any]] = []
    wall0 = time.monotonic()
    stopped_by = None
    try:
        arm.connect()
        scene = (ScriptedDemo(arm, task, active, passive, distractors, noise, pauses, beside)
                 if arm.simulated else OperatorDemo())  # fmt: skip
        with Controls(keys) as controls:
            attempt = 0
            while len(rows) < episodes:
                # another recording on this folder may take the same number meanwhile:
                # claiming it (O_EXCL) moves this one to the next free number
                path, file = claim_episode(folder, next_episode_path(folder))
                index = int(path.name.split(".")[0].removeprefix("episode_"))
                row, outcome = _one_episode(
                    arm, scene, ws, (path, file), index, (task, active, passive, distractors),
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
        arm.disconnect()
    ok = [r["success"] for r in rows if r["success"] is not None]
    summary = {
        "task": task,
        "robot": arm.name,
        "episodes": len(rows),
        "folder": str(folder),
        "ticks": sum(r["ticks"] for r in rows),
        "simulated_s": round(sum(r["duration_s"] for r in rows), 2),
        "wall_s": round(time.monotonic() - wall0, 2),
        "success_rate": round(sum(ok) / len(ok), 3) if ok else None,
        "overruns": sum(r["overruns"] for r in rows),
        "stopped_by": stopped_by,
        "noise_rad": noise or None,
        "pauses": pauses,
        "beside": beside,
    }
    if not arm.simulated:
        summary.pop("simulated_s")
    return summary, rows


def _one_episode(
    arm: Robot,
    scene: Any,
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
        scene_meta = scene.set(episode_seed)
        extra = {**arm.begin(), **scene_meta}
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
        "robot": arm.name,
        "camera_names": list(arm.cameras),
        "cameras": {n: c.info for n, c in arm.cameras.items()},
        "rate_hz": RATE_HZ,
        "seed": seed,
        "episode_seed": list(episode_seed),
        "episode": index,
        "fomtool_version": __version__,
        "started": now_iso(),
        "workspace": str(ws.root),
        **extra,
    }
    topics = {EXECUTED_TOPIC: EXECUTED_SCHEMA} if "noise" in meta else None
    writer = EpisodeWriter(path, meta, list(arm.cameras), file, masks=arm.segmented,
                           extra=topics)  # fmt: skip
    with bar(f"{task} episode {index}", total=round(max_seconds * RATE_HZ)) as b:
        try:
            outcome = record_episode(arm, writer, max_seconds, controls, scene,
                                     on_tick=lambda k: b.advance())  # fmt: skip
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
        **scene.end(),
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
