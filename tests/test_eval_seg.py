"""eval-seg: the runner's files and counts on a tiny world, its bad inputs, and (with the
builtin segmenter) FO memory beating the text prompt on look-alikes."""

import json
import shutil

import numpy as np
import pytest
import torch
from fom_world import make_world, tiny_checkpoint, write_testset

from fomtool.errors import FomtoolError
from fomtool.evaluation.eval_seg import evaluate
from fomtool.memory import bank
from fomtool.memory.register import RegisterConfig, register
from fomtool.seg.sam3 import BUILTIN_DIR, Segmenter

torch.set_num_threads(1)
FAST = dict(epochs=1, present=4, absent=2, val_present=2, val_absent=1, lr=3e-2)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny")


@pytest.fixture(scope="module")
def ckpt_visual(tmp_path_factory):
    """A tiny checkpoint whose vocabulary has SAM3's visual-prompt word (the exemplar row)."""
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny-visual", visual=True)


@pytest.fixture
def ws(tmp_path, ckpt):
    return make_world(tmp_path / "ws", ckpt)


def _one_line_error(r, *words):
    assert r.exit_code == 1, r.stdout
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fomtool: error: "), r.stderr
    for w in words:
        assert w in lines[0], lines[0]


def test_eval_seg_bad_inputs(cli, ws):
    _one_line_error(cli("eval-seg", "nope", "-w", ws.root), "unknown test set", "sim testset")
    write_testset(ws, "tiny", images=3)
    _one_line_error(cli("eval-seg", "tiny", "-w", ws.root), "memory bank is empty")
    # the bank holds an FO the test set does not know
    seg = Segmenter.load(ws.settings["segmenter"]["checkpoint"], device="cpu")
    register(ws, ["blue_cup"], RegisterConfig.for_method("fom", **FAST), segmenter=seg)
    ann = ws.testset_dir("tiny") / "annotations.json"
    data = json.loads(ann.read_text())
    data["categories"] = [c for c in data["categories"] if c["name"] != "blue_cup"]
    ids = {c["id"] for c in data["categories"]}
    data["annotations"] = [a for a in data["annotations"] if a["category_id"] in ids]
    ann.write_text(json.dumps(data))
    _one_line_error(cli("eval-seg", "tiny", "-w", ws.root), "is registered", "register")
    write_testset(ws, "tiny", images=3)
    _one_line_error(cli("eval-seg", "tiny", "--method", "ptsam", "-w", ws.root), "no ptsam memory")
    _one_line_error(cli("eval-seg", "tiny", "--method", "sam2", "-w", ws.root), "sam2")


def test_eval_seg_writes_the_report(cli, tmp_path, ckpt_visual):
    ws = make_world(tmp_path / "ws", ckpt_visual, captures=True)
    seg = Segmenter.load(ws.settings["segmenter"]["checkpoint"], device="cpu")
    register(ws, None, RegisterConfig.for_method("fom", **FAST), segmenter=seg)
    register(ws, None, RegisterConfig.for_method("m2c", **FAST), segmenter=seg)
    write_testset(ws, "Tiny-S", images=5)
    r = cli("eval-seg", "Tiny-S", "--method", "fom", "--method", "text", "--method", "m2c",
            "--method", "exemplar", "--overlays", "2", "-w", ws.root, "--json")  # fmt: skip
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["queries"] == 5 * 3 and out["fos"] == 3
    # Table I order
    assert [i["method"] for i in out["items"]] == ["text", "exemplar", "m2c", "fom"]
    d = ws.report_dir("eval-seg", "tiny_s")
    report = json.loads((d / "report.json").read_text())
    ann = json.loads((ws.testset_dir("tiny_s") / "annotations.json").read_text())
    n_present = len({(a["image_id"], a["category_id"]) for a in ann["annotations"]})
    for m in ("fom", "text", "m2c", "exemplar"):
        o = report["overall"][m]
        assert o["present_queries"] == n_present and o["queries"] == 15
        rows = [json.loads(x) for x in (d / f"queries_{m}.jsonl").read_text().splitlines()]
        assert len(rows) == 15 and sum(r["present"] for r in rows) == n_present
        assert len(json.loads((d / f"predictions_{m}.json").read_text())) == o["accepted"]
        assert set(report["per_fo"][m]) == {"blue_cup", "red_can_a", "red_can_b"}
    assert "| fom |" in (d / "table.md").read_text()
    assert (d / "overlays" / "present.png").is_file()
    lat = report["timing"]["latency"]
    assert lat["text_ms"]["n"] == lat["memory_ms"]["n"] == 5
    # --limit
    r = cli("eval-seg", "tiny_s", "--limit", "2", "-w", ws.root, "--json")
    assert json.loads(r.stdout)["queries"] == 6


