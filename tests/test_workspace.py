import json
import os

import pytest

from fomtool.errors import FomtoolError
from fomtool.workspace import (
    DEFAULT_SETTINGS,
    Workspace,
    atomic_dir,
    atomic_write_json,
)


def test_create_writes_default_settings_and_reopens(tmp_path):
    ws = Workspace.create(tmp_path / "ws")
    assert (ws.root / "fomtool.toml").exists()
    again = Workspace.open(ws.root)
    assert again.settings == DEFAULT_SETTINGS


def test_missing_workspace_is_a_clear_error(tmp_path):
    with pytest.raises(FomtoolError, match="does not exist"):
        Workspace.open(tmp_path / "nope")


def test_settings_override_and_typo_rejected(tmp_path):
    (tmp_path / "fomtool.toml").write_text("[segmenter]\nimage_size = 336\n")
    assert Workspace.open(tmp_path).settings["segmenter"]["image_size"] == 336
    (tmp_path / "fomtool.toml").write_text("[segmenter]\nimgsize = 336\n")
    with pytest.raises(FomtoolError, match="unknown setting segmenter.imgsize"):
        Workspace.open(tmp_path)
    (tmp_path / "fomtool.toml").write_text('[segmenter]\nimage_size = "big"\n')
    with pytest.raises(FomtoolError, match="must be int"):
        Workspace.open(tmp_path)
    (tmp_path / "fomtool.toml").write_text("[segmenter\n")
    with pytest.raises(FomtoolError, match="not valid TOML"):
        Workspace.open(tmp_path)


def test_layout_paths(tmp_path):
    ws = Workspace.create(tmp_path)
    assert ws.captures_dir("red_can") == tmp_path / "fos/red_can/captures"
    assert ws.cutouts_dir("red_can") == tmp_path / "fos/red_can/cutouts"
    assert ws.scenes_dir("red_can") == tmp_path / "scenes/red_can"
    assert ws.memory_path("red_can") == tmp_path / "memory/red_can.safetensors"
    assert ws.testset_dir("SYN-30-S".replace("-", "_")) == tmp_path / "testsets/syn_30_s"
    with pytest.raises(FomtoolError, match="invalid FO id"):
        ws.fo_dir("Red Can")


def test_cards_create_update_and_group(tmp_path):
    ws = Workspace.create(tmp_path)
    with pytest.raises(FomtoolError, match="give --phrase and --category"):
        ws.upsert_card("red_a")
    ws.upsert_card("red_a", phrase="red can", category="can", similar_group="red_cans")
    ws.upsert_card("red_b", phrase="red can", category="can", similar_group="red_cans")
    ws.upsert_card("cup_x", phrase="blue cup", category="cup")
    card = ws.upsert_card("red_a", notes="strawberry juice")
    assert card.phrase == "red can" and card.notes == "strawberry juice"
    assert ws.fo_ids() == ["cup_x", "red_a", "red_b"]
    assert ws.similar_group_members("red_a") == ["red_b"]
    assert ws.similar_group_members("cup_x") == []
    with pytest.raises(FomtoolError, match="unknown FO 'nope'"):
        ws.load_card("nope")


def test_malformed_card(tmp_path):
    ws = Workspace.create(tmp_path)
    (tmp_path / "fos/bad").mkdir(parents=True)
    (tmp_path / "fos/bad/fo.json").write_text("{not json")
    with pytest.raises(FomtoolError, match="not valid JSON"):
        ws.load_card("bad")
    (tmp_path / "fos/bad/fo.json").write_text(json.dumps({"id": "bad", "phrase": "x"}))
    with pytest.raises(FomtoolError, match="missing category"):
        ws.load_card("bad")


def test_atomic_write_leaves_no_temp_files(tmp_path):
    atomic_write_json(tmp_path / "a.json", {"x": 1})
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 1}
    assert os.listdir(tmp_path) == ["a.json"]


def test_atomic_dir_keeps_old_on_failure(tmp_path):
    target = tmp_path / "scenes"
    with atomic_dir(target) as d:
        (d / "one.txt").write_text("1")
    with pytest.raises(RuntimeError), atomic_dir(target) as d:
        (d / "two.txt").write_text("2")
        raise RuntimeError("interrupted")
    assert sorted(os.listdir(target)) == ["one.txt"]
    assert sorted(os.listdir(tmp_path)) == ["scenes"]
