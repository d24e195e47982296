"""The simulated robot cameras: a `Camera` (fomtool/cameras/base.py) that renders the current
state of a running simulation from one of the scene's cameras (`static`, `arm/wrist`).

Like a real camera it returns the picture of *now*: `read()` renders the MjData as it is
when called, stamped with the simulation time, so record-demo and rollouts read simulated
and real cameras with the same code. Both cameras of a scene share one renderer (one GL
context); rendering must happen on the thread that created it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from fomtool.cameras.base import Frame
from fomtool.errors import FomtoolError
from fomtool.sim.render import SceneRenderer, camera_names

ROBOT_CAMERAS = {"static": "static", "wrist": "arm/wrist"}  # recording name -> MJCF camera
ROBOT_CAMERA_SIZE = 336  # the paper's policy input


class SimRobotCamera:
    """Renders `camera` of `data` at size x size whenever read."""

    live = False

    def __init__(
        self,
        renderer: SceneRenderer,
        data: mujoco.MjData,
        camera: str,
        clock: Callable[[], float],
        name: str | None = None,
    ):
        if camera not in camera_names(renderer.model):
            raise FomtoolError(
                f"the simulated scene has no camera {camera!r} (it has "
                f"{', '.join(camera_names(renderer.model)) or 'none'}): rebuild the world with "
                "`fomtool sim world`"
            )
        self.renderer, self.data, self.camera, self.clock = renderer, data, camera, clock
        self.name = name or camera
        self.info: dict[str, Any] = {
            "kind": "sim",
            "spec": f"sim:{camera}",
            "width": renderer.width,
            "height": renderer.height,
            "fps": None,
            **camera_geometry(renderer.model, camera),
        }
        self._index = 0

    def read(self) -> Frame:
        rgb, _ = self.renderer.render(self.data, self.camera, segment=False)
        self._index += 1
        return Frame(rgb, float(self.clock()), self._index, {"camera": self.camera})

    def read_segmented(self) -> tuple[Frame, np.ndarray]:
        """The frame and its exact object map (int32 HxW: index into `renderer.ids`, -1 none),
        from one render of the same state: the ground truth `--masks oracle` trains on."""
        rgb, objmap = self.renderer.render(self.data, self.camera, segment=True)
        self._index += 1
        return Frame(rgb, float(self.clock()), self._index, {"camera": self.camera}), objmap

    def close(self) -> None:
        """The shared renderer belongs to whoever made it (see `robot_cameras`)."""


def camera_geometry(model: mujoco.MjModel, camera: str) -> dict[str, Any]:
    """A scene camera's vertical field of view and its optical frame (z forward, x right,
    y down) in the arm's frames: in `base_link` (the world: the arm's base is at its origin)
    or in the link that carries it. What a recording's Foxglove calibration and frames need."""
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.cam_bodyid[cid])) or ""
    parent = body.removeprefix("arm/") if body.startswith("arm/link") else "base_link"
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.cam_quat[cid])
    # MuJoCo cameras look along -z with +y up: the optical frame is it turned about x by pi
    optical = rot.reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, optical.reshape(9))
    w, x, y, z = (float(v) for v in quat)
    return {"fovy_deg": float(model.cam_fovy[cid]),
            "extrinsics": {"parent": parent, "xyz": [float(v) for v in model.cam_pos[cid]],
                           "quat_xyzw": [x, y, z, w]}}  # fmt: skip


def robot_cameras(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    clock: Callable[[], float],
    size: int = ROBOT_CAMERA_SIZE,
) -> tuple[dict[str, SimRobotCamera], SceneRenderer]:
    """The two robot cameras of a scene ({"static", "wrist"} -> camera) and their renderer
    (close it when done)."""
    renderer = SceneRenderer(model, size)
    try:
        cams = {
            name: SimRobotCamera(renderer, data, mjcf, clock, name)
            for name, mjcf in ROBOT_CAMERAS.items()
        }
    except FomtoolError:
        renderer.close()
        raise
    return cams, renderer
