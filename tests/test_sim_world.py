"""The simulated world: determinism, SYN-30's structure, renders (headless), exact masks."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from fomtool.sim import textures
from fomtool.sim.render import SceneRenderer, free_camera
from fomtool.sim.scenes import PRETRAIN_SEED_MIN, place_objects, pose_objects, random_scene
from fomtool.sim.world import (
    CONCEPT_VOCABULARY,
    FO_CATEGORIES,
    build_model,
    generate_world,
    world_assets,
)


@pytest.fixture(scope="module")
def syn30():
    spec = generate_world(0)
    return spec, build_model(spec)


def test_same_seed_same_world_other_seed_other_identities():
    a, b = generate_world(0).to_dict(), generate_world(0).to_dict()
    assert a == b
    assert world_assets(generate_world(3)) == world_assets(generate_world(3))
    c = generate_world(1)
    art = lambda w: [(o.colour, o.category, o.pattern, o.params) for o in w.fos]  # noqa: E731
    assert art(c) != art(generate_world(0))


def test_syn30_groups_share_phrase_category_silhouette():
    spec = generate_world(0)
    assert len(spec.fos) == 30
    assert {o.category for o in spec.fos} == set(FO_CATEGORIES)
    groups = spec.groups()
    assert all(2 <= len(m) <= 4 for m in groups.values())
    assert {m[0].difficulty for m in groups.values()} == {"easy", "hard"}
    phrases = set()
    for members in groups.values():
        m0 = members[0]
        for o in members:
            assert (o.phrase, o.category, o.size, o.rgb, o.accent, o.similar_group) == (
                m0.phrase, m0.category, m0.size, m0.rgb, m0.accent, m0.similar_group,
            )  # fmt: skip
            # the id says nothing of the artwork
            assert o.pattern not in o.id and o.id.startswith(o.similar_group)
        fams = [o.pattern for o in members]
        sigs = {textures.signature(o.pattern, o.params) for o in members}
        assert len(sigs) == len(members)
        if m0.difficulty == "easy":
            assert len(set(fams)) == len(fams)
        else:
            assert len(set(fams)) == 1
        assert m0.phrase not in phrases
        phrases.add(m0.phrase)
    for o in spec.objects:
        assert all(w in CONCEPT_VOCABULARY for w in o.phrase.split()), o.phrase
    for o in spec.fos:  # the 70 mm gripper closes on cans, cups and lids
        if o.category in ("can", "lid"):
            assert 2 * o.size["radius"] < 0.065
    assert {o.category for o in spec.distractors} == {"bottle", "apple", "lemon", "block"}
    assert {o.id for o in spec.passives} == {"basket", "goal_pad", "coaster"}


@pytest.mark.parametrize("seed", [1, 1000, 1234])
def test_other_seeds_are_well_formed(seed):
    spec = generate_world(seed)
    assert len(spec.fos) == 30
    for members in spec.groups().values():
        assert 2 <= len(members) <= 4
        assert len({textures.signature(o.pattern, o.params) for o in members}) == len(members)


def _portraits(spec, model, size=96):
    """Each FO alone at one pose, one close view: (rgb, mask)."""
    data = mujoco.MjData(model)
    out = {}
    with SceneRenderer(model, size) as r:
        for o in spec.fos:
            pose_objects(model, data, {o.id: (0.34, 0.0, 0.0)})
            cam = free_camera(
                (0.34, 0, o.height / 2), 2.2 * max(o.height, 2 * o.footprint) + 0.05, 90, -20
            )
            rgb, objmap = r.render(data, cam)
            out[o.id] = (rgb, objmap == r.ids.index(o.id))
    return out


def test_every_fo_visible_and_distinct_from_its_mates(syn30):
    spec, model = syn30
    shots = _portraits(spec, model)
    for o in spec.fos:
        assert shots[o.id][1].sum() > 300, o.id  # visible, a fair part of a 96 px view
    for members in spec.groups().values():
        for a, b in itertools.combinations(members, 2):
            (ra, ma), (rb, mb) = shots[a.id], shots[b.id]
            iou = (ma & mb).sum() / (ma | mb).sum()
            assert iou > 0.97, (a.id, b.id)  # one silhouette
            both = ma & mb
            diff = np.abs(ra[both].astype(float) - rb[both].astype(float)).mean()
            assert diff > 4.0, (a.id, b.id, diff)  # the label artwork differs


def test_placement_puts_every_fo_in_the_static_view(syn30):
    spec, model = syn30
    data = mujoco.MjData(model)
    rng = np.random.default_rng(5)
    ids = [o.id for o in spec.fos]
    with SceneRenderer(model, 160) as r:
        for k in range(0, len(ids), 6):
            batch = ids[k : k + 6]
            poses = place_objects(model, data, batch, rng)
            assert set(poses) == set(batch)
            for x, y, _ in poses.values():
                assert 0.18 <= x <= 0.50 and -0.25 <= y <= 0.25
            _, objmap = r.render(data, "static")
            masks = r.masks(objmap)
            for i in batch:  # every placed FO is seen (occlusion may hide part of it)
                assert i in masks and masks[i].sum() > 5, i
            # parked objects are never rendered
            assert set(masks) <= set(batch)


def test_both_cameras_render_headless(syn30):
    spec, model = syn30
    data = mujoco.MjData(model)
    place_objects(model, data, [spec.fos[0].id], np.random.default_rng(0))
    with SceneRenderer(model, 64) as r:
        cams = r.cameras
        assert "static" in cams
        for cam in cams:
            rgb, objmap = r.render(data, cam)
            assert rgb.shape == (64, 64, 3) and rgb.dtype == np.uint8
            assert rgb.std() > 5  # a picture, not a blank buffer
    try:
        import fomtool.sim.arm  # noqa: F401
    except ImportError:
        return
    assert "arm/wrist" in cams


def test_random_scene_masks_and_determinism(syn30):
    spec, model = syn30
    a = [random_scene(spec, model, np.random.default_rng(7), size=96) for _ in range(2)]
    assert np.array_equal(a[0]["image"], a[1]["image"])
    rng = np.random.default_rng(PRETRAIN_SEED_MIN)
    kinds, n = set(), 0
    for _ in range(8):
        s = random_scene(spec, model, rng, size=96, n_objects=(2, 4))
        assert s["image"].shape == (96, 96, 3)
        for inst in s["instances"]:
            assert inst["mask"].shape == (96, 96) and inst["mask"].dtype == bool
            assert inst["mask"].sum() >= 16
            o = spec.get(inst["fo_id"])
            assert (inst["phrase"], inst["category"], inst["colour"]) == (
                o.phrase, o.category, o.colour,
            )  # fmt: skip
            kinds.add(inst["kind"])
            n += 1
        masks = [i["mask"] for i in s["instances"]]
        for m1, m2 in itertools.combinations(masks, 2):
            assert not (m1 & m2).any()  # visible masks never overlap
    assert n > 8 and "fo" in kinds


def test_the_simulated_lab_renders_headless_without_mujoco_gl():
    """Without a display and without MUJOCO_GL (a plain shell on a server) the lab picks EGL:
    MuJoCo's own default (GLFW) fails at the first render."""
    drop = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    code = ("import os, fomtool.sim, mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
            "r = mujoco.Renderer(m, 8, 8); r.update_scene(mujoco.MjData(m)); "
            "print(r.render().shape, os.environ['MUJOCO_GL'])")  # fmt: skip
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=60)  # fmt: skip
    assert r.returncode == 0, r.stderr[-1500:]
    assert r.stdout.split() == ["(8,", "8,", "3)", "egl"]
