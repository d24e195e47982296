"""Segmenter speed, measured in one run: text-prompt vs preloaded-memory latency per image,
the vision pass vs the heads, throughput for N prompts sharing one vision pass, and the vision
pass against the first-generation embedded model (a 96-d x 4 ViT at 168 px, timed with random
weights: its speed does not depend on them).

    .venv/bin/python bench/benchmarks/bench_seg.py [--checkpoint builtin|DIR] [--size PX] \
        [--reps N] [--third-generation]

The paper (RTX 5090, real SAM3 at 504): text prompt 48.2 ms, preloaded memory 43.3 ms.
Without the builtin checkpoint (before `make pretrain`) a random model of the builtin's
architecture is timed instead; the line "model:" says which.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch


def timed(fn, reps: int) -> tuple[float, float]:
    fn()  # warm-up
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(1000 * (time.perf_counter() - t))
    return statistics.mean(ts), statistics.stdev(ts) if len(ts) > 1 else 0.0


def load(checkpoint: str, size: int | None):
    from fomtool.errors import FomtoolError
    from fomtool.seg.sam3 import Segmenter

    try:
        return Segmenter.load(checkpoint, image_size=size, device="cpu"), checkpoint
    except FomtoolError:
        if checkpoint != "builtin":
            raise
    from transformers import Sam3Model

    from fomtool.seg.config import small_config
    from fomtool.seg.pretrain.recipes import Recipe
    from fomtool.seg.pretrain.training import build_segmenter
    from fomtool.seg.sam3 import Segmenter as S

    r = Recipe()
    seg = build_segmenter(r)
    if size and size != r.image_size:
        cfg = small_config(seg.tokenizer.vocab_size, image_size=size, **r.model)
        seg = S(Sam3Model(cfg), seg.tokenizer, size, "random")
    return S(seg.model, seg.tokenizer, seg.image_size, "random"), "random (builtin architecture)"


def first_generation():
    """The first embedded model's architecture (shipped until 2026-12-17), random weights."""
    from transformers import Sam3Model

    from fomtool.seg.config import small_config
    from fomtool.seg.sam3 import ConceptTokenizer, Segmenter
    from fomtool.seg.vocabulary import concept_words

    tok = ConceptTokenizer.build_word_level(concept_words())
    dims = {"vit_dim": 96, "vit_layers": 4, "dim": 96, "encoder_layers": 2,
            "decoder_layers": 3, "queries": 10, "text_dim": 96, "text_layers": 2}  # fmt: skip
    return Segmenter(Sam3Model(small_config(tok.vocab_size, 168, **dims)), tok, 168, "random")


@torch.no_grad()
def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default="builtin")
    ap.add_argument("--size", type=int, default=None)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=int(os.environ.get("FOMTOOL_THREADS", "2")))
    ap.add_argument("--third-generation", action="store_true",
                    help="also time the third generation's architecture (random weights: the "
                    "heads on a 32 x 32 grid) against this model, in the same run")  # fmt: skip
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    seg, what = load(a.checkpoint, a.size)
    params = sum(p.numel() for p in seg.model.parameters()) / 1e6
    print(f"model: {what}, {params:.2f} M parameters, {seg.image_size} px, {a.threads} threads, "
          f"{seg.device}")  # fmt: skip
    image = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    phrase = "red can"
    memory = seg.concept_tokens([phrase])  # preloaded: computed once, reused for every image

    def text_mode():
        vis = seg.vision(seg.preprocess([image]))
        seg.forward(vis, *seg.concept_tokens([phrase]))

    def memory_mode():
        vis = seg.vision(seg.preprocess([image]))
        seg.forward(vis, *memory)

    # interleave the two modes so that load from other processes hits both alike
    text, mem = [], []
    for _ in range(a.reps):
        text.append(timed(text_mode, 1)[0])
        mem.append(timed(memory_mode, 1)[0])
    tm, ts = statistics.mean(text), statistics.stdev(text)
    mm, ms = statistics.mean(mem), statistics.stdev(mem)
    print(
        f"latency per image: text prompt {tm:.1f} +- {ts:.1f} ms, preloaded memory "
        f"{mm:.1f} +- {ms:.1f} ms, ratio {tm / mm:.3f} (paper: 48.2 vs 43.3 ms, 1.114)"
    )

    px = seg.preprocess([image])
    vis = seg.vision(px)
    v_ms, v_sd = timed(lambda: seg.vision(px), a.reps)
    h_ms, h_sd = timed(lambda: seg.forward(vis, *memory), a.reps)
    t_ms, t_sd = timed(lambda: seg.concept_tokens([phrase]), a.reps)
    print(
        f"vision pass {v_ms:.1f} +- {v_sd:.1f} ms; heads {h_ms:.1f} +- {h_sd:.1f} ms; "
        f"text encoder {t_ms:.2f} +- {t_sd:.2f} ms; vision share {v_ms / (v_ms + h_ms):.2f}"
    )

    old = first_generation()
    opx = old.preprocess([image])
    o_ms, o_sd = timed(lambda: old.vision(opx), a.reps)
    print(
        f"vision pass of the first-generation builtin (ViT 96-d x 4, 168 px): {o_ms:.1f} +- "
        f"{o_sd:.1f} ms; this model's / it: {v_ms / o_ms:.2f}"
    )

    if a.third_generation:
        from fomtool.seg.pretrain.recipes import THIRD_GENERATION, Recipe
        from fomtool.seg.pretrain.training import build_segmenter

        g3 = build_segmenter(Recipe(**THIRD_GENERATION))  # random weights, in eval mode
        gpx = g3.preprocess([image])
        gvis = g3.vision(gpx)
        gmem = g3.concept_tokens([phrase])
        gv, gv_sd = timed(lambda: g3.vision(gpx), a.reps)
        gh, gh_sd = timed(lambda: g3.forward(gvis, *gmem), a.reps)
        gt, _ = timed(lambda: g3.forward(gvis, *g3.concept_tokens([phrase])), a.reps)
        print(
            f"third generation (heads on {g3.image_size // 14} x {g3.image_size // 14}, "
            f"{g3.pixel_size} px CNN): vision {gv:.1f} +- {gv_sd:.1f} ms ({gv / v_ms:.2f}x this "
            f"model's), heads {gh:.1f} +- {gh_sd:.1f} ms ({gh / h_ms:.2f}x), text prompt + "
            f"heads {gt:.1f} ms vs memory {gh:.1f} ms (ratio {gt / gh:.3f})"
        )

    for n in (1, 4, 16):
        tokens = memory[0].expand(n, -1, -1)
        valid = memory[1].expand(n, -1)

        def shared(tokens=tokens, valid=valid):
            seg.forward(seg.vision(seg.preprocess([image])), tokens, valid)

        ms_, _ = timed(shared, max(3, a.reps // 4))
        print(f"N = {n:2d} prompts, one image: {ms_:.1f} ms per image, "
              f"{1000 * n / ms_:.1f} prompts/s, {ms_ / n:.1f} ms per prompt")  # fmt: skip


if __name__ == "__main__":
    main()
