"""The FO memory bank: one safetensors file per FO and method, with its identity in metadata.

    memory/<fo_id>.safetensors            fom (the paper's FO memory)
    memory/<method>/<fo_id>.safetensors   learned baselines: text-token, ptsam, m2c

Tensors: `tokens` (32, D) - the prompt tokens to inject -, `valid` (32,) uint8, and the
module's own parameters under `param.<name>` (W, delta, b, ...) plus `concept` (the phrase's
tokens it was learned from). Metadata (strings): fo_id, phrase, category, similar_group,
method, backbone_sha256, image_size, hidden_size, options, config, metrics (JSON), created,
fomtool_version. A memory is valid only with the backbone it was learned on: `load` refuses
any other.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import Tensor

from fomtool import __version__
from fomtool.errors import FomtoolError, error_line
from fomtool.memory.tokens import METHODS, PromptModule, build, check_method
from fomtool.workspace import (
    FOCard,
    Workspace,
    atomic_write_bytes,
    check_slug,
    now_iso,
    remove_path,
)

JSON_KEYS = ("options", "config", "metrics")
FORMAT = "fomtool-memory-1"


@dataclass
class Memory:
    """One bank entry: the tokens to inject and what they were learned for, on what."""

    fo_id: str
    method: str
    tokens: Tensor  # (32, D)
    valid: Tensor  # (32,) bool
    phrase: str
    category: str
    similar_group: str | None
    backbone_sha256: str
    image_size: int
    params: dict[str, Tensor] = field(default_factory=dict)  # "concept", "W", ...
    options: dict[str, Any] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    created: str = field(default_factory=now_iso)
    fomtool_version: str = __version__

    @classmethod
    def from_module(
        cls,
        module: PromptModule,
        card: FOCard,
        segmenter: Any,
        config: dict[str, Any] | None = None,
        metrics: dict[str, Any] | None = None,
    ) -> Memory:
        with torch.no_grad():
            tokens, valid = module.tokens()
        params = {k: v.detach().cpu().float().clone() for k, v in module.named_parameters()}
        params["concept"] = module.concept[0].detach().cpu().float()
        return cls(
            fo_id=card.id,
            method=module.method,
            tokens=tokens[0].detach().cpu().float().clone(),
            valid=valid[0].detach().cpu().bool(),
            phrase=card.phrase,
            category=card.category,
            similar_group=card.similar_group,
            backbone_sha256=segmenter.sha256,
            image_size=int(segmenter.image_size),
            params=params,
            options=module.options(),
            config=dict(config or {}),
            metrics=dict(metrics or {}),
        )

    @property
    def hidden_size(self) -> int:
        return int(self.tokens.shape[-1])

    def module(self) -> PromptModule:
        """The trained module back (e.g. to fine-tune it further)."""
        concept = self.params["concept"]
        m = build(self.method, concept, self.valid, **self.options)
        state = {k: v for k, v in self.params.items() if k != "concept"}
        m.load_state_dict({**m.state_dict(), **state})
        return m

    def batch(self, device: Any = None) -> tuple[Tensor, Tensor]:
        """(tokens (1, 32, D), valid (1, 32)) ready for `Segmenter.forward`."""
        return self.tokens[None].to(device), self.valid[None].to(device)

    def metadata(self) -> dict[str, str]:
        meta = {
            "fo_id": self.fo_id,
            "method": self.method,
            "phrase": self.phrase,
            "category": self.category,
            "similar_group": self.similar_group or "",
            "backbone_sha256": self.backbone_sha256,
            "image_size": str(self.image_size),
            "hidden_size": str(self.hidden_size),
            "created": self.created,
            "fomtool_version": self.fomtool_version,
            "format": FORMAT,
        }
        for key in JSON_KEYS:
            meta[key] = json.dumps(getattr(self, key), default=str)
        return meta


# ---------------------------------------------------------------------------------------------
# Paths


def bank_dir(ws: Workspace, method: str = "fom") -> Path:
    check_method(method)
    return ws.memory_dir if method == "fom" else ws.memory_dir / method


def memory_path(ws: Workspace, fo_id: str, method: str = "fom") -> Path:
    check_slug(fo_id)
    return (
        ws.memory_path(fo_id) if method == "fom" else bank_dir(ws, method) / f"{fo_id}.safetensors"
    )


def train_dir(ws: Workspace, fo_id: str, method: str = "fom") -> Path:
    """Where an unfinished registration keeps its state for --resume."""
    return ws.memory_dir / ".train" / check_method(method) / check_slug(fo_id)


# ---------------------------------------------------------------------------------------------
# Save / read / load


def save(ws: Workspace, memory: Memory) -> Path:
    """Write (atomically) memory/<fo_id>.safetensors, or memory/<method>/<fo_id>.safetensors."""
    tensors = {
        "tokens": memory.tokens.contiguous(),
        "valid": memory.valid.to(torch.uint8).contiguous(),
    }
    for name, value in memory.params.items():
        tensors[f"param.{name}"] = value.contiguous()
    data = st_save(tensors, metadata=memory.metadata())
    return atomic_write_bytes(memory_path(ws, memory.fo_id, memory.method), data)


def read(path: Path) -> Memory:
    """A bank file, without checking it against any segmenter."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise FomtoolError(f"memory file not found: {path}") from None
    try:
        tensors = st_load(raw)
        with safe_open(str(path), "pt") as f:
            meta = f.metadata() or {}
    except (SafetensorError, ValueError, OSError) as e:
        raise FomtoolError(
            f"{path} is not a readable memory file ({e}); delete it and register again"
        ) from None
    missing = [k for k in ("fo_id", "method", "backbone_sha256", "image_size") if k not in meta]
    if missing or "tokens" not in tensors or "valid" not in tensors:
        raise FomtoolError(
            f"{path} is not a fomtool memory file (missing {', '.join(missing) or 'tensors'})"
        )
    if meta.get("format") != FORMAT:
        raise FomtoolError(
            f"{path} has memory format {meta.get('format')!r}; this fomtool reads {FORMAT!r}"
        )
    try:
        extra = {k: json.loads(meta.get(k) or "{}") for k in JSON_KEYS}
        image_size = int(meta["image_size"])
    except ValueError as e:
        raise FomtoolError(f"{path} has unreadable metadata ({e}); register it again") from None
    if not all(isinstance(v, dict) for v in extra.values()):
        raise FomtoolError(f"{path}: metadata {', '.join(JSON_KEYS)} must be JSON objects")
    tokens = tensors["tokens"]
    if tokens.ndim != 2 or tensors["valid"].shape != tokens.shape[:1]:
        raise FomtoolError(f"{path}: tokens of shape {tuple(tokens.shape)} are not (32, D)")
    bad = [k for k, t in tensors.items() if t.is_floating_point() and not t.isfinite().all()]
    if bad:
        raise FomtoolError(
            f"{path}: {', '.join(bad)} hold NaN or infinite values; register it again"
        )
    return Memory(
        fo_id=meta["fo_id"],
        method=meta["method"],
        tokens=tensors["tokens"],
        valid=tensors["valid"].bool(),
        phrase=meta.get("phrase", ""),
        category=meta.get("category", ""),
        similar_group=meta.get("similar_group") or None,
        backbone_sha256=meta["backbone_sha256"],
        image_size=image_size,
        params={k[len("param.") :]: v for k, v in tensors.items() if k.startswith("param.")},
        created=meta.get("created", ""),
        fomtool_version=meta.get("fomtool_version", ""),
        **extra,
    )


