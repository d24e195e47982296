"""Bad input and faults, stage by stage: one line on stderr, the right exit status, no
traceback, and the workspace exactly as it was (nothing written, nothing lost).

Each case names a template workspace, prepares what it needs and returns the command line;
the tree under the case's folder is compared before and after the command."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shlex
import shutil
import signal
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from fom_world import make_world, tiny_checkpoint, write_testset
from policy_fixtures import make_policy_ws, rewrite_meta
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from fomtool.cli import app
from fomtool.data.images import write_image
from fomtool.memory.register import RegisterConfig, register
from fomtool.workspace import Workspace, atomic_dir, atomic_write_json, umask

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
ROOT = os.geteuid() == 0


# ---------------------------------------------------------------------------------------------
# Templates: copied per case, so a case may break its copy at will


@pytest.fixture(scope="module")
def templates(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("templates")
    Workspace.create(base / "blank")
    fo = make_world(base / "fo", tiny_checkpoint(base / "ckpt"))
    cfg = RegisterConfig.for_method(
        "fom", epochs=1, present=2, absent=1, val_present=1, val_absent=1
    )
    register(fo, ["red_can_a", "blue_cup"], cfg)
    write_testset(fo, "tiny", images=2)
    photos = fo.captures_dir("red_can_a")
    photos.mkdir(parents=True)
    for p in sorted((FIXTURES / "photos/red_stripe_can").iterdir())[:2]:
        shutil.copy(p, photos / p.name)
    from fomtool.sim.world import generate_world, write_world

    write_world(Workspace.create(base / "sim"), generate_world(0))
    write_world(Workspace.create(base / "sim_no_arm"), generate_world(0), with_arm=False)
    return {"blank": base / "blank", "fo": fo.root, "sim": base / "sim",
            "sim_no_arm": base / "sim_no_arm", "policy": _policy_template(base / "policy")}


def _policy_template(root: Path) -> Path:
    """Three recorded Collect_Can demonstrations, a tiny dp trained 2 steps on them
    (policies/Collect_Can/dp/run1) and a rollout of 2 episodes (rollouts/.../dp/demo)."""
    from fomtool.policies.train import TrainOptions, train
    from fomtool.rollout.runner import RolloutOptions, run_rollouts

    make_policy_ws(root)
    ws = Workspace.open(root)
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # a shared 2-core machine: two threads spin against each other
    try:
        train(ws, TrainOptions("dp", "Collect_Can", overrides={
            "down_dims": (16, 32, 64), "warmup_steps": 5, "steps": 2, "batch_size": 4}))
        run_rollouts(ws, RolloutOptions("dp", "Collect_Can", episodes=2, time_limit_s=0.2))
    finally:
        torch.set_num_threads(n)
    return root


def _tree(root: Path) -> dict[str, str]:
    """Every entry under root: a file's checksum, "dir", or a link's target (links are not
    followed: what a stage did through one shows at its target, wherever that is in root)."""
    out = {}
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            p = Path(folder) / name
            key = str(p.relative_to(root))
            if p.is_symlink():
                out[key] = f"link -> {os.readlink(p)}"
            else:
                out[key] = hashlib.sha1(p.read_bytes()).hexdigest() if p.is_file() else "dir"
    return dict(sorted(out.items()))


def _read_only(path: Path, on: bool) -> None:
    if ROOT:  # root ignores permission bits; the immutable flag stops it too
        subprocess.run(["chattr", "-R", "+i" if on else "-i", str(path)], check=True)
    else:
        subprocess.run(["chmod", "-R", "a-w" if on else "u+w", str(path)], check=True)


def _toml(ws: Path, text: str) -> None:
    (ws / "fomtool.toml").write_text(text)


def _break_memory(ws: Path, fo: str = "red_can_a", **meta: str) -> None:
    """Rewrite a memory's metadata (and make its tokens NaN with tokens='nan')."""
    path = ws / "memory" / f"{fo}.safetensors"
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        old = f.metadata()
    tensors = load_file(str(path))
    if meta.pop("tokens", None) == "nan":
        tensors["tokens"][0, 0] = float("nan")
    save_file(tensors, str(path), metadata={**old, **meta})


def _coco(ws: Path, edit: Callable[[dict], object]) -> None:
    path = ws / "testsets/tiny/annotations.json"
    data = json.loads(path.read_text())
    path.write_text(json.dumps(edit(data)))


def _set_seg(data: dict, seg: object) -> dict:
    data["annotations"][0]["segmentation"] = seg
    return data


# ---------------------------------------------------------------------------------------------
# Files from someone else, links out of the workspace, resumes that would drop work (issue 32)

RUN = "policies/Collect_Can/dp/run1"
MARKER = "PWNED"  # in the case folder: what a payload that ran would have created


class Payload:
    """What a shared checkpoint can hold: unpickling it (torch.load(weights_only=False), or
    pickle.loads) runs `touch <marker>` before any format check could look at it."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {shlex.quote(self.marker)}",)


def _payload(path: Path, d: Path, bare: bool = False) -> None:
    """A pickle with a payload at `path`, laid out as an older fomtool's file would be."""
    obj = {"format": "fomtool-policy-1", "fo_id": "red_can_a", "module": Payload(d / MARKER)}
    path.parent.mkdir(parents=True, exist_ok=True)
    if bare:
        path.write_bytes(pickle.dumps(obj, protocol=2))
    else:
        torch.save(obj, path)


def _newer_checkpoint(ws: Path) -> None:
    from safetensors import safe_open

    path = ws / RUN / "last.pt"
    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    save_file(load_file(str(path)), str(path), metadata={**meta, "fomtool.version": "99"})


def _link_out(ws: Path, d: Path, inside: str) -> None:
    """Move ws/<inside> (if any) to d/outside and leave a symbolic link to it in its place:
    a folder someone pointed at a shared disk, a home directory."""
    target, link = d / "outside", ws / inside
    if link.exists():
        shutil.move(str(link), str(target))
    else:
        target.mkdir()
        (target / "NOTES.txt").write_text("not the workspace's\n")
    link.parent.mkdir(parents=True, exist_ok=True)
    link.symlink_to(target, target_is_directory=True)


