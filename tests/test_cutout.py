"""cutout: mask accuracy on generated plain-background photos, quality flags, the stage's files,
load_cutouts for compose, and failures that keep the previous cutouts."""

import importlib.util
import json

import cv2
import numpy as np
import pytest

from fomtool.data import cutout as C
from fomtool.data.images import read_image, write_image
from fomtool.data.synthetic import BACKGROUNDS, COLOURS, PhotoSpec, photo, random_spec
from fomtool.errors import FomtoolError
from fomtool.workspace import Workspace

HAS_ORT = importlib.util.find_spec("onnxruntime") is not None


def _set(n, seed, size=(240, 320)):
    """Random objects (5 shapes, 10 colours, labels, soft shadows, uneven light, 5 papers);
    every 4th a low-contrast one (a pale tint of the paper's colour)."""
    rng = np.random.default_rng(seed)
    return [photo(random_spec(rng, low_contrast=i % 4 == 3), *size, rng) for i in range(n)]


def test_classic_mean_iou():
    ious = [C.iou(C.cutout_classic(rgb), gt) for rgb, gt in _set(16, seed=11)]
    assert np.mean(ious) >= 0.9, np.round(ious, 3)


@pytest.mark.parametrize(
    "name, spec",
    [
        # A white label on white paper splits the can in two: still one object.
        (
            "white label",
            PhotoSpec(
                shape="can",
                colour=COLOURS["red"],
                stripe=(240, 240, 240),
                background=BACKGROUNDS["white"],
            ),
        ),
        # A long, dark, soft shadow beside the object stays background.
        (
            "strong shadow",
            PhotoSpec(
                shape="box",
                colour=COLOURS["green"],
                stripe=None,
                shadow=0.5,
                shadow_offset=(0.2, 0.08),
            ),
        ),
        # Pale yellow on beige: little contrast.
        (
            "low contrast",
            PhotoSpec(
                shape="fruit", colour=(240, 220, 150), stripe=None, background=BACKGROUNDS["beige"]
            ),
        ),
        (
            "dark paper",
            PhotoSpec(shape="bottle", colour=COLOURS["orange"], background=BACKGROUNDS["dark"]),
        ),
    ],
)
def test_classic_hard_cases(name, spec):
    rgb, gt = photo(spec, 240, 320, np.random.default_rng(5))
    assert C.iou(C.cutout_classic(rgb), gt) >= 0.9, name


def test_classic_at_720p_uses_the_edge_band():
    for rgb, gt in _set(2, seed=3, size=(720, 1280)):
        mask = C.cutout_classic(rgb)
        assert mask.shape == gt.shape and C.iou(mask, gt) >= 0.93


@pytest.mark.skipif(not HAS_ORT, reason="onnxruntime (fomtool[u2netp]) not installed")
def test_u2netp():
    data = _set(2, seed=21)
    prob = C.u2netp_probability(data[0][0])
    assert prob.shape == data[0][1].shape and prob.min() >= 0 and prob.max() <= 1
    for rgb, gt in data:
        assert C.iou(C.cutout_u2netp(rgb), gt) >= 0.85
    mask, used, check = C.cutout(data[0][0], "auto")
    assert used in ("classic", "u2netp") and check["agreement"] > 0.8


def test_u2netp_missing_is_a_clear_error(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name in ("rembg", "onnxruntime") else real(name),
    )
    C._u2netp_session.cache_clear()
    try:
        assert not C.u2netp_available()
        rgb = _set(1, seed=0)[0][0]
        with pytest.raises(FomtoolError, match=r"install fomtool\[u2netp\]"):
            C._u2netp_path()
        _, used, check = C.cutout(rgb, "auto")  # falls back to classic alone
        assert used == "classic" and check["agreement"] is None
    finally:
        C._u2netp_session.cache_clear()


def test_quality_flags():
    disc = np.zeros((200, 200), bool)
    cv2.circle(disc.view(np.uint8), (100, 100), 40, 1, -1)
    q = C.quality(disc)
    assert q["ok"] and q["flags"] == [] and q["compactness"] > 0.85 and q["agreement"] is None
    assert abs(q["area_share"] - np.pi * 40**2 / 200**2) < 0.01
    shifted = np.roll(disc, 90, axis=1)
    assert C.quality(disc, shifted)["flags"] == ["disagree"]
    assert C.quality(disc, disc)["agreement"] == 1.0
    edge = np.roll(disc, 80, axis=0)
    assert "touches_border" in C.quality(edge)["flags"]
    tiny = np.zeros((200, 200), bool)
    tiny[100:115, 100:115] = True  # 15 px a side: an object, but 0.6 % of the frame
    assert C.quality(tiny)["flags"] == ["too_small"]
    assert "too_large" in C.quality(np.pad(np.ones((190, 190), bool), 5))["flags"]
    comb = np.zeros((200, 200), bool)
    comb[40:160, 40:160:6] = True
    comb[40:44, 40:160] = True
    assert "ragged" in C.quality(comb)["flags"]
    assert C.quality(np.zeros((50, 50), bool))["flags"] == ["empty"]
    # a few pixels across is no object, whatever share of a tiny capture it fills
    dot = np.zeros((3, 3), bool)
    dot[1, 1] = True
    q = C.quality(dot)
    assert q["flags"][0] == "degenerate" and not q["ok"] and q["box_px"] == [1, 1]
    assert C.quality(np.ones((7, 30), bool))["flags"][0] == "degenerate"
    assert "degenerate" not in C.quality(np.pad(np.ones((8, 8), bool), 20))["flags"]


