"""FO memory: token modules, the bank (incl. the backbone check), registration and --resume,
the register / memory CLI and its bad inputs, and torchrun (gloo, 2 processes)."""

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from fom_world import make_world, tiny_checkpoint

from fomtool.errors import FomtoolError
from fomtool.memory import bank
from fomtool.memory import register as reg
from fomtool.memory.register import RegisterConfig, register
from fomtool.memory.tokens import FOMemory, build
from fomtool.seg.sam3 import Segmenter
from fomtool.workspace import Workspace

torch.set_num_threads(1)  # tiny models on a shared 2-core machine: threads only contend

# Small enough for seconds per FO on CPU; lr raised so a few steps move the tiny model.
FAST = dict(epochs=2, present=8, absent=4, val_present=4, val_absent=2, lr=3e-2)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny")


@pytest.fixture
def ws(tmp_path, ckpt):
    return make_world(tmp_path / "ws", ckpt)


@pytest.fixture(scope="module")
def seg(ckpt):
    return Segmenter.load(ckpt, device="cpu")


# ---------------------------------------------------------------------------------------------
# Token modules


def test_untrained_modules_reproduce_the_text_prompt(seg):
    c, v = seg.concept_tokens(["red can"])
    for method in ("fom", "text-token", "m2c"):
        t, valid = build(method, c[0], v[0]).tokens()
        assert torch.equal(valid, v)
        assert torch.allclose(t[valid], c[v].float(), atol=1e-6)
    t, _ = build("fom", c[0], v[0], affine=True).tokens()
    assert torch.allclose(t, c.float(), atol=1e-6)


def test_fom_transforms_valid_slots_only(seg):
    c, v = seg.concept_tokens(["red can"])
    m = FOMemory(c[0], v[0])
    with torch.no_grad():
        m.W.mul_(2.0)
    t, valid = m.tokens()
    assert torch.allclose(t[valid], 2 * c[v], atol=1e-5)
    assert torch.equal(t[~valid], c[~v])  # padded slots unchanged


def test_ptsam_replaces_the_text_with_8_tokens(seg):
    c, v = seg.concept_tokens(["red can"])
    t, valid = build("ptsam", c[0], v[0]).tokens()
    assert valid.sum() == 8 and valid[0, :8].all()
    assert t.shape == c.shape


# ---------------------------------------------------------------------------------------------
# The bank


def _memory(ws, seg):
    card = ws.load_card("red_can_a")
    c, v = seg.concept_tokens([card.phrase])
    m = FOMemory(c[0], v[0])
    with torch.no_grad():
        m.W.add_(0.01 * torch.randn_like(m.W))
    return m, bank.Memory.from_module(m, card, seg, {"epochs": 3}, {"val_score": 0.5})


def test_bank_round_trip_and_metadata(ws, seg):
    module, mem = _memory(ws, seg)
    path = bank.save(ws, mem)
    assert path == ws.memory_dir / "red_can_a.safetensors"
    back = bank.load(ws, "red_can_a", seg)
    assert torch.equal(back.tokens, mem.tokens) and torch.equal(back.valid, mem.valid)
    assert back.phrase == "red can" and back.similar_group == "red_cans"
    assert back.backbone_sha256 == seg.sha256 and back.image_size == seg.image_size
    assert back.config == {"epochs": 3} and back.metrics == {"val_score": 0.5}
    assert back.fomtool_version and back.created
    assert torch.allclose(back.module().tokens()[0], module.tokens()[0])
    assert [m.fo_id for m in bank.list_bank(ws)] == ["red_can_a"]
    bank.remove(ws, "red_can_a")
    assert not path.exists() and bank.list_bank(ws) == []


def test_bank_refuses_a_mismatched_backbone(ws, seg, tmp_path):
    _, mem = _memory(ws, seg)
    bank.save(ws, mem)
    other = Segmenter.load(tiny_checkpoint(tmp_path / "other", seed=1), device="cpu")
    assert other.sha256 != seg.sha256
    with pytest.raises(FomtoolError, match=f"{seg.sha256[:12]}.*{other.sha256[:12]}"):
        bank.load(ws, "red_can_a", other)
    bigger = Segmenter.load(ws.settings["segmenter"]["checkpoint"], image_size=84, device="cpu")
    with pytest.raises(FomtoolError, match="image size 56.*84"):
        bank.load(ws, "red_can_a", bigger)


