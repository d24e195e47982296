"""One robot interface for every stage that works an arm (LeRobot's `Robot` shape): the PiPER
arm with its two cameras and its CAN bus, simulated (`SimRobot`, fomtool/robots/simulated.py)
or real (`PiperRobot`, fomtool/robots/piper/robot.py); `open_robot` (fomtool/robots/open.py)
picks one by name.

    robot = open_robot(ws, "sim", drive=True)   # drive: the host commands (rollout);
    robot.connect()                             # else it listens to a leader arm (record-demo)
    ... the stage sets up its scene (sim: robot.lab) ...
    robot.begin()                               # an episode: clock at 0, bus caught up
    obs = robot.observe(t)                      # follower state (+ the leader's command)
    frame = robot.grab("static")
    robot.send(np.array([*q, gripper_m]))       # through the driver's safety caps
    robot.home(q0, g0); robot.disconnect()

The stages drive it through the one paced tick loop (fomtool/robots/loop.py) on `robot.clock`;
`robot.tap` holds every raw CAN frame since the last tick, for the recording.
"""

from __future__ import annotations

import abc
import collections
from typing import Any, ClassVar, NamedTuple

import can
import numpy as np

from fomtool.cameras.base import Camera, Frame
from fomtool.errors import FomtoolError
from fomtool.robots.interpolate import COMMAND_PERIOD_S
from fomtool.robots.loop import Clock
from fomtool.robots.piper.driver import LeaderAction, PiperState

ROBOTS = ("sim", "piper")
CAMERA_NAMES = ("static", "wrist")
SPEED_PERCENT = 100  # a driven arm's speed, as the demonstrations' leader; the step cap limits it
HOME_TOLERANCE_RAD = 0.01
HOME_TIMEOUT_S = 20.0


class Observation(NamedTuple):
    """The follower's newest state and, on a robot that listens, the leader's newest command
    (None on a driven robot)."""

    state: PiperState
    leader: LeaderAction | None


class CanTap:
    """A bus listener keeping every frame (with its host receive time) until the loop drains
    it; counts the frames received, so the simulation can wait for the receiver to catch up."""

    def __init__(self) -> None:
        self.frames: collections.deque[tuple[can.Message, float]] = collections.deque()
        self.count = 0
        self.received = 0  # frames from the bus (not those the host sent)

    def __call__(self, msg: can.Message, host_time: float, sent: bool) -> None:
        self.frames.append((msg, host_time))
        self.count += 1
        self.received += not sent

    def drain(self) -> list[tuple[can.Message, float]]:
        out = []
        while self.frames:
            out.append(self.frames.popleft())
        return out


class Robot(abc.ABC):
    """The arm, its cameras and its bus. `drive`: the host commands the arm (enabled, CAN joint
    mode: `send`, `home`, `stop`); else the host only listens while a leader arm drives it."""

    name: ClassVar[str]  # "sim" | "piper": the --robot value
    simulated: ClassVar[bool]
    cameras: dict[str, Camera]
    clock: Clock
    tap: CanTap
    segmented = False  # simulation: grab also renders the instance masks (`ground_truth`)

    def __init__(self, drive: bool):
        self.drive = drive
        self.cameras = {}
        self.tap = CanTap()
        self.client: Any = None  # PiperDriver (driving) or LeaderSniffer (listening)
        self._bus: Any = None

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the cameras and the bus and join it (FomtoolError naming what is missing)."""

    @abc.abstractmethod
    def begin(self) -> dict[str, Any]:
        """Start an episode once its scene is set: the tap emptied, the clock at zero, the bus
        caught up. Returns the robot's part of the episode's metadata."""

    @abc.abstractmethod
    def observe(self, t: float | None = None) -> Observation:
        """The fresh state at timeline second t, or RobotLost when the arm fell silent."""

    @abc.abstractmethod
    def grab(self, name: str) -> Frame:
        """The newest frame of camera `name`."""

    def ground_truth(self, name: str) -> tuple[np.ndarray, list[str]]:
        """Simulation only: the object map of the frame `grab(name)` returned last (an index
        into the object ids per pixel, -1 none) and its object ids."""
        raise FomtoolError(f"the {self.name} robot has no ground-truth masks")

    def send(self, command: np.ndarray) -> tuple[np.ndarray, float]:
        """Joint targets (6, rad) and gripper opening (m) through the driver's safety caps;
        returns what was sent."""
        driver = self._driver()
        return driver.send_joint_targets(command[:6]), driver.send_gripper(float(command[6]))

    def home(self, q0: np.ndarray, g0: float) -> dict[str, Any]:
        """Stream the initial pose at 50 Hz (the driver caps each step) until the arm is there."""
        t = start = self.clock.now()
        target = np.array([*q0, g0])
        while True:
            state = self.observe().state
            err = float(np.abs(np.asarray(state.joints_rad) - q0).max())
            if err < HOME_TOLERANCE_RAD:
                return {"homed": True, "home_s": round(t - start, 3)}
            if t - start > HOME_TIMEOUT_S:
                return {"homed": False, "home_s": round(t - start, 3),
                        "home_error_rad": round(err, 4)}  # fmt: skip
            self.send(target)
            t += COMMAND_PERIOD_S
            self.clock.wait_until(t)

    def stop(self) -> dict[str, Any]:
        """Hold the arm where it is (its measured position)."""
        q = np.asarray(self.observe().state.joints_rad)
        self._driver().send_joint_targets(q)
        return {"stopped": True, "held_at_rad": np.round(q, 5).tolist()}

    def quick_stop(self) -> None:
        """Stop at once (a second Ctrl-C)."""
        self._driver().quick_stop()

    @abc.abstractmethod
    def disconnect(self) -> None:
        """Release the bus and the cameras. Sends nothing (never a power cut)."""

    def _leave_bus(self) -> None:
        """Stop the bus client and shut the bus (once; a second call does nothing)."""
        client, bus, self.client, self._bus = self.client, self._bus, None, None
        try:
            if client is not None:
                client.close()
        finally:
            if bus is not None:
                bus.shutdown()

    def _driver(self) -> Any:
        if not self.drive:
            raise FomtoolError("the host only listens to this arm (a leader arm drives it)")
        return self.client
