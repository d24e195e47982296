"""The simulated "phone": registration photos of one FO on a plain background, and photos of
the empty work scene for compose. A `Camera` (fomtool/cameras/base.py) like any other source.

The look is deliberately unlike the robot cameras, as in the paper (a cellphone, a plain
background, another place): a backdrop plane of a random muted colour with a faint texture,
a viewpoint all around the object (elevation 15-70 deg, distance varied), random key-light
direction, intensity and tint with soft shadows, and phone-like exposure, white balance and
sensor noise.
"""

from __future__ import annotations

import time
import zlib
from typing import Any

import cv2
import mujoco
import numpy as np

from fomtool.cameras.base import Frame
from fomtool.data.images import encode_image
from fomtool.errors import FomtoolError
from fomtool.sim import world as W
from fomtool.sim.render import free_camera
from fomtool.sim.scenes import arm_ready
from fomtool.workspace import Workspace

PHOTO_SIZE = (640, 480)  # width, height


def _backdrop_texture() -> np.ndarray:
    """Grey paper: low-frequency blotches plus fine grain; the material tints it per photo."""
    rng = np.random.default_rng(11)
    low = cv2.resize(rng.normal(0, 1, (8, 8)).astype(np.float32), (256, 256), cv2.INTER_CUBIC)
    img = 225 + 7 * low + cv2.GaussianBlur(rng.normal(0, 4, (256, 256)), (0, 0), 1.5)
    return np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, 2)


def photo_model(ws: Workspace, spec: W.WorldSpec, obj: W.ObjectSpec) -> mujoco.MjModel:
    """One object standing at the origin on a backdrop plane, with a shadow-casting key light."""
    world = [
        '<geom name="backdrop" type="plane" size="6 6 0.1" material="backdrop"/>',
        '<light name="key" directional="true" pos="0.5 0.5 1.5" dir="-0.3 -0.3 -1" '
        'diffuse="0.7 0.7 0.7" specular="0.25 0.25 0.25" castshadow="true"/>',
        '<light name="fill" directional="true" pos="-0.5 -0.5 1" dir="0.5 0.5 -1" '
        'diffuse="0.2 0.2 0.2" specular="0 0 0" castshadow="false"/>',
        W.object_body_xml(obj, (0.0, 0.0, W.TABLE_Z + 0.0002)),
    ]
    asset = [
        '<texture name="sky" type="skybox" builtin="gradient" rgb1="0.85 0.85 0.86" '
        'rgb2="0.55 0.55 0.57" width="64" height="64"/>',
        '<texture name="backdrop" type="2d" file="backdrop.png"/>',
        '<material name="backdrop" texture="backdrop" texrepeat="4 4" specular="0.05"/>',
        W.COMMON_ASSETS,
        W.object_assets_xml(spec, [obj]),
    ]
    xml = W.compose_scene(
        [{"default": W.DEFAULTS, "asset": "\n".join(asset), "worldbody": "\n".join(world)}],
        model="fomtool-photo",
        statistic='<statistic center="0 0 0.05" extent="1"/>',
        # a tight shadow frustum: no shadow acne on the backdrop under grazing light
        visual=W.VISUAL_XML.replace('zfar="10"/>', 'zfar="10" shadowclip="0.8"/>'),
    )
    assets = {"textures/backdrop.png": encode_image(_backdrop_texture(), ".png")}
    for sub in ("textures", "meshes"):
        for p in (ws.world_dir / sub).glob("*"):
            if p.stem == obj.id or (
                obj.similar_group and p.stem.startswith(f"{obj.similar_group}_")
            ):
                assets[f"{sub}/{p.name}"] = p.read_bytes()
    try:
        return mujoco.MjModel.from_xml_string(xml, assets=assets)
    except ValueError as e:
        raise FomtoolError(
            f"the photo scene of {obj.id!r} does not load ({e}); rebuild with `fomtool sim world`"
        ) from None


