"""Arranging objects on the table, and random labelled scenes for pretraining the segmenter.

`place_objects` stands chosen objects upright at random, non-overlapping table positions
(group mates often right beside each other) and parks the rest out of view. `random_scene`
renders one such arrangement with exact visible masks; a pretraining job calls it thousands
of times on worlds of many seeds (`generate_world(seed)` for seeds >= 1000, built in memory).
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from fomtool.sim.render import SceneRenderer, free_camera, object_handles
from fomtool.sim.world import WORKSPACE_X, WORKSPACE_Y, WorldSpec

PRETRAIN_SEED_MIN = 1000  # worlds of seeds >= this are pretraining worlds, never test sets
REST_Z = 0.0002  # objects start this far above the table: no initial penetration


def footprints(model: mujoco.MjModel) -> dict[str, float]:
    """Radius (m) of each object's outline seen from above, from its primitive geoms (round
    ones by their radius, boxes by their corners; meshes only when a body has nothing else)."""
    G = mujoco.mjtGeom
    round_types = {int(t) for t in (G.mjGEOM_CYLINDER, G.mjGEOM_CAPSULE, G.mjGEOM_SPHERE)}
    mesh, ellipsoid = int(G.mjGEOM_MESH), int(G.mjGEOM_ELLIPSOID)
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    mat = np.zeros(9)
    out = {}
    for obj_id, h in object_handles(model).items():
        geoms = np.nonzero(model.geom_bodyid == h.body)[0]
        prims = [g for g in geoms if model.geom_type[g] != mesh] or list(geoms)
        reach = 0.0
        for g in prims:
            centre = float(np.hypot(*model.geom_pos[g, :2]))
            kind = int(model.geom_type[g])
            if kind in round_types or kind == ellipsoid:
                size = model.geom_size[g]
                r = max(size[0], size[1]) if kind == ellipsoid else size[0]
                reach = max(reach, centre + float(r))
                continue
            mujoco.mju_quat2Mat(mat, model.geom_quat[g])
            corners = model.geom_aabb[g, :3] + signs * model.geom_aabb[g, 3:]
            xy = (corners @ mat.reshape(3, 3).T + model.geom_pos[g])[:, :2]
            reach = max(reach, float(np.hypot(xy[:, 0], xy[:, 1]).max()))
        out[obj_id] = reach
    return out


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def park_all(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Send every object back to its parking place (its qpos0), at rest."""
    for h in object_handles(model).values():
        data.qpos[h.qpos : h.qpos + 7] = model.qpos0[h.qpos : h.qpos + 7]
        data.qvel[h.dof : h.dof + 6] = 0.0


def arm_ready(model: mujoco.MjModel, data: mujoco.MjData) -> bool:
    """Put the arm (when the scene has one) in its ready pose, out of the workspace's way."""
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "arm/joint1") < 0:
        return False
    from fomtool.sim.arm import Arm

    Arm(model, data).reset()
    return True


def pose_objects(
    model: mujoco.MjModel, data: mujoco.MjData, poses: dict[str, tuple[float, float, float]]
) -> None:
    """Stand objects upright at exact (x, y, yaw) poses (e.g. a test image's recorded `poses`),
    park the rest, mj_forward."""
    handles = object_handles(model)
    park_all(model, data)
    for obj_id, (x, y, yaw) in poses.items():
        h = handles[obj_id]
        data.qpos[h.qpos : h.qpos + 3] = (x, y, REST_Z)
        data.qpos[h.qpos + 3 : h.qpos + 7] = _yaw_quat(yaw)
    mujoco.mj_forward(model, data)


def place_objects(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    ids: list[str],
    rng: np.random.Generator,
    *,
    radii: dict[str, float] | None = None,
    **spots: Any,
) -> dict[str, tuple[float, float, float]]:
    """Stand `ids` upright at random table positions drawn by `draw_spots` (its keyword
    arguments pass through) and park every other object. `radii` = footprints(model),
    computed once by a caller that places many times. Returns id -> (x, y, yaw) of those
    placed; an id that finds no room is left parked. Calls mj_forward, so `data` is ready
    to render."""
    placed = draw_spots(ids, radii or footprints(model), rng, **spots)
    pose_objects(model, data, placed)
    return placed


