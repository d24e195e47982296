"""A trained run's folder, the one place that knows its layout:

    policies/<task>/<policy>/<run>/
        last.pt                     everything to resume exactly, and to deploy
        checkpoints/step_NNNNNNN.pt every --checkpoint-every steps
    (both safetensors files, kind fomtool-policy: fomtool/policies/checkpoints.py, no pickle)
        train_log.jsonl             one line per logged step (loss, lr, samples/s, val_loss)
        loss_curve.png              train and validation loss
        policy.json                 configuration, data, segmenter and memory checksums, and
                                    what a rollout needs: the task, the trained FOs (`fos`),
                                    the masks source (`masks`); then the summary

`train` writes it; `rollout` finds it (`find_run`) and reads everything it needs from it, never
from the demonstrations. A run trained before `fos` was written names no FOs: a rollout of it
takes them from --active and --passive, or says so in one line.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from fomtool.errors import FomtoolError
from fomtool.workspace import Workspace

RUN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
LAST, CHECKPOINTS, LOG, CURVE, INFO = (
    "last.pt", "checkpoints", "train_log.jsonl", "loss_curve.png", "policy.json")  # fmt: skip


class Run:
    """The files of one run folder."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.last = self.folder / LAST
        self.checkpoints = self.folder / CHECKPOINTS
        self.log = self.folder / LOG
        self.curve = self.folder / CURVE
        self.info = self.folder / INFO

    @classmethod
    def named(cls, ws: Workspace, task: str, policy: str, name: str) -> Run:
        if not RUN_NAME.match(name or ""):
            raise FomtoolError(f"invalid run name {name!r}: use letters, digits, '_', '-' and '.'")
        return cls(ws.policy_dir(task, policy) / name)

    def step_file(self, step: int) -> Path:
        return self.checkpoints / f"step_{step:07d}.pt"

    def saved_steps(self) -> list[Path]:
        """The step checkpoints, oldest first."""
        return sorted(self.checkpoints.glob("step_*.pt")) if self.folder.is_dir() else []

    def resume_point(self, resume: bool) -> Path | None:
        """The checkpoint --resume continues from: last.pt, else the newest step file (a full
        disk can fail last.pt after its step file). None for a new run. A folder without any
        checkpoint holds nothing a run could continue (it stopped before its first one, a full
        disk say): a new run starts over in it rather than wedge on it."""
        point = self.last if self.last.is_file() else (self.saved_steps() or [None])[-1]
        if resume and point is None:
            raise FomtoolError(f"nothing to resume: {self.folder} has no last.pt (the run "
                               "stopped before its first checkpoint); start it again without "
                               "--resume")  # fmt: skip
        if point is not None and not resume:
            raise FomtoolError(
                f"run {self.folder} exists: continue it with --resume or give a new --run name"
            )
        return point


def find_run(ws: Workspace, task: str, policy: str, name: str | None) -> Run:
    """The run to deploy: `name` (a run name, as train takes it), or the one whose last.pt is
    newest; its checkpoint must say it is a run of `policy` on `task`."""
    from fomtool.policies.checkpoints import checkpoint_header

    folder = ws.policy_dir(task, policy)
    hint = f"train one with `fomtool train --policy {policy} --task {task}`"
    if name is not None:
        run = Run.named(ws, task, policy, name)
        if not run.last.is_file():
            raise FomtoolError(f"no trained run {run.folder} (no last.pt): {hint}")
    else:
        runs = [Run(p) for p in folder.iterdir()] if folder.is_dir() else []
        runs = [r for r in runs if r.last.is_file()]
        if not runs:
            raise FomtoolError(f"no trained run of {policy} for {task} in {folder}: {hint}")
        run = max(runs, key=lambda r: r.last.stat().st_mtime)
    head = checkpoint_header(run.last)  # the header only: no tensor is read
    if (head["policy"], head["task"]) != (policy, task):
        raise FomtoolError(
            f"{run.last} is a {head['policy']} run on {head['task']}, not {policy} on "
            f"{task} (copied or moved?): roll it out with --policy {head['policy']} --task "
            f"{head['task']}, or train {policy} on {task}"
        )
    return run


def trained_fos(meta: dict[str, Any]) -> tuple[str | None, str | None]:
    """(active, passive) FO the run was trained on (its first training episode's); (None,
    None) for a run trained before its policy.json named them."""
    fos = meta.get("fos") or {}
    return fos.get("active"), fos.get("passive")
