"""Simulated test sets, the simulated phone camera and the `sim` CLI, on a written world."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from fomtool.data.coco import decode_mask, load_coco
from fomtool.data.images import read_image
from fomtool.errors import FomtoolError
from fomtool.sim.render import SceneRenderer
from fomtool.sim.scenes import arm_ready, pose_objects
from fomtool.sim.testset import make_testset
from fomtool.sim.world import generate_world, load_world, write_world
from fomtool.workspace import Workspace


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    ws = Workspace.create(tmp_path_factory.mktemp("simws"))
    write_world(ws, generate_world(0))
    return ws


def test_world_on_disk_and_cards(ws):
    spec, model = load_world(ws)
    assert spec.to_dict() == generate_world(0).to_dict()
    assert len(ws.fo_ids()) == 30
    card = ws.load_card("red_can_1")
    assert (card.phrase, card.category, card.similar_group) == ("red can", "can", "red_can")
    assert card.extra["sim"]["world_seed"] == 0
    assert sorted(ws.similar_group_members("red_can_1")) == ["red_can_2"]
    assert (ws.world_dir / "textures" / "red_can_1.png").is_file()
    assert model.ncam >= 1


def test_world_refuses_to_overwrite_a_real_card(tmp_path):
    ws = Workspace.create(tmp_path)
    ws.upsert_card("red_can_1", phrase="red can", category="can")
    with pytest.raises(FomtoolError, match="not from a simulated world"):
        write_world(ws, generate_world(0))
    assert not (ws.world_dir / "world.json").exists()


def test_world_of_another_seed_needs_a_new_workspace(ws):
    with pytest.raises(FomtoolError, match="new workspace"):
        write_world(ws, generate_world(4))
    assert load_world(ws)[0].seed == 0


def test_testset_annotations_equal_segmentation_render(ws):
    meta = make_testset(ws, "t-check", "challenge", images=4, seed=3)
    root = ws.testset_dir("t-check")
    assert root.name == "t_check"
    coco = load_coco(root / "annotations.json")
    assert [c["name"] for c in coco["categories"]] == [o.id for o in generate_world(0).fos]
    assert meta["images"] == 4 and meta["annotations"] == len(coco["annotations"]) > 0
    cat = {c["id"]: c for c in coco["categories"]}
    spec, model = load_world(ws)
    data = mujoco.MjData(model)
    arm_ready(model, data)
    with SceneRenderer(model, 504) as r:
        for img in coco["images"]:
            assert read_image(root / "images" / img["file_name"]).shape == (504, 504, 3)
            pose_objects(model, data, {k: tuple(v) for k, v in img["poses"].items()})
            _, objmap = r.render(data, "static")
            truth = r.masks(objmap, 64)
            anns = [a for a in coco["annotations"] if a["image_id"] == img["id"]]
            got = {cat[a["category_id"]]["name"]: a for a in anns}
            assert set(got) == {i for i in truth if spec.get(i).kind == "fo"}
            for fo_id, a in got.items():
                assert np.array_equal(decode_mask(a["segmentation"]), truth[fo_id])
                assert cat[a["category_id"]]["supercategory"] == spec.get(fo_id).category
                assert a["similar_group"] == spec.get(fo_id).similar_group
                assert a["area"] == truth[fo_id].sum() and a["iscrowd"] == 0


def test_testset_is_deterministic_and_validates(ws):
    make_testset(ws, "det_a", "standard", images=2, seed=5)
    make_testset(ws, "det_b", "standard", images=2, seed=5)
    a = load_coco(ws.testset_dir("det_a") / "annotations.json")
    b = load_coco(ws.testset_dir("det_b") / "annotations.json")
    assert a["annotations"] == b["annotations"] and a["images"] == b["images"]
    with pytest.raises(FomtoolError, match="seed"):
        make_testset(ws, "bad", "standard", images=1, seed=1000)
    with pytest.raises(FomtoolError, match="kind"):
        make_testset(ws, "bad", "hard", images=1)


def test_sim_photo_camera(ws):
    from fomtool.cameras.open import open_camera

    cam = open_camera("sim", workspace=ws, fo_id="red_can_1", seed=0)
    assert cam.live is False and cam.info["width"] == 640
    frames = [cam.read() for _ in range(3)]
    cam.close()
    for f in frames:
        assert f.image.shape == (480, 640, 3) and f.image.dtype == np.uint8
    a, b = (frames[i].image.astype(float) for i in (0, 1))
    assert np.abs(a - b).mean() > 5  # a new viewpoint, light and background each time
    assert 15 <= frames[0].meta["elevation_deg"] <= 70
    again = open_camera("sim", workspace=ws, fo_id="red_can_1", seed=0)
    assert np.array_equal(again.read().image, frames[0].image)  # deterministic per seed
    again.close()
    empty = open_camera("sim", workspace=ws, fo_id=None, seed=1)
    assert empty.read().image.shape == (480, 640, 3)
    empty.close()
    with pytest.raises(FomtoolError, match="no object"):
        open_camera("sim", workspace=ws, fo_id="nobody_1")


def test_sim_photo_camera_needs_a_world(tmp_path):
    from fomtool.sim.photo import SimPhotoCamera

    with pytest.raises(FomtoolError, match="sim world"):
        SimPhotoCamera(Workspace.create(tmp_path), "red_can_1")


def test_sim_cli(cli, tmp_path):
    root = tmp_path / "w"
    r = cli("sim", "world", "-w", root, "--seed", "0", "--json")
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["fos"] == 30 and len(out["items"]) == out["groups"]
    r = cli("sim", "testset", "-w", root, "--kind", "standard", "--images", "2", "--json")
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["name"] == "SYN-30-S"
    assert (root / "testsets" / "syn_30_s" / "meta.json").is_file()
    r = cli("sim", "testset", "-w", root, "--kind", "nope", "--images", "2")
    assert r.exit_code == 1 and r.stderr.count("\n") == 1 and "kind" in r.stderr
    r = cli("sim", "view", "-w", root, "--out", tmp_path / "v.png", "--json")
    assert r.exit_code == 0, r.stderr
    assert read_image(root / "world" / "view.png").shape[0] > 300
    assert (tmp_path / "v.png").stat().st_size < 500_000
    r = cli("sim", "view", "-w", tmp_path)
    assert r.exit_code == 1 and "sim world" in r.stderr
