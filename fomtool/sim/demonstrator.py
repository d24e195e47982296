"""The scripted demonstrator: a simulated leader (teaching input) arm that does a task.

It turns the task's `Motion`s (planned from simulation ground truth, one at a time, when the
previous one is done) into joint keyframes at 10 Hz with inverse kinematics, adds human-like
variation (the episode's `Style`: speed, offsets, pauses, a slow tremor), and publishes leader
control frames on the CAN bus exactly as a PiPER leader arm does: 0x151 (CAN, MOVE J), the
joint targets 0x155-0x157 and the gripper 0x159. Between two keyframes it publishes at 50 Hz
the linear interpolation (the paper's 10 Hz actions interpolated to 50 Hz commands), so at
every 10 Hz tick the newest leader frame is that tick's keyframe: the recorded action.

The follower (the simulated PiPER) tracks the frames; nothing here touches the arm's servos.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from fomtool.robots.piper import protocol as P
from fomtool.robots.piper.follower import MAX_JOINT_ACC_RAD_S2, MAX_JOINT_SPEED_RAD_S
from fomtool.sim.arm import Arm, slerp
from fomtool.sim.piper import SenderBus
from fomtool.sim.tasks import (
    JOINT_SPEED_RAD_S,
    LINEAR_SPEED_M_S,
    Motion,
    Style,
    Task,
    TaskScene,
)

KEYFRAME_HZ = 10.0
PUBLISH_HZ = 50.0
SETTLE_TOL_RAD = 0.01  # the demonstrator waits until the arm is this close before moving on
SETTLE_MAX_S = 1.5
LEADER_SPEED_PERCENT = 100
GRIPPER_EFFORT_NM = 1.0
# A motion is slowed down until its keyframes stay within this share of the arm's joint speed
# and acceleration limits (a person's demonstration never drives the arm to its limits).
LIMIT_SHARE = 0.8


class DemoFailed(Exception):
    """The scripted motion cannot be carried out (no IK solution on the way)."""


def min_jerk(s: np.ndarray) -> np.ndarray:
    """The smooth 0 -> 1 profile of a human reaching movement."""
    return 10 * s**3 - 15 * s**4 + 6 * s**5


class ScriptedLeader:
    """A leader arm doing `task` in `scene`. Call `on_step(t)` after every simulated follower
    period (it is a `SimPiper` hook): it publishes at 50 Hz on `bus`. `keyframe(k)` is the
    action of 10 Hz tick k; `done` once the script ended and the arm settled; `failure` holds
    the reason when the script could not be carried out."""

    def __init__(self, task: Task, scene: TaskScene, style: Style, bus: SenderBus):
        self.task, self.scene, self.style, self.bus = task, scene, style, bus
        self.arm: Arm = scene.arm
        self.dt = 1.0 / KEYFRAME_HZ
        q0 = self.arm.joint_positions()
        self._q = [q0]  # keyframes without tremor (IK chains from these)
        self._g = [self.arm.gripper_opening()]
        self._script: Iterator[Motion] | None = task.script(scene, style)
        self._pending: list[tuple[np.ndarray, float]] = []  # keyframes of the current motion
        self._track_m: float | None = None
        self._waited = 0
        self.phase = "start"
        self.phases: list[tuple[str, int]] = []  # (motion name, first keyframe index)
        self.failure: str | None = None
        self.done = False
        rng = np.random.default_rng(style.seed)
        self._tremor_f = rng.uniform(0.3, 1.2, 6)
        self._tremor_phi = rng.uniform(0, 2 * math.pi, 6)
        self.published = 0

    # -- keyframes ------------------------------------------------------------------------
    def keyframe(self, k: int) -> tuple[np.ndarray, float]:
        """(joint targets rad, gripper m) of 10 Hz keyframe k, tremor included."""
        self._ensure(k)
        k = min(k, len(self._q) - 1)
        t = k * self.dt
        wobble = self.style.tremor_rad * np.sin(2 * math.pi * self._tremor_f * t + self._tremor_phi)
        return self._q[k] + wobble, self._g[k]

    def _ensure(self, k: int) -> None:
        while len(self._q) <= k and not self.done:
            self._extend()

    def _hold(self, n: int = 1) -> None:
        self._q += [self._q[-1]] * n
        self._g += [self._g[-1]] * n

    def _extend(self) -> None:
        """Append the next keyframe: of the current motion, or of the next one once the arm
        has caught up (or a hold while it catches up)."""
        if self._pending:
            if (
                self._track_m is not None
                and self._lag_m() > self._track_m
                and (self._waited * self.dt < SETTLE_MAX_S)
            ):
                self._waited += 1  # pushing something: wait for the arm instead of pressing on
                self._hold()
                return
            self._waited = 0
            q, g = self._pending.pop(0)
            self._q.append(q)
            self._g.append(g)
            return
        if self._script is None:
            if not self._settled():
                self._hold()
                return
            self.done = True
            self.phase = "done"
            return
        if not self._settled():
            self._hold()
            return
        self._waited = 0
        try:
            motion = next(self._script)
        except StopIteration:
            self._script = None
            return
        self.phase = motion.name
        self.phases.append((motion.name, len(self._q)))
        try:
            self._append(motion)
        except DemoFailed as e:
            self.failure = f"{motion.name}: {e}"
            self._script = None

    def _lag_m(self) -> float:
        """How far the measured TCP trails the last commanded keyframe."""
        return float(np.linalg.norm(self.arm.tcp_pose()[0] - self.arm.fk(self._q[-1])[0]))

    def _settled(self) -> bool:
        err = np.abs(self.arm.joint_positions() - self._q[-1]).max()
        if err < SETTLE_TOL_RAD or self._waited * self.dt >= SETTLE_MAX_S:
            return True
        self._waited += 1
        return False

    def _append(self, m: Motion) -> None:
        q0, g0 = self._q[-1], self._g[-1]
        g1 = g0 if m.gripper_m is None else m.gripper_m
        speed = self.style.speed
        if m.pose is None:
            qs = None
            n = max(1, round((m.duration_s or 0.5) / self.dt))
        elif m.path == "joint":
            res = self.arm.ik(*m.pose, q_init=q0, restarts=6)
            if not res.success:
                raise DemoFailed(f"no IK solution at {np.round(m.pose[0], 3).tolist()} m")
            dq = float(np.abs(res.q - q0).max())
            duration = m.duration_s or max(0.6, dq / (JOINT_SPEED_RAD_S * speed))
            n = max(1, round(duration / self.dt))
            while True:
                s = min_jerk(np.arange(1, n + 1) / n)[:, None]
                qs = q0 + s * (res.q - q0)
                if (stretch := self._stretch(q0, qs)) <= 1.0:
                    break
                n = math.ceil(n * stretch)
        else:
            qs, n = self._line(q0, m, speed)
            while (stretch := self._stretch(q0, qs)) > 1.0:
                qs, n = self._line(q0, m, speed, math.ceil(n * stretch))
        s = np.arange(1, n + 1) / n
        gs = g0 + s * (g1 - g0)
        self._pending = [(q0 if qs is None else qs[i], float(gs[i])) for i in range(n)]
        self._pending += [self._pending[-1]] * round(m.pause_s / self.dt)
        self._track_m = m.track_m

    def _stretch(self, q0: np.ndarray, qs: np.ndarray) -> float:
        """How much longer the keyframes qs (after q0) must take to stay within LIMIT_SHARE of
        the joint speed and acceleration limits (<= 1: they already do)."""
        q = np.vstack([q0, q0, qs, qs[-1:]])  # at rest before and after
        v = np.abs(np.diff(q, axis=0)).max(axis=0) / self.dt
        a = np.abs(np.diff(q, 2, axis=0)).max(axis=0) / self.dt**2
        v_max = LIMIT_SHARE * np.asarray(MAX_JOINT_SPEED_RAD_S)
        a_max = LIMIT_SHARE * np.asarray(MAX_JOINT_ACC_RAD_S2)
        need = max(float((v / v_max).max()), math.sqrt(float((a / a_max).max())))
        return need * 1.05 if need > 1.0 else need

    def _line(self, q0: np.ndarray, m: Motion, speed: float,
              n: int | None = None) -> tuple[np.ndarray, int]:  # fmt: skip
        p0, r0 = self.arm.fk(q0)
        p1, r1 = m.pose
        dist = float(np.linalg.norm(np.asarray(p1) - p0))
        duration = m.duration_s or max(0.5, dist / (LINEAR_SPEED_M_S * speed))
        n = n or max(1, round(duration / self.dt))
        qs, q = [], q0
        for s in min_jerk(np.arange(1, n + 1) / n):
            target = (1 - s) * p0 + s * np.asarray(p1)
            res = self.arm.ik(target, slerp(r0, r1, float(s)), q_init=q, restarts=0)
            if not res.success:
                res = self.arm.ik(target, slerp(r0, r1, float(s)), q_init=q, restarts=4)
            if not res.success or np.abs(res.q - q).max() > 0.5:
                raise DemoFailed(f"no IK solution on the line at {np.round(target, 3).tolist()} m")
            qs.append(res.q)
            q = res.q
        return np.array(qs), n

    # -- the bus ------------------------------------------------------------------------------
    def command(self, t: float) -> tuple[np.ndarray, float]:
        """The 50 Hz command at time t: linear between the keyframes around t."""
        k = int(math.floor(t / self.dt + 1e-9))
        s = t / self.dt - k
        qa, ga = self.keyframe(k)
        if s < 1e-6:
            return qa, ga
        qb, gb = self.keyframe(k + 1)
        return qa + s * (qb - qa), ga + s * (gb - ga)

    def frames(self, t: float) -> list:
        q, g = self.command(t)
        lo, hi = np.asarray(P.JOINT_LIMITS_RAD).T
        q = np.clip(q, lo, hi)  # a leader arm cannot leave its own joint range
        return [
            P.encode_motion_control(1, 1, LEADER_SPEED_PERCENT),
            *P.encode_joint_targets(P.rad_to_mdeg(q)),
            P.encode_gripper(min(max(g, 0.0), P.GRIPPER_MAX_M), GRIPPER_EFFORT_NM, enable=True),
        ]

    def on_step(self, t: float) -> None:
        """SimPiper hook: publish on the 50 Hz grid."""
        n = t * PUBLISH_HZ
        if abs(n - round(n)) > 1e-6:
            return
        frames = self.frames(t)
        self.bus.send_all(frames)
        self.published += len(frames)
