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


def test_pattern_prompts_name_an_instances_artwork_and_near_misses_name_none():
    import numpy as np

    scene = [
        {"category": "can", "colour": "white", "pattern": "dotted"},
        {"category": "can", "colour": "white", "pattern": "zigzag"},
        {"category": "block", "colour": "red", "pattern": None},
    ]
    rng = np.random.default_rng(0)
    r = pretrain.Recipe(absent_frac=0.0, category_only_frac=0.0, pattern_frac=1.0)
    named = {pretrain.sample_prompt(scene, rng, r) for _ in range(100)}
    assert named == {"dotted white can", "zigzag white can", "red block"}
    assert pretrain.matching(scene, "zigzag white can") == [2]
    assert pretrain.matching(scene, "white can") == [1, 2]
    near = pretrain.Recipe(absent_frac=1.0, pattern_near_miss=1.0)
    misses = [pretrain.sample_prompt(scene, rng, near) for _ in range(100)]
    assert all(not pretrain.matching(scene, p) for p in misses)
    three = [p for p in misses if len(p.split()) == 3]
    assert len(three) > 50 and all(p.split()[0] in pretrain.ARTWORK for p in three)
    assert not {"dotted white can", "zigzag white can"} & set(three)


def test_warm_start_into_the_pattern_vocabulary_keeps_every_known_word(tmp_path):
    src, path = _exported(tmp_path, seed=1)
    dst = pretrain.build_segmenter(pretrain.Recipe(seed=2, pattern_frac=0.4))
    key = "text_encoder.text_model.embeddings.token_embedding.weight"
    old = src.model.state_dict()[key]
    assert dst.model.state_dict()[key].shape[0] == old.shape[0] + 6  # "striped" was known
    pretrain.warm_start(dst, path)
    new = dst.model.state_dict()[key]
    assert torch.equal(new[: len(old)], old)
    assert torch.allclose(new[len(old) :], old.mean(0).expand(6, -1))
    assert dst.tokenizer.tok.token_to_id("dotted") == len(old)


def test_artwork_auc_pairs_each_worn_artwork_with_one_nobody_wears():
    """A scripted model whose presence is 0.9 for the worn artwork's phrase: AUC exactly 1."""
    import numpy as np

    class Out:
        def __init__(self, p):
            self.presence = torch.tensor(p)

    class Scripted:
        model = torch.nn.Linear(1, 1)
        asked: list = []

        def concept_tokens(self, phrases):
            self.asked.append(phrases)
            return phrases, None

        def preprocess(self, images):
            return images

        def vision(self, pixels):
            class V:
                def select(self, idx):
                    return idx

            return V()

        def forward(self, vis, phrases, valid):
            return Out([0.9 if p.startswith("dotted") else 0.2 for p in phrases])

    scenes = [
        [{"category": "can", "colour": "white", "pattern": "dotted"}],
        [{"category": "block", "colour": "red", "pattern": None}],  # wears none: skipped
        [{"category": "can", "colour": "white", "pattern": "dotted"},
         {"category": "can", "colour": "white", "pattern": "zigzag"}],
    ]  # fmt: skip
    data = pretrain.SceneSet(np.zeros((3, 8, 8, 3), np.uint8), np.zeros((3, 8, 8)), scenes)
    seg = Scripted()
    auc = pretrain.artwork_auc(seg, data)
    assert len(seg.asked) == 2
    for (worn, other), scene in zip(seg.asked, [scenes[0], scenes[2]], strict=True):
        assert pretrain.matching(scene, worn) and not pretrain.matching(scene, other)
        assert worn.endswith("white can") and other.endswith("white can")
    assert seg.asked[1][0] in ("dotted white can", "zigzag white can")
    assert auc == (1.0 if all(a[0].startswith("dotted") for a in seg.asked) else 0.75)


def test_a_phase_recorded_before_the_artwork_keys_is_not_a_new_phase(tmp_path):
    state = {"step": 0, "elapsed": 0.0}
    pretrain.record_phase(state, pretrain.Recipe(), tmp_path)
    for p in state["phases"]:  # as a run from before the artwork prompts recorded it
        p.pop("pattern_frac")
        p.pop("pattern_near_miss")
    state.update(step=300, elapsed=60.0)
    pretrain.record_phase(state, pretrain.Recipe(), tmp_path)
    assert len(state["phases"]) == 1
    pretrain.record_phase(state, pretrain.Recipe(pattern_frac=0.4), tmp_path)
    assert [p["step"] for p in state["phases"]] == [0, 300]
