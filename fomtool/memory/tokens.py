"""FO memory tokens and the learned baselines' prompt parameterisations.

Every module here turns an FO's concept tokens C (SAM3's projected text tokens of its phrase,
32 x D, frozen) into the prompt tokens the frozen segmenter is conditioned on:

- `fom` (the paper's eq. 1): M_k = W C_k on valid slots, padded slots unchanged; W (D x D) = I
  at the start, so an untrained memory is exactly the text prompt. `affine=True` is the
  authors' release variant M = W (C + delta) + b (delta = 0, b = 0 at the start).
- `text-token` (prompt tuning, Lester et al. 2021): the 32 x D token values themselves are
  learned, as an offset delta on C (no W).
- `ptsam` (Piater et al. 2025): 8 learned prompt tokens replace the text tokens entirely.
- `m2c`: one learned concept embedding (the whole 32 x D token matrix) initialised from the
  text, searched with the full SAM3 loss and its own optimiser settings (see `METHOD_DEFAULTS`).

A module holds C and the valid mask as buffers, so once trained `tokens()` needs no text
encoder: that is the "preloaded memory" inference mode.
"""

from __future__ import annotations

import abc
from typing import Any

import torch
from torch import Tensor, nn

from fomtool.errors import FomtoolError

METHODS = ("fom", "text-token", "ptsam", "m2c")
PTSAM_TOKENS = 8

# Per-method training settings that differ from the paper's FOM recipe. "loss" names the
# absent weighting: "fom" = L_present + absent_weight * L_absent (presence only); "full" = the
# full SAM3 loss on every scene, absent scenes at weight 1 (they still train presence only).
METHOD_DEFAULTS: dict[str, dict[str, Any]] = {
    "fom": {},
    "text-token": {},
    "ptsam": {},
    "m2c": {"lr": 5e-4, "min_lr": 5e-6, "weight_decay": 0.0, "schedule": "cosine", "loss": "full"},
}


class PromptModule(nn.Module, abc.ABC):
    """Base: frozen concept tokens C (1, 32, D) and valid (1, 32) of one FO's phrase."""

    method = "base"

    def __init__(self, concept: Tensor, valid: Tensor):
        super().__init__()
        if concept.ndim == 2:
            concept, valid = concept[None], valid[None]
        self.register_buffer("concept", concept.detach().float().clone())
        self.register_buffer("valid_mask", valid.detach().bool().clone())

    @property
    def dim(self) -> int:
        return int(self.concept.shape[-1])

    @abc.abstractmethod
    def tokens(self) -> tuple[Tensor, Tensor]:
        """(tokens (1, 32, D), valid (1, 32) bool) to inject into `Segmenter.forward`."""

    def options(self) -> dict[str, Any]:
        """What `build` needs besides C to rebuild this module (stored in the bank)."""
        return {}


class FOMemory(PromptModule):
    """M = W C on valid slots (paper), or W (C + delta) + b with affine=True (release)."""

    method = "fom"

    def __init__(self, concept: Tensor, valid: Tensor, affine: bool = False):
        super().__init__(concept, valid)
        self.affine = affine
        self.W = nn.Parameter(torch.eye(self.dim))
        if affine:
            self.delta = nn.Parameter(torch.zeros_like(self.concept[0]))
            self.b = nn.Parameter(torch.zeros(self.dim))

    def tokens(self) -> tuple[Tensor, Tensor]:
        c = self.concept
        if self.affine:
            mapped = (c + self.delta) @ self.W.T + self.b
        else:
            mapped = c @ self.W.T
        valid = self.valid_mask
        return torch.where(valid[..., None], mapped, c), valid

    def options(self) -> dict[str, Any]:
        return {"affine": self.affine}


class TextTokens(PromptModule):
    """Prompt tuning: the token values C + delta are learned directly (delta = 0 at start)."""

    method = "text-token"

    def __init__(self, concept: Tensor, valid: Tensor):
        super().__init__(concept, valid)
        self.delta = nn.Parameter(torch.zeros_like(self.concept[0]))

    def tokens(self) -> tuple[Tensor, Tensor]:
        return self.concept + self.delta, self.valid_mask


class PromptTokens(PromptModule):
    """PTSAM: n learned tokens in place of the text; the phrase only sets their scale.

    Initialised at random with the mean and spread of the phrase's valid tokens (PTSAM does
    not start from the text; starting from it would make it text-token tuning)."""

    method = "ptsam"

    def __init__(self, concept: Tensor, valid: Tensor, n: int = PTSAM_TOKENS, seed: int = 0):
        super().__init__(concept, valid)
        if not 1 <= n <= concept.shape[-2]:
            raise FomtoolError(f"ptsam needs 1..{concept.shape[-2]} prompt tokens, got {n}")
        self.n = n
        real = self.concept[self.valid_mask]
        g = torch.Generator().manual_seed(seed)
        init = torch.randn((n, self.dim), generator=g) * real.std() + real.mean(0)
        self.prompt = nn.Parameter(init)

    def tokens(self) -> tuple[Tensor, Tensor]:
        slots = self.concept.shape[-2]
        tokens = torch.zeros_like(self.concept)
        tokens = torch.cat([self.prompt[None], tokens[:, self.n :]], dim=1)
        valid = torch.zeros((1, slots), dtype=torch.bool, device=tokens.device)
        valid[:, : self.n] = True
        return tokens, valid

    def options(self) -> dict[str, Any]:
        return {"n": self.n}


class ConceptEmbedding(PromptModule):
    """M2C: a learned concept embedding E (32 x D) initialised from the text tokens."""

    method = "m2c"

    def __init__(self, concept: Tensor, valid: Tensor):
        super().__init__(concept, valid)
        self.embedding = nn.Parameter(self.concept[0].clone())

    def tokens(self) -> tuple[Tensor, Tensor]:
        return self.embedding[None], self.valid_mask


MODULES: dict[str, type[PromptModule]] = {
    "fom": FOMemory,
    "text-token": TextTokens,
    "ptsam": PromptTokens,
    "m2c": ConceptEmbedding,
}


def check_method(method: str) -> str:
    if method not in MODULES:
        raise FomtoolError(f"unknown memory method {method!r}: use one of {', '.join(METHODS)}")
    return method


def build(method: str, concept: Tensor, valid: Tensor, **options: Any) -> PromptModule:
    """A fresh module of `method` on one FO's concept tokens (C (32, D) or (1, 32, D))."""
    cls = MODULES[check_method(method)]
    if method != "fom":
        options.pop("affine", None)
    if method != "ptsam":
        options.pop("n", None)
        options.pop("seed", None)
    return cls(concept, valid, **options)
