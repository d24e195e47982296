"""Policy checkpoints: the file (safetensors + JSON through fomtool/checkpoint.py, kind
fomtool-policy; an older fomtool's pickle converted once) and the training state it holds, so
a resumed run continues exactly: model, EMA, optimizer, LR schedule, RNG, the position in the
data order. Under torchrun only rank 0 writes (fomtool/distributed.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from fomtool import distributed
from fomtool.checkpoint import load_state, read_state_header, save_state
from fomtool.errors import FomtoolError

KIND, VERSION = "fomtool-policy", 2
OLD_FORMAT = "fomtool-policy-1"  # version 1: a torch.save pickle with this "format" key
WHAT = "fomtool policy checkpoint"


def save_checkpoint(path: Path, ck: dict[str, Any]) -> None:
    save_state(path, ck, KIND, VERSION)


def _old_checkpoint(old: Any) -> dict[str, Any] | None:
    """Version 1 (torch.save, read by the restricted unpickler) holds the same dict."""
    if not isinstance(old, dict) or old.get("format") != OLD_FORMAT:
        return None
    return {k: v for k, v in old.items() if k != "format"}


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A policy checkpoint (last.pt, checkpoints/step_N.pt): safetensors, kind and version
    checked first; an older fomtool's pickle is converted once."""
    ck = load_state(path, KIND, VERSION, WHAT, _old_checkpoint)
    if not isinstance(ck, dict) or not {"policy", "family", "task", "config", "model"} <= set(ck):
        raise FomtoolError(f"{path} is a damaged fomtool policy checkpoint (keys missing)")
    return ck


# what only training reads: a weights file (save_weights) leaves these out
TRAINING_ONLY = ("optimizer", "scheduler", "rng", "data")


def save_weights(src: Path, dest: Path) -> Path:
    """The deployable part of checkpoint `src` as its own file at `dest`: the weights a rollout
    loads (the EMA's where there is one, as Policy loads them) and the run's settings, without
    the optimizer, schedule and RNG, so a finished run can be kept (committed, shared) at a
    third of its last.pt. It loads and rolls out as last.pt does; it cannot be trained on."""
    ck = load_checkpoint(src)
    kept = {k: v for k, v in ck.items() if k not in TRAINING_ONLY}
    if ck.get("ema"):
        kept["model"] = ck["ema"]["module"]
    kept["ema"] = None
    kept["weights_only"] = True
    save_state(dest, kept, KIND, VERSION)
    return dest


def checkpoint_header(path: Path) -> dict[str, Any]:
    """A checkpoint's settings (task, policy, config, ...) without its tensors: fast."""
    ck = read_state_header(path, KIND, VERSION, WHAT, _old_checkpoint)
    if not isinstance(ck, dict) or not {"policy", "task"} <= set(ck):
        raise FomtoolError(f"{path} is a damaged fomtool policy checkpoint (keys missing)")
    return ck


class TrainingState:
    """What a checkpoint holds of a run in progress: `meta` (the run's settings and data, as
    policy.json) and the live model, EMA, optimizer and schedule."""

    def __init__(self, meta: dict[str, Any], model: nn.Module, ema: Any,
                 optim: torch.optim.Optimizer, sched: Any):  # fmt: skip
        self.meta, self.model, self.ema, self.optim, self.sched = meta, model, ema, optim, sched

    def capture(self, step: int, epoch: int, pos: int) -> dict[str, Any]:
        return {
            **self.meta, "step": step, "data": {"epoch": epoch, "pos": pos},
            "model": self.model.state_dict(),
            "ema": None if self.ema is None else self.ema.state_dict(),
            "optimizer": self.optim.state_dict(), "scheduler": self.sched.state_dict(),
            "rng": {"torch": torch.get_rng_state(),
                    "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None},
        }  # fmt: skip

    def restore(self, ck: dict[str, Any]) -> tuple[int, int, int]:
        """Load a checkpoint's state; returns (step, epoch, position in the epoch)."""
        if ck.get("weights_only"):
            raise FomtoolError("this checkpoint holds a finished run's weights only (no "
                               "optimizer or schedule): roll it out, it cannot be trained on")
        self.model.load_state_dict(ck["model"])
        if self.ema is not None:
            self.ema.load_state_dict(ck["ema"])
        self.optim.load_state_dict(ck["optimizer"])
        self.sched.load_state_dict(ck["scheduler"])
        torch.set_rng_state(ck["rng"]["torch"])
        if torch.cuda.is_available() and ck["rng"].get("cuda") is not None:
            torch.cuda.set_rng_state_all(ck["rng"]["cuda"])
        return ck["step"], ck["data"]["epoch"], ck["data"]["pos"]

    def save(self, paths: list[Path], step: int, epoch: int, pos: int) -> None:
        """Write the state at `step` to every path (rank 0 alone under torchrun)."""
        if distributed.rank_world()[0] != 0:
            return
        ck = self.capture(step, epoch, pos)
        for path in paths:
            save_checkpoint(path, ck)