def check_backbone(memory: Memory, segmenter: Any, path: Path | str = "") -> None:
    """Refuse a memory learned on another backbone or at another input size."""
    where = f" ({path})" if path else ""
    if memory.backbone_sha256 != segmenter.sha256:
        raise FomtoolError(
            f"the memory of FO {memory.fo_id!r}{where} was learned on backbone "
            f"{memory.backbone_sha256[:12]}, but the segmenter is {segmenter.sha256[:12]} "
            f"({segmenter.checkpoint or 'this checkpoint'}): a memory is only valid with its "
            f"backbone; register it again (`fomtool register --fo {memory.fo_id}`)"
        )
    if memory.image_size != segmenter.image_size:
        raise FomtoolError(
            f"the memory of FO {memory.fo_id!r}{where} was learned at image size "
            f"{memory.image_size}, but the segmenter runs at {segmenter.image_size}: set "
            f"segmenter.image_size = {memory.image_size} or register it again"
        )
    if memory.hidden_size != segmenter.hidden_size:
        raise FomtoolError(
            f"the memory of FO {memory.fo_id!r}{where} has width {memory.hidden_size}, the "
            f"segmenter's prompt tokens are {segmenter.hidden_size} wide; register it again"
        )


def exists(ws: Workspace, fo_id: str, method: str = "fom") -> bool:
    return memory_path(ws, fo_id, method).is_file()


