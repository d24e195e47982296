"""The pretraining command line: `python -m fomtool.seg.pretrain` (see the package's docstring)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from fomtool.seg import pretrain
from fomtool.seg.losses import LossWeights
from fomtool.seg.pretrain.evaluation import TEST_WORLDS, test_checkpoint
from fomtool.seg.pretrain.export import export
from fomtool.seg.pretrain.recipes import (
    CNN_ONLY,
    FIRST_GENERATION,
    RUN_DIR,
    THIRD_GENERATION,
    Recipe,
)
from fomtool.seg.pretrain.scenes import render_caches
from fomtool.seg.pretrain.training import end_of_budget, pack_run, train


def recipe_from_args(a: argparse.Namespace) -> Recipe:
    """The generation's recipe with the flags that were given in place of its defaults."""
    presets = {1: FIRST_GENERATION, 3: THIRD_GENERATION}
    base = Recipe(**presets.get(a.generation, {}))
    if a.generation == 2 and getattr(a, "cnn_only", False):
        base = Recipe(**CNN_ONLY)
    given = {
        k: getattr(a, k, None)
        for k in ("minutes", "absent_frac", "colour_near_miss", "pattern_frac",
                  "pattern_near_miss", "instance_weight", "artwork_weight")  # fmt: skip
        if getattr(a, k, None) is not None
    }
    if getattr(a, "instance_levels", None):
        given["instance_levels"] = tuple(int(k) for k in a.instance_levels.split(","))
    return dataclasses.replace(
        base,
        init_from=str(a.init_from) if a.init_from else base.init_from,
        weights=LossWeights(semantic=5.0, class_focal=a.class_loss == "focal"),
        **given,
    )


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m fomtool.seg.pretrain",
                                 description=pretrain.__doc__.split("\n")[0])
    ap.add_argument("--run", type=Path, default=RUN_DIR)
    ap.add_argument(
        "--generation", type=int, choices=(1, 2, 3), default=2,
        help="2: SAM3's heads over the first generation's ViT fused with the frozen packaged "
        "CNN (default); 1: the first embedded model, a ViT trained from scratch at 168 px; "
        "3: the heads on a 32-cell grid of the CNN, exemplar prompts",
    )  # fmt: skip
    ap.add_argument("--cnn-only", action="store_true",
                    help="generation 2's first attempt (run 6): the CNN alone, heads from scratch")
    ap.add_argument("--minutes", type=float, default=None, help="budget [default: the recipe's]")
    ap.add_argument("--fresh", action="store_true", help="ignore runs/<run>/last.pt")
    ap.add_argument("--cache-only", action="store_true", help="render the scene cache, stop")
    ap.add_argument("--export-only", action="store_true", help="export <run>/best, stop")
    ap.add_argument("--no-export", action="store_true")
    ap.add_argument("--pack", type=Path, metavar="DIR",
                    help="write the run's resumable state (last.pt, curve, recipe) to DIR, stop")
    ap.add_argument("--test", metavar="CHECKPOINT",
                    help="every held-out measure of an exported checkpoint on the test worlds "
                    "(never trained on or selected by), as JSON; stop")
    ap.add_argument("--test-worlds", type=int, nargs=2, default=TEST_WORLDS, metavar=("LO", "HI"))
    ap.add_argument("--init-from", type=Path, help="warm start from an exported checkpoint dir")
    ap.add_argument("--stop-after", type=float, help="pause after M minutes (resumable)")
    for name, text in (
        ("absent_frac", "share of absent prompts"),
        ("colour_near_miss", "share of absent prompts: a colour of the scene, another category"),
        ("pattern_frac", "share of colour + category prompts also naming the instance's artwork"),
        ("pattern_near_miss", "share of absent prompts: a present concept with other artwork"),
        ("instance_weight", "weight of the instance-contrast term on pooled features (0: off)"),
        ("artwork_weight", "weight of the artwork head's loss on pooled features (0: off)"),
    ):  # fmt: skip
        flag = "--" + name.replace("_", "-")
        ap.add_argument(flag, type=float, default=None, help=f"{text} [default: the recipe's]")
    ap.add_argument("--instance-levels", default=None,
                    help="pooled levels the instance terms read, e.g. 2 (x1) [0,1,2]")
    ap.add_argument(
        "--class-loss", choices=("bce", "focal"), default="bce",
        help="query-score loss: the official weighted BCE, or focal (the first runs)",
    )  # fmt: skip
    a = ap.parse_args(argv)
    r = recipe_from_args(a)
    if a.pack:
        print(json.dumps(pack_run(a.run, a.pack)))
        return
    if a.test:
        print(json.dumps(test_checkpoint(r, a.test, a.run / "cache", tuple(a.test_worlds))))
        return
    if a.export_only:
        print(f"exported to {export(a.run)}")
        return
    a.run.mkdir(parents=True, exist_ok=True)
    if a.cache_only:
        render_caches(r, a.run / "cache")
        return
    # a spent budget needs no scenes rendered: its end is exported as it is
    state = None if a.fresh else end_of_budget(r, a.run)
    if state is None:
        state = train(r, a.run, resume=not a.fresh, stop_after=a.stop_after)
    if state["elapsed"] < r.minutes * 60:
        print(f"paused at {state['elapsed'] / 60:.1f} min, step {state['step']}")
        return
    print(
        f"done: {state['step']} steps, best score {state['best_score']:.3f} at {state['best_step']}"
    )
    if not a.no_export:
        print(f"exported to {export(a.run)}")

