"""compose: copy-paste scenes, their masks and bookkeeping, determinism, files and CLI errors."""

import json

import cv2
import numpy as np
import pytest

from fomtool.data import coco
from fomtool.data import compose as compose_mod
from fomtool.data.compose import Layer, SceneComposer, annotate, compose_fo, composite
from fomtool.data.images import encode_image, read_image, write_image
from fomtool.errors import FomtoolError
from fomtool.workspace import Workspace, atomic_write_json

# Flat, far-apart colours: every composited pixel can be traced to the FO that made it.
COLOURS = {
    "red_a": (220, 20, 20),
    "red_b": (20, 200, 20),
    "blue_c": (20, 20, 220),
    "yellow_d": (230, 220, 0),
}
GREY = (128, 128, 128)
GROUPS = {"red_a": "red_can", "red_b": "red_can", "blue_c": None, "yellow_d": None}


def flat_cutout(colour, h=60, w=36, pad=6):
    """An RGBA ellipse of one colour; the alpha-0 pixels carry a white "capture background"."""
    img = np.zeros((h + 2 * pad, w + 2 * pad, 4), np.uint8)
    img[..., :3] = 255
    cv2.ellipse(img, (pad + w // 2, pad + h // 2), (w // 2, h // 2), 0, 0, 360, (*colour, 255), -1)
    return img


def flat_composer(size=160, photometric=False, **kw):
    pool = {f: [flat_cutout(c), flat_cutout(c, 50, 50)] for f, c in COLOURS.items()}
    grey = np.full((200, 240, 3), GREY, np.uint8)
    return SceneComposer(pool, GROUPS, [grey], size, photometric=photometric, **kw)


def make_ws(tmp_path, fos=COLOURS, flagged_only=()):
    ws = Workspace.create(tmp_path / "ws")
    for fo_id in fos:
        ws.upsert_card(fo_id, phrase="thing", category="can", similar_group=GROUPS.get(fo_id))
        d = ws.cutouts_dir(fo_id)
        items = []
        for k in range(3):
            write_image(d / f"{k:04d}.png", flat_cutout(COLOURS[fo_id], 60 + 10 * k, 36))
            items.append({"file": f"{k:04d}.png", "flags": [], "ok": fo_id not in flagged_only})
        write_image(d / "0003.png", flat_cutout((0, 0, 0)))  # flagged: a black blob
        items.append({"file": "0003.png", "flags": ["touches_border"], "ok": False})
        atomic_write_json(d / "index.json", {"method": "test", "items": items})
    return ws


def nearest_palette(pixels, palette):
    d = ((pixels[:, None, :].astype(int) - np.array(palette)[None]) ** 2).sum(-1)
    return d.argmin(1)


# ---------------------------------------------------------------------------------------------
# The generator


def test_masks_agree_with_composited_pixels():
    # Pure red, green and blue FOs on black: channel k of a pixel is 255 x the final weight of
    # FO k there, so "mask = weight >= 0.5" can be checked against the pixels exactly.
    rgb = {"r": (255, 0, 0), "g": (0, 255, 0), "b": (0, 0, 255)}
    pool = {f: [flat_cutout(c), flat_cutout(c, 50, 50)] for f, c in rgb.items()}
    black = np.zeros((200, 240, 3), np.uint8)
    comp = SceneComposer(pool, {"r": "x", "g": "x"}, [black], 256, photometric=False)
    checked = 0
    for scene in comp.scenes("r", 12, 6, seed=3):
        img = scene.image
        for inst in scene.instances:
            m, channel = inst.mask, img[..., list(rgb).index(inst.fo_id)].astype(int)
            assert m.dtype == bool and m.shape == img.shape[:2] and m.sum() >= 64
            sure = np.abs(channel - 127.5) > 1.5  # leave the rounding of exactly 0.5 aside
            assert ((channel >= 128) == m)[sure].all()
            assert (channel[m] >= 127).all()
            x, y, w, h = coco.mask_bbox(m)
            assert inst.bbox_xyxy == (x, y, x + w, y + h)
            checked += 1
        pasted = {i.fo_id for i in scene.instances} | set(scene.dropped)
        for fo_id in set(rgb) - pasted:  # an FO not in the scene leaves no trace
            assert img[..., list(rgb).index(fo_id)].max() == 0
        if scene.instances:  # masks never overlap
            assert np.sum([i.mask for i in scene.instances], axis=0).max() <= 1
    assert checked > 20


def test_flat_objects_keep_their_exact_colour_inside():
    comp = flat_composer(size=256)
    cores = 0
    for scene in comp.scenes("red_a", 8, 4, seed=3):
        for inst in scene.instances:
            # away from the soft rim (blur sigma <= 1.5 px) exactly the object's colour
            core = cv2.erode(inst.mask.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0
            assert (scene.image[core] == np.array(COLOURS[inst.fo_id])).all()
            cores += core.sum()
    assert cores > 2000


def test_masks_agree_with_pixels_under_photometric_jitter():
    comp = flat_composer(photometric=True)
    names = list(COLOURS)
    palette = [COLOURS[f] for f in names] + [GREY]
    for scene in comp.scenes("blue_c", 8, 4, seed=5):
        for inst in scene.instances:
            core = cv2.erode(inst.mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
            near = nearest_palette(scene.image[core], palette)
            assert (near == names.index(inst.fo_id)).mean() > 0.95


def test_soft_edges_do_not_bleed_the_capture_background():
    # The cutouts' alpha-0 pixels are white; a soft rim must blend object into scene only.
    comp = flat_composer()
    for scene in comp.scenes("red_a", 6, 0, seed=1):
        img = scene.image.astype(int)
        assert img.max(-1).max() <= 230  # no pixel brighter than the brightest FO colour


def occluder(h, w, a=1.0):
    patch = np.zeros((h, w, 4), np.float32)
    patch[..., :3] = a * 0.5  # premultiplied grey
    patch[..., 3] = a
    return patch


def test_occlusion_bookkeeping():
    bg = np.zeros((64, 64, 3), np.float32)
    layers = [
        Layer("hidden", occluder(20, 20), 10, 10),
        Layer("cover", occluder(30, 30), 5, 5),  # covers "hidden" entirely
        Layer("partly", occluder(20, 20), 40, 30),
        Layer("front", occluder(20, 10), 40, 30),  # hides the left half of "partly"
        Layer("sliver", occluder(20, 20), 0, 44),
        Layer("front2", occluder(20, 18), 0, 44),  # leaves 2 px columns = 40 px < 64
    ]
    image, weights = composite(bg, layers)
    instances, dropped = annotate(layers, weights)
    by_id = {i.fo_id: i for i in instances}
    assert dropped == ["hidden", "sliver"]
    assert list(by_id) == ["cover", "partly", "front", "front2"]
    expected = np.zeros((64, 64), bool)
    expected[30:50, 50:60] = True
    assert (by_id["partly"].mask == expected).all()
    assert by_id["partly"].bbox_xyxy == (50.0, 30.0, 60.0, 50.0)
    assert by_id["partly"].visible == pytest.approx(0.5)
    assert by_id["cover"].visible == 1.0 and by_id["cover"].mask.sum() == 900
    # a half-transparent layer on top leaves the one below annotated where it still dominates
    layers = [Layer("below", occluder(20, 20), 0, 0), Layer("glass", occluder(20, 20, 0.4), 0, 0)]
    instances, dropped = annotate(layers, composite(bg, layers)[1])
    assert [i.fo_id for i in instances] == ["below"] and dropped == ["glass"]


def test_heavy_overlap_scenes_keep_bookkeeping_consistent():
    # Huge objects on a small canvas: occlusion everywhere, many instances dropped.
    comp = flat_composer(size=96, object_share=0.9)  # the target often ends up hidden
    scenes = list(comp.scenes("red_a", 20, 10, seed=11))
    assert sum(len(s.dropped) for s in scenes) >= 5
    for s in scenes:
        ids = [i.fo_id for i in s.instances]
        assert (s.target in ids) == s.present  # a hidden target is redrawn, never lost
        assert not set(ids) & set(s.dropped)
        for inst in s.instances:
            assert inst.visible >= compose_mod.MIN_VISIBLE
            assert inst.mask.sum() >= comp.min_pixels
        if s.instances:
            assert np.sum([i.mask for i in s.instances], axis=0).max() <= 1


def test_present_absent_and_hard_negatives():
    # 4 more FOs outside the group, so a group mate is rarely drawn by chance alone
    pool = {f: [flat_cutout(c)] for f, c in COLOURS.items()}
    pool |= {f"other_{k}": [flat_cutout((40 * k, 90, 160))] for k in range(4)}
    comp = SceneComposer(pool, GROUPS, [], 128)
    scenes = list(comp.scenes("red_a", 20, 40, seed=2))
    present = [s for s in scenes if s.present]
    absent = [s for s in scenes if not s.present]
    assert len(present) == 20 and len(absent) == 40
    assert all(s.target == "red_a" for s in scenes)
    assert any(not s.present for s in scenes[:20])  # present and absent are shuffled
    for s in present:
        assert "red_a" in [i.fo_id for i in s.instances]
        assert len(s.instances) + len(s.dropped) <= 1 + compose_mod.MAX_OTHERS
    for s in absent:
        assert "red_a" not in [i.fo_id for i in s.instances] + s.dropped
        assert (s.image == COLOURS["red_a"]).all(-1).sum() == 0
    with_mate = np.mean([any(i.fo_id == "red_b" for i in s.instances) for s in absent])
    assert with_mate >= 0.65  # ~0.8 by design
    with_mate = np.mean([any(i.fo_id == "red_b" for i in s.instances) for s in present])
    assert 0.3 <= with_mate <= 0.9  # ~0.5 by design
    assert comp.group_mates("red_a") == ["red_b"] and comp.group_mates("blue_c") == []


def test_scenes_without_target():
    comp = flat_composer(size=96)
    for s in comp.scenes(None, 3, 2, seed=0):
        assert s.target is None and not s.present
        assert 1 <= len(s.instances) + len(s.dropped) <= compose_mod.MAX_OTHERS + 1


def test_determinism_per_seed():
    comp = flat_composer(size=96, photometric=True)
    a = list(comp.scenes("red_a", 4, 2, seed=7))
    b = list(flat_composer(size=96, photometric=True).scenes("red_a", 4, 2, seed=7))
    c = list(comp.scenes("red_a", 4, 2, seed=8))
    for x, y in zip(a, b, strict=True):
        assert (x.image == y.image).all() and x.present == y.present and x.seed == y.seed
        assert [i.fo_id for i in x.instances] == [i.fo_id for i in y.instances]
        assert all((i.mask == j.mask).all() for i, j in zip(x.instances, y.instances, strict=True))
    assert any((x.image != z.image).any() for x, z in zip(a, c, strict=True))
    # a scene's seed reproduces it on its own
    again = comp.scene("red_a", a[3].present, a[3].seed)
    assert (again.image == a[3].image).all()
    # a Generator works too and records the seed it drew
    s = comp.scene("red_a", True, np.random.default_rng(0))
    assert (comp.scene("red_a", True, s.seed).image == s.image).all()


def test_generated_backgrounds_vary():
    pool = {"red_a": [flat_cutout(COLOURS["red_a"])]}
    comp = SceneComposer(pool, {}, [], 64)
    imgs = [s.image for s in comp.scenes("red_a", 0, 8, seed=0)]
    assert all(i.shape == (64, 64, 3) and i.dtype == np.uint8 for i in imgs)
    means = [i.reshape(-1, 3).mean(0) for i in imgs]
    assert np.ptp(np.array(means), axis=0).max() > 30  # not one colour
    assert any(i.std() > 3 for i in imgs)  # some are textured or gradients


def test_composer_rejects_bad_pools():
    with pytest.raises(FomtoolError, match="no cutouts"):
        SceneComposer({}, {}, [], 64)
    with pytest.raises(FomtoolError, match="empty alpha"):
        SceneComposer({"x": [np.zeros((10, 10, 4), np.uint8)]}, {}, [], 64)
    with pytest.raises(FomtoolError, match="RGBA"):
        SceneComposer({"x": [np.zeros((10, 10, 3), np.uint8)]}, {}, [], 64)
    comp = flat_composer(size=64)
    with pytest.raises(FomtoolError, match="no cutouts in this composer"):
        comp.scene("nope", True, 0)


# ---------------------------------------------------------------------------------------------
# Workspace and files


def test_from_workspace_skips_flagged_and_fos_without_cutouts(tmp_path):
    ws = make_ws(tmp_path)
    ws.upsert_card("bare", phrase="thing", category="cup")  # a card, no cutouts
    comp = SceneComposer.from_workspace(ws, size=96)
    assert comp.ids == sorted(COLOURS)
    assert all(len(c) == 3 for c in comp.pool.values())  # the flagged black blob left out
    assert comp.groups["red_a"] == "red_can" and comp.backgrounds == []
    assert len(SceneComposer.from_workspace(ws, include_flagged=True, size=96).pool["red_a"]) == 4
    with pytest.raises(FomtoolError, match="has no cutouts"):
        SceneComposer.from_workspace(ws, ["bare"])
    with pytest.raises(FomtoolError, match="unknown FO"):
        SceneComposer.from_workspace(ws, ["nope"])
    # cropped to the alpha box once, when loading
    crop = comp.pool["red_a"][0]
    assert (crop[0, :, 3] >= 128).any() and (crop[:, 0, 3] >= 128).any()


def test_compose_fo_writes_coco_scenes(tmp_path):
    ws = make_ws(tmp_path)
    ws.upsert_card("bare", phrase="thing", category="cup")
    write_image(ws.backgrounds_dir / "table.jpg", np.full((120, 160, 3), GREY, np.uint8))
    summary = compose_fo(ws, "red_a", n_present=5, n_absent=3, seed=4, size=96)
    out = ws.scenes_dir("red_a")
    assert summary["scenes"] == 8 and summary["backgrounds"] == 1
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"{i:06d}.jpg" for i in range(8)]
    assert read_image(out / "contact_sheet.png").shape[2] == 3
    data = coco.load_coco(out / "annotations.json")
    assert [c["name"] for c in data["categories"]] == sorted(COLOURS)  # "bare" has no cutouts
    assert sum(im["present"] for im in data["images"]) == 5
    assert all(im["target"] == "red_a" for im in data["images"])
    assert summary["instances"] == len(data["annotations"])
    # the files hold exactly what the in-memory generator yields for the same seed
    comp = SceneComposer.from_workspace(ws, size=96)
    names = {c["id"]: c["name"] for c in data["categories"]}
    for im, scene in zip(data["images"], comp.scenes("red_a", 5, 3, seed=4), strict=True):
        assert im["present"] == scene.present and im["seed"] == scene.seed
        anns = [a for a in data["annotations"] if a["image_id"] == im["id"]]
        assert [names[a["category_id"]] for a in anns] == [i.fo_id for i in scene.instances]
        for a, inst in zip(anns, scene.instances, strict=True):
            assert (coco.decode_mask(a["segmentation"]) == inst.mask).all()  # RLE round trip
            x, y, w, h = a["bbox"]
            assert (x, y, x + w, y + h) == inst.bbox_xyxy and a["area"] == inst.mask.sum()
        jpg = read_image(out / im["file_name"]).astype(int)
        assert np.abs(jpg - scene.image).mean() < 6  # JPEG of the same (noisy) pixels


def test_compose_is_deterministic_on_disk(tmp_path):
    ws = make_ws(tmp_path)
    compose_fo(ws, "blue_c", 3, 2, seed=9, size=64)
    first = coco.load_coco(ws.scenes_dir("blue_c") / "annotations.json")
    jpgs = [p.read_bytes() for p in sorted((ws.scenes_dir("blue_c") / "images").iterdir())]
    compose_fo(ws, "blue_c", 3, 2, seed=9, size=64)
    again = coco.load_coco(ws.scenes_dir("blue_c") / "annotations.json")
    assert first["images"] == again["images"] and first["annotations"] == again["annotations"]
    assert jpgs == [p.read_bytes() for p in sorted((ws.scenes_dir("blue_c") / "images").iterdir())]
    compose_fo(ws, "blue_c", 3, 2, seed=10, size=64)
    other = coco.load_coco(ws.scenes_dir("blue_c") / "annotations.json")
    assert other["annotations"] != first["annotations"]


def test_failed_compose_leaves_previous_scenes(tmp_path, monkeypatch):
    ws = make_ws(tmp_path)
    compose_fo(ws, "red_a", 2, 1, seed=0, size=64)
    out = ws.scenes_dir("red_a")
    before = (out / "annotations.json").read_bytes()
    calls = []

    def failing_encode(img, suffix, quality=95):
        calls.append(suffix)
        if len(calls) == 3:
            raise FomtoolError("disk full")
        return encode_image(img, suffix, quality)

    monkeypatch.setattr(compose_mod, "encode_image", failing_encode)
    with pytest.raises(FomtoolError, match="disk full"):
        compose_fo(ws, "red_a", 4, 1, seed=1, size=64)
    assert (out / "annotations.json").read_bytes() == before
    assert len(list((out / "images").iterdir())) == 3
    assert [p.name for p in out.parent.iterdir()] == ["red_a"]  # no temp folder left


def test_compose_fo_bad_inputs(tmp_path):
    ws = make_ws(tmp_path, flagged_only=("yellow_d",))
    ws.upsert_card("bare", phrase="thing", category="cup")
    with pytest.raises(FomtoolError, match="unknown FO 'nope'"):
        compose_fo(ws, "nope", 1, 1)
    with pytest.raises(FomtoolError, match="'bare' has no cutouts"):
        compose_fo(ws, "bare", 1, 1)
    with pytest.raises(FomtoolError, match="are flagged.*--include-flagged"):
        compose_fo(ws, "yellow_d", 1, 1)
    with pytest.raises(FomtoolError, match="nothing to compose"):
        compose_fo(ws, "red_a", 0, 0)
    assert not (ws.root / "scenes").exists()
    summary = compose_fo(ws, "yellow_d", 1, 1, size=64, include_flagged=True)
    assert summary["scenes"] == 2
    (ws.cutouts_dir("blue_c") / "0001.png").write_bytes(b"not a png")
    with pytest.raises(FomtoolError, match="cannot read image.*0001.png"):
        compose_fo(ws, "red_a", 1, 1)
    (ws.cutouts_dir("blue_c") / "index.json").write_text('{"items": 3}')
    with pytest.raises(FomtoolError, match="malformed cutout index"):
        compose_fo(ws, "red_a", 1, 1)
    assert not ws.scenes_dir("red_a").exists()


# ---------------------------------------------------------------------------------------------
# CLI


def test_cli_compose_one_and_all(cli, tmp_path):
    ws = make_ws(tmp_path, fos=["red_a", "red_b", "blue_c"])
    ws.upsert_card("bare", phrase="thing", category="cup")
    r = cli(
        "compose",
        "-w",
        ws.root,
        "--fo",
        "red_a",
        "--present",
        "3",
        "--absent",
        "2",
        "--size",
        "64",
        "--json",
    )
    assert r.exit_code == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["fo_id"] == "red_a" and summary["scenes"] == 5
    r = cli(
        "compose",
        "-w",
        ws.root,
        "--all",
        "--present",
        "2",
        "--absent",
        "1",
        "--size",
        "64",
        "--json",
    )
    assert r.exit_code == 0, r.stderr
    summary = json.loads(r.stdout)
    assert [row["fo_id"] for row in summary["items"]] == ["blue_c", "red_a", "red_b"]
    assert summary["scenes"] == 9
    assert sorted(p.name for p in (ws.root / "scenes").iterdir()) == ["blue_c", "red_a", "red_b"]
    r = cli(
        "compose", "-w", ws.root, "--fo", "red_b", "--present", "1", "--absent", "1", "--size", "64"
    )
    assert r.exit_code == 0 and "compose" in r.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--fo", "nope"], "unknown FO 'nope'"),
        (["--fo", "bare"], "has no cutouts"),
        (["--fo", "red_a", "--present", "0", "--absent", "0"], "nothing to compose"),
        ([], "give --fo ID or --all"),
        (["--fo", "red_a", "--all"], "give --fo ID or --all"),
    ],
)
def test_cli_compose_errors(cli, tmp_path, args, message):
    ws = make_ws(tmp_path, fos=["red_a"])
    ws.upsert_card("bare", phrase="thing", category="cup")
    r = cli("compose", "-w", ws.root, *args)
    assert r.exit_code == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fomtool: error: ") and message in lines[0]
    assert not (ws.root / "scenes").exists()


def test_cli_compose_all_without_cutouts(cli, tmp_path):
    ws = Workspace.create(tmp_path / "ws")
    ws.upsert_card("bare", phrase="thing", category="cup")
    r = cli("compose", "-w", ws.root, "--all")
    assert r.exit_code == 1 and "no FO" in r.stderr and "cutout" in r.stderr
