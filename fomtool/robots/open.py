"""`open_robot`: the `Robot` that `--robot` names, not yet connected."""

from __future__ import annotations

from fomtool.errors import FomtoolError
from fomtool.robots.robot import ROBOTS, Robot
from fomtool.workspace import Workspace


def open_robot(ws: Workspace, kind: str, drive: bool, paced: bool = False,
               segmented: bool = False) -> Robot:  # fmt: skip
    """`kind` sim or piper; `drive`: the host commands the arm (rollout), else it listens to
    a leader arm (record-demo). Simulation only: `paced` holds the loop to the wall clock,
    `segmented` renders the instance masks with every frame."""
    if kind not in ROBOTS:
        raise FomtoolError(f"unknown robot {kind!r}: use one of {', '.join(ROBOTS)}")
    if kind == "sim":
        from fomtool.robots.simulated import SimRobot

        return SimRobot(ws, drive, paced=paced, segmented=segmented)
    from fomtool.robots.piper.robot import PiperRobot

    return PiperRobot(ws, drive)