def draw_spots(
    ids: list[str],
    radius: dict[str, float],
    rng: np.random.Generator,
    *,
    near: dict[str, str] | None = None,
    gap: tuple[float, float] = (0.004, 0.05),
    x_range: tuple[float, float] = WORKSPACE_X,
    y_range: tuple[float, float] = WORKSPACE_Y,
    clearance: float = 0.004,
    keep_out: list[tuple[float, float, float]] | None = None,
    tries: int = 200,
) -> dict[str, tuple[float, float, float]]:
    """Random upright table poses for `ids` (pure: no simulation): centres within x_range,
    y_range, random yaw, outlines (circles of `radius[id]`) at least `clearance` apart;
    `near` maps an id to one placed before it that it should stand beside (a gap drawn from
    `gap`); `keep_out` = (x, y, radius) discs to leave free (e.g. where the gripper is).
    Returns id -> (x, y, yaw); an id that finds no room is left out."""
    placed: dict[str, tuple[float, float, float]] = {}
    discs = list(keep_out or [])
    near = near or {}
    for obj_id in ids:
        r = radius[obj_id]
        anchor = placed.get(near.get(obj_id, ""))
        for attempt in range(tries):
            if anchor is not None and attempt < tries // 2:
                ar = radius[near[obj_id]]
                d = ar + r + rng.uniform(*gap)
                a = rng.uniform(0, 2 * np.pi)
                x, y = anchor[0] + d * np.cos(a), anchor[1] + d * np.sin(a)
                if not (
                    x_range[0] - 0.03 <= x <= x_range[1] + 0.03
                    and abs(y) <= max(map(abs, y_range)) + 0.03
                ):
                    continue
            else:
                x, y = rng.uniform(*x_range), rng.uniform(*y_range)
            if all(np.hypot(x - dx, y - dy) >= r + dr + clearance for dx, dy, dr in discs):
                break
        else:
            continue
        yaw = float(rng.uniform(-np.pi, np.pi))
        discs.append((x, y, r))
        placed[obj_id] = (float(x), float(y), yaw)
    return placed


def choose_objects(
    world: WorldSpec,
    rng: np.random.Generator,
    n_fos: int,
    n_distractors: int = 0,
    mate_prob: float = 0.5,
    fo_pool: list[str] | None = None,
) -> tuple[list[str], dict[str, str]]:
    """Pick n_fos FOs (each next one a group mate of one already picked with mate_prob, set
    to stand beside it) and n_distractors distractors. Returns (ids, near)."""
    pool = list(fo_pool or [o.id for o in world.fos])
    ids: list[str] = []
    near: dict[str, str] = {}
    while len(ids) < min(n_fos, len(pool)):
        mates = [(m.id, i) for i in ids for m in world.mates(i) if m.id not in ids and m.id in pool]
        if mates and rng.random() < mate_prob:
            mate, anchor = mates[int(rng.integers(len(mates)))]
            ids.append(mate)
            near[mate] = anchor
        else:
            rest = [i for i in pool if i not in ids]
            ids.append(rest[int(rng.integers(len(rest)))])
    distractors = [o.id for o in world.distractors]
    k = min(n_distractors, len(distractors))
    ids += [str(d) for d in rng.choice(distractors, size=k, replace=False)] if k else []
    return ids, near


def wrist_region(
    model: mujoco.MjModel, data: mujoco.MjData
) -> tuple[tuple[float, float], tuple[float, float]]:
    """(x_range, y_range) of table in the wrist camera's view: ahead of and below the TCP."""
    tcp = data.site_xpos[model.site("arm/tcp").id]
    x0, y0 = float(tcp[0]) + 0.05, float(tcp[1])
    return (x0 - 0.03, x0 + 0.07), (y0 - 0.08, y0 + 0.08)


