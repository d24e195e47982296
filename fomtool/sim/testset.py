"""Robot-camera test sets of the simulated lab (SYN-30-S and SYN-30-C, after FO-30-S/-C).

Scenes of the workspace's world seen by the static camera at 504 x 504: FOs placed at random,
their group mates often right beside them; the challenge kind has more FOs per image, denser
placement (more occlusion) and distractors. Ground truth is MuJoCo's segmentation render:
visible masks, exact under occlusion.

Writes testsets/<name>/ (name lower-cased, '-' -> '_'):
  images/NNNNNN.jpg, annotations.json (COCO, RLE; categories = every FO of the world),
  meta.json (kind, seeds, counts, query statistics), preview.jpg (overlays of a few images).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from fomtool import progress
from fomtool.data import coco
from fomtool.data.images import contact_sheet, encode_image, overlay_mask
from fomtool.errors import FomtoolError
from fomtool.sim.render import SceneRenderer
from fomtool.sim.scenes import (
    PRETRAIN_SEED_MIN,
    arm_ready,
    choose_objects,
    footprints,
    place_objects,
)
from fomtool.sim.world import load_world
from fomtool.workspace import Workspace, atomic_dir, atomic_write_json, now_iso

IMAGE_SIZE = 504
MIN_PIXELS = 64  # an FO with fewer visible pixels is not annotated (it is "absent")


@dataclass(frozen=True)
class Kind:
    images: int
    seed: int
    fos: tuple[tuple[int, ...], tuple[float, ...]]  # FOs per image: values, probabilities
    distractors: tuple[tuple[int, ...], tuple[float, ...]]
    mate_prob: float  # chance that the next FO is a group mate of one already placed
    gap: tuple[float, float]  # outline-to-outline distance of a mate beside its anchor (m)
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    passive_prob: float  # chance of a passive object (basket, pad, coaster) as clutter


KINDS = {
    # FO-30-S: 600 images, 1268 FO-present queries (2.1 per image)
    "standard": Kind(
        600,
        1,
        ((1, 2, 3), (0.2, 0.5, 0.3)),
        ((0, 1), (0.75, 0.25)),
        0.5,
        (0.006, 0.05),
        (0.18, 0.50),
        (-0.25, 0.25),
        0.0,
    ),
    # FO-30-C: 400 images, 1192 FO-present queries (3.0 per image), clutter and occlusion
    "challenge": Kind(
        400,
        2,
        ((2, 3, 4), (0.25, 0.5, 0.25)),
        ((1, 2, 3), (0.3, 0.4, 0.3)),
        0.6,
        (0.001, 0.015),
        (0.22, 0.46),
        (-0.17, 0.17),
        0.3,
    ),
}
DEFAULT_NAMES = {"standard": "SYN-30-S", "challenge": "SYN-30-C"}


def make_testset(
    ws: Workspace,
    name: str | None = None,
    kind: str = "standard",
    images: int | None = None,
    seed: int | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Render and write one test set; returns its summary (also in meta.json).

    An existing folder of that name is replaced only if this stage made it and holds nothing
    else, or with overwrite=True: a hand-made test set is not lost to a name clash."""
    if kind not in KINDS:
        raise FomtoolError(f"unknown test-set kind {kind!r}: use standard or challenge")
    k = KINDS[kind]
    name = name or DEFAULT_NAMES[kind]
    images = k.images if images is None else images
    seed = k.seed if seed is None else seed
    if images < 1:
        raise FomtoolError(f"--images must be at least 1, got {images}")
    if not 0 <= seed < PRETRAIN_SEED_MIN:
        raise FomtoolError(
            f"test-set seed {seed} is out of range: use 0..{PRETRAIN_SEED_MIN - 1} "
            f"(seeds >= {PRETRAIN_SEED_MIN} belong to pretraining worlds)"
        )
    out_dir = ws.testset_dir(name)
    if out_dir.exists() and not overwrite:
        foreign = _not_ours(out_dir)
        if foreign:
            raise FomtoolError(
                f"{out_dir} exists and was not made by `fomtool sim testset` ({foreign});"
                " pick another name or pass --overwrite to replace it"
            )
    world, model = load_world(ws)
    if world.seed >= PRETRAIN_SEED_MIN:
        raise FomtoolError(
            f"the workspace's world has seed {world.seed}, a pretraining world: the segmenter "
            f"saw it; build a test world: `fomtool sim world --seed S` (S < {PRETRAIN_SEED_MIN})"
        )
    fo_ids = [o.id for o in world.fos]
    cards = [ws.load_card(i) for i in fo_ids]
    cats = coco.categories(cards)
    cat_of = {c["name"]: c["id"] for c in cats}
    rng = np.random.default_rng([seed, list(KINDS).index(kind), 0x7E57])
    data = mujoco.MjData(model)
    arm_ready(model, data)
    radii = footprints(model)
    diffuse = model.light_diffuse.copy()
    coco_images, anns, previews = [], [], []
    n_present = n_sim_neg = 0
    with atomic_dir(out_dir) as tmp, SceneRenderer(model, IMAGE_SIZE) as renderer:
        (tmp / "images").mkdir()
        for i in progress.track(range(images), f"testset {name}"):
            n_fo = int(rng.choice(k.fos[0], p=k.fos[1]))
            n_dis = int(rng.choice(k.distractors[0], p=k.distractors[1]))
            ids, near = choose_objects(world, rng, n_fo, n_dis, k.mate_prob)
            if rng.random() < k.passive_prob:
                ids.append(world.passives[int(rng.integers(len(world.passives)))].id)
            poses = place_objects(
                model,
                data,
                ids,
                rng,
                near=near,
                gap=k.gap,
                x_range=k.x_range,
                y_range=k.y_range,
                radii=radii,
            )
            model.light_diffuse[:] = diffuse * rng.uniform(0.9, 1.1)  # the same look, +-10 %
            rgb, objmap = renderer.render(data, "static")
            visible = renderer.masks(objmap, MIN_PIXELS)
            present = [f for f in fo_ids if f in visible]
            file_name = f"{i:06d}.jpg"
            (tmp / "images" / file_name).write_bytes(encode_image(rgb, ".jpg", 95))
            coco_images.append(
                {
                    "id": i,
                    "file_name": file_name,
                    "width": IMAGE_SIZE,
                    "height": IMAGE_SIZE,
                    "camera": "static",
                    "fo_ids": present,
                    "objects": ids,
                    "poses": {o: list(p) for o, p in poses.items()},  # x, y (m), yaw (rad)
                }
            )
            for f in present:
                anns.append(
                    coco.annotation(
                        len(anns) + 1,
                        i,
                        cat_of[f],
                        visible[f],
                        fo_id=f,
                        similar_group=world.get(f).similar_group,
                    )
                )
            n_present += len(present)
            groups = {world.get(f).similar_group for f in present}
            n_sim_neg += sum(
                1 for o in world.fos if o.id not in present and o.similar_group in groups
            )
            if len(previews) < 12:
                view = rgb
                for j, f in enumerate(present):
                    view = overlay_mask(view, visible[f], _colour(j))
                previews.append(view)
        model.light_diffuse[:] = diffuse
        info = {
            "description": f"{name}: simulated {kind} test set",
            "world_seed": world.seed,
            "seed": seed,
            "kind": kind,
            "created": now_iso(),
        }
        coco.write_coco(tmp / "annotations.json", coco_images, anns, cats, info)
        (tmp / "preview.jpg").write_bytes(
            encode_image(contact_sheet(previews, tile=252, cols=4), ".jpg", 90)
        )
        meta = {
            "name": name,
            "kind": kind,
            "seed": seed,
            "world_seed": world.seed,
            "images": images,
            "image_size": IMAGE_SIZE,
            "camera": "static",
            "fos": len(fo_ids),
            "annotations": len(anns),
            "fos_per_image": round(n_present / images, 3),
            "present_queries": n_present,
            "absent_queries": images * len(fo_ids) - n_present,
            "similar_negative_queries": n_sim_neg,
            "min_visible_pixels": MIN_PIXELS,
            "path": str(out_dir),
        }
        atomic_write_json(tmp / "meta.json", meta)
    return meta


OUR_FILES = {"images", "annotations.json", "preview.jpg", "meta.json"}


def _not_ours(folder: Path) -> str:
    """Why `folder` is not a test set this stage wrote ('' if it is one)."""
    if not folder.is_dir():
        return "not a folder"
    others = sorted(p.name for p in folder.iterdir() if p.name not in OUR_FILES)
    if others:
        return f"it holds {', '.join(others[:3])}{' ...' if len(others) > 3 else ''}"
    try:
        meta = json.loads((folder / "meta.json").read_text("utf-8"))
    except (OSError, ValueError):
        return "no meta.json of this stage"
    if not isinstance(meta, dict) or not {"kind", "world_seed", "min_visible_pixels"} <= set(meta):
        return "its meta.json is not this stage's"
    return ""


def _colour(j: int) -> tuple[int, int, int]:
    palette = [(255, 0, 80), (0, 200, 255), (255, 200, 0), (120, 255, 0), (200, 0, 255)]
    return palette[j % len(palette)]
