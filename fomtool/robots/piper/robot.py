"""The real PiPER as a `Robot`: socketcan `robot.can_channel`, the `[cameras]` settings (each
camera in its own reader thread) and the wall clock.

Listening (record-demo), `LeaderSniffer` reads the follower's feedback and the leader arm's
commands (the operator moves the leader; the host stays silent). Driving (rollout),
`PiperDriver` enables the arm in CAN joint mode and commands it through its safety caps.
"""

from __future__ import annotations

from typing import Any

from fomtool.cameras.base import Camera, Frame
from fomtool.errors import FomtoolError
from fomtool.robots.loop import WallClock
from fomtool.robots.piper.driver import LeaderSniffer, PiperDriver, open_bus
from fomtool.robots.robot import CAMERA_NAMES, SPEED_PERCENT, Observation, Robot
from fomtool.workspace import Workspace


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


class PiperRobot(Robot):
    """The real PiPER pair (record-demo: follower and leader) or arm (rollout)."""

    name = "piper"
    simulated = False

    def __init__(self, ws: Workspace, drive: bool, camera_size: int = 336):
        super().__init__(drive)
        self.ws, self.camera_size = ws, camera_size
        self.clock = WallClock()

    def connect(self) -> None:
        try:
            open_robot_cameras(self.ws, self.cameras, self.camera_size)
            self._bus = open_bus(self.ws.settings["robot"]["can_channel"], "socketcan")
            self.client = (PiperDriver(self._bus, "socketcan") if self.drive
                           else LeaderSniffer(self._bus, "socketcan"))  # fmt: skip
            self.client.add_listener(self.tap)
            self.client.connect(timeout=2.0)
            if self.drive:
                self.client.enable()
                self.client.set_mode_can_joint(SPEED_PERCENT)
        except BaseException:
            self.disconnect()
            raise

    def begin(self) -> dict[str, Any]:
        self.tap.drain()
        self.clock.start()
        return {"can_channel": self.client.channel}

    def observe(self, t: float | None = None) -> Observation:
        if self.drive:
            return Observation(self.client.check_watchdog(), None)
        return Observation(*self.client.check_teleop())

    def grab(self, name: str) -> Frame:
        return self.cameras[name].latest()  # type: ignore[attr-defined]

    def disconnect(self) -> None:
        self._leave_bus()
        for cam in self.cameras.values():
            cam.close()
        self.cameras = {}
