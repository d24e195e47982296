"""The pretraining recipe's warm start: same weights in, history carried, mismatches refused."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from fomtool.seg.pretrain.cli import recipe_from_args
from fomtool.seg.pretrain.evaluation import artwork_auc
from fomtool.seg.pretrain.prompts import (
    ARTWORK,
    Exemplar,
    instance_batch,
    make_batch,
    matching,
    sample_exemplar,
    sample_prompt,
)
from fomtool.seg.pretrain.recipes import (
    CNN_ONLY,
    FIRST_GENERATION,
    THIRD_GENERATION,
    Recipe,
    render_size,
)
from fomtool.seg.pretrain.scenes import SceneSet, map_cache
from fomtool.seg.pretrain.training import (
    OLD_LAST_KIND,
    artwork_head,
    artwork_loss,
    build_segmenter,
    instance_loss,
    load_last,
    record_phase,
    save_last,
    source_history,
    train_step,
    vision_of,
    warm_start,
)
from fomtool.seg.vocabulary import VISUAL_PROMPT


def _exported(tmp_path, seed: int, history: dict | None = None):
    torch.manual_seed(seed)
    # the vocabulary without the artwork words, so a warm start can grow it
    seg = build_segmenter(Recipe(seed=seed, pattern_frac=0, pattern_near_miss=0))
    meta = {"step": 120, "minutes": 3.5, **({"history": history} if history else {})}
    return seg, seg.save(tmp_path / f"ckpt{seed}", meta)


def test_warm_start_loads_the_exported_weights(tmp_path):
    src, path = _exported(tmp_path, seed=1)
    dst = build_segmenter(Recipe(seed=2, pattern_frac=0, pattern_near_miss=0))
    before = dst.model.state_dict()["detr_decoder.query_embed.weight"].clone()
    meta = warm_start(dst, path)
    assert meta["step"] == 120
    theirs = dst.model.state_dict()
    for k, a in src.model.state_dict().items():
        assert torch.equal(a, theirs[k]), k
    assert not torch.equal(before, dst.model.state_dict()["detr_decoder.query_embed.weight"])


def test_source_history_counts_every_earlier_run(tmp_path):
    _, first = _exported(tmp_path, seed=1)
    assert source_history(Recipe(init_from=str(first)))["steps"] == 120
    _, second = _exported(tmp_path, seed=3, history={"steps": 900, "minutes": 40.0})
    h = source_history(Recipe(init_from=str(second)))
    assert (h["steps"], h["minutes"]) == (900, 40.0)
    assert source_history(Recipe(init_from=None)) is None


def test_warm_start_refuses_another_vocabulary(tmp_path):
    _, path = _exported(tmp_path, seed=1)
    tok = json.loads((path / "tokenizer.json").read_text())
    tok["model"]["vocab"]["zebra"] = len(tok["model"]["vocab"])
    (path / "tokenizer.json").write_text(json.dumps(tok))
    with pytest.raises(SystemExit, match="vocabulary differs"):
        warm_start(build_segmenter(Recipe()), path)


def test_colour_near_misses_name_a_colour_of_the_scene_on_another_category():
    import numpy as np

    scene = [{"category": "cup", "colour": "red"}, {"category": "can", "colour": "blue"}]
    r = Recipe(absent_frac=1.0, colour_near_miss=1.0, pattern_near_miss=0.0)
    rng = np.random.default_rng(0)
    phrases = [sample_prompt(scene, rng, r) for _ in range(200)]
    assert all(not matching(scene, p) for p in phrases)
    assert {p.split()[0] for p in phrases} <= {"red", "blue"}
    assert "red cup" not in phrases and "blue can" not in phrases


def test_a_resumed_run_with_other_data_settings_starts_a_phase(tmp_path):
    state = {"step": 0, "elapsed": 0.0}
    record_phase(state, Recipe(), tmp_path)
    state.update(step=500, elapsed=600.0)
    record_phase(state, Recipe(), tmp_path)  # same settings: same phase
    record_phase(state, Recipe(absent_frac=0.5), tmp_path)
    assert [(p["step"], p["absent_frac"]) for p in state["phases"]] == [(0, 0.4), (500, 0.5)]
    assert json.loads((tmp_path / "recipe.json").read_text())["absent_frac"] == 0.5


def test_pattern_prompts_name_an_instances_artwork_and_near_misses_name_none():
    import numpy as np

    scene = [
        {"category": "can", "colour": "white", "pattern": "dotted"},
        {"category": "can", "colour": "white", "pattern": "zigzag"},
        {"category": "block", "colour": "red", "pattern": None},
    ]
    rng = np.random.default_rng(0)
    r = Recipe(absent_frac=0.0, category_only_frac=0.0, pattern_frac=1.0)
    named = {sample_prompt(scene, rng, r) for _ in range(100)}
    assert named == {"dotted white can", "zigzag white can", "red block"}
    assert matching(scene, "zigzag white can") == [2]
    assert matching(scene, "white can") == [1, 2]
    near = Recipe(absent_frac=1.0, pattern_near_miss=1.0)
    misses = [sample_prompt(scene, rng, near) for _ in range(100)]
    assert all(not matching(scene, p) for p in misses)
    three = [p for p in misses if len(p.split()) == 3]
    assert len(three) > 50 and all(p.split()[0] in ARTWORK for p in three)
    assert not {"dotted white can", "zigzag white can"} & set(three)


def test_warm_start_into_the_pattern_vocabulary_keeps_every_known_word(tmp_path):
    src, path = _exported(tmp_path, seed=1)
    dst = build_segmenter(Recipe(seed=2, pattern_frac=0.4))
    key = "text_encoder.text_model.embeddings.token_embedding.weight"
    old = src.model.state_dict()[key]
    assert dst.model.state_dict()[key].shape[0] == old.shape[0] + 6  # "striped" was known
    warm_start(dst, path)
    new = dst.model.state_dict()[key]
    assert torch.equal(new[: len(old)], old)
    assert torch.allclose(new[len(old) :], old.mean(0).expand(6, -1))
    assert dst.tokenizer.tok.token_to_id("dotted") == len(old)


def test_distinct_new_words_are_drawn_apart_at_the_known_spread(tmp_path):
    src, path = _exported(tmp_path, seed=1)
    key = "text_encoder.text_model.embeddings.token_embedding.weight"
    old = src.model.state_dict()[key]
    rows = []
    for _ in range(2):
        dst = build_segmenter(Recipe(seed=2, pattern_frac=0.4))
        warm_start(dst, path, "distinct")
        rows.append(dst.model.state_dict()[key])
    new = rows[0]
    assert torch.equal(new, rows[1])  # seeded
    assert torch.equal(new[: len(old)], old)
    added = new[len(old):]
    gaps = torch.pdist(added)
    known = torch.pdist(old)
    assert gaps.min() > 0.3 * known.median() and gaps.median() > 0.5 * known.median()
    assert (added.mean(0) - old.mean(0)).abs().max() < old.std(0).max()


def test_a_run_begun_under_mean_redraws_its_artwork_words_once_on_resume(tmp_path):
    from fomtool.seg.pretrain.training import settle_new_words

    _, path = _exported(tmp_path, seed=1)
    r = Recipe(seed=2, pattern_frac=0.4, exemplar_frac=0.3, init_from=str(path))
    seg = build_segmenter(r)
    warm_start(seg, path, "mean")
    emb = seg.model.get_submodule("text_encoder.text_model.embeddings.token_embedding").weight
    opt = torch.optim.AdamW([emb], lr=1e-3)
    emb.grad = torch.ones_like(emb)
    opt.step()  # moments everywhere
    state = {"step": 5500}
    fresh: dict = {"step": 0}
    assert settle_new_words(seg, r, fresh, opt, resumed=False) == []
    assert fresh["new_words_drawn"] is None  # began under "mean": nothing drawn
    vocab = seg.tokenizer.tok.get_vocab()
    before = emb.detach().clone()
    drawn = settle_new_words(seg, dataclasses.replace(r, new_words="distinct"), state, opt, True)
    assert set(drawn) == set(ARTWORK) - {"striped"}  # "striped" was known; "visual" is kept
    assert state["new_words_drawn"] == 5500
    rows = [vocab[w] for w in drawn]
    others = [i for i in range(len(before)) if i not in rows]
    assert torch.equal(emb[others], before[others])
    assert torch.pdist(emb[rows].detach()).min() > 10 * torch.pdist(before[rows]).max()
    moments = opt.state[emb]
    assert moments["exp_avg"][rows].abs().max() == 0 and moments["exp_avg"][others].abs().min() > 0
    again = emb.detach().clone()
    assert settle_new_words(seg, dataclasses.replace(r, new_words="distinct"), state, opt,
                            True) == []  # fmt: skip
    assert torch.equal(emb, again)  # once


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
    data = SceneSet(np.zeros((3, 8, 8, 3), np.uint8), np.zeros((3, 8, 8)), scenes)
    seg = Scripted()
    auc = artwork_auc(seg, data)
    assert len(seg.asked) == 2
    for (worn, other), scene in zip(seg.asked, [scenes[0], scenes[2]], strict=True):
        assert matching(scene, worn) and not matching(scene, other)
        assert worn.endswith("white can") and other.endswith("white can")
    assert seg.asked[1][0] in ("dotted white can", "zigzag white can")
    assert auc == (1.0 if all(a[0].startswith("dotted") for a in seg.asked) else 0.75)


def test_a_phase_recorded_before_the_artwork_keys_is_not_a_new_phase(tmp_path):
    state = {"step": 0, "elapsed": 0.0}
    record_phase(state, Recipe(), tmp_path)
    for p in state["phases"]:  # as a run from before the artwork prompts recorded it
        p.pop("pattern_frac")
        p.pop("pattern_near_miss")
    state.update(step=300, elapsed=60.0)
    record_phase(state, Recipe(), tmp_path)
    assert len(state["phases"]) == 1
    record_phase(state, Recipe(pattern_frac=0.4), tmp_path)
    assert [p["step"] for p in state["phases"]] == [0, 300]


def test_instance_loss_is_low_for_separated_objects_and_log_n_for_identical_features():
    import math

    labels = ["a", "a", "b", "b", "c", "c"]
    apart = torch.eye(3).repeat_interleave(2, 0)  # each object its own direction
    assert instance_loss(apart, labels, 0.1) < 1e-3
    same = torch.ones(6, 4)  # nothing tells the objects apart: 1 view among 5 others
    assert instance_loss(same, labels, 0.1) == pytest.approx(math.log(5), abs=1e-5)
    # no object seen twice: nothing to pull together, and no gradient either
    z = torch.randn(3, 4, requires_grad=True)
    loss = instance_loss(z, ["a", "b", "c"], 0.1)
    loss.backward()
    assert float(loss.detach()) == 0.0 and torch.all(z.grad == 0)


def test_mask_pooled_averages_each_level_under_the_mask():
    from fomtool.seg.sam3 import VisionFeatures

    fpn = tuple(torch.zeros(2, 3, s, s) for s in (8, 4, 2, 1))
    for f in fpn:
        f[1, :, : f.shape[-1] // 2] = 2.0  # image 1: top half 2, bottom half 0
    vis = VisionFeatures(fpn, tuple(torch.zeros(1, 3, s, s) for s in (8, 4, 2, 1)))
    top = torch.zeros(16, 16, dtype=torch.bool)
    top[:8] = True
    z = vis.mask_pooled(torch.stack([top, top, torch.ones(16, 16, dtype=torch.bool)]), [1, 0, 1])
    assert z.shape == (3, 9)
    assert torch.allclose(z[0], torch.full((9,), 2.0))
    assert torch.allclose(z[1], torch.zeros(9))
    assert torch.allclose(z[2], torch.ones(9))


def test_instance_batches_come_from_one_world_and_label_every_visible_instance():
    import numpy as np

    per_world, size = 4, 16
    ids = np.zeros((8, size, size), np.uint8)
    instances = []
    for i in range(8):
        ids[i, :4, :4], ids[i, 8:, 8:] = 1, 2
        instances.append([{"fo_id": f"w{i // per_world}_x"}, {"fo_id": f"w{i // per_world}_y"}])
    data = SceneSet(np.zeros((8, size, size, 3), np.uint8), ids, instances)
    r = Recipe(scenes_per_world=per_world, instance_scenes=3, image_size=14)
    seg = build_segmenter(r)
    for seed in range(5):
        pixels, masks, scene_of, labels, artwork = instance_batch(
            data, seg, np.random.default_rng(seed), r
        )
        assert pixels.shape[0] == 3 and masks.shape == (6, size, size)
        assert scene_of == [0, 0, 1, 1, 2, 2]
        assert len({lab.split("_")[0] for lab in labels}) == 1  # one world
        assert all(int(m.sum()) in (16, 64) for m in masks)
        assert artwork == [None] * 6


def test_a_training_step_with_instance_contrast_logs_it_and_reaches_the_neck_only():
    import numpy as np

    per_world, size = 4, 56
    ids = np.zeros((8, size, size), np.uint8)
    instances = []
    for i in range(8):
        ids[i, 4:24, 4:20], ids[i, 30:50, 30:46] = 1, 2
        w = i // per_world
        instances.append([
            {"fo_id": f"red_can_{w}1", "phrase": "red can", "category": "can", "colour": "red"},
            {"fo_id": f"red_can_{w}2", "phrase": "red can", "category": "can", "colour": "red"},
        ])  # fmt: skip
    images = np.random.default_rng(0).integers(0, 255, (8, size, size, 3), dtype=np.uint8)
    data = SceneSet(images, ids, instances)
    r = Recipe(**{**CNN_ONLY, "image_size": size}, scenes_per_world=per_world,
                        instance_scenes=2, batch_scenes=1, prompts_per_scene=1)  # fmt: skip
    seg = build_segmenter(r)
    seg.model.train().requires_grad_(True)
    rng = np.random.default_rng(0)
    batch = make_batch(data, seg, rng, r)
    without = train_step(seg, batch, r)
    assert "instance" not in without
    seg.model.zero_grad()
    r.instance_weight = 1.0
    logs = train_step(seg, batch, r, instance_batch(data, seg, rng, r))
    assert logs["instance"] > 0
    assert logs["total"] == pytest.approx(without["total"] + logs["instance"], rel=1e-4)
    neck = seg.tower.neck.lateral[1].weight  # the stride-8 lateral: what the pooling reads
    assert neck.grad is not None and neck.grad.abs().sum() > 0
    assert all(p.grad is None for p in seg.tower.backbone.parameters())  # frozen


@pytest.mark.parametrize("tower", ["efficientnet-lite0", "vit+efficientnet-lite0", "fine"])
def test_cached_frozen_maps_train_the_neck_and_heads_like_pixels_do(tmp_path, tower):
    """The frozen parts' maps cached per scene give the same features as the pixel path, and
    a step on them trains the neck (or fusion) and heads (the frozen parts never run again)."""
    import numpy as np

    recipe = {"efficientnet-lite0": CNN_ONLY, "vit+efficientnet-lite0": {},
              "fine": {**THIRD_GENERATION, "vit_size": 28}}[tower]
    side = 56 if tower == "fine" else 28
    r = Recipe(**{**recipe, "image_size": side, "init_from": None, "exemplar_frac": 0},
                        batch_scenes=2, prompts_per_scene=1)  # fmt: skip
    size = render_size(r)  # 28 px (fine: 56) segmenter inputs: the CNN sees 32 or 64
    assert size == {"efficientnet-lite0": 32, "vit+efficientnet-lite0": 64, "fine": 64}[tower]
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (3, size, size, 3), dtype=np.uint8)
    ids = np.zeros((3, size, size), np.uint8)
    ids[:, 4:20, 6:18] = 1
    inst = [[{"fo_id": "red_can_1", "category": "can", "colour": "red", "phrase": "red can"}]] * 3
    shard = tmp_path / "train_0000.npz"
    np.savez(shard, images=images, ids=ids, instances=np.array(json.dumps(inst)))
    seg = build_segmenter(r)
    maps = map_cache(seg, [shard])
    assert all(p.exists() for p in maps[0])
    mtimes = [p.stat().st_mtime_ns for p in maps[0]]
    assert map_cache(seg, [shard]) == maps  # kept: resumable
    assert [p.stat().st_mtime_ns for p in maps[0]] == mtimes
    data = SceneSet.load([shard], maps)
    cached = vision_of(seg, tuple(torch.from_numpy(m[0][None].astype(np.float32))
                                           for m in data.maps))  # fmt: skip
    direct = seg.vision(seg.preprocess([images[0]]))
    for a, b in zip(cached.fpn, direct.fpn, strict=True):
        assert torch.allclose(a, b, atol=2e-2 * b.abs().max())  # fp16 cache
    seg.model.train().requires_grad_(True)
    for m in seg.tower.frozen():
        m.requires_grad_(False)
    batch = make_batch(data, seg, np.random.default_rng(1), r)
    assert isinstance(batch.inputs, tuple) and batch.inputs[0].shape[0] == 2
    logs = train_step(seg, batch, r)
    assert np.isfinite(logs["total"])
    learned = seg.tower.fuse[2] if hasattr(seg.tower, "fuse") else seg.tower.neck.lateral[2]
    assert learned.weight.grad.abs().sum() > 0
    assert all(p.grad is None for m in seg.tower.frozen() for p in m.parameters())
    assert seg.model.detr_decoder.query_embed.weight.grad.abs().sum() > 0


def test_generation_flags_pick_the_recipe_and_given_flags_override_it():
    import argparse

    def args(**kw):
        base = dict(generation=2, minutes=None, absent_frac=None, colour_near_miss=None,
                    pattern_frac=None, pattern_near_miss=None, instance_weight=None,
                    init_from=None, class_loss="bce", cnn_only=False)  # fmt: skip
        return argparse.Namespace(**{**base, **kw})

    second = recipe_from_args(args())
    assert second.tower == "vit+efficientnet-lite0" and second.image_size == 168
    assert render_size(second) == 384 and second.init_from == "results/pretrain/gen1"
    run6 = recipe_from_args(args(cnn_only=True))
    assert run6.tower == "efficientnet-lite0" and run6.image_size == 336 and not run6.init_from
    assert render_size(run6) == 384
    first = recipe_from_args(args(generation=1, class_loss="focal", minutes=108.0))
    assert first.tower == "" and first.image_size == 168 and first.model["vit_layers"] == 4
    assert first.minutes == 108.0 and first.absent_frac == 0.25 and first.weights.class_focal
    assert build_segmenter(first).tower is None  # SAM3's own ViT, from scratch
    assert recipe_from_args(args(generation=1, absent_frac=0.4)).absent_frac == 0.4


def test_a_first_generation_checkpoint_warm_starts_the_fused_tower_as_itself(tmp_path):
    """The second generation starts as the first: the ViT side and the heads take its
    weights, the CNN enters through fusion convolutions that start at zero."""
    import numpy as np
    import torch.nn.functional as F

    first = build_segmenter(Recipe(**{**FIRST_GENERATION,
                                                        "image_size": 56}))  # fmt: skip
    path = first.save(tmp_path / "gen1", {"step": 10, "minutes": 1.0})
    r = Recipe(init_from=None, image_size=56, seed=3, pattern_frac=0, pattern_near_miss=0)
    fused = build_segmenter(r)
    assert fused.pixel_size == 4 * 32 and first.pixel_size == 56
    warm_start(fused, path)
    im = np.random.default_rng(0).integers(0, 256, (90, 120, 3), dtype=np.uint8)
    pixels = fused.preprocess([im])
    small = F.interpolate(pixels, size=(56, 56), mode="bilinear", antialias=True)
    a, b = fused.vision(pixels), first.vision(small)
    for x, y in zip(a.fpn, b.fpn, strict=True):
        assert torch.allclose(x, y, atol=1e-5)
    tokens, valid = first.concept_tokens(["red can"])
    out_a = fused.forward(a, tokens, valid)
    out_b = first.forward(b, tokens, valid)
    assert torch.allclose(out_a.presence, out_b.presence, atol=1e-5)
    assert all(float(c.weight.abs().sum()) == 0 for c in fused.tower.fuse)


def test_instance_contrast_on_cached_maps_reads_only_the_levels_asked_for(tmp_path):
    """With cached frozen maps the contrast batch is maps too, and `instance_levels` (2 = x1,
    what SAM3's decoder reads) sends its gradient into that level's fusion alone."""
    import numpy as np

    per_world = 3
    r = Recipe(init_from=None, image_size=28, scenes_per_world=per_world,
                        instance_scenes=3, instance_weight=1.0, instance_levels=(2,))  # fmt: skip
    size = render_size(r)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (per_world, size, size, 3), dtype=np.uint8)
    ids = np.zeros((per_world, size, size), np.uint8)
    ids[:, 4:30, 4:30], ids[:, 34:60, 34:60] = 1, 2
    inst = [[{"fo_id": "red_can_1", "category": "can", "colour": "red", "phrase": "red can"},
             {"fo_id": "red_can_2", "category": "can", "colour": "red", "phrase": "red can"}]
            ] * per_world  # fmt: skip
    shard = tmp_path / "train_0000.npz"
    np.savez(shard, images=images, ids=ids, instances=np.array(json.dumps(inst)))
    seg = build_segmenter(r)
    for conv in seg.tower.fuse:  # away from the zero start, so every level's gradient can flow
        torch.nn.init.normal_(conv.weight, std=0.05)
    data = SceneSet.load([shard], map_cache(seg, [shard]))
    inst_batch = instance_batch(data, seg, np.random.default_rng(1), r)
    assert isinstance(inst_batch[0], tuple) and inst_batch[0][0].shape[0] == per_world
    assert len(inst_batch[3]) == 2 * per_world
    seg.model.train().requires_grad_(True)
    for m in seg.tower.frozen():
        m.requires_grad_(False)
    seg.model.zero_grad()
    z = vision_of(seg, inst_batch[0]).mask_pooled(inst_batch[1], inst_batch[2])
    d = z.shape[1] // 3
    instance_loss(z[:, 2 * d :], inst_batch[3], r.instance_temperature).backward()
    assert seg.tower.fuse[2].weight.grad.abs().sum() > 0
    assert seg.tower.fuse[0].weight.grad is None or seg.tower.fuse[0].weight.grad.abs().sum() == 0
    batch = make_batch(data, seg, np.random.default_rng(2), r)
    seg.model.zero_grad()
    logs = train_step(seg, batch, r, inst_batch)
    assert logs["instance"] > 0


def test_the_artwork_head_classifies_the_pooled_levels_it_is_given_and_trains_the_fusion():
    """The artwork head's loss is the cross-entropy of each instance's artwork family (or
    none) from the pooled instance_levels only, is added at artwork_weight, and reaches the
    fusion of the level it reads (not the others)."""
    import numpy as np

    per_world, size = 4, 56
    ids = np.zeros((per_world, size, size), np.uint8)
    ids[:, 4:24, 4:20], ids[:, 30:50, 30:46] = 1, 2
    inst = [[{"fo_id": "red_can_1", "category": "can", "colour": "red", "phrase": "red can",
              "pattern": "dotted"},
             {"fo_id": "red_can_2", "category": "can", "colour": "red", "phrase": "red can",
              "pattern": None}]] * per_world  # fmt: skip
    images = np.random.default_rng(0).integers(0, 255, (per_world, size, size, 3), dtype=np.uint8)
    data = SceneSet(images, ids, inst)
    r = Recipe(init_from=None, image_size=28, scenes_per_world=per_world,
                        instance_scenes=2, batch_scenes=1, prompts_per_scene=1,
                        instance_levels=(2,), artwork_weight=0.5)  # fmt: skip
    seg = build_segmenter(r)
    for conv in seg.tower.fuse:
        torch.nn.init.normal_(conv.weight, std=0.05)
    head = artwork_head(r)
    assert head.in_features == r.model["dim"] and head.out_features == len(ARTWORK) + 1
    rng = np.random.default_rng(0)
    inst_batch = instance_batch(data, seg, rng, r)
    assert inst_batch[4] == ["dotted", None] * 2
    z = torch.randn(4, r.model["dim"])
    expected = torch.nn.functional.cross_entropy(
        head(z), torch.tensor([ARTWORK.index("dotted"), len(ARTWORK)] * 2)
    )
    got = artwork_loss(z, inst_batch[4], head)
    assert float(got.detach()) == pytest.approx(float(expected.detach()))
    seg.model.train().requires_grad_(True)
    for m in seg.tower.frozen():
        m.requires_grad_(False)
    batch = make_batch(data, seg, rng, r)
    r0 = Recipe(**{**r.__dict__, "artwork_weight": 0.0})
    seg.model.zero_grad()
    torch.manual_seed(0)  # the same dropout in both steps
    plain = train_step(seg, batch, r0, inst_batch)
    seg.model.zero_grad()
    torch.manual_seed(0)
    logs = train_step(seg, batch, r, inst_batch, head)
    assert "artwork" not in plain and logs["artwork"] > 0
    assert logs["total"] == pytest.approx(plain["total"] + 0.5 * logs["artwork"], rel=1e-4)
    assert head.weight.grad is not None and head.weight.grad.abs().sum() > 0
    assert seg.tower.fuse[2].weight.grad.abs().sum() > 0


def test_source_history_of_a_runs_best_counts_its_own_warm_start(tmp_path):
    """Warm-starting from a run's best/ (not exported) counts that run's steps and its own
    prior's."""
    _, path = _exported(tmp_path, seed=1)
    (path / "fomtool.json").write_text(json.dumps({"image_size": 168}))  # as best/ writes it
    (path / "training.json").write_text(json.dumps(
        {"step": 700, "minutes": 60.0, "prior": {"steps": 14000, "minutes": 200.0}}))  # fmt: skip
    h = source_history(Recipe(init_from=str(path)))
    assert (h["steps"], h["minutes"]) == (14700, 260.0)


def _world_scenes(size: int = 32) -> SceneSet:
    """Two worlds of three scenes: red_can_1 in scenes 0 and 1, its look-alike red_can_2 in 0
    and 2, blue_box_1 in 2; the second world holds other objects."""
    import numpy as np

    def o(fo, colour, category):
        return {"fo_id": fo, "category": category, "colour": colour,
                "phrase": f"{colour} {category}"}  # fmt: skip

    layout = [
        [o("red_can_1", "red", "can"), o("red_can_2", "red", "can")],
        [o("red_can_1", "red", "can")],
        [o("red_can_2", "red", "can"), o("blue_box_1", "blue", "box")],
        [o("green_cup_1", "green", "cup")], [o("green_cup_1", "green", "cup")],
        [o("green_cup_2", "green", "cup")],
    ]  # fmt: skip
    ids = np.zeros((len(layout), size, size), np.uint8)
    for i, inst in enumerate(layout):
        for k in range(len(inst)):  # instance k + 1: a 10 x 10 square, left to right
            ids[i, 2:12, 1 + 12 * k : 11 + 12 * k] = k + 1
    images = np.zeros((len(layout), size, size, 3), np.uint8)
    return SceneSet(images, ids, layout)


def test_exemplar_prompts_show_the_object_in_another_scene_of_its_world():
    import numpy as np

    data = _world_scenes()
    rng = np.random.default_rng(0)
    for _ in range(20):
        view, boxes, labels, named, shown = sample_exemplar(data, 1, rng, 3, False, True)
        # red_can_1 is in scene 1; its only other view is scene 0, red_can_2 beside it
        assert (view, named, shown["fo_id"]) == (0, "red_can_1", "red_can_1")
        assert np.allclose(boxes[0], [1 / 32, 2 / 32, 11 / 32, 12 / 32])
        assert labels.tolist() == [1, 0]
        assert np.allclose(boxes[1], [13 / 32, 2 / 32, 23 / 32, 12 / 32])
    absent = [sample_exemplar(data, 1, rng, 3, True, False) for _ in range(50)]
    assert all(a[3] is None and a[4]["fo_id"] != "red_can_1" for a in absent)
    assert all(a[2].tolist() == [1, -10] for a in absent)  # no negative box asked for
    shown = [a[4]["fo_id"] for a in absent]
    assert "red_can_2" in shown and shown.count("red_can_2") > shown.count("blue_box_1")
    # scene 5's green_cup_2 is seen nowhere else (no present exemplar); an absent one shows
    # its look-alike green_cup_1, the only other object of the world
    assert sample_exemplar(data, 5, rng, 3, False, True) is None
    assert sample_exemplar(data, 5, rng, 3, True, True)[4]["fo_id"] == "green_cup_1"


def test_a_batch_with_exemplars_targets_the_object_and_trains_the_geometry_encoder():
    import numpy as np

    data = _world_scenes()
    r = Recipe(**{**THIRD_GENERATION, "image_size": 56, "vit_size": 28,
                           "init_from": None, "exemplar_frac": 1.0}, scenes_per_world=3,
                        batch_scenes=3, prompts_per_scene=2, absent_frac=0.5)  # fmt: skip
    seg = build_segmenter(r)
    assert VISUAL_PROMPT in seg.tokenizer.words
    batch = make_batch(data, seg, np.random.default_rng(3), r)
    shown = [p for p in batch.prompts if isinstance(p, Exemplar)]
    assert shown and len(batch.inputs) == 3 + len({p.view for p in shown})
    for p, t in zip(batch.prompts, batch.targets, strict=True):
        if isinstance(p, Exemplar):
            assert p.view >= 3 and t.present == bool(len(t.masks))
    seg.model.train().requires_grad_(True)
    for m in seg.tower.frozen():
        m.requires_grad_(False)
    logs = train_step(seg, batch, r)
    assert np.isfinite(logs["total"])
    assert seg.model.geometry_encoder.boxes_pool_project.weight.grad.abs().sum() > 0
    assert seg.tower.fuse[2].weight.grad.abs().sum() > 0


def test_a_runs_last_checkpoint_is_safetensors_and_an_old_pickle_converts_once(tmp_path):
    """last.pt round-trips model, optimiser and state; a version-1 torch.save file is read
    without unpickling code and rewritten once; a payload in one never runs."""
    import os
    import pickle

    from fomtool.errors import FomtoolError

    seg = build_segmenter(Recipe(init_from=None))
    seg.model.requires_grad_(True)
    opt = torch.optim.AdamW(seg.model.parameters(), lr=1e-3)
    seg.model.text_projection.weight.sum().backward()
    opt.step()
    state = {"step": 7, "elapsed": 12.5, "evals": [{"step": 5, "eval": {"recall": 0.25}}],
             "prior": {"from": "results/pretrain/gen1", "steps": 3}, "phases": []}  # fmt: skip
    last = tmp_path / "last.pt"
    save_last(seg, opt, state, last)
    assert last.read_bytes()[8:9] == b"{"  # a safetensors header, not a pickle
    ck = load_last(last)
    assert ck["state"] == state
    w = "text_projection.weight"
    assert torch.equal(ck["model"][w], seg.model.state_dict()[w])
    opt.load_state_dict(ck["opt"])  # the optimiser's own layout comes back
    old = tmp_path / "old.pt"
    torch.save({"kind": OLD_LAST_KIND, "version": 1, "model": seg.model.state_dict(),
                "opt": opt.state_dict(), "state": state}, old)  # fmt: skip
    assert load_last(old)["state"] == state
    assert old.read_bytes()[8:9] == b"{"  # converted in place

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil = tmp_path / "evil.pt"
    evil.write_bytes(pickle.dumps({"model": {}, "state": Payload()}, protocol=2))
    with pytest.raises(FomtoolError, match="evil.pt"):
        load_last(evil)
    assert not marker.exists()


@pytest.mark.parametrize("generation", [2, 3])
def test_export_writes_the_weights_and_a_model_card_from_the_template(tmp_path, generation):
    from fomtool.seg.pretrain.export import export
    from fomtool.seg.pretrain.training import save_best
    from fomtool.seg.sam3 import Segmenter

    preset = {"init_from": None}
    if generation == 3:
        preset = {**THIRD_GENERATION, "image_size": 56, "vit_size": 28, "init_from": None}
    r = Recipe(**preset)
    seg = build_segmenter(r)
    metrics = {"scenes": 4, "present_prompts": 6, "absent_prompts": 4, "best_query_recall": 0.9,
               "recall": 0.5, "precision": 0.7, "presence_auc": 0.95, "miou": 0.4}  # fmt: skip
    run = tmp_path / "run"
    phases = [{"step": 0, "minutes": 0.0, "absent_frac": 0.4},
              {"step": 30, "minutes": 1.1, "absent_frac": 0.4, "new_words": "distinct"}]
    save_best(seg, run / "best", r, {"step": 40, "elapsed": 90.0, "phases": phases}, metrics)
    (run / "curve.jsonl").write_text(
        json.dumps({"step": 20, "minutes": 0.7, "total": 40.0, "presence": 5.0}) + "\n"
        + json.dumps({"step": 40, "minutes": 1.5, "eval": metrics}) + "\n"
    )  # fmt: skip
    dest = export(run, tmp_path / "builtin")
    card = (dest / "MODEL_CARD.md").read_text()
    shipped = Segmenter.load(dest, device="cpu")
    assert shipped.sha256 in card and "$" not in card  # every field of the template filled
    assert "| recall | 0.500 | >= 0.6 (below) |" in card
    assert "**Below the quality bar** on recall" in card
    assert "| 40 (eval, 4 scenes) | 1.5 |" in card
    assert ("FineTower" in card) == (generation == 3)
    assert ("Visual exemplars" in card) == (generation == 3)
    assert json.loads((dest / "fomtool.json").read_text())["history"]["steps"] == 40
    assert "  - steps 30-40 (from minute 1.1)" in card and "embeddings: distinct" in card


def test_sharded_maps_read_each_scene_from_its_shard():
    import numpy as np

    from fomtool.seg.pretrain.scenes import ShardedMaps

    a, b = np.arange(6).reshape(3, 2), np.arange(6, 10).reshape(2, 2)
    maps = ShardedMaps([a, b])
    assert len(maps) == 5
    assert [maps[i].tolist() for i in range(5)] == np.concatenate([a, b]).tolist()
    assert maps[np.int64(3)].tolist() == [6, 7]


def test_a_packed_run_resumes_elsewhere_without_the_packaged_backbone(tmp_path):
    from fomtool.seg.pretrain.training import load_last, pack_run, save_last

    seg = build_segmenter(Recipe(**{**THIRD_GENERATION, "image_size": 56, "vit_size": 28,
                                    "init_from": None}))  # fmt: skip
    opt = torch.optim.AdamW([p for p in seg.model.parameters()], lr=1e-3)
    run = tmp_path / "run"
    run.mkdir()
    save_last(seg, opt, {"step": 5, "elapsed": 60.0, "evals": []}, run / "last.pt")
    (run / "recipe.json").write_text(json.dumps({"vit_size": 28}))
    (run / "curve.jsonl").write_text("".join(json.dumps({"step": s}) + "\n" for s in (0, 5, 9)))
    out = pack_run(run, tmp_path / "packed")
    assert out["step"] == 5 and out["minutes"] == 1.0
    ck = load_last(tmp_path / "packed" / "last.pt")
    assert not any(k.startswith("vision_encoder.backbone.") for k in ck["model"])
    assert any(k.startswith("vision_encoder.fuse.") for k in ck["model"])
    curve = (tmp_path / "packed" / "curve.jsonl").read_text().splitlines()
    steps = [json.loads(x)["step"] for x in curve]
    assert steps == [0, 5]  # nothing past the packed step


def test_a_packed_spent_budget_gives_its_end_as_best_without_rendering(tmp_path):
    """A fresh folder seeded with a packed state whose budget is spent writes the end of the
    schedule as best/ (the weights of last.pt, the metrics of its final evaluation), and a
    state short of its budget or not evaluated at its last step writes nothing."""
    from safetensors.torch import load_file

    from fomtool.seg.pretrain.training import end_of_budget, pack_run, save_last

    r = Recipe(**{**THIRD_GENERATION, "image_size": 56, "vit_size": 28, "init_from": None,
                  "minutes": 1.0})  # fmt: skip
    seg = build_segmenter(r)
    with torch.no_grad():
        seg.model.text_projection.weight.add_(0.5)  # weights no fresh build has
    opt = torch.optim.AdamW(seg.model.parameters(), lr=1e-3)
    final = {"scenes": 400, "recall": 0.6}
    run = tmp_path / "run"
    run.mkdir()
    state = {"step": 9, "elapsed": 60.0, "evals": [{"step": 9, "eval": final}]}
    save_last(seg, opt, state, run / "last.pt")
    (run / "recipe.json").write_text("{}")
    (run / "curve.jsonl").write_text(json.dumps({"step": 9}) + "\n")
    pack_run(run, tmp_path / "packed")
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    for name in ("last.pt", "curve.jsonl"):
        (fresh / name).write_bytes((tmp_path / "packed" / name).read_bytes())
    assert end_of_budget(r, fresh)["step"] == 9
    best = load_file(str(fresh / "best" / "model.safetensors"))
    w = "text_projection.weight"
    assert torch.equal(best[w], seg.model.state_dict()[w])
    info = json.loads((fresh / "best" / "training.json").read_text())
    assert info["metrics"] == final and info["step"] == 9
    assert not (fresh / "cache").exists()  # nothing rendered
    short = tmp_path / "short"
    short.mkdir()
    save_last(seg, opt, {**state, "elapsed": 59.0}, short / "last.pt")
    assert end_of_budget(r, short) is None and not (short / "best").exists()
    stale = tmp_path / "stale"
    stale.mkdir()
    save_last(seg, opt, {**state, "step": 10}, stale / "last.pt")
    assert end_of_budget(r, stale)["step"] == 10 and not (stale / "best").exists()


def test_a_checkpoint_is_tested_on_worlds_of_its_own_rendered_once(tmp_path):
    """`--test`: every held-out measure on worlds named by the call, rendered as the recipe
    renders its held-out scenes, into a shard named by those worlds (so other worlds never
    reuse it)."""
    from fomtool.seg.pretrain.evaluation import test_checkpoint

    r = Recipe(**{**THIRD_GENERATION, "image_size": 56, "vit_size": 28, "init_from": None,
                  "eval_scenes_per_world": 2})  # fmt: skip
    seg = build_segmenter(r)
    path = seg.save(tmp_path / "ckpt", {"step": 1, "minutes": 0.1})
    out = test_checkpoint(r, path, tmp_path / "cache", worlds=(6000, 6002))
    assert out["worlds"] == [6000, 6002] and out["scenes"] == 4
    assert out["sha256"] == seg.sha256[:12]
    for k in ("best_query_recall", "recall", "precision", "presence_auc", "artwork_auc",
              "exemplar_auc"):  # fmt: skip
        assert 0.0 <= out[k] <= 1.0, k
    shard = tmp_path / "cache" / "test-6000-6002_0000.npz"
    stamp = shard.stat().st_mtime_ns
    again = test_checkpoint(r, path, tmp_path / "cache", worlds=(6000, 6002))
    assert again == out and shard.stat().st_mtime_ns == stamp  # rendered once, deterministic