def _phone_look(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Exposure, white balance, a soft vignette and sensor noise."""
    h, w = rgb.shape[:2]
    img = rgb.astype(np.float32) * rng.uniform(0.85, 1.15) * rng.uniform(0.93, 1.07, 3)
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - w / 2) / w) ** 2 + ((yy - h / 2) / h) ** 2
    img *= (1 - rng.uniform(0.1, 0.35) * r2)[..., None]
    img += rng.normal(0, rng.uniform(1.5, 4.0), img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


class SimPhotoCamera:
    """Each read() renders a new 640x480 photo: of FO `fo_id` alone on a plain background,
    or (fo_id None) of the empty table from robot-like viewpoints. Never exhausted;
    deterministic for (world, fo_id, seed)."""

    live = False

    def __init__(self, workspace: Workspace, fo_id: str | None, seed: int = 0):
        self.ws = workspace
        self.spec = W.load_spec(workspace)
        self.fo_id = fo_id
        self.width, self.height = PHOTO_SIZE
        self._rng = np.random.default_rng([seed, zlib.crc32((fo_id or "").encode())])
        self._index = 0
        if fo_id is None:
            _, self.model = W.load_world(workspace)
            self.obj = None
        else:
            self.obj = self.spec.get(fo_id)
            self.model = photo_model(workspace, self.spec, self.obj)
        self.data = mujoco.MjData(self.model)
        if fo_id is None:
            arm_ready(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        self.renderer = mujoco.Renderer(self.model, self.height, self.width)
        self._light = (self.model.light_diffuse.copy(), self.model.light_dir.copy())
        self.info: dict[str, Any] = {
            "kind": "sim",
            "spec": "sim",
            "fo_id": fo_id,
            "world_seed": self.spec.seed,
            "seed": seed,
            "width": self.width,
            "height": self.height,
            "fps": 0,
        }

    def _object_view(self) -> tuple[mujoco.MjvCamera, dict[str, Any]]:
        rng, o = self._rng, self.obj
        yaw = rng.uniform(-np.pi, np.pi)
        self.data.qpos[3:7] = (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
        size = max(o.height, 2 * o.footprint)
        elevation = rng.uniform(15, 70)
        distance = float(size * rng.uniform(2.0, 3.6) + 0.04)
        lookat = (rng.normal(0, 0.01), rng.normal(0, 0.01), o.height * rng.uniform(0.3, 0.6))
        cam = free_camera(lookat, distance, float(rng.uniform(0, 360)), -float(elevation))
        hsv = np.uint8([[[rng.integers(0, 180), rng.integers(0, 90), rng.integers(120, 245)]]])
        bg = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0] / 255.0
        self.model.mat_rgba[self.model.material("backdrop").id, :3] = bg
        meta = {
            "elevation_deg": round(elevation, 2),
            "distance_m": round(distance, 4),
            "azimuth_deg": round(cam.azimuth, 2),
            "background_rgb": [round(float(c), 3) for c in bg],
        }
        return cam, meta

    def _table_view(self) -> tuple[mujoco.MjvCamera, dict[str, Any]]:
        rng = self._rng
        lookat = (rng.uniform(0.26, 0.40), rng.uniform(-0.08, 0.08), 0.0)
        cam = free_camera(
            lookat,
            float(rng.uniform(0.6, 0.95)),
            float(rng.uniform(190, 235)),
            -float(rng.uniform(30, 55)),
        )
        return cam, {
            "elevation_deg": round(-cam.elevation, 2),
            "distance_m": round(cam.distance, 4),
            "azimuth_deg": round(cam.azimuth, 2),
        }

    def read(self) -> Frame | None:
        rng = self._rng
        cam, meta = self._object_view() if self.obj is not None else self._table_view()
        diffuse, direction = self._light
        gain = rng.uniform(0.6, 1.25)
        tint = rng.uniform(0.9, 1.1, 3)
        self.model.light_diffuse[:] = diffuse * gain
        self.model.light_diffuse[0] *= tint
        d = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), -1.0])
        self.model.light_dir[0] = d / np.linalg.norm(d)
        mujoco.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, camera=cam)
        rgb = _phone_look(self.renderer.render(), rng)
        self.model.light_diffuse[:], self.model.light_dir[:] = diffuse, direction
        frame = Frame(
            rgb,
            timestamp=time.monotonic(),
            index=self._index,
            meta={"source": "sim", "fo_id": self.fo_id, "light_gain": round(gain, 3), **meta},
        )
        self._index += 1
        return frame

    def close(self) -> None:
        self.renderer.close()
