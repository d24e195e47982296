"""The simulated lab as a robot: the workspace's world with the PiPER on a virtual CAN bus
(`SimPiper`), its two robot cameras, and task episodes (placement, ground truth, success).

record-demo adds the scripted leader arm; a rollout adds a policy driving `PiperDriver` on
the same channel. Time is simulated: `advance_to(t)` steps the world (physics, follower,
hooks) to t seconds after the episode began.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from fomtool.errors import FomtoolError
from fomtool.sim.arm import Arm
from fomtool.sim.piper import SimPiper
from fomtool.sim.robot_camera import ROBOT_CAMERA_SIZE, SimRobotCamera, robot_cameras
from fomtool.sim.scenes import footprints
from fomtool.sim.tasks import Task, TaskScene, place_episode
from fomtool.sim.world import WorldSpec, load_world
from fomtool.workspace import Workspace


class SimLab:
    """One running simulation of the world `(spec, model)` (see `SimLab.open(ws)`)."""

    def __init__(
        self, spec: WorldSpec, model: mujoco.MjModel, camera_size: int = ROBOT_CAMERA_SIZE
    ):
        self.spec, self.model = spec, model
        self.data = mujoco.MjData(model)
        self.arm = Arm(model, self.data)
        self.piper = SimPiper(self.arm)
        self.radii = footprints(model)
        self.cameras: dict[str, SimRobotCamera]
        self.cameras, self._renderer = robot_cameras(model, self.data, self.piper.now, camera_size)
        self.task: Task | None = None
        self.scene: TaskScene | None = None
        self.placements: dict[str, tuple[float, float, float]] = {}

    @classmethod
    def open(cls, ws: Workspace, camera_size: int = ROBOT_CAMERA_SIZE) -> SimLab:
        """The lab of the workspace's world (FomtoolError when `fomtool sim world` was not run)."""
        spec, model = load_world(ws)
        if not any(model.body(i).name.startswith("arm/") for i in range(model.nbody)):
            raise FomtoolError(
                f"the simulated world in {ws.world_dir} has no arm (`sim world --no-arm`):"
                f" rebuild it with `fomtool sim world -w {ws.root}`"
            )
        return cls(spec, model, camera_size)

    @property
    def channel(self) -> str:
        """The virtual CAN channel the simulated arm is on."""
        return self.piper.channel

    def now(self) -> float:
        return self.piper.now()

    def reset_episode(
        self,
        task: Task,
        active: str,
        passive: str,
        rng: np.random.Generator,
        distractors: int = 0,
        similar: int = 0,
        beside: int = 0,
    ) -> dict[str, Any]:
        """A new episode: objects placed for `task`, the arm at rest in its ready pose, the
        follower fresh (in leader/follower mode), sim time 0. Returns the placements."""
        self.piper.hooks.clear()
        self.placements = place_episode(task, self.arm, self.spec, active, passive, rng,
                                        distractors, similar, self.radii, beside)  # fmt: skip
        self.piper.reset()
        self.task = task
        self.scene = TaskScene(self.arm, self.spec, active, passive)
        return {k: [round(v, 4) for v in xyz] for k, xyz in self.placements.items()}

    def advance_to(self, t: float) -> None:
        self.piper.advance_to(t)

    def success(self) -> bool | None:
        if self.task is None or self.scene is None:
            return None
        return self.task.success(self.scene)

    def task_state(self) -> dict[str, Any]:
        if self.task is None or self.scene is None:
            return {}
        return self.task.describe(self.scene)

    def close(self) -> None:
        self.piper.close()
        self._renderer.close()

    def __enter__(self) -> SimLab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