def random_view(rng: np.random.Generator) -> mujoco.MjvCamera:
    """A robot-like free view of the workspace: from the front half, 0.45-0.95 m away."""
    lookat = (rng.uniform(0.26, 0.42), rng.uniform(-0.08, 0.08), rng.uniform(0.0, 0.04))
    return free_camera(
        lookat,
        distance=float(rng.uniform(0.45, 0.95)),
        azimuth=float(rng.uniform(-70, 250)),  # 180 = from +x (the front), 90 = from +y
        elevation=float(rng.uniform(-75, -25)),
    )


class _Cache:
    """One renderer + data per (model, size): creating a GL context per scene is slow."""

    def __init__(self, limit: int = 2):
        # (id(model), size) -> (model, renderer, data, base light diffuse, footprints)
        self.entries: dict[tuple[int, int], tuple] = {}
        self.limit = limit

    def get(self, model: mujoco.MjModel, size: int):
        key = (id(model), size)
        if key not in self.entries:
            while len(self.entries) >= self.limit:
                old = self.entries.pop(next(iter(self.entries)))
                old[1].close()
            data = mujoco.MjData(model)
            arm_ready(model, data)
            self.entries[key] = (
                model,  # held so id(model) stays unique while cached
                SceneRenderer(model, size),
                data,
                model.light_diffuse.copy(),
                footprints(model),
            )
        return self.entries[key][1:]


_cache = _Cache()


def random_scene(
    world: WorldSpec,
    model: mujoco.MjModel,
    rng: np.random.Generator,
    size: int = 224,
    n_objects: tuple[int, int] = (1, 5),
    distractor_frac: float = 0.25,
    static_prob: float = 0.3,
    wrist_prob: float = 0.2,
    min_pixels: int = 16,
    fo_pool: list[str] | None = None,
) -> dict[str, Any]:
    """One random labelled scene of `world` (compiled as `model`, e.g. by build_model), its FOs
    drawn from `fo_pool` (default: all of the world's).

    n_objects (inclusive range) objects stand on the table: FOs, their group mates often
    beside them, and distractors (about `distractor_frac` of the objects). The view is the
    wrist camera with `wrist_prob` (objects then stand in front of the gripper; only when
    the scene has the arm), the static camera with `static_prob`, else a random robot-like
    free view; lighting varies.
    Returns {"image": RGB uint8 size x size, "camera": "wrist" | "static" | "free",
    "instances": [{"fo_id", "kind",
    "phrase", "category", "colour", "similar_group", "mask": bool HxW}, ...]} for every
    object with at least `min_pixels` visible pixels (FOs first, then distractors)."""
    renderer, data, diffuse, radii = _cache.get(model, size)
    n = int(rng.integers(n_objects[0], n_objects[1] + 1))
    n_dis = int(rng.binomial(n, distractor_frac))
    ids, near = choose_objects(world, rng, n - n_dis, n_dis, fo_pool=fo_pool)
    u = rng.random()
    if u < wrist_prob and "arm/wrist" in renderer.cameras:
        kind, camera = "wrist", "arm/wrist"
        x_range, y_range = wrist_region(model, data)
    else:
        static = "static" in renderer.cameras and u < wrist_prob + static_prob
        kind, camera = ("static", "static") if static else ("free", random_view(rng))
        x_range, y_range = WORKSPACE_X, WORKSPACE_Y
    place_objects(model, data, ids, rng, near=near, radii=radii, x_range=x_range, y_range=y_range)
    model.light_diffuse[:] = diffuse * rng.uniform(0.7, 1.3)
    rgb, objmap = renderer.render(data, camera)
    model.light_diffuse[:] = diffuse
    instances = []
    for obj_id, mask in renderer.masks(objmap, min_pixels).items():
        o = world.get(obj_id)
        if o.kind == "passive":
            continue
        instances.append(
            {
                "fo_id": o.id,
                "kind": o.kind,
                "phrase": o.phrase,
                "category": o.category,
                "colour": o.colour,
                "similar_group": o.similar_group,
                "mask": mask,
            }
        )
    instances.sort(key=lambda d: d["kind"] != "fo")
    return {"image": rgb, "camera": kind, "instances": instances}
