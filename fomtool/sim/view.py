"""`fomtool sim view`: one picture of the world - every FO, a row per similar group, seen
alike so group mates can be compared - and sample scenes from both robot cameras, with the
visible masks outlined."""

from __future__ import annotations

from pathlib import Path

import cv2
import mujoco
import numpy as np

from fomtool.data.images import contact_sheet, overlay_mask, write_image
from fomtool.sim.render import SceneRenderer, free_camera
from fomtool.sim.scenes import (
    arm_ready,
    choose_objects,
    footprints,
    place_objects,
    wrist_region,
)
from fomtool.sim.world import WorldSpec, load_world
from fomtool.workspace import Workspace, atomic_write_bytes

TILE = 150
COLS = 4  # groups have at most 4 members
PALETTE = [(255, 0, 80), (0, 200, 255), (255, 200, 0), (120, 255, 0), (200, 0, 255)]


def _portraits(spec: WorldSpec, model: mujoco.MjModel, renderer: SceneRenderer) -> dict:
    """Each FO alone at the workspace centre, from the same close free view."""
    data = mujoco.MjData(model)
    arm_ready(model, data)
    radii = footprints(model)
    out = {}
    for o in spec.fos:
        place_objects(
            model,
            data,
            [o.id],
            np.random.default_rng(0),
            x_range=(0.34, 0.34),
            y_range=(0.0, 0.0),
            radii=radii,
        )
        h = model.body(o.body).id
        adr = model.jnt_qposadr[model.body_jntadr[h]]
        data.qpos[adr + 3 : adr + 7] = (1, 0, 0, 0)  # the same yaw for every FO
        mujoco.mj_forward(model, data)
        size = max(o.height, 2 * o.footprint)
        # from -y, looking along +y: the arm (at the origin) stays out of the frame
        cam = free_camera((0.34, 0.0, o.height / 2), 1.5 * size + 0.03, 90.0, -20.0)
        rgb, _ = renderer.render(data, cam, segment=False)
        out[o.id] = rgb
    return out


def _sample_scenes(spec: WorldSpec, model: mujoco.MjModel, renderer: SceneRenderer, seed: int):
    """Two scenes per robot camera (FOs, mates beside them, a distractor), masks outlined."""
    rng = np.random.default_rng(seed)
    data = mujoco.MjData(model)
    has_arm = arm_ready(model, data)
    radii = footprints(model)
    tiles, labels = [], []
    cameras = ["static"] + (["arm/wrist"] if has_arm and "arm/wrist" in renderer.cameras else [])
    for cam in cameras:
        for _ in range(2):
            ids, near = choose_objects(spec, rng, 3, 1, mate_prob=0.7)
            if cam == "static":
                place_objects(model, data, ids, rng, near=near, radii=radii)
            else:  # in front of the wrist camera: below and ahead of the gripper
                xr, yr = wrist_region(model, data)
                place_objects(model, data, ids, rng, near=near, radii=radii, x_range=xr, y_range=yr)
            rgb, objmap = renderer.render(data, cam)
            masks = renderer.masks(objmap, 16)
            for j, (obj_id, m) in enumerate(masks.items()):
                if spec.get(obj_id).kind == "fo":
                    rgb = overlay_mask(rgb, m, PALETTE[j % len(PALETTE)], alpha=0.25)
            tiles.append(rgb)
            labels.append(f"{cam} camera")
    return tiles, labels


def _caption(img: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((24, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], 0)


def make_view(ws: Workspace, out: Path | None = None, seed: int = 0) -> dict:
    """Write world/view.png (and a copy at `out`); returns the summary."""
    spec, model = load_world(ws)
    with SceneRenderer(model, 336) as r:  # one GL context for all (creating one costs ~1 s)
        portraits = _portraits(spec, model, r)
        scene_tiles, scene_labels = _sample_scenes(spec, model, r, seed)
    rows = []
    for group, members in spec.groups().items():
        tiles = [portraits[o.id] for o in members]
        labels = [f"{o.id}" for o in members]
        tiles += [np.full_like(tiles[0], 255)] * (COLS - len(tiles))
        labels += [""] * (COLS - len(labels))
        sheet = contact_sheet(tiles, labels, tile=TILE, cols=COLS)
        m0 = members[0]
        rows.append(_caption(sheet, f'{group}: "{m0.phrase}", {m0.difficulty}, {len(members)} FOs'))
    scenes = contact_sheet(scene_tiles, scene_labels, tile=TILE * 2, cols=2)
    half = (len(rows) + 1) // 2
    left = np.concatenate(rows[:half], 0)
    right = np.concatenate(rows[half:], 0)
    right = np.concatenate(
        [right, np.full((left.shape[0] - right.shape[0], right.shape[1], 3), 255, np.uint8)]
    )
    fos = np.concatenate([left, np.full((left.shape[0], 12, 3), 255, np.uint8), right], 1)
    width = max(fos.shape[1], scenes.shape[1])
    pad = lambda a: np.pad(a, ((0, 0), (0, width - a.shape[1]), (0, 0)), constant_values=255)  # noqa: E731
    scenes = _caption(scenes, "sample scenes (FO masks tinted)")
    sheet = np.concatenate([pad(fos), pad(scenes)], 0)
    path = write_image(ws.world_dir / "view.png", sheet)
    if out is not None:  # a compact copy for docs: 6 bits per channel
        bgr = cv2.cvtColor((sheet >> 2) << 2, cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 6])
        atomic_write_bytes(Path(out), buf.tobytes())
    return {
        "view": str(path),
        "copy": str(out) if out else None,
        "fos": len(spec.fos),
        "groups": len(rows),
        "scenes": len(scene_tiles),
        "cameras": sorted(set(scene_labels)),
        "size": f"{sheet.shape[1]}x{sheet.shape[0]}",
    }
