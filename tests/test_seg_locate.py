"""`fomtool locate` on a tiny random checkpoint."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fomtool.data.images import read_image, write_image
from fomtool.seg.config import tiny_segmenter
from fomtool.workspace import Workspace, atomic_write_text, settings_toml


@pytest.fixture
def ws(tmp_path) -> Workspace:
    ck = tiny_segmenter(seed=3).save(tmp_path / "ck")
    ws = Workspace.create(tmp_path / "ws")
    settings = ws.settings
    settings["segmenter"].update(checkpoint=str(ck), device="cpu")
    atomic_write_text(ws.root / "fomtool.toml", settings_toml(settings))
    ws = Workspace.open(ws.root)
    ws.upsert_card("red_can_1", phrase="red can", category="can")
    rng = np.random.default_rng(0)
    write_image(ws.root / "shot.jpg", rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    return ws


def test_locate_phrase_json_and_overlay(cli, ws):
    r = cli("locate", ws.root / "shot.jpg", "--phrase", "red can", "--threshold", "0",
            "--json", "-w", ws.root)  # fmt: skip
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["phrase"] == "red can" and out["prompt"] == "phrase"
    assert out["detections"] == len(out["items"]) >= 1  # threshold 0 accepts every query
    first = out["items"][0]
    x0, y0, x1, y1 = first["box_xyxy"]
    assert 0 <= x0 <= x1 <= 64 and 0 <= y0 <= y1 <= 48
    scores = [d["score"] for d in out["items"]]
    assert scores == sorted(scores, reverse=True)
    overlay = ws.root / "reports" / "locate" / "shot.png"
    assert out["overlay"] == str(overlay)
    assert read_image(overlay).shape == (48, 64, 3)


def test_locate_fo_uses_the_card_phrase_and_table(cli, ws, tmp_path):
    r = cli("locate", ws.root / "shot.jpg", "--fo", "red_can_1", "--threshold", "1",
            "--out", tmp_path / "o.png", "-w", ws.root)  # fmt: skip
    assert r.exit_code == 0, r.stderr
    assert "red can" in r.stdout and "card:red_can_1" in r.stdout
    assert (tmp_path / "o.png").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--phrase", "red can", "--fo", "red_can_1"], "one of them"),
        ([], "one of them"),
        (["--phrase", "red wontae can"], "unknown words wontae"),
        (["--fo", "nobody"], "nobody"),
        (["--phrase", "can", "--threshold", "2"], "between 0 and 1"),
    ],
)
def test_locate_bad_input_is_one_line(cli, ws, args, message):
    r = cli("locate", ws.root / "shot.jpg", *args, "-w", ws.root)
    assert r.exit_code == 1
    assert message in r.stderr and r.stderr.count("\n") == 1


def test_locate_missing_image(cli, ws):
    r = cli("locate", ws.root / "nope.jpg", "--phrase", "can", "-w", ws.root)
    assert r.exit_code == 1 and "image not found" in r.stderr