def test_bank_refuses_garbage(ws, seg):
    ws.memory_dir.mkdir(parents=True)
    ws.memory_path("red_can_a").write_bytes(b"not a safetensors file")
    with pytest.raises(FomtoolError, match="not a readable memory file"):
        bank.load(ws, "red_can_a", seg)
    with pytest.raises(FomtoolError, match="has no fom memory"):
        bank.load(ws, "blue_cup", seg)


# ---------------------------------------------------------------------------------------------
# Registration


def test_shared_pool_serves_every_fo(ws, seg):
    from fomtool.data.compose import SceneComposer

    comp = SceneComposer.from_workspace(ws, None, size=seg.image_size)
    fos = ["blue_cup", "red_can_a", "red_can_b"]
    mates = {f: comp.group_mates(f) for f in fos}
    pool = reg.ScenePool(seg, comp)
    splits = reg.plan(pool, fos, mates, 12, 6, 0, reg.TRAIN_TAG)
    for fo, s in splits.items():
        assert len(s.present) == 12 and len(s.absent) == 6
        assert all(fo in pool.scenes[i].labels for i in s.present)
        assert not any(
            fo in pool.scenes[i].labels or fo in pool.scenes[i].dropped for i in s.absent
        )
    # a scene serves several FOs: fewer scenes than 3 x 18
    assert len(pool) < sum(len(s.all) for s in splits.values())
    # hard negatives: most absent scenes of a red can show its look-alike
    with_mate = sum("red_can_b" in pool.scenes[i].labels for i in splits["red_can_a"].absent)
    assert with_mate >= 4
    again = reg.ScenePool(seg, comp)
    assert reg.plan(again, fos, mates, 12, 6, 0, reg.TRAIN_TAG) == splits  # deterministic


def test_register_lowers_the_loss_and_writes_the_bank(ws, seg):
    cfg = RegisterConfig.for_method("fom", **{**FAST, "epochs": 3})
    totals, rows = register(ws, ["red_can_a"], cfg, segmenter=seg)
    (row,) = rows
    assert row["loss_last"] < row["loss_first"]
    mem = bank.load(ws, "red_can_a", seg)
    hist = mem.metrics["history"]
    assert [h["epoch"] for h in hist] == [0, 1, 2, 3]
    assert mem.metrics["val_score"] == max(round(h["val_score"], 4) for h in hist)
    assert mem.config["epochs"] == 3 and mem.config["method"] == "fom"
    assert not bank.train_dir(ws, "red_can_a").exists()  # state removed when finished
    assert totals["vision_passes"] == 8 + 4 + 4 + 2


def test_register_all_shares_vision_passes(ws, seg):
    cfg = RegisterConfig.for_method("fom", **{**FAST, "epochs": 1})
    totals, rows = register(ws, None, cfg, segmenter=seg)
    assert sorted(r["fo_id"] for r in rows) == ["blue_cup", "red_can_a", "red_can_b"]
    assert totals["vision_passes"] < totals["vision_passes_one_by_one"]
    assert bank.registered(ws) == ["blue_cup", "red_can_a", "red_can_b"]


@pytest.mark.parametrize("method", ["text-token", "ptsam", "m2c"])
def test_baselines_keep_banks_of_their_own(ws, seg, method):
    cfg = RegisterConfig.for_method(method, **{**FAST, "epochs": 1})
    register(ws, ["blue_cup"], cfg, segmenter=seg)
    assert (ws.memory_dir / method / "blue_cup.safetensors").is_file()
    assert not ws.memory_path("blue_cup").exists()
    mem = bank.load(ws, "blue_cup", seg, method)
    assert mem.method == method
    if method == "m2c":  # its own optimiser settings unless overridden
        assert mem.config["schedule"] == "cosine" and mem.config["weight_decay"] == 0.0


def test_resume_continues_where_it_stopped(ws, seg, monkeypatch, tmp_path):
    cfg = RegisterConfig.for_method("fom", **{**FAST, "epochs": 3})
    # the uninterrupted run, in a copy of the workspace
    shutil.copytree(ws.root, tmp_path / "copy")
    ref_ws = Workspace.open(tmp_path / "copy")
    register(ref_ws, ["red_can_a"], cfg, segmenter=seg)
    ref = bank.load(ref_ws, "red_can_a", seg)

    real_save = reg._save_state
    calls = []

    def interrupting_save(*args, **kw):
        real_save(*args, **kw)
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(reg, "_save_state", interrupting_save)
    with pytest.raises(KeyboardInterrupt):
        register(ws, ["red_can_a"], cfg, segmenter=seg)
    monkeypatch.setattr(reg, "_save_state", real_save)
    assert not bank.exists(ws, "red_can_a")
    assert (bank.train_dir(ws, "red_can_a") / reg.STATE_FILE).is_file()

    with pytest.raises(FomtoolError, match="other settings.*epochs"):
        register(ws, ["red_can_a"], RegisterConfig.for_method("fom", **FAST), True, seg)
    _, (row,) = register(ws, ["red_can_a"], cfg, resume=True, segmenter=seg)
    assert row["resumed_from"] == 2
    got = bank.load(ws, "red_can_a", seg)
    assert torch.allclose(got.params["W"], ref.params["W"], atol=1e-6)
    assert got.metrics["best_epoch"] == ref.metrics["best_epoch"]
    # a finished FO is skipped by --resume
    totals, rows = register(ws, ["red_can_a"], cfg, resume=True, segmenter=seg)
    assert rows == [] and totals["skipped_finished"] == ["red_can_a"]


