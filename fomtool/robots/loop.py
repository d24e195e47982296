"""The paced 10 Hz tick loop that `record-demo` and `rollout` both drive, and its clocks.

Each tick waits for its scheduled second on the robot's clock, runs the stage's step (observe,
act, record its messages), writes the `/tick` message and asks the stage whether the episode
is over. What differs between robots is the clock alone:

- `WallClock` (a real arm): real time, MCAP times are Unix time. The loop is paced: a tick
  that starts late is an overrun, and a loop more than a period behind skips the ticks it
  missed (they show as gaps in `demos validate`).
- `SimClock` (the simulated lab): waiting is simulating. Each wait advances the simulation
  (physics, the simulated follower's 200 Hz feedback) to the tick's simulated time, then waits
  until the CAN receiver has seen every frame sent, so the newest state at a tick is the state
  at that tick's simulated time and the timeline is simulated time at exactly 10 Hz however
  fast or slow the machine is. `paced` (rollout --paced) also holds the loop to the wall clock,
  as on a real arm; the simulation stands still in between.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from fomtool.data.episodes import (
    FLUSH_EVERY_S,
    RATE_HZ,
    TICK_TOPIC,
    EpisodeWriter,
    ns,
    tick_message,
)
from fomtool.errors import FomtoolError

PERIOD_S = 1.0 / RATE_HZ
OVERRUN_S = 0.2 * PERIOD_S  # a paced tick starting this late counts as an overrun


# ---------------------------------------------------------------------------------------------
# Clocks


class Clock(Protocol):
    simulated: bool  # the timeline is simulated time
    paced: bool  # held to the wall clock: late ticks are overruns, a period late are skipped

    def start(self) -> None:
        """Time zero of an episode."""

    def now(self) -> float:
        """Timeline seconds since start()."""

    def wall_now(self) -> float:
        """Wall-clock seconds since start()."""

    def wait_until(self, t: float, wall: float | None = None) -> None:
        """Return at timeline second t (sleep, or simulate up to it); paced, first wait for
        wall-clock second `wall` (default t)."""

    def log_ns(self, t: float) -> int:
        """MCAP time of timeline second t."""

    def from_host(self, monotonic_s: float) -> float:
        """The timeline second of a host time.monotonic() stamp."""

    def bus_time(self, t: float) -> float:
        """Timeline second t on the clock of CAN frame timestamps."""


class WallClock:
    """Real time. MCAP times are Unix time."""

    simulated = False
    paced = True

    def __init__(self, sleep: Callable[[float], None] = time.sleep):
        self._sleep = sleep
        self.start()

    def start(self) -> None:
        self.t0, self.epoch0 = time.monotonic(), time.time()

    def now(self) -> float:
        return time.monotonic() - self.t0

    wall_now = now

    def wait_until(self, t: float, wall: float | None = None) -> None:
        t = t if wall is None else wall
        while (left := t - self.now()) > 0:
            self._sleep(min(left, 0.05))  # short naps keep signals and keys responsive

    def log_ns(self, t: float) -> int:
        return ns(self.epoch0 + t)

    def from_host(self, monotonic_s: float) -> float:
        return monotonic_s - self.t0

    def bus_time(self, t: float) -> float:
        return self.epoch0 + t  # socketcan stamps frames with the kernel's CLOCK_REALTIME


class SimClock:
    """Simulated time of a `SimLab`, from the simulation time `start()` found (an episode's
    reset, or the end of the driver's handshake): waiting is simulating. `caught_up()` says
    whether the bus receiver has seen every frame sent so far; a wait returns only then."""

    simulated = True

    def __init__(self, lab: Any, caught_up: Callable[[], bool], paced: bool = False,
                 timeout_s: float = 10.0):  # fmt: skip
        self.lab, self._caught_up, self.paced, self.timeout_s = lab, caught_up, paced, timeout_s
        self.wall = WallClock()
        self.t0 = 0.0

    def start(self) -> None:
        self.t0 = self.lab.now()
        self.wall.start()

    def now(self) -> float:
        """Seconds of this episode: simulated (also when paced: the wall clock only waits)."""
        return self.lab.now() - self.t0

    def wall_now(self) -> float:
        return self.wall.now()

    def wait_until(self, t: float, wall: float | None = None) -> None:
        if self.paced:
            self.wall.wait_until(t if wall is None else wall)
        self.lab.advance_to(self.t0 + t)
        self.sync()

    def sync(self) -> None:
        """Wait until the CAN receiver has seen every frame the simulation sent."""
        deadline = time.monotonic() + self.timeout_s
        while not self._caught_up():
            if time.monotonic() > deadline:
                raise FomtoolError(
                    "the CAN receiver did not keep up with the simulated arm within "
                    f"{self.timeout_s:g} s: the machine is overloaded"
                )
            time.sleep(0.0002)

    def log_ns(self, t: float) -> int:
        return ns(self.t0 + t)

    def from_host(self, monotonic_s: float) -> float:
        return self.now()  # simulated sources carry their own (simulated) stamps

    def bus_time(self, t: float) -> float:
        return self.t0 + t


# ---------------------------------------------------------------------------------------------
# The loop


@dataclass(frozen=True)
class Tick:
    index: int
    scheduled: float  # the timeline second it is due
    actual: float  # when it started: timeline second, or wall-clock second when paced
    lag: float
    overrun: bool


@dataclass
class TickCount:
    """What the loop of one episode counted, and how the episode ended."""

    ticks: int = 0
    overruns: int = 0
    skipped: int = 0  # paced: ticks skipped after the loop fell a period behind
    span_ticks: int = 0  # the last tick's index + 1: the episode's length in ticks
    can_frames: int = 0
    end_reason: str = ""
    timed_out: bool = False  # it ran its ticks out
    stop: bool = False  # the run stops after this episode (a signal, a key)
    wall_s: float = 0.0
    lags: list[float] = field(default_factory=list)


class Stage(Protocol):
    """What one stage does at each tick of the loop."""

    def step(self, tick: Tick) -> int:
        """Observe, act and record the tick's messages; returns the MCAP time of its /tick."""

    def over(self, tick: Tick) -> str | None:
        """Why the episode ends after this tick (the stage sets `stop` itself), or None."""


def run_ticks(clock: Clock, writer: EpisodeWriter, max_ticks: int, stage: Stage,
              out: TickCount, limit_reason: str,
              on_tick: Callable[[int], None] | None = None) -> TickCount:  # fmt: skip
    """Tick at 10 Hz on `clock` until `stage.over` names a reason or `max_ticks` ran out
    (`limit_reason`); counts into `out` and returns it. A chunk of the recording is flushed
    every FLUSH_EVERY_S: what a crash can lose."""
    wall0 = time.monotonic()
    flushed, flush_ticks = 0, max(1, round(FLUSH_EVERY_S * RATE_HZ))
    k = 0
    while k < max_ticks:
        scheduled = k * PERIOD_S
        clock.wait_until(scheduled)
        actual = clock.wall_now() if clock.paced else clock.now()
        lag = actual - scheduled
        if clock.paced and lag >= PERIOD_S:  # fell behind: skip the ticks missed
            skip = int(lag // PERIOD_S)
            out.skipped += skip
            k += skip
            continue
        overrun = clock.paced and lag > OVERRUN_S
        out.overruns += int(overrun)
        tick = Tick(k, scheduled, actual, lag, overrun)
        t_log = stage.step(tick)
        writer.json(TICK_TOPIC, k, tick_message(k, scheduled, actual, lag, overrun,
                                                time.monotonic() - wall0), t_log, t_log)
        out.ticks += 1
        out.span_ticks = k + 1
        out.lags.append(lag)
        if out.ticks - flushed >= flush_ticks:
            writer.flush()
            flushed = out.ticks
        if on_tick is not None:
            on_tick(k)
        k += 1
        reason = stage.over(tick)
        if reason:
            out.end_reason = reason
            break
    else:
        out.end_reason, out.timed_out = limit_reason, True
    out.wall_s = time.monotonic() - wall0
    return out
