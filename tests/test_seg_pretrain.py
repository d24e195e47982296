"""The pretraining recipe's warm start: same weights in, history carried, mismatches refused."""

from __future__ import annotations

import json

import pytest
import torch

from fomtool.seg import pretrain


def _exported(tmp_path, seed: int, history: dict | None = None):
    torch.manual_seed(seed)
    seg = pretrain.build_segmenter(pretrain.Recipe(seed=seed))
    meta = {"step": 120, "minutes": 3.5, **({"history": history} if history else {})}
    return seg, seg.save(tmp_path / f"ckpt{seed}", meta)


def test_warm_start_loads_the_exported_weights(tmp_path):
    src, path = _exported(tmp_path, seed=1)
    dst = pretrain.build_segmenter(pretrain.Recipe(seed=2))
    before = dst.model.state_dict()["detr_decoder.query_embed.weight"].clone()
    meta = pretrain.warm_start(dst, path)
    assert meta["step"] == 120
    theirs = dst.model.state_dict()
    for k, a in src.model.state_dict().items():
        assert torch.equal(a, theirs[k]), k
    assert not torch.equal(before, dst.model.state_dict()["detr_decoder.query_embed.weight"])


def test_source_history_counts_every_earlier_run(tmp_path):
    _, first = _exported(tmp_path, seed=1)
    assert pretrain.source_history(pretrain.Recipe(init_from=str(first)))["steps"] == 120
    _, second = _exported(tmp_path, seed=3, history={"steps": 900, "minutes": 40.0})
    h = pretrain.source_history(pretrain.Recipe(init_from=str(second)))
    assert (h["steps"], h["minutes"]) == (900, 40.0)
    assert pretrain.source_history(pretrain.Recipe()) is None


def test_warm_start_refuses_another_vocabulary(tmp_path):
    _, path = _exported(tmp_path, seed=1)
    tok = json.loads((path / "tokenizer.json").read_text())
    tok["model"]["vocab"]["zebra"] = len(tok["model"]["vocab"])
    (path / "tokenizer.json").write_text(json.dumps(tok))
    with pytest.raises(SystemExit, match="vocabulary differs"):
        pretrain.warm_start(pretrain.build_segmenter(pretrain.Recipe()), path)


def test_colour_near_misses_name_a_colour_of_the_scene_on_another_category():
    import numpy as np

    scene = [{"category": "cup", "colour": "red"}, {"category": "can", "colour": "blue"}]
    r = pretrain.Recipe(absent_frac=1.0, colour_near_miss=1.0)
    rng = np.random.default_rng(0)
    phrases = [pretrain.sample_prompt(scene, rng, r) for _ in range(200)]
    assert all(not pretrain.matching(scene, p) for p in phrases)
    assert {p.split()[0] for p in phrases} <= {"red", "blue"}
    assert "red cup" not in phrases and "blue can" not in phrases


def test_a_resumed_run_with_other_data_settings_starts_a_phase(tmp_path):
    state = {"step": 0, "elapsed": 0.0}
    pretrain.record_phase(state, pretrain.Recipe(), tmp_path)
    state.update(step=500, elapsed=600.0)
    pretrain.record_phase(state, pretrain.Recipe(), tmp_path)  # same settings: same phase
    pretrain.record_phase(state, pretrain.Recipe(absent_frac=0.5), tmp_path)
    assert [(p["step"], p["absent_frac"]) for p in state["phases"]] == [(0, 0.25), (500, 0.5)]
    assert json.loads((tmp_path / "recipe.json").read_text())["absent_frac"] == 0.5
