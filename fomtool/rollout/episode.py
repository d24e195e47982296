"""One rollout episode: a trained policy drives a `Robot` through the one tick loop
(fomtool/robots/loop.py), each tick in named steps:

1. `observe`: the follower's state (flange pose, gripper) and both cameras' newest frames (with
   `--masks oracle`, the simulator's masks of the target and the passive object);
2. `act`: the policy's action for this observation (its own queue or ensemble of chunks);
3. `command`: the action as five linearly interpolated 50 Hz commands through the driver and
   its safety caps (paced: each in its own 20 ms wall-clock slot);
4. `record`: the tick in the demonstration schema plus the policy's chunk, what it saw of each
   FO and the commands sent.

The episode is over when the scene's task check has held SUCCESS_HOLD_S (simulation), at its
time limit (a failure), or on a signal: the arm is then stopped where it is; after any other
ending it returns to its initial pose. The scene (`SimScene`, `OperatorScene`) is what the
episode is about: where the objects stand, and how it went.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fomtool.data.episodes import (
    ACTION_TOPIC,
    DETECTIONS_TOPIC,
    JPEG_QUALITY,
    RATE_HZ,
    STATE_TOPIC,
    EpisodeWriter,
    action_message,
    ns,
    state_message,
)
from fomtool.data.images import encode_image
from fomtool.errors import FomtoolError
from fomtool.progress import stderr
from fomtool.robots.controls import Controls
from fomtool.robots.interpolate import COMMAND_PERIOD_S, COMMANDS_PER_TICK, interpolate
from fomtool.robots.loop import Tick, TickCount, run_ticks
from fomtool.robots.robot import SPEED_PERCENT, Robot

SUCCESS_HOLD_S = 0.5  # the task's check holds this long: the episode is over

CHUNK_TOPIC = "/policy/chunk"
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
                       "rad and gripper in m per step), from the step the arm heads for over "
                       "the tick on (the run's action_offset): DP its 16 executed steps when "
                       "it replanned, ACT the rest of its chunk every tick.",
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


# ---------------------------------------------------------------------------------------------
# Scenes: what an episode is about


class SimScene:
    """A scenario (fomtool/rollout/scenario.py) stood in the simulated lab; judged by the
    task's check on the simulator's ground truth."""

    def __init__(self, robot: Any, task: Any, scenario: Any):
        self.lab, self.task, self.scenario = robot.lab, task, scenario
        self.scene: Any = None

    def set(self) -> dict[str, Any]:
        from fomtool.rollout.scenario import place
        from fomtool.sim.tasks import TaskScene

        lab, scenario = self.lab, self.scenario
        lab.piper.hooks.clear()
        place(scenario, lab.arm)
        lab.piper.reset()  # sim time 0, a fresh follower (powered, as in record-demo)
        lab.task = self.task
        lab.scene = self.scene = TaskScene(lab.arm, lab.spec, scenario.target, scenario.passive)
        return {"world_seed": lab.spec.seed, "scenario": scenario.to_json(),
                "placements": {k: [round(v, 4) for v in p]
                               for k, p in scenario.placements.items()},
                "confusers": list(scenario.confusers),
                "task_description": self.task.description}  # fmt: skip

    def holds(self) -> bool:
        """Whether the task's check holds now (the episode may be over)."""
        return bool(self.outcome(False)["success"])

    def outcome(self, timed_out: bool) -> dict[str, Any]:
        from fomtool.rollout.scenario import outcome

        return outcome(self.task, self.scene, self.scenario, timed_out)


class OperatorScene:
    """The real desk: the operator sets the scene and judges the episode in a terminal."""

    def __init__(self, task: Any, target: str, passive: str, keys: bool):
        self.task, self.keys = task, keys
        self.scenario = {"target": target, "passive": passive}

    def set(self) -> dict[str, Any]:
        if self.keys:  # the real desk has no placements to apply
            stderr.print(f"set up the scene for {self.task.name} with {self.scenario['target']}"
                         f" and {self.scenario['passive']}, then press Enter")  # fmt: skip
            input()
        return {"scenario": self.scenario}

    def holds(self) -> bool:
        return False  # judged once, at the end

    def outcome(self, timed_out: bool) -> dict[str, Any]:
        """The operator's verdict in a terminal; unknown (None) without one."""
        if timed_out:
            return {"success": False, "reason": "timeout"}
        if not self.keys:
            return {"success": None, "reason": "not judged (no terminal)"}
        stderr.print("did the arm succeed? [y/n]")
        ok = input().strip().lower().startswith("y")
        return {"success": ok, "reason": "success" if ok else "operator: failed"}