def _fo_with_captures(ws, fo_id, specs, size=(240, 320)):
    ws.upsert_card(fo_id, phrase="red can", category="can")
    rng = np.random.default_rng(0)
    gts = []
    for i, spec in enumerate(specs):
        rgb, gt = photo(spec, *size, rng)
        write_image(ws.captures_dir(fo_id) / f"{i:04d}.jpg", rgb)
        gts.append(gt)
    return gts


@pytest.fixture
def ws(tmp_path):
    return Workspace.create(tmp_path / "ws")


def test_cutout_stage_files_and_load_cutouts(cli, ws):
    specs = [PhotoSpec(center=(0.4 + 0.1 * i, 0.5), angle=10 * i) for i in range(3)]
    specs.append(PhotoSpec(scale=0.9, center=(0.5, 0.9)))  # cut off by the frame's edge
    gts = _fo_with_captures(ws, "red_can_a", specs)
    r = cli("cutout", "-w", ws.root, "--fo", "red_can_a", "--method", "classic", "--json")
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout)
    assert (out["cutouts"], out["ok"], out["flagged"]) == (4, 3, 1)
    folder = ws.cutouts_dir("red_can_a")
    index = json.loads((folder / "index.json").read_text())
    assert set(index) == {"method", "created", "items"} and index["method"] == "classic"
    keys = {
        "file",
        "capture",
        "method",
        "area_share",
        "box_px",
        "touches_border",
        "compactness",
        "agreement",
        "flags",
        "ok",
    }
    assert all(set(it) == keys for it in index["items"])
    assert [it["file"] for it in index["items"]] == [f"{i:04d}.png" for i in range(4)]
    assert index["items"][3]["flags"][0] == "touches_border" and not index["items"][3]["ok"]
    for i, gt in enumerate(gts):
        rgba = read_image(folder / f"{i:04d}.png", alpha=True)
        capture = read_image(ws.captures_dir("red_can_a") / f"{i:04d}.jpg")
        alpha = rgba[..., 3]
        assert rgba.shape == (240, 320, 4) and set(np.unique(alpha)) <= {0, 255}
        assert (rgba[..., :3][alpha == 0] == 0).all()
        assert (rgba[..., :3][alpha > 0] == capture[alpha > 0]).all()
        assert C.iou(alpha > 0, gt) >= 0.85
    sheet = read_image(folder / "contact_sheet.png")
    assert sheet.shape[0] > 100 and sheet.shape[1] > 400

    loaded = C.load_cutouts(ws, "red_can_a")
    assert [it["file"] for _, it in loaded] == ["0000.png", "0001.png", "0002.png"]
    assert loaded[0][0].shape == (240, 320, 4)
    assert len(C.load_cutouts(ws, "red_can_a", include_flagged=True)) == 4


def test_failed_run_keeps_previous_cutouts(cli, ws):
    _fo_with_captures(ws, "can_b", [PhotoSpec(), PhotoSpec(center=(0.4, 0.5))])
    assert cli("cutout", "-w", ws.root, "--fo", "can_b", "--method", "classic", "-q").exit_code == 0
    folder = ws.cutouts_dir("can_b")
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    (ws.captures_dir("can_b") / "0001.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    r = cli("cutout", "-w", ws.root, "--fo", "can_b", "--method", "classic")
    assert r.exit_code == 1 and "0001.jpg" in r.stderr.strip().splitlines()[-1]
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    assert sorted(p.name for p in ws.fo_dir("can_b").iterdir()) == [
        "captures",
        "cutouts",
        "fo.json",
    ]


def test_cutout_bad_inputs(cli, ws):
    ws.upsert_card("no_photos", phrase="blue box", category="box")
    for args, msg in [
        (("--fo", "nobody"), "unknown FO 'nobody'"),
        (("--fo", "no_photos"), "has no captures"),
        (("--all",), "no FO in"),
        ((), "give either --fo ID or --all"),
        (("--fo", "no_photos", "--all"), "give either --fo ID or --all"),
        (("--fo", "no_photos", "--method", "magic"), "unknown cutout method"),
    ]:
        r = cli("cutout", "-w", ws.root, *args)
        assert r.exit_code == 1, args
        assert r.stderr.startswith("fomtool: error: ") and msg in r.stderr, (args, r.stderr)
    assert not ws.cutouts_dir("no_photos").exists()
    with pytest.raises(FomtoolError, match="run `fomtool cutout --fo no_photos` first"):
        C.load_cutouts(ws, "no_photos")


def test_all_flagged_is_an_error_for_compose(ws):
    _fo_with_captures(ws, "edge_can", [PhotoSpec(scale=0.9, center=(0.5, 0.92))])
    result = C.cutout_fo(ws, "edge_can", "classic")
    assert result.flagged == 1
    with pytest.raises(FomtoolError, match="are flagged"):
        C.load_cutouts(ws, "edge_can")
    assert len(C.load_cutouts(ws, "edge_can", include_flagged=True)) == 1