def test_config_validation():
    with pytest.raises(FomtoolError, match="--epochs"):
        RegisterConfig.for_method("fom", epochs=0)
    with pytest.raises(FomtoolError, match="--affine"):
        RegisterConfig.for_method("ptsam", affine=True)
    with pytest.raises(FomtoolError, match="unknown memory method"):
        RegisterConfig.for_method("lora")
    c = RegisterConfig.for_method("fom")
    assert (c.lr, c.weight_decay, c.clip, c.batch, c.epochs, c.present, c.absent) == (
        1e-4, 0.1, 1.0, 8, 30, 256, 64,
    )  # fmt: skip
    assert c.absent_weight == 0.1 and not c.affine


# ---------------------------------------------------------------------------------------------
# CLI


def _one_line_error(r, *words):
    assert r.exit_code == 1, r.stdout
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fomtool: error: "), r.stderr
    for w in words:
        assert w in lines[0], lines[0]


def test_cli_register_and_memory_commands(cli, ws):
    args = ["-w", ws.root, "--epochs", "1", "--present", "4", "--absent", "2",
            "--val-present", "2", "--val-absent", "1", "--json"]  # fmt: skip
    r = cli("register", "--fo", "blue_cup", "--fo", "red_can_a", "--fo", "blue_cup", *args)
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout)  # a repeated id registers once
    assert out["fos"] == 2 and [i["fo_id"] for i in out["items"]] == ["blue_cup", "red_can_a"]
    r = cli("memory", "list", "-w", ws.root, "--json")
    assert [i["fo_id"] for i in json.loads(r.stdout)["items"]] == ["blue_cup", "red_can_a"]
    r = cli("memory", "show", "blue_cup", "-w", ws.root, "--json")
    info = json.loads(r.stdout)
    assert info["config"]["epochs"] == 1 and info["phrase"] == "blue cup"
    assert len(info["history"]) == 2
    r = cli("memory", "rm", "blue_cup", "-w", ws.root, "--json")
    assert r.exit_code == 0 and not ws.memory_path("blue_cup").exists()
    _one_line_error(cli("memory", "rm", "blue_cup", "-w", ws.root), "no memory")


def test_cli_register_bad_inputs(cli, ws):
    shutil.rmtree(ws.cutouts_dir("blue_cup"))
    _one_line_error(cli("register", "--fo", "blue_cup", "-w", ws.root), "no cutouts", "cutout")
    _one_line_error(cli("register", "--fo", "nope", "-w", ws.root), "unknown FO")
    _one_line_error(cli("register", "-w", ws.root), "--fo ID or --all")
    _one_line_error(cli("register", "--fo", "red_can_a", "--method", "lora", "-w", ws.root), "lora")
    for fo in ("red_can_a", "red_can_b"):
        shutil.rmtree(ws.cutouts_dir(fo))
    _one_line_error(cli("register", "--all", "-w", ws.root), "no FO", "usable cutouts")


# ---------------------------------------------------------------------------------------------
# torchrun


