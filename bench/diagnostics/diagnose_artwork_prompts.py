"""Does a segmenter read label artwork from a prompt? On held-out pretraining scenes (the
second generation's scene cache, runs/pretrain-v2/cache: the recipe's eval worlds), for one
instance that wears artwork per scene: the presence of "<its artwork> <colour> <category>", of
the same with an artwork no instance there wears, and of the plain "<colour> <category>".

    .venv/bin/python bench/diagnostics/diagnose_artwork_prompts.py runs/pretrain-v3/best \
        [more checkpoints]

One line per checkpoint (journal/2026-12-17_segmenter-second-generation.md, "Why the artwork
AUC stays at chance").
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import torch

from fomtool.seg.pretrain.evaluation import artwork_prompts
from fomtool.seg.pretrain.recipes import Recipe
from fomtool.seg.pretrain.scenes import SceneSet, attach_patterns
from fomtool.seg.sam3 import Segmenter

os.environ.setdefault("HF_HUB_OFFLINE", "1")


@torch.no_grad()
def artwork_presence(seg: Segmenter, data: SceneSet, scenes: int) -> np.ndarray:
    """(n, 3) presence of the worn artwork's phrase, another artwork's, the plain phrase."""
    seg.model.eval()
    rows = []
    for i, worn, other, plain in artwork_prompts(data, scenes):
        tokens, valid = seg.concept_tokens([worn, other, plain])
        vis = seg.vision(seg.preprocess([data.images[i]])).select([0, 0, 0])
        rows.append(seg.forward(vis, tokens, valid).presence.tolist())
    return np.asarray(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoints", nargs="+", type=Path)
    ap.add_argument("--cache", type=Path, default=Path("runs/pretrain-v2/cache"))
    ap.add_argument("--scenes", type=int, default=80)
    a = ap.parse_args()
    torch.set_num_threads(1)
    r = Recipe()
    data = SceneSet.load(sorted(a.cache.glob("eval_*.npz")))
    attach_patterns(data, r.eval_worlds, r.eval_scenes_per_world)
    for ck in a.checkpoints:
        p = artwork_presence(Segmenter.load(ck, device="cpu"), data, a.scenes)
        worn, other, plain = p.mean(0)
        print(f"{ck}: {len(p)} scenes; presence worn {worn:.3f}, other artwork {other:.3f}, "
              f"plain {plain:.3f}; worn above other {(p[:, 0] > p[:, 1]).mean():.0%}")  # fmt: skip


if __name__ == "__main__":
    main()
