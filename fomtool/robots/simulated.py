"""The simulated PiPER (`SimLab`) as a `Robot`: its two rendered cameras, its virtual CAN bus
and `SimClock`, so the simulation's timeline is simulated time.

Listening (record-demo), a `LeaderSniffer` reads the follower's feedback and the commands of
the leader arm that the stage's scene puts on the bus (`open_leader`: the scripted
demonstrator); driving (rollout), `PiperDriver` commands the follower, its safety caps applied
as on the real arm. The stage stands its scene in `robot.lab` before `begin()`.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from typing import Any

import can
import numpy as np

from fomtool.cameras.base import Frame
from fomtool.robots.loop import SimClock
from fomtool.robots.piper.driver import LeaderSniffer, PiperDriver, RobotLost
from fomtool.robots.robot import SPEED_PERCENT, Observation, Robot
from fomtool.workspace import Workspace

# Simulated time stands still while the policy thinks, so host-time feedback age says
# nothing about the simulated arm: its watchdog only catches a simulation that stopped.
SIM_WATCHDOG_S = 60.0
STOP_SETTLE_S = 0.5  # how long the stopped arm is watched (its speed is reported)


class SimRobot(Robot):
    """The simulated lab of the workspace's world (`fomtool sim world`)."""

    name = "sim"
    simulated = True

    def __init__(self, ws: Workspace, drive: bool, camera_size: int | None = None,
                 paced: bool = False, segmented: bool = False):  # fmt: skip
        """`paced`: hold the loop to the wall clock too; `segmented`: render the instance
        masks with every frame (`ground_truth`)."""
        super().__init__(drive)
        self.ws, self.camera_size, self.paced, self.segmented = ws, camera_size, paced, segmented
        self.lab: Any = None
        self._connected = False
        self._objmaps: dict[str, np.ndarray] = {}

    def connect(self) -> None:
        """Open the lab and its bus. The simulated follower answers once an episode's scene
        is set, so the bus client joins at the first `begin()`."""
        from fomtool.sim.lab import SimLab
        from fomtool.sim.robot_camera import ROBOT_CAMERA_SIZE

        self.lab = SimLab.open(self.ws, self.camera_size or ROBOT_CAMERA_SIZE)
        self.cameras = dict(self.lab.cameras)
        self._leader = None if self.drive else self.lab.piper.open_sender()
        # the bus opens before the simulation sends anything, so every frame sent reaches it
        self._bus = can.Bus(interface="virtual", channel=self.lab.channel)
        self._sent0 = self.lab.piper.frames_sent
        self.client = (PiperDriver(self._bus, "virtual", watchdog_s=SIM_WATCHDOG_S) if self.drive
                       else LeaderSniffer(self._bus, "virtual"))  # fmt: skip
        self.client.add_listener(self.tap)
        self.clock = SimClock(self.lab, self._caught_up, self.paced)

    def open_leader(self) -> Any:
        """The bus on which a scripted leader arm sends its commands (listening only)."""
        return self._leader

    def _caught_up(self) -> bool:
        return self.tap.received >= self.lab.piper.frames_sent - self._sent0

    def begin(self) -> dict[str, Any]:
        self.tap.drain()  # frames of an earlier episode
        self.lab.piper.prime()  # feedback (and a leader's first command) at time 0
        if self.drive:
            with self._pumping():
                self._join()
                self.client.set_mode_can_joint(SPEED_PERCENT, timeout=5.0)
        else:
            self._join()
        self.clock.sync()
        self.clock.start()  # the handshake took a few simulated periods at rest
        return {}

    def _join(self) -> None:
        if not self._connected:  # the first episode: start listening
            self.client.connect(timeout=5.0)
            self._connected = True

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

    def observe(self, t: float | None = None) -> Observation:
        if self.drive:
            return Observation(self.client.check_watchdog(), None)
        state, action = self.client.observation(), self.client.action()
        t = self.clock.now() if t is None else t
        fresh = state.bus_time.get("joints", -math.inf) >= t - 2 * self.lab.piper.period
        if state.joints_rad is None or not fresh or action is None:
            raise RobotLost(f"the simulated arm sent no feedback for tick time {t:.2f} s")
        return Observation(state, action)

    def grab(self, name: str) -> Frame:
        if not self.segmented:
            return self.cameras[name].read()
        frame, self._objmaps[name] = self.cameras[name].read_segmented()
        return frame

    def ground_truth(self, name: str) -> tuple[np.ndarray, list[str]]:
        return self._objmaps[name], self.cameras[name].renderer.ids

    def stop(self) -> dict[str, Any]:
        """Hold the arm where it is; report how fast it still moves after STOP_SETTLE_S."""
        out = super().stop()
        self.clock.wait_until(self.clock.now() + STOP_SETTLE_S)
        speeds = self.lab.piper.plant.joint_velocities()
        return {**out, "max_joint_speed_rad_s": round(float(np.abs(speeds).max()), 5),
                "after_s": STOP_SETTLE_S}  # fmt: skip

    def disconnect(self) -> None:
        with contextlib.suppress(Exception):
            self._leave_bus()
        if self.lab is not None:
            self.lab.close()
            self.lab = None