def _free_port() -> int:
    # a fixed port collides with any other torchrun on the machine (another test run, CI)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_torchrun_gloo_two_ranks_split_the_fos(ws):
    torchrun = Path(sys.executable).with_name("torchrun")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    port = str(_free_port())
    cmd = [str(torchrun), "--nproc-per-node", "2", "--master-port", port, "-m", "fomtool.cli",
           "register", "--all", "-w", str(ws.root), "--epochs", "1", "--present", "4",
           "--absent", "2", "--val-present", "2", "--val-absent", "1", "--json"]  # fmt: skip
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert len(lines) == 1  # only rank 0 prints
    out = json.loads(lines[0])
    assert out["ranks"] == 2 and out["fos"] == 3
    assert sorted(i["fo_id"] for i in out["items"]) == ["blue_cup", "red_can_a", "red_can_b"]
    assert bank.registered(ws) == ["blue_cup", "red_can_a", "red_can_b"]
    # eval-seg: images split across the ranks, rank 0 writes the same report as one process
    from fom_world import write_testset

    write_testset(ws, "tiny", images=5)
    port = str(_free_port())
    cmd = [str(torchrun), "--nproc-per-node", "2", "--master-port", port, "-m", "fomtool.cli",
           "eval-seg", "tiny", "-w", str(ws.root), "--overlays", "1", "--json"]  # fmt: skip
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert len(lines) == 1 and json.loads(lines[0])["queries"] == 15
    d = ws.report_dir("eval-seg", "tiny")
    two = (d / "queries_fom.jsonl").read_text(), json.loads((d / "report.json").read_text())
    from fomtool.evaluation.eval_seg import evaluate

    evaluate(ws, "tiny", ["fom", "text"], overlays=1, timing_images=1)
    one = (d / "queries_fom.jsonl").read_text(), json.loads((d / "report.json").read_text())
    assert two[0] == one[0]
    assert two[1]["overall"] == one[1]["overall"]


def test_register_names_memories_that_accept_every_absent_scene(cli, ws, seg, monkeypatch):
    real = reg.validate

    def red_can_a_always_present(seg_, module, pool, fo_id, split, cfg):
        v = real(seg_, module, pool, fo_id, split, cfg)
        return {**v, "fpr": 1.0} if fo_id == "red_can_a" else {**v, "fpr": 0.5}

    monkeypatch.setattr(reg, "validate", red_can_a_always_present)
    monkeypatch.setattr(Segmenter, "from_settings", classmethod(lambda cls, s: seg))
    cfg = RegisterConfig.for_method("fom", **{**FAST, "epochs": 1})
    totals, rows = register(ws, ["red_can_a", "blue_cup"], cfg, segmenter=seg)
    assert totals["accept_every_absent"] == ["red_can_a"]
    assert {r["fo_id"]: r["val_fpr"] for r in rows} == {"red_can_a": 1.0, "blue_cup": 0.5}
    args = ("--epochs", "1", "--present", "8", "--absent", "4", "--val-present", "4",
            "--val-absent", "2", "-w", ws.root)  # fmt: skip
    r = cli("register", "--fo", "red_can_a", "--fo", "blue_cup", *args)
    assert r.exit_code == 0
    (line,) = [x for x in r.stderr.splitlines() if x.startswith("warning:")]
    assert "1 memory accepted every held-out absent scene (red_can_a)" in line
    r = cli("register", "--fo", "red_can_a", "--fo", "blue_cup", "--json", *args)
    assert json.loads(r.stdout)["accept_every_absent"] == ["red_can_a"]
    assert "warning: 1 memory" in r.stderr  # stdout stays one JSON object
    r = cli("register", "--fo", "red_can_a", "--fo", "blue_cup", "-q", *args)
    assert r.exit_code == 0 and "warning" not in r.stderr


def test_register_all_skips_fos_without_cutouts(ws, seg):
    shutil.rmtree(ws.cutouts_dir("blue_cup"))
    cfg = RegisterConfig.for_method("fom", **{**FAST, "epochs": 1})
    totals, rows = register(ws, None, cfg, segmenter=seg)
    assert sorted(r["fo_id"] for r in rows) == ["red_can_a", "red_can_b"]
    assert totals["without_cutouts"] == ["blue_cup"]


def test_locate_uses_the_memory_when_registered(cli, ws, seg, tmp_path):
    from fom_world import cutout

    from fomtool.data.images import write_image

    img = tmp_path / "shot.png"
    write_image(img, cutout((30, 60, 210), None, 40, 40, pad=12)[..., :3])
    r = cli("locate", img, "--fo", "blue_cup", "-w", ws.root, "--json")
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["prompt"] == "card:blue_cup"
    register(ws, ["blue_cup"], RegisterConfig.for_method("fom", **{**FAST, "epochs": 1}),
             segmenter=seg)  # fmt: skip
    r = cli("locate", img, "--fo", "blue_cup", "-w", ws.root, "--json")
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["prompt"] == "memory:fom:memory/blue_cup.safetensors"
    r = cli("locate", img, "--fo", "blue_cup", "--no-memory", "-w", ws.root, "--json")
    assert json.loads(r.stdout)["prompt"] == "card:blue_cup"
