"""Speed of register and eval-seg, measured in one run on one machine.

- register --all with shared vision features vs registering the same FOs one by one: the
  ratio of wall times, vision passes of each, time per FO, time per FO per epoch;
- eval-seg: queries per second (every image x every FO, fom + text), and per-query latency in
  text mode vs preloaded-memory mode.

The FOs are synthetic (flat cutouts, several look-alike groups); the segmenter is the builtin
checkpoint when it exists, else a random model of the builtin's size (speed does not depend
on the weights).

    .venv/bin/python bench/benchmarks/bench_register.py [--fos 8] [--epochs 2] [--present 32] \
        [--absent 8]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))

import torch  # noqa: E402
from fom_world import make_world, write_testset  # noqa: E402

from fomtool.evaluation.eval_seg import evaluate  # noqa: E402
from fomtool.memory.register import RegisterConfig, register  # noqa: E402
from fomtool.progress import set_enabled  # noqa: E402
from fomtool.seg.sam3 import BUILTIN_DIR, Segmenter  # noqa: E402

COLOURS = [(210, 30, 30), (30, 60, 210), (30, 160, 60), (230, 200, 40), (120, 50, 150)]
STRIPES = [(240, 240, 240), (30, 30, 30), (230, 120, 30)]
CATS = ["can", "cup", "lid", "box"]
COLOUR_WORDS = ["red", "blue", "green", "yellow", "purple"]


def world_fos(n: int) -> dict:
    """n FOs in look-alike groups of up to 3 (same phrase and colour, other stripes)."""
    fos = {}
    for i in range(n):
        g, k = divmod(i, 3)
        colour, cat = COLOURS[g % len(COLOURS)], CATS[g % len(CATS)]
        phrase = f"{COLOUR_WORDS[g % len(COLOURS)]} {cat}"
        fos[f"fo_{i:02d}"] = (phrase, cat, f"group_{g}", colour, STRIPES[k])
    return fos


def random_builtin_sized(path: Path) -> Path:
    from transformers import Sam3Model

    from fomtool.seg.config import small_config
    from fomtool.seg.pretrain.recipes import Recipe
    from fomtool.seg.sam3 import ConceptTokenizer
    from fomtool.seg.vocabulary import concept_words

    r = Recipe()
    tok = ConceptTokenizer.build_word_level(concept_words())
    model = Sam3Model(small_config(tok.vocab_size, r.image_size, **r.model))
    Segmenter(model, tok, r.image_size, sha256="").save(path)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fos", type=int, default=8)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--present", type=int, default=32)
    ap.add_argument("--absent", type=int, default=8)
    ap.add_argument("--test-images", type=int, default=20)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--checkpoint", action="append", metavar="DIR",
                    help="segmenter(s) to time, in this one run (repeat; default: the builtin, "
                    "or a random model of its size before `make pretrain`)")  # fmt: skip
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    set_enabled(False)
    tmp = Path(tempfile.mkdtemp(prefix="bench_register_"))
    try:
        builtin = (BUILTIN_DIR / "model.safetensors").is_file()
        default = BUILTIN_DIR if builtin else random_builtin_sized(tmp / "ckpt")
        for k, ckpt in enumerate(args.checkpoint or [default]):
            bench_one(Path(ckpt), args, tmp / f"run{k}", builtin or bool(args.checkpoint))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def bench_one(ckpt: Path, args: argparse.Namespace, tmp: Path, trained: bool) -> None:
    fos = world_fos(args.fos)
    shared_ws = make_world(tmp / "shared", ckpt, fos=fos, n_cutouts=3, image_size=0)
    alone_ws = make_world(tmp / "alone", ckpt, fos=fos, n_cutouts=3, image_size=0)
    seg = Segmenter.from_settings(shared_ws.settings["segmenter"])
    print(
        f"segmenter: {ckpt if trained else 'random, builtin-sized'} ({seg.sha256[:12]}), "
        f"{seg.image_size} px, D={seg.hidden_size}, torch threads {torch.get_num_threads()}"
    )
    cfg = RegisterConfig.for_method(
        "fom", epochs=args.epochs, present=args.present, absent=args.absent
    )
    # one by one first, so any warm-up favours the shared run's rival
    t0, c0 = time.perf_counter(), time.process_time()
    alone_passes = 0
    for fo in fos:
        tot, _ = register(alone_ws, [fo], cfg, segmenter=seg)
        alone_passes += tot["vision_passes"]
    t_alone, c_alone = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    shared, rows = register(shared_ws, None, cfg, segmenter=seg)
    t_shared, c_shared = time.perf_counter() - t0, time.process_time() - c0
    train_s = sum(r["seconds"] for r in rows)
    n, e = len(fos), args.epochs
    vision_ms = 1000 * shared["vision_seconds"] / max(shared["vision_passes"], 1)
    print(
        f"register {n} FOs x {e} epochs x {args.present}+{args.absent} scenes (+32+16 held out)"
    )
    print(
        f"  one by one:            {t_alone:.1f} s wall, {c_alone:.1f} CPU-s, "
        f"{alone_passes} vision passes"
    )
    print(
        f"  shared vision (--all): {t_shared:.1f} s wall, {c_shared:.1f} CPU-s, "
        f"{shared['vision_passes']} vision passes"
    )
    print(
        f"  ratio one-by-one / shared: {t_alone / t_shared:.2f}x wall, "
        f"{c_alone / c_shared:.2f}x CPU"
    )
    print(f"  time per FO (shared): {t_shared / n:.1f} s; vision {vision_ms:.1f} ms per scene")
    print(f"  training per FO per epoch (incl. held-out scoring): {train_s / n / e:.2f} s")

    write_testset(shared_ws, "bench", images=args.test_images, size=504)
    rep = evaluate(shared_ws, "bench", ["fom", "text"], overlays=0, segmenter=seg)
    t = rep["timing"]
    lat = t["latency"]
    print(
        f"eval-seg: {rep['images']} images x {len(rep['fos'])} FOs x 2 methods: "
        f"{t['queries_per_s']:.1f} queries/s (vision {t['vision_ms_per_image']:.1f} ms/image, "
        f"heads {t['heads_ms_per_query']['fom']:.2f} ms/query)"
    )
    print(
        f"  latency per query: text {lat['text_ms']['mean']:.1f} +- {lat['text_ms']['std']:.1f}"
        f" ms, memory {lat['memory_ms']['mean']:.1f} +- {lat['memory_ms']['std']:.1f} ms"
    )


if __name__ == "__main__":
    main()
