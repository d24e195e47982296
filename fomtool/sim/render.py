"""Rendering the simulated lab: RGB frames and exact per-object visible masks.

Masks come from MuJoCo's segmentation pass (per pixel: geom id), mapped geom -> body ->
object, so occlusion is exact: a mask holds only the pixels where the object is the nearest
surface. Objects are the bodies named `fo/<id>`, `passive/<id>` and `distractor/<id>`.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

OBJECT_KINDS = ("fo", "passive", "distractor")
_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)  # a plain int: numpy compares enums element by element


@dataclass
class ObjectHandle:
    id: str
    kind: str
    body: int  # body id
    qpos: int  # address of the free joint's 7 qpos values
    dof: int  # address of its 6 dofs


def object_handles(model: mujoco.MjModel) -> dict[str, ObjectHandle]:
    """Every object body of a scene model by object id (the body name after `kind/`)."""
    out = {}
    for b in range(model.nbody):
        name = model.body(b).name
        kind, _, obj_id = name.partition("/")
        if kind not in OBJECT_KINDS or not obj_id or "/" in obj_id:
            continue
        j = model.body_jntadr[b]
        if j < 0 or int(model.jnt_type[j]) != int(mujoco.mjtJoint.mjJNT_FREE):
            continue
        out[obj_id] = ObjectHandle(
            obj_id, kind, b, int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])
        )
    return out


def camera_names(model: mujoco.MjModel) -> list[str]:
    return [model.camera(i).name for i in range(model.ncam)]


class SceneRenderer:
    """Renders one model at one size: `render(data, camera)` -> (RGB uint8 HxWx3, object map
    int32 HxW holding an index into `self.ids`, -1 where no object is the nearest surface).

    `camera` is a camera name ("static", "arm/wrist") or a mujoco.MjvCamera (free views)."""

    def __init__(self, model: mujoco.MjModel, size: int | tuple[int, int] = 504):
        h, w = (size, size) if isinstance(size, int) else size
        self.model = model
        self.height, self.width = h, w
        self.renderer = mujoco.Renderer(model, h, w)
        handles = object_handles(model)
        self.ids = list(handles)
        self.handles = handles
        body_to_obj = np.full(model.nbody, -1, np.int32)
        for k, hd in enumerate(handles.values()):
            body_to_obj[hd.body] = k
        # geom id -> object index; one extra slot at the end for "no geom"
        self._geom_to_obj = np.append(body_to_obj[model.geom_bodyid], -1).astype(np.int32)

    @property
    def cameras(self) -> list[str]:
        return camera_names(self.model)

    def render(
        self, data: mujoco.MjData, camera: str | mujoco.MjvCamera = "static", segment: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        r = self.renderer
        r.update_scene(data, camera=camera)
        rgb = r.render().copy()
        if not segment:
            return rgb, None
        r.enable_segmentation_rendering()
        try:
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        gid = np.where(seg[..., 1] == _GEOM, seg[..., 0], -1)
        return rgb, self._geom_to_obj[gid]

    def masks(self, objmap: np.ndarray, min_pixels: int = 1) -> dict[str, np.ndarray]:
        """Visible mask (bool HxW) of every object with at least `min_pixels` pixels."""
        counts = np.bincount(objmap[objmap >= 0].ravel(), minlength=len(self.ids))
        return {self.ids[k]: objmap == k for k in np.nonzero(counts >= min_pixels)[0]}

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def free_camera(
    lookat: tuple[float, float, float], distance: float, azimuth: float, elevation: float
) -> mujoco.MjvCamera:
    """A free camera: azimuth/elevation in degrees (elevation < 0 looks down)."""
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = lookat
    cam.distance = distance
    cam.azimuth = azimuth
    cam.elevation = elevation
    return cam