def _cache_key_link(ws: Path, d: Path) -> list[str]:
    """The policy cache's key.json a link out; one episode's cache gone, so train rebuilds
    it and writes the key again."""
    folder = next((ws / "cache/policies/Collect_Can").glob("fsae-*"))
    shutil.move(str(folder / "key.json"), str(d / "key.json"))
    (folder / "key.json").symlink_to(d / "key.json")
    next(folder.glob("episode_000000-*.safetensors")).unlink()
    return [*TRAIN, "--run", "run2", "-w", str(ws)]


def _demos_invalid_or_another_task(ws: Path, d: Path) -> list[str]:
    demos = ws / "demos/Collect_Can"
    rewrite_meta(demos / "episode_000000.mcap", "episode", task="Push_Box")
    cut = demos / "episode_000001.mcap"
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size * 2 // 3])  # truncated in transit
    rewrite_meta(demos / "episode_000002.mcap", "episode", kind="rollout")
    return [*TRAIN, "--run", "run2", "-w", str(ws)]


def _copied_run(ws: Path, d: Path) -> list[str]:
    shutil.copytree(ws / RUN, ws / "policies/Push_Box/dp/run1")
    return ["rollout", "--policy", "dp", "--task", "Push_Box", "--episodes", "1", "-w", str(ws)]


def _one_pixel_cutouts(ws: Path, d: Path) -> list[str]:
    folder = ws / "fos/red_can_a/cutouts"
    index = {"items": [{"file": p.name} for p in sorted(folder.glob("*.png"))]}
    for it in index["items"]:
        write_image(folder / it["file"], np.full((1, 1, 4), 255, np.uint8))
        it["ok"] = True  # marked ok, as an older cutout (or a hand) left it
    (folder / "index.json").write_text(json.dumps(index))
    return ["compose", "--fo", "red_can_a", "--present", "2", "--absent", "0", "-w", str(ws)]


POL = ["rollout", "--policy", "dp", "--task", "Collect_Can", "--episodes", "1", "--time-limit",
       "0.2"]  # fmt: skip
TRAIN = ["train", "--policy", "dp", "--task", "Collect_Can", "--steps", "2", "--set",
         "batch_size=4", "--set", "down_dims=[16,32,64]", "--set", "warmup_steps=5"]  # fmt: skip


# ---------------------------------------------------------------------------------------------
# The table


@dataclass
class Case:
    id: str
    template: str | None  # None: an empty folder; "x" copies templates[x] to <case>/ws
    prepare: Callable[[Path, Path], list[str]]  # (ws, case folder) -> command line
    fragment: str  # in the one stderr line
    code: int = 1
    read_only: bool = False  # the workspace is made read-only after `prepare`
    keeps: str | None = None  # what it may leave behind on purpose (a path under the case)


def ro(id_: str, template: str, args: list[str], fragment: str) -> Case:
    return Case(id_, template, lambda ws, d: [*args, "-w", str(ws)], fragment, read_only=True)


def tr(id_: str, extra: list[str], fragment: str) -> Case:
    """A new tiny dp run on the policy template, with `extra` options."""
    return Case(id_, "policy", lambda ws, d: [*TRAIN, "--run", "r0", *extra, "-w", str(ws)],
                fragment)  # fmt: skip


def _hand_made_testset(ws: Path, d: Path) -> list[str]:
    (ws / "testsets/mine").mkdir(parents=True)
    (ws / "testsets/mine/NOTES.txt").write_text("annotated by hand, 3 days")
    return ["sim", "testset", "mine", "--images", "1", "-w", str(ws)]


def _rgb_cutout(ws: Path, d: Path) -> list[str]:
    folder = ws / "fos/red_can_a/cutouts"
    for p in folder.glob("*.png"):
        write_image(p, np.full((40, 30, 3), 200, np.uint8))  # no alpha channel
    return ["compose", "--fo", "red_can_a", "--present", "2", "--absent", "0", "-w", str(ws)]


def _unreadable_memory(ws: Path, d: Path) -> list[str]:
    (ws / "memory/red_can_a.safetensors").write_bytes(b"garbage")
    return ["memory", "list", "-w", str(ws)]


LOC = ["locate", str(FIXTURES / "backgrounds/0000.jpg")]
REG = ["register", "--fo", "red_can_a", "--epochs", "1", "--present", "2", "--absent", "1",
       "--val-present", "1", "--val-absent", "1"]  # fmt: skip
ROLL = ["rollout", "--policy", "dp", "--task", "Collect_Can", "--episodes", "1"]
REC = ["record-demo", "--task", "Collect_Can", "--active", "red_can_1", "--passive", "basket",
       "--robot", "sim"]