def load(ws: Workspace, fo_id: str, segmenter: Any, method: str = "fom") -> Memory:
    """The FO's memory, checked against the segmenter it will condition."""
    path = memory_path(ws, fo_id, method)
    if not path.is_file():
        flag = "" if method == "fom" else f" --method {method}"
        raise FomtoolError(
            f"FO {fo_id!r} has no {method} memory ({path} is missing); run "
            f"`fomtool register --fo {fo_id}{flag}`"
        )
    memory = read(path)
    if memory.fo_id != fo_id or memory.method != method:
        raise FomtoolError(
            f"{path} holds the {memory.method} memory of {memory.fo_id!r}, "
            f"not the {method} memory of {fo_id!r}"
        )
    check_backbone(memory, segmenter, path)
    return memory


def list_bank(ws: Workspace, method: str | None = None) -> list[Memory]:
    """Every memory in the bank (of one method, or of all), sorted by method then FO."""
    memories, unreadable = scan_bank(ws, method)
    if unreadable:
        raise FomtoolError(unreadable[0][1])
    return memories


def scan_bank(
    ws: Workspace, method: str | None = None
) -> tuple[list[Memory], list[tuple[Path, str]]]:
    """(the readable memories, (path, why) of each unreadable file): one bad file does not
    hide the others."""
    methods = [check_method(method)] if method else list(METHODS)
    out, unreadable = [], []
    for m in methods:
        folder = bank_dir(ws, m)
        for p in sorted(folder.glob("*.safetensors")) if folder.is_dir() else []:
            try:
                out.append(read(p))
            except (FomtoolError, OSError) as e:
                unreadable.append((p, str(e) if isinstance(e, FomtoolError) else error_line(e)))
    return out, unreadable


def registered(ws: Workspace, method: str = "fom") -> list[str]:
    folder = bank_dir(ws, method)
    return sorted(p.stem for p in folder.glob("*.safetensors")) if folder.is_dir() else []


def remove(ws: Workspace, fo_id: str, method: str | None = None) -> list[Path]:
    """Delete an FO's memory (one method, or every method) and its unfinished training state."""
    methods = [check_method(method)] if method else list(METHODS)
    removed = []
    for m in methods:
        for path in (memory_path(ws, fo_id, m), train_dir(ws, fo_id, m)):
            if remove_path(path):  # a link out of the workspace: refused, nothing deleted
                removed.append(path)
    if not removed:
        what = f"{method} memory" if method else "memory"
        raise FomtoolError(f"FO {fo_id!r} has no {what} in {ws.memory_dir}")
    return removed


def unreadable_row(path: Path, why: str) -> dict[str, Any]:
    """A `memory list` line for a file that cannot be read: its name and the problem."""
    method = path.parent.name if path.parent.name in METHODS else "fom"
    row = dict.fromkeys(("fo_id", "method", "phrase", "group", "backbone", "image_size",
                         "best_epoch", "val_score", "created"), "")  # fmt: skip
    return {**row, "fo_id": path.stem, "method": method, "problem": why}


def summary_row(m: Memory) -> dict[str, Any]:
    """One line of `memory list`."""
    metrics = m.metrics or {}
    return {
        "fo_id": m.fo_id,
        "method": m.method,
        "phrase": m.phrase,
        "group": m.similar_group or "",
        "backbone": m.backbone_sha256[:12],
        "image_size": m.image_size,
        "best_epoch": metrics.get("best_epoch", ""),
        "val_score": metrics.get("val_score", ""),
        "created": m.created,
    }