def test_the_exemplar_prompt_boxes_the_fo_in_its_own_photos(tmp_path, ckpt, ckpt_visual):
    """SAM3's own visual prompt: up to four capture photos tiled into one view, a positive box
    on the FO's cutout mask in each; its tokens are the geometry encoder's, per FO."""
    from fomtool.memory.exemplar import TILE_PX, exemplar_prompts, exemplar_view

    ws = make_world(tmp_path / "ws", ckpt_visual, captures=True)
    view, boxes = exemplar_view(ws, "red_can_a")
    assert view.shape == (2 * TILE_PX, 2 * TILE_PX, 3) and boxes.shape == (3, 4)  # 3 cutouts
    h, w = view.shape[:2]
    for x0, y0, x1, y1 in (boxes * [w, h, w, h]).round().astype(int):
        # the red can (white stripe at mid-height) fills its box; grey table all around it
        body = view[y0 + (y1 - y0) // 4, (x0 + x1) // 2].astype(int)
        assert body[0] > 150 and body[1] < 90, body
        assert np.abs(view[max(0, y0 - 6), x0:x1].astype(int) - 120).max() < 30
    seg = Segmenter.load(ws.settings["segmenter"]["checkpoint"], device="cpu")
    tokens, valid = exemplar_prompts(ws, seg, ["red_can_a", "red_can_b"])
    text, _ = seg.concept_tokens(["visual"])
    assert tokens.shape[0] == 2 and tokens.shape[1] > text.shape[1]
    assert not torch.allclose(tokens[0], tokens[1])  # the stripe differs, so do the tokens
    assert valid[:, text.shape[1] :].sum(1).tolist() == [4, 4]  # three boxes and the CLS token
    shutil.rmtree(ws.cutouts_dir("blue_cup"))
    with pytest.raises(FomtoolError, match="has no cutouts"):
        exemplar_view(ws, "blue_cup")
    old = make_world(tmp_path / "old", ckpt, captures=True)  # a vocabulary without "visual"
    with pytest.raises(FomtoolError, match="no visual-prompt word"):
        exemplar_prompts(old, Segmenter.load(ckpt, device="cpu"), ["red_can_a"])


# ---------------------------------------------------------------------------------------------
# The honest "beats the text prompt" check needs a segmenter that can find a concept: the
# tiny random model finds nothing with any prompt. It runs on the embedded checkpoint, on the
# simulated lab: two look-alike red cans (same phrase) and a cup, photographed, cut out,
# registered with few epochs, then a rendered robot-camera test set.

LOOK_ALIKES = ("red_can_1", "red_can_2", "red_cup_1")
MIN_BUILTIN_RECALL = 0.1  # below this the text prompt accepts ~nothing: the comparison is void


def _builtin_recall() -> float | None:
    meta = BUILTIN_DIR / "fomtool.json"
    if not (BUILTIN_DIR / "model.safetensors").is_file() or not meta.is_file():
        return None
    return float(json.loads(meta.read_text()).get("metrics", {}).get("recall", 0.0))


def _builtin_below_bar() -> bool:
    from fomtool.seg.pretrain.evaluation import QUALITY_BAR

    metrics = json.loads((BUILTIN_DIR / "fomtool.json").read_text()).get("metrics", {})
    return any(metrics.get(k, 0.0) < bar for k, bar in QUALITY_BAR.items())


@pytest.mark.slow
@pytest.mark.skipif(_builtin_recall() is None, reason="builtin segmenter not exported yet")
@pytest.mark.skipif(
    (_builtin_recall() or 0.0) < MIN_BUILTIN_RECALL,
    reason=f"the builtin's own held-out recall@0.5 is {_builtin_recall()} < {MIN_BUILTIN_RECALL}: "
    "it accepts nothing with any prompt, so fom vs text is degenerate (see fomtool/seg/builtin)",
)
def test_fom_beats_text_on_look_alikes_with_the_builtin(tmp_path):
    from fomtool.data.capture import capture_fo
    from fomtool.data.cutout import cutout_fo
    from fomtool.sim.photo import SimPhotoCamera
    from fomtool.sim.testset import make_testset
    from fomtool.sim.world import generate_world, write_world
    from fomtool.workspace import Workspace

    ws = Workspace.create(tmp_path / "ws")
    write_world(ws, generate_world(0))
    for fo in LOOK_ALIKES:
        cam = SimPhotoCamera(ws, fo)
        capture_fo(ws, fo, cam, count=8)
        cam.close()
        cutout_fo(ws, fo, "classic")
    seg = Segmenter.from_settings({**ws.settings["segmenter"], "device": "cpu"})
    cfg = RegisterConfig.for_method("fom", epochs=3, present=32, absent=8)
    register(ws, list(LOOK_ALIKES), cfg, segmenter=seg)
    assert bank.registered(ws) == sorted(LOOK_ALIKES)
    make_testset(ws, "held_out", "standard", images=120)
    report = evaluate(ws, "held_out", ["fom", "text"], segmenter=seg, timing_images=2)
    fom, text = report["overall"]["fom"], report["overall"]["text"]
    assert fom["present_queries"] > 0 and fom["similar_queries"] > 0
    keys = ("miou", "recall", "sim_fpr")
    beats = fom["miou"] > text["miou"] and fom["recall"] > text["recall"]
    if not (beats and fom["sim_fpr"] <= text["sim_fpr"]) and _builtin_below_bar():
        pytest.xfail(
            f"fom {[round(fom[k], 3) for k in keys]} vs text {[round(text[k], 3) for k in keys]} "
            "(mIoU, recall, SimilarFO FPR): the builtin is below its quality bar (MODEL_CARD.md)"
        )
    assert fom["miou"] > text["miou"]
    assert fom["recall"] > text["recall"]
    assert fom["sim_fpr"] <= text["sim_fpr"]


def test_runner_metrics_on_scripted_predictions(ws, monkeypatch):
    """Scripted detections through the runner: fom answers exactly the ground truth; text
    also answers a SimilarFO-negative query with the look-alike's mask. Exact metrics."""
    from fomtool.data import coco
    from fomtool.evaluation import eval_seg
    from fomtool.seg.sam3 import Detection

    seg = Segmenter.load(ws.settings["segmenter"]["checkpoint"], device="cpu")
    register(ws, None, RegisterConfig.for_method("fom", **FAST), segmenter=seg)
    write_testset(ws, "scripted", images=8, seed=5)
    data = json.loads((ws.testset_dir("scripted") / "annotations.json").read_text())
    name = {c["id"]: c["name"] for c in data["categories"]}
    group = {c["name"]: c["similar_group"] for c in data["categories"]}
    fos = sorted(name.values())
    gt = {}  # (image id, fo) -> mask
    for a in data["annotations"]:
        gt[(a["image_id"], name[a["category_id"]])] = coco.decode_mask(a["segmentation"])
    images = [im["id"] for im in data["images"]]
    methods = ["text", "fom"]  # the runner's order
    calls = []

    def scripted(seg_, vis, tokens, valid, size):
        k = len(calls)
        calls.append(1)
        image, method = images[k // len(methods)], methods[k % len(methods)]
        out = []
        for fo in [c["name"] for c in data["categories"]]:
            mask = gt.get((image, fo))
            if mask is None and method == "text":
                mate = [f for f in fos if f != fo and group[f] and group[f] == group[fo]]
                mask = next((gt[(image, m)] for m in mate if (image, m) in gt), None)
            out.append(None if mask is None else Detection(mask, (0, 0, 1, 1), 0.9, 0.9, 0))
        return out

    monkeypatch.setattr(eval_seg, "_run_queries", scripted)
    report = evaluate(ws, "scripted", methods, segmenter=seg, timing_images=1)
    n_present = len(gt)
    n_absent = len(images) * len(fos) - n_present
    n_similar = sum(
        1
        for i in images
        for fo in fos
        if (i, fo) not in gt
        and any((i, f) in gt for f in fos if f != fo and group[fo] and group[f] == group[fo])
    )
    assert n_similar > 0
    fom, text = report["overall"]["fom"], report["overall"]["text"]
    assert (fom["present_queries"], fom["absent_queries"], fom["similar_queries"]) == (
        n_present, n_absent, n_similar,
    )  # fmt: skip
    assert (fom["miou"], fom["recall"], fom["precision"], fom["sim_fpr"], fom["fpr"]) == (
        1.0, 1.0, 1.0, 0.0, 0.0,
    )  # fmt: skip
    assert text["miou"] == 1.0 and text["recall"] == 1.0 and text["sim_fpr"] == 1.0
    assert text["precision"] == pytest.approx(n_present / (n_present + n_similar))
    assert text["fpr"] == pytest.approx(n_similar / n_absent)