CASES = [
    # 1. OS errors: one line naming the path and the cause
    Case("init-under-a-file", None, lambda ws, d: ["init", str(d / "FILE/ws")], "a file"),
    Case("init-a-file", None, lambda ws, d: ["init", str(d / "FILE")], "it is a file"),
    Case("settings-a-folder", "blank",
         lambda ws, d: (os.remove(ws / "fomtool.toml"), os.mkdir(ws / "fomtool.toml"),
                        ["memory", "list", "-w", str(ws)])[-1], "is a folder"),
    Case("sim-world-in-a-file", None, lambda ws, d: ["sim", "world", "-w", str(d / "FILE")],
         "it is a file"),
    Case("workspace-a-file", None, lambda ws, d: ["memory", "list", "-w", str(d / "FILE")],
         "is a file, not a folder"),
    Case("init-read-only", "blank", lambda ws, d: ["init", str(ws / "new")], "read-only",
         read_only=True),
    ro("capture-read-only", "fo", ["capture", "--fo", "red_can_a", "--camera",
                                   str(FIXTURES / "photos/red_stripe_can"), "--count", "1"],
       "cannot be written"),
    ro("cutout-read-only", "fo", ["cutout", "--fo", "red_can_a", "--method", "classic"],
       "read-only"),
    ro("compose-read-only", "fo", ["compose", "--fo", "red_can_a", "--present", "1"],
       "read-only"),
    ro("register-read-only", "fo", REG, "memory bank"),
    ro("locate-read-only", "fo", [*LOC, "--phrase", "red can"], "--out"),
    ro("eval-seg-read-only", "fo", ["eval-seg", "tiny"], "report folder"),
    ro("sim-world-read-only", "sim", ["sim", "world"], "read-only"),
    ro("record-demo-read-only", "sim", ["record-demo", "--task", "Collect_Can", "--active",
                                        "red_can_1", "--passive", "basket"], "demos folder"),
    ro("memory-rm-read-only", "fo", ["memory", "rm", "red_can_a"], "read-only"),
    # 2. parsers
    Case("settings-not-utf8", "blank",
         lambda ws, d: ((ws / "fomtool.toml").write_bytes(b"\xff\xfe[capture]\n"),
                        ["memory", "list", "-w", str(ws)])[-1], "not UTF-8"),
    Case("memory-metadata-not-json", "fo",
         lambda ws, d: (_break_memory(ws, config="{not json"),
                        ["memory", "show", "red_can_a", "-w", str(ws)])[-1],
         "unreadable metadata"),
    Case("memory-list-flags-unreadable", "fo", _unreadable_memory, "1 of 2 memory files"),
    Case("eval-seg-rle-wrong-size", "fo",
         lambda ws, d: (_coco(ws, lambda c: _set_seg(c, {"size": [9, 9], "counts": [81]})),
                        ["eval-seg", "tiny", "-w", str(ws)])[-1], "RLE of size 9x9"),
    Case("eval-seg-rle-malformed", "fo",
         lambda ws, d: (_coco(ws, lambda c: _set_seg(c, {"size": [64, 64], "counts": "zz!"})),
                        ["eval-seg", "tiny", "-w", str(ws)])[-1], "malformed RLE"),
    Case("eval-seg-coco-a-list", "fo",
         lambda ws, d: (_coco(ws, lambda c: [c]), ["eval-seg", "tiny", "-w", str(ws)])[-1],
         "expected a JSON object"),
    Case("locate-out-txt", "fo", lambda ws, d: [*LOC, "--phrase", "red can", "--out",
                                                str(d / "o.txt"), "-w", str(ws)], ".txt"),
    Case("locate-out-no-suffix", "fo", lambda ws, d: [*LOC, "--phrase", "red can", "--out",
                                                      str(d / "o"), "-w", str(ws)], "no suffix"),
    Case("locate-out-folder", "fo", lambda ws, d: [*LOC, "--phrase", "red can", "--out",
                                                   str(ws), "-w", str(ws)], "is a folder"),
    # 3. numbers
    Case("register-lr-nan", "fo", lambda ws, d: [*REG, "--lr", "nan", "-w", str(ws)],
         "--lr must be a finite number"),
    Case("register-weight-decay-inf", "fo",
         lambda ws, d: [*REG, "--weight-decay", "inf", "-w", str(ws)],
         "--weight-decay must be a finite number"),
    Case("register-diverges", "fo",
         lambda ws, d: [*REG, "--lr", "1e9", "--epochs", "3", "-q", "-w", str(ws)],
         "training diverged", keeps="ws/memory"),  # the last good epoch's state
    Case("register-present-huge", "fo",
         lambda ws, d: [*REG[:5], "--present", "1000000000000", "-w", str(ws)],
         "--present must be <= 100000"),
    Case("compose-present-huge", "fo",
         lambda ws, d: ["compose", "--fo", "red_can_a", "--present", "1000000000000", "-w",
                        str(ws)], "more than the 100000"),
    Case("compose-present-2-63", "fo",
         lambda ws, d: ["compose", "--fo", "red_can_a", "--present", str(2**63), "-w",
                        str(ws)], "more than the 100000"),
    Case("settings-blur-negative", "blank",
         lambda ws, d: (_toml(ws, "[capture]\nblur_threshold = -5.0\n"),
                        ["memory", "list", "-w", str(ws)])[-1], "capture.blur_threshold"),
    Case("settings-count-negative", "blank",
         lambda ws, d: (_toml(ws, "[capture]\ncount = -5\n"),
                        ["memory", "list", "-w", str(ws)])[-1], "capture.count must be >= 1"),
    Case("settings-image-size-negative", "blank",
         lambda ws, d: (_toml(ws, "[segmenter]\nimage_size = -14\n"),
                        ["memory", "list", "-w", str(ws)])[-1], "segmenter.image_size must be"),
    # 4. silent success and data loss
    Case("sim-testset-hand-made", "sim", _hand_made_testset, "not made by `fomtool sim testset`"),
    Case("capture-camera-empty", "fo",
         lambda ws, d: ["capture", "--fo", "red_can_a", "--camera", "", "-w", str(ws)],
         "--camera is empty"),
    Case("compose-cutout-without-alpha", "fo", _rgb_cutout, "has no alpha channel"),
    Case("record-demo-too-many-distractors", "sim",
         lambda ws, d: ["record-demo", "--task", "Collect_Can", "--active", "red_can_1",
                        "--passive", "basket", "--distractors", "100", "-w", str(ws)],
         "--distractors 100"),
    Case("rollout-action-steps-beyond-the-horizon", "policy",
         lambda ws, d: [*POL, "--action-steps", "99", "-w", str(ws)], "--action-steps 99"),
    Case("rollout-step-without-its-checkpoint", "policy",
         lambda ws, d: [*POL, "--step", "777", "-w", str(ws)], "--step 777"),
    Case("rollout-action-steps-zero-for-dp", "policy",
         lambda ws, d: [*POL, "--action-steps", "0", "-w", str(ws)], "takes 1 to"),
    Case("rollout-ensemble-coeff-for-dp", "policy",
         lambda ws, d: [*POL, "--ensemble-coeff", "0.1", "-w", str(ws)],
         "only ACT's temporal ensemble"),
    Case("record-demo-noise-negative", "sim",
         lambda ws, d: [*REC, "--noise", "-0.1", "-w", str(ws)], "--noise -0.1"),
    Case("record-demo-noise-too-large", "sim",
         lambda ws, d: [*REC, "--noise", "2", "-w", str(ws)], "between 0 and 0.5"),
    Case("record-demo-noise-nan", "sim",
         lambda ws, d: [*REC, "--noise", "nan", "-w", str(ws)], "--noise nan"),
    Case("record-demo-noise-on-the-real-arm", "sim",
         lambda ws, d: [*REC[:-1], "piper", "--noise", "0.02", "-w", str(ws)],
         "--noise needs --robot sim"),
    Case("record-demo-pauses-negative", "sim",
         lambda ws, d: [*REC, "--pauses", "-1", "-w", str(ws)], "--pauses -1"),
    Case("record-demo-pauses-nan", "sim",
         lambda ws, d: [*REC, "--pauses", "nan", "-w", str(ws)], "between 0 and 10"),
    Case("record-demo-pauses-on-the-real-arm", "sim",
         lambda ws, d: [*REC[:-1], "piper", "--pauses", "3", "-w", str(ws)],
         "--pauses needs --robot sim"),
    Case("record-demo-beside-more-than-the-world-has", "sim",
         lambda ws, d: [*REC, "--distractors", "2", "--beside", "99", "-w", str(ws)],
         "--distractors 2 with --beside 99"),
    Case("record-demo-beside-on-the-real-arm", "sim",
         lambda ws, d: [*REC[:-1], "piper", "--beside", "2", "-w", str(ws)],
         "--beside needs --robot sim"),
    # issue 36: demos export | show | viewer
    Case("demos-export-out-not-empty", "policy",
         lambda ws, d: ((d / "out").mkdir(), (d / "out/KEEP.txt").write_text("mine\n"),
                        ["demos", "export", "Collect_Can", "--out", str(d / "out"), "-w",
                         str(ws)])[-1], "exists and is not empty"),
    Case("demos-export-format-unknown", "policy",
         lambda ws, d: ["demos", "export", "Collect_Can", "--format", "rlds", "--out",
                        str(d / "out"), "-w", str(ws)], "--format 'rlds'"),
    Case("demos-export-codec-unknown", "policy",
         lambda ws, d: ["demos", "export", "Collect_Can", "--codec", "vp9", "--out",
                        str(d / "out"), "-w", str(ws)], "--codec 'vp9'"),
    Case("demos-export-no-such-task", "policy",
         lambda ws, d: ["demos", "export", "Push_Box", "--out", str(d / "out"), "-w", str(ws)],
         "no demonstrations 'Push_Box'"),
    Case("demos-export-masks-of-a-recording-without", "policy",
         lambda ws, d: (rewrite_meta(ws / "demos/Collect_Can/episode_000000.mcap", "episode",
                                     drop="/sim/masks/"),
                        ["demos", "export", "Collect_Can", "--with-masks", "--out",
                         str(d / "out"), "-w", str(ws)])[-1], "has no FO masks"),
    Case("demos-show-no-such-episode", "policy",
         lambda ws, d: ["demos", "show", "Collect_Can/7", "--out", str(d / "s.png"), "-w",
                        str(ws)], "no episode 'Collect_Can/7'"),
    Case("demos-show-not-a-png", "policy",
         lambda ws, d: ["demos", "show", "Collect_Can/0", "--out", str(d / "s.jpg"), "-w",
                        str(ws)], "give a .png"),
    Case("demos-show-not-an-episode", "policy",
         lambda ws, d: ((d / "x.mcap").write_bytes(b"garbage"),
                        ["demos", "show", str(d / "x.mcap"), "--out", str(d / "s.png"), "-w",
                         str(ws)])[-1], "not a readable MCAP file"),
    Case("demos-viewer-out-a-file", None,
         lambda ws, d: ["demos", "viewer", "--out", str(d / "FILE")], "is a file"),
    Case("locate-memory-nan", "fo",
         lambda ws, d: (_break_memory(ws, tokens="nan"),
                        [*LOC, "--fo", "red_can_a", "-w", str(ws)])[-1], "NaN"),
    Case("locate-memory-unknown-format", "fo",
         lambda ws, d: (_break_memory(ws, format="fomtool-memory-9"),
                        [*LOC, "--fo", "red_can_a", "-w", str(ws)])[-1], "memory format"),
    Case("locate-no-memory-without-fo", "fo",
         lambda ws, d: [*LOC, "--phrase", "red can", "--no-memory", "-w", str(ws)],
         "--no-memory goes with --fo"),
    Case("init-twice", None, lambda ws, d: ["init", str(d / "A"), "-w", str(d / "B")],
         "give the workspace once"),
    # 8.
    Case("can-channel-empty", "sim",
         lambda ws, d: (_toml(ws, '[robot]\ncan_channel = ""\n'),
                        ["record-demo", "--task", "Collect_Can", "--active", "red_can_1",
                         "--passive", "basket", "--robot", "piper", "-w", str(ws)])[-1],
         "robot.can_channel"),
    Case("record-demo-world-without-arm", "sim_no_arm",
         lambda ws, d: ["record-demo", "--task", "Collect_Can", "--active", "red_can_1",
                        "--passive", "basket", "-w", str(ws)], "has no arm"),
    # 16. rollout (the cases that need a trained run are in tests/test_rollout.py)
    Case("rollout-no-world", "blank", lambda ws, d: [*ROLL, "-w", str(ws)], "no simulated world"),
    Case("rollout-no-trained-run", "sim", lambda ws, d: [*ROLL, "-w", str(ws)], "no trained run"),
    Case("rollout-wrong-category", "sim",
         lambda ws, d: [*ROLL, "--active", "pink_cup_1", "-w", str(ws)], "needs a can"),
    Case("rollout-unknown-setting", "sim",
         lambda ws, d: [*ROLL, "--setting", "crowded", "-w", str(ws)], "unknown setting"),
    Case("rollout-unknown-fo", "sim",
         lambda ws, d: [*ROLL, "--passive", "bucket", "-w", str(ws)], "not in the simulated world"),
    # 32.1 no pickle from a file: a payload never runs, whichever stage meets it first
    Case("rollout-checkpoint-pickle-payload", "policy",
         lambda ws, d: (_payload(ws / RUN / "last.pt", d), [*POL, "-w", str(ws)])[-1],
         "refused, an old pickle that would import posix.system"),
    Case("train-resume-checkpoint-pickle-payload", "policy",
         lambda ws, d: (_payload(ws / RUN / "last.pt", d),
                        ["train", "--policy", "dp", "--task", "Collect_Can", "--resume", "-w",
                         str(ws)])[-1], "refused, an old pickle"),
    Case("rollout-run-bare-pickle-payload", "policy",
         lambda ws, d: (_payload(ws / RUN / "last.pt", d, bare=True),
                        [*POL, "--run", "run1", "-w", str(ws)])[-1], "posix.system"),
    Case("register-resume-state-pickle-payload", "fo",
         lambda ws, d: (_payload(ws / "memory/.train/fom/red_can_a/state.pt", d, bare=True),
                        [*REG, "--resume", "-w", str(ws)])[-1], "state.pt: refused"),
    Case("rollout-checkpoint-a-memory-file", "policy",
         lambda ws, d: (shutil.copy(ws / "memory/red_can_1.safetensors", ws / RUN / "last.pt"),
                        [*POL, "-w", str(ws)])[-1], "a safetensors file without fomtool's kind"),
    Case("rollout-checkpoint-newer-version", "policy",
         lambda ws, d: (_newer_checkpoint(ws), [*POL, "-w", str(ws)])[-1],
         "version 99, newer than this fomtool reads"),
    Case("rollout-checkpoint-garbage", "policy",
         lambda ws, d: ((ws / RUN / "last.pt").write_bytes(b"not a checkpoint\n"),
                        [*POL, "-w", str(ws)])[-1], "neither safetensors nor"),
    # 32.2 a resume never deletes finished work
    Case("rollout-resume-fewer-episodes", "policy",
         lambda ws, d: [*POL, "--resume", "-w", str(ws)],
         "holds 2 finished episodes, 1 of them beyond --episodes 1"),
    Case("train-resume-fewer-steps", "policy",
         lambda ws, d: ["train", "--policy", "dp", "--task", "Collect_Can", "--resume", "--steps",
                        "1", "-w", str(ws)], "is at step 2: --steps 1 would end it"),
    # 32.3 nothing written, replaced or deleted through a link out of the workspace
    Case("compose-output-a-link-out", "fo",
         lambda ws, d: (_link_out(ws, d, "scenes/red_can_a"),
                        ["compose", "--fo", "red_can_a", "--present", "2", "--absent", "0", "-w",
                         str(ws)])[-1], "scenes/red_can_a is a symbolic link to"),
    Case("cutout-output-a-link-out", "fo",
         lambda ws, d: (_link_out(ws, d, "fos/red_can_a/cutouts"),
                        ["cutout", "--fo", "red_can_a", "--method", "classic", "-w",
                         str(ws)])[-1], "cutouts is a symbolic link to"),
    Case("eval-seg-report-a-link-out", "fo",
         lambda ws, d: (_link_out(ws, d, "reports/eval-seg/tiny"),
                        ["eval-seg", "tiny", "-w", str(ws)])[-1], "outside the workspace"),
    Case("rollout-resume-folder-a-link-out", "policy",
         lambda ws, d: (_link_out(ws, d, "rollouts/Collect_Can/dp/demo"),
                        [*POL, "--episodes", "2", "--resume", "-w", str(ws)])[-1],
         "demo is a symbolic link to"),
    Case("train-cache-key-a-link-out", "policy", _cache_key_link, "key.json is a symbolic link"),
    Case("memory-rm-through-a-link-out", "fo",
         lambda ws, d: (_link_out(ws, d, "memory"), ["memory", "rm", "red_can_a", "-w",
                                                     str(ws)])[-1], "memory is a symbolic link"),
    Case("demos-prune-through-a-link-out", "policy",
         lambda ws, d: (_link_out(ws, d, "demos/Collect_Can"),
                        ["demos", "validate", "Collect_Can", "--prune", "-w", str(ws)])[-1],
         "Collect_Can is a symbolic link"),
    Case("rollout-run-a-path", "policy",
         lambda ws, d: [*POL, "--run", "../../Collect_Can/dp/run1", "-w", str(ws)],
         "invalid run name"),
    Case("eval-seg-image-outside-the-test-set", "fo",
         lambda ws, d: (_coco(ws, lambda c: (c["images"][0].update(file_name="../../../fomtool"
                                                                   ".toml"), c)[1]),
                        ["eval-seg", "tiny", "-w", str(ws)])[-1], "outside the test set"),
    Case("eval-seg-image-an-absolute-path", "fo",
         lambda ws, d: (_coco(ws, lambda c: (c["images"][1].update(file_name=str(d / "FILE")),
                                             c)[1]),
                        ["eval-seg", "tiny", "-w", str(ws)])[-1], "outside the test set"),
    # 32.4 inputs checked where they enter
    Case("train-every-demo-invalid-or-another-task", "policy", _demos_invalid_or_another_task,
         "all 3 demonstrations of Collect_Can are left out"),
    Case("rollout-run-of-another-task", "policy", _copied_run,
         "is a dp run on Collect_Can, not dp on Push_Box"),
    Case("init-empty-name", None, lambda ws, d: ["init", ""], "the folder name is empty"),
    Case("compose-cutouts-of-one-pixel", "fo", _one_pixel_cutouts, "is 1x1 px"),
    # 32.5 the smaller ones
    tr("train-batch-size-0", ["--set", "batch_size=0"], "setting batch_size must be > 0, got 0"),
    tr("train-lr-negative-by-set", ["--set", "lr=-1"], "setting lr must be > 0"),
    tr("train-gripper-unknown", ["--set", "gripper=wide"],
       "gripper must be one of width, binary, got 'wide'"),
    tr("train-device-absent-gpu", ["--device", "cuda:99"], "--device cuda:99"),
    tr("train-device-unknown", ["--device", "tpu"], "use auto, cpu, cuda or cuda:N"),
    *([tr("train-device-cuda-without-cuda", ["--device", "cuda"], "CUDA is not available")]
      if not torch.cuda.is_available() else []),
    Case("settings-image-size-14", "blank",
         lambda ws, d: (_toml(ws, "[segmenter]\nimage_size = 14\n"),
                        ["memory", "list", "-w", str(ws)])[-1],
         "a multiple of 14 from 28 to 1008, got 14"),
    Case("settings-image-size-huge", "blank",
         lambda ws, d: (_toml(ws, "[segmenter]\nimage_size = 14000\n"),
                        ["memory", "list", "-w", str(ws)])[-1], "from 28 to 1008, got 14000"),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line(case: Case, templates, tmp_path, monkeypatch):
    monkeypatch.delenv("FOMTOOL_WORKSPACE", raising=False)
    monkeypatch.delenv("FOMTOOL_DEBUG", raising=False)
    d = tmp_path / "case"
    d.mkdir()
    monkeypatch.chdir(d)  # what a stage wrote to "." shows in the tree too (init '')
    (d / "FILE").write_text("a file, not a folder\n")
    ws = d / "ws"
    if case.template:
        shutil.copytree(templates[case.template], ws, symlinks=True)
    args = case.prepare(ws, d)
    before = _tree(d)
    if case.read_only:
        _read_only(ws, True)
    try:
        r = CliRunner().invoke(app, args, catch_exceptions=False)
    finally:
        if case.read_only:
            _read_only(ws, False)
    assert r.exit_code == case.code, (r.stdout[-2000:], r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fomtool: error: "), r.stderr
    assert case.fragment in lines[0], lines[0]
    assert "Traceback" not in r.stderr + r.stdout
    assert not (d / MARKER).exists(), "a pickle's payload ran"
    after = _tree(d)
    if case.keeps:
        after = {k: v for k, v in after.items() if not k.startswith(case.keeps)}
        before = {k: v for k, v in before.items() if not k.startswith(case.keeps)}
    assert after == before  # nothing written, nothing lost


def test_the_table_covers_each_kind():
    assert len(CASES) >= 70 and len({c.id for c in CASES}) == len(CASES)


def _ws(templates, name: str, tmp_path: Path) -> Path:
    ws = tmp_path / "ws"
    shutil.copytree(templates[name], ws, symlinks=True)
    return ws


def _cli(*args: object):
    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


# ---------------------------------------------------------------------------------------------
# What the table cannot say in one row


def test_unexpected_error_is_one_line_and_debug_shows_it(templates, tmp_path, monkeypatch):
    from fomtool.memory import bank

    def boom(*a, **k):
        raise RuntimeError("boom\n  at a second line")

    monkeypatch.setattr(bank, "scan_bank", boom)
    monkeypatch.delenv("FOMTOOL_DEBUG", raising=False)
    r = _cli("memory", "list", "-w", templates["blank"])
    assert r.exit_code == 1
    assert r.stderr == ("fomtool: error: unexpected RuntimeError: boom"
                        " (run with FOMTOOL_DEBUG=1 for the traceback)\n")  # fmt: skip
    monkeypatch.setenv("FOMTOOL_DEBUG", "1")
    with pytest.raises(RuntimeError, match="boom"):
        _cli("memory", "list", "-w", templates["blank"])


def test_settings_take_what_the_flags_take(tmp_path):
    ws = Workspace.create(tmp_path / "ws")
    _toml(ws.root, "[capture]\nfps = 29.97\n[cameras]\nfps = 15\n")
    s = Workspace.open(ws.root).settings
    assert s["capture"]["fps"] == 29.97 and s["cameras"]["fps"] == 15


def test_polygon_segmentations_are_decoded(templates, tmp_path):
    """CVAT exports polygons: eval-seg scores them like the same masks as RLE."""
    import cv2

    from fomtool.data import coco
    from fomtool.evaluation.eval_seg import evaluate

    ws = _ws(templates, "fo", tmp_path)
    rle_report = evaluate(Workspace.open(ws), "tiny", overlays=0, timing_images=1)
    rle_masks = {a["id"]: a["segmentation"] for a in
                 json.loads((ws / "testsets/tiny/annotations.json").read_text())["annotations"]}

    def to_polygons(data: dict) -> dict:
        for a in data["annotations"]:
            mask = coco.decode_mask(a["segmentation"]).astype(np.uint8)
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            a["segmentation"] = [c.reshape(-1).astype(float).tolist() for c in contours
                                 if len(c) >= 3]  # fmt: skip
        return data

    _coco(ws, to_polygons)
    data = json.loads((ws / "testsets/tiny/annotations.json").read_text())
    inter = union = 0
    for a in data["annotations"]:
        im = next(i for i in data["images"] if i["id"] == a["image_id"])
        poly = coco.decode_mask(a["segmentation"], (im["height"], im["width"]))
        gt = coco.decode_mask(rle_masks[a["id"]])
        inter, union = inter + (poly & gt).sum(), union + (poly | gt).sum()
    # contours through the border pixels' centres: the same shapes, less half a pixel
    assert inter / union > 0.6, inter / union
    poly = evaluate(Workspace.open(ws), "tiny", overlays=0, timing_images=1)
    for m in ("fom", "text"):
        a, b = rle_report["overall"][m], poly["overall"][m]
        assert a["queries"] == b["queries"] and a["present_queries"] == b["present_queries"]


def test_sim_world_rerun_keeps_a_phrase_the_user_set(templates, tmp_path):
    ws = _ws(templates, "sim", tmp_path)
    card = ws / "fos/red_can_1/fo.json"
    data = json.loads(card.read_text())
    data["phrase"] = "my red can"
    card.write_text(json.dumps(data))
    r = _cli("sim", "world", "--json", "-w", ws)
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["phrases_kept"] == ["red_can_1"]
    assert json.loads(card.read_text())["phrase"] == "my red can"


def _term_on_call(monkeypatch, module, name: str, at: int) -> None:
    """Make module.name send this process SIGTERM on its `at`-th call (1-based)."""
    real = getattr(module, name)
    calls = []

    def wrapped(*a, **k):
        out = real(*a, **k)
        calls.append(1)
        if len(calls) == at:
            os.kill(os.getpid(), signal.SIGTERM)
        return out

    monkeypatch.setattr(module, name, wrapped)


def test_sigterm_in_capture_keeps_meta_in_step(templates, tmp_path, monkeypatch):
    from fomtool.data import capture

    ws = _ws(templates, "fo", tmp_path)
    _term_on_call(monkeypatch, capture, "write_image", 2)
    r = _cli("capture", "--fo", "blue_cup", "--camera", FIXTURES / "photos/blue_star_box",
             "--count", "5", "--blur-threshold", "0", "-w", ws)  # fmt: skip
    assert r.exit_code == 143 and r.stderr.strip().endswith("fomtool: terminated"), r.stderr
    folder = ws / "fos/blue_cup/captures"
    meta = json.loads((folder / "meta.json").read_text())
    on_disk = sorted(p.name for p in folder.glob("*.jpg"))
    assert on_disk == ["0000.jpg", "0001.jpg"]
    assert [f["file"] for run in meta["runs"] for f in run["frames"]] == on_disk
    assert meta["runs"][-1]["status"] == "interrupted"


@pytest.mark.parametrize("stage", ["compose", "cutout"])
def test_sigterm_leaves_no_temporary_and_the_old_output(stage, templates, tmp_path, monkeypatch):
    from fomtool.data import compose, cutout

    ws = _ws(templates, "fo", tmp_path)
    if stage == "compose":
        args = ["compose", "--fo", "red_can_a", "--present", "4", "--absent", "0"]
        _term_on_call(monkeypatch, compose, "encode_image", 2)
        out = ws / "scenes/red_can_a"
    else:
        args = ["cutout", "--fo", "red_can_a", "--method", "classic"]
        _term_on_call(monkeypatch, cutout, "read_image", 1)
        out = ws / "fos/red_can_a/cutouts"
    before = _tree(out.parent)
    r = _cli(*args, "-q", "-w", ws)
    assert r.exit_code == 143 and r.stderr == "fomtool: terminated\n", r.stderr
    assert _tree(out.parent) == before


def test_a_killed_runs_temporaries_are_removed_by_the_next(templates, tmp_path):
    ws = _ws(templates, "fo", tmp_path)
    scenes = ws / "scenes"
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = [scenes / f".red_can_a.{dead.pid}.abcd.tmp", scenes / ".red_can_a.k3j2l1.tmp"]
    live = scenes / f".red_can_a.{os.getpid()}.efgh.tmp"  # a run in progress: not touched
    for p in [*stale, live]:
        (p / "images").mkdir(parents=True)
    other = scenes / f".blue_cup.{dead.pid}.abcd.tmp"  # another FO's: its own run cleans it
    other.mkdir()
    r = _cli("compose", "--fo", "red_can_a", "--present", "2", "--absent", "0", "-q", "-w", ws)
    assert r.exit_code == 0, r.stderr
    assert not any(p.exists() for p in stale)
    assert live.is_dir() and other.is_dir()
    assert (scenes / "red_can_a/annotations.json").is_file()


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_atomic_writes_honour_the_umask(mask, tmp_path):
    from fomtool.workspace import atomic_write_text

    old = os.umask(mask)
    try:
        assert umask() == mask
        f = atomic_write_text(tmp_path / "a.txt", "x")
        with atomic_dir(tmp_path / "d") as d:
            (d / "x").write_text("x")
        atomic_write_json(tmp_path / "d" / "y.json", {})
    finally:
        os.umask(old)
    assert f.stat().st_mode & 0o777 == 0o666 & ~mask
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o777 & ~mask
    assert (tmp_path / "d/y.json").stat().st_mode & 0o777 == 0o666 & ~mask


# ---------------------------------------------------------------------------------------------
# Issue 32, what the table cannot say in one row: successes, and runs in several steps


def _full_disk_at(monkeypatch, fragment: str) -> list[str]:
    """os.fsync fails with ENOSPC, as on a full disk, for the next file whose name holds
    `fragment` (once); returns the names it failed, for the test to check."""
    import errno

    real, failed = os.fsync, []

    def fsync(fd: int) -> None:
        name = os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
        if fragment in name and not failed:
            failed.append(name)
            raise OSError(errno.ENOSPC, "No space left on device")
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return failed


@pytest.mark.parametrize("at", [".last.pt.", ".step_0000001.pt."],
                         ids=["last.pt", "the first checkpoint"])  # fmt: skip
def test_a_full_disk_names_the_file_and_the_run_goes_on(at, templates, tmp_path, monkeypatch):
    ws = _ws(templates, "policy", tmp_path)
    args = [*TRAIN, "--run", "full", "--checkpoint-every", "1", "--log-every", "1", "-q",
            "-w", ws]  # fmt: skip
    failed = _full_disk_at(monkeypatch, at)
    r = _cli(*args)
    assert failed and r.exit_code == 1, r.stderr
    name = "last.pt" if at == ".last.pt." else "checkpoints/step_0000001.pt"
    assert r.stderr == (f"fomtool: error: {ws / RUN.replace('run1', 'full') / name}: No space "
                        "left on device (the disk is full)\n")  # fmt: skip
    run = ws / "policies/Collect_Can/dp/full"
    assert not list(run.rglob("*.tmp"))  # the temporary of the failed write is gone
    monkeypatch.undo()
    # with a checkpoint on disk the run resumes from it; without one a new run starts over
    resume = [*TRAIN[:5], "--run", "full", "--resume", "--log-every", "1", "-q", "-w", ws]
    again = _cli(*resume) if at == ".last.pt." else _cli(*args)
    assert again.exit_code == 0, again.stderr
    from fomtool.policies.checkpoints import load_checkpoint
    from fomtool.policies.train import read_log

    assert load_checkpoint(run / "last.pt")["step"] == 2
    assert [row["step"] for row in read_log(run / "train_log.jsonl")] == [1, 2]


def test_a_full_disk_in_a_rollout_names_the_episode_and_resume_goes_on(templates, tmp_path,
                                                                        monkeypatch):  # fmt: skip
    ws = _ws(templates, "policy", tmp_path)
    args = [*POL, "--episodes", "2", "--setting", "distractors", "-q", "-w", ws]
    failed = _full_disk_at(monkeypatch, "episode_000001.mcap.partial")
    r = _cli(*args)
    assert failed and r.exit_code == 1
    folder = ws / "rollouts/Collect_Can/dp/distractors"
    assert r.stderr == (f"fomtool: error: {folder / 'episode_000001.mcap.partial'}: No space "
                        "left on device (the disk is full)\n")  # fmt: skip
    assert json.loads((folder / "summary.json").read_text())["n"] == 1
    monkeypatch.undo()
    again = _cli(*args, "--resume", "--json")
    assert again.exit_code == 0, again.stderr
    out = json.loads(again.stdout)
    assert out["n"] == 2 and out["complete"] and [e["index"] for e in out["episodes"]] == [0, 1]
    assert sorted(p.name for p in folder.glob("episode_*.mcap*")) == [
        "episode_000000.mcap", "episode_000001.mcap"]  # fmt: skip


def test_train_leaves_out_invalid_and_other_task_demos_and_says_so(templates, tmp_path,
                                                                    caplog):  # fmt: skip
    ws = _ws(templates, "policy", tmp_path)
    demos = ws / "demos/Collect_Can"
    rewrite_meta(demos / "episode_000000.mcap", "episode", task="Push_Box")
    cut = demos / "episode_000001.mcap"
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size * 2 // 3])
    r = _cli(*TRAIN, "--run", "screened", "--json", "-w", ws)
    assert r.exit_code == 0, r.stderr
    warnings = [rec.getMessage() for rec in caplog.records if "left out" in rec.getMessage()]
    assert len(warnings) == 2, warnings
    assert "episode_000000.mcap left out: recorded for Push_Box, not Collect_Can" in warnings[0]
    assert "episode_000001.mcap left out: invalid: incomplete" in warnings[1]
    out = json.loads(r.stdout)
    assert sorted(out["left_out"]) == ["episode_000000.mcap", "episode_000001.mcap"]
    assert out["train_episodes"] + out["val_episodes"] == 1
    meta = json.loads((ws / "policies/Collect_Can/dp/screened/policy.json").read_text())
    assert meta["episodes"] == ["episode_000002.mcap"]


def test_a_resume_counts_a_finished_episode_the_summary_missed(templates, tmp_path):
    """Killed between an episode's file and the summary's line for it: the file is finished
    work, counted on --resume, not deleted and run again."""
    ws = _ws(templates, "policy", tmp_path)
    folder = ws / "rollouts/Collect_Can/dp/demo"
    summary = json.loads((folder / "summary.json").read_text())
    row = summary["episodes"].pop()
    (folder / "summary.json").write_text(json.dumps(summary))
    before = (folder / "episode_000001.mcap").read_bytes()
    r = _cli(*POL, "--episodes", "2", "--resume", "--json", "-q", "-w", ws)
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["n"] == 2 and out["episodes"][1] == row
    assert (folder / "episode_000001.mcap").read_bytes() == before


def test_an_old_pickle_checkpoint_is_converted_once_and_rolls_out(templates, tmp_path,
                                                                   caplog):  # fmt: skip
    from fomtool.policies.checkpoints import OLD_FORMAT, load_checkpoint

    ws = _ws(templates, "policy", tmp_path)
    last = ws / RUN / "last.pt"
    torch.save({"format": OLD_FORMAT, **load_checkpoint(last)}, last)  # as fomtool wrote it
    assert last.read_bytes()[:2] == b"PK"
    args = [*POL, "--setting", "similar", "-q", "-w", ws]
    r = _cli(*args)
    assert r.exit_code == 0, r.stderr
    assert "converted the old pickle fomtool policy checkpoint" in caplog.text
    assert last.read_bytes()[8:9] == b"{"  # safetensors from now on
    caplog.clear()
    r = _cli(*args[:-3], "--setting", "distractors", "-q", "-w", ws)
    assert r.exit_code == 0 and "converted" not in caplog.text, r.stderr


def test_a_swap_left_pointing_out_of_the_workspace_is_not_followed(templates, tmp_path):
    """An older fomtool's replace of a linked output folder left `.<name>.old` a link to
    the link's target; every later run failed ("Cannot call rmtree on a symbolic link") and
    left its temporary. Now the link itself is removed; what it points at is not touched."""
    ws = _ws(templates, "fo", tmp_path)
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "precious.txt").write_text("keep me\n")
    (ws / "scenes").mkdir(exist_ok=True)
    (ws / "scenes/.red_can_a.old").symlink_to(outside, target_is_directory=True)
    for _ in range(2):
        r = _cli("compose", "--fo", "red_can_a", "--present", "2", "--absent", "0", "-q",
                 "-w", ws)  # fmt: skip
        assert r.exit_code == 0, r.stderr
    assert (outside / "precious.txt").read_text() == "keep me\n"
    assert sorted(p.name for p in (ws / "scenes").iterdir()) == ["red_can_a"]


def test_a_link_inside_the_workspace_is_fine(templates, tmp_path):
    ws = _ws(templates, "fo", tmp_path)
    (ws / "elsewhere").mkdir()
    (ws / "scenes").mkdir(exist_ok=True)
    (ws / "scenes/red_can_a").symlink_to(ws / "elsewhere", target_is_directory=True)
    r = _cli("compose", "--fo", "red_can_a", "--present", "2", "--absent", "0", "-q", "-w", ws)
    assert r.exit_code == 0, r.stderr
    assert (ws / "scenes/red_can_a/annotations.json").is_file()


def test_a_broken_png_is_our_one_line_and_nothing_from_opencv(templates, tmp_path, capfd):
    """OpenCV logs to the process's stderr itself (fd 2), past Python: only capfd sees it."""
    import cv2

    ok, png = cv2.imencode(".png", np.zeros((50, 50, 3), np.uint8))
    broken = tmp_path / "broken.png"
    broken.write_bytes(png.tobytes()[:60])
    capfd.readouterr()
    r = _cli("locate", broken, "--phrase", "red can", "-w", templates["fo"])
    assert r.exit_code == 1 and r.stderr.count("\n") == 1 and "cannot read image" in r.stderr
    assert capfd.readouterr().err == ""