# ---------------------------------------------------------------------------------------------
# One episode


@dataclass
class EpisodeResult(TickCount):
    command_lags: list[float] = field(default_factory=list)  # wall s (paced / real arm)
    timing: dict[str, list[float]] = field(default_factory=dict)  # per tick, s
    end: dict[str, Any] = field(default_factory=dict)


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


def oracle_masks(robot: Robot, name: str, keys: tuple[str, ...], objects: tuple[str, str]
                 ) -> dict[str, np.ndarray]:  # fmt: skip
    """The simulator's masks of `objects` in the last frame of camera `name`, under `keys`."""
    objmap, ids = robot.ground_truth(name)
    out = {}
    for key, obj in zip(keys, objects, strict=True):
        m = objmap == ids.index(obj) if obj in ids else None
        if m is not None and m.any():
            out[key] = m
    return out


class _PolicyTicks:
    """The steps of one rollout tick, and when the episode is over."""

    def __init__(self, robot: Robot, policy: Any, writer: EpisodeWriter, controls: Controls,
                 scene: Any, oracle: tuple[str, str] | None, labels: dict[str, tuple[str, str]],
                 out: EpisodeResult):  # fmt: skip
        self.robot, self.policy, self.writer, self.controls, self.scene = (robot, policy, writer,
                                                                           controls, scene)
        self.oracle, self.labels, self.out = oracle, labels, out
        self.keys = tuple(policy.fo_ids)
        state = robot.observe().state
        self.q0 = np.asarray(state.joints_rad, dtype=np.float64)
        self.g0 = float(state.gripper_m)
        self.prev = np.array([*self.q0, self.g0])
        self.since_ok: float | None = None

    def step(self, tick: Tick) -> int:
        state, images, truth = self.observe()
        action = self.act(state, images, truth)
        commands = self.command(tick, action)
        return self.record(tick, state, action, images, commands)

    def observe(self) -> tuple[Any, dict[str, np.ndarray], dict[str, Any] | None]:
        robot = self.robot
        state = robot.observe().state
        if state.end_pose is None or state.gripper_m is None:
            raise FomtoolError("the arm reports no flange pose or gripper opening")
        images = {name: robot.grab(name).image for name in robot.cameras}
        truth = None
        if self.oracle is not None:
            truth = {name: oracle_masks(robot, name, self.keys, self.oracle)
                     for name in robot.cameras}  # fmt: skip
        return state, images, truth

    def act(self, state: Any, images: dict[str, np.ndarray],
            truth: dict[str, Any] | None) -> np.ndarray:  # fmt: skip
        policy, timing = self.policy, self.out.timing
        t0 = time.perf_counter()
        action = policy.step(images, state.end_pose.as_tuple(), state.gripper_m, truth,
                             state.joints_rad)
        step_s = time.perf_counter() - t0
        for key in ("segment", "fsae", "policy"):
            timing.setdefault(key, []).append(policy.timings.get(f"{key}_s", 0.0))
        timing.setdefault("step", []).append(step_s)
        return action

    def command(self, tick: Tick, action: np.ndarray) -> list[dict[str, Any]]:
        """Paced, the five commands' wall-clock slots start when the action is ready (a late
        tick shifts them rather than bursting them out), so their lateness is the 50 Hz
        stream's own jitter; on the timeline they stay 20 ms apart from the tick."""
        robot, clock, commands = self.robot, self.robot.clock, []
        scheduled = tick.scheduled
        start = max(scheduled, clock.wall_now()) if clock.paced else scheduled
        for j, c in enumerate(interpolate(self.prev, action, COMMANDS_PER_TICK)):
            t_cmd = scheduled + j * COMMAND_PERIOD_S
            slot = start + j * COMMAND_PERIOD_S
            clock.wait_until(t_cmd, slot)
            c_lag = clock.wall_now() - slot if clock.paced else 0.0
            q_sent, g_sent = robot.send(c)
            if clock.paced:
                self.out.command_lags.append(c_lag)
            commands.append({"t_s": round(t_cmd, 4), "slot_s": round(slot, 6),
                             "lag_s": round(c_lag, 6),
                             "target": np.round(c, 6).tolist(),
                             "sent_joints_rad": np.round(q_sent, 6).tolist(),
                             "sent_gripper_m": round(float(g_sent), 6)})  # fmt: skip
        self.prev = action
        return commands

    def record(self, tick: Tick, state: Any, action: np.ndarray, images: dict[str, np.ndarray],
               commands: list[dict[str, Any]]) -> int:  # fmt: skip
        robot, writer, policy, k = self.robot, self.writer, self.policy, tick.index
        t_log = robot.clock.log_ns(tick.scheduled)
        for msg, _host in robot.tap.drain():
            writer.can(msg.arbitration_id, msg.data, msg.timestamp, t_log, ns(msg.timestamp))
            self.out.can_frames += 1
        writer.json(STATE_TOPIC, k, state_message(k, state, state.bus_time["joints"]), t_log,
                    ns(state.bus_time["joints"]))  # fmt: skip
        writer.json(ACTION_TOPIC, k, action_message(k, [round(float(v), 6) for v in action[:6]],
                                                     round(float(action[6]), 6), SPEED_PERCENT,
                                                     0.0), t_log, t_log)  # fmt: skip
        for name, img in images.items():
            writer.image(name, k, encode_image(img, ".jpg", JPEG_QUALITY), t_log, t_log)
            writer.json(DETECTIONS_TOPIC.format(name), k,
                        _detections_json(policy, k, name, self.labels), t_log, t_log)  # fmt: skip
        chunk = policy.last_chunk if policy.replanned else None
        timing_ms = {key: round(v[-1] * 1000, 2) for key, v in self.out.timing.items()}
        writer.json(CHUNK_TOPIC, k, {"tick": k, "replanned": policy.replanned,
                                     "actions": [] if chunk is None else
                                     np.round(chunk, 5).tolist(), "timing_ms": timing_ms},
                    t_log, t_log)  # fmt: skip
        writer.json(COMMANDS_TOPIC, k, {"tick": k, "commands": commands}, t_log, t_log)
        return t_log

    def over(self, tick: Tick) -> str | None:
        if self.controls.signal:
            self.out.stop = True
            return f"signal {self.controls.signal}"
        clock = self.robot.clock
        if self.scene.holds():
            self.since_ok = self.since_ok if self.since_ok is not None else clock.now()
        else:
            self.since_ok = None
        if self.since_ok is not None and clock.now() - self.since_ok >= SUCCESS_HOLD_S - 1e-9:
            return "success"
        return None

    def finish(self) -> None:
        """Stopped by a signal: the arm held where it is; else the outcome, and home."""
        out = self.out
        if out.stop:
            out.end = {"outcome": {"success": False, "reason": out.end_reason},
                       **self.robot.stop()}  # fmt: skip
            return
        out.end = {"outcome": self.scene.outcome(out.timed_out),
                   **self.robot.home(self.q0, self.g0)}  # fmt: skip


def run_episode(
    robot: Robot,
    policy: Any,
    writer: EpisodeWriter,
    time_limit_s: float,
    controls: Controls,
    scene: Any,
    oracle: tuple[str, str] | None = None,
    labels: dict[str, tuple[str, str]] | None = None,
    on_tick: Callable[[int], None] | None = None,
) -> EpisodeResult:
    """The 10 Hz loop of one episode (the scene set and the robot begun). `oracle`: (target,
    passive) whose simulator masks feed FSAE; `labels`: the policy's FO keys -> (role, FO id)
    for the detection topics. Returns how it ended; the caller finishes the recording."""
    out = EpisodeResult()
    ticks = _PolicyTicks(robot, policy, writer, controls, scene, oracle, labels or {}, out)
    max_ticks = max(1, round(time_limit_s * RATE_HZ))
    run_ticks(robot.clock, writer, max_ticks, ticks, out, "time_limit", on_tick)
    ticks.finish()
    return out
