"""Fill a policy's training cache (cache/policies/<task>/) from the last demonstration
backwards, beside the `fomtool train` that fills it from the first: the same CacheBuilder, key
and files, so the two meet in the middle and train reads the rest as hits. On a 2-core machine
this halves the segmenter pass before a long run (the second-generation builtin's vision pass
is 172 ms a frame: an hour for 120 demonstrations).

    .venv/bin/python bench/reproduce/fill_policy_cache.py -w WS --task Push_Box --policy dp \
        --masks oracle
    [--forward] [--set fsae_level=x4]

`--set`: the settings train is given that pick the cache (train's `--set`; e.g. `fsae_level`).

It needs the FO memories that train needs (`--masks segmenter`, the default for dp and act).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

from fomtool.errors import FomtoolError  # noqa: E402
from fomtool.policies.dataset import CacheBuilder, screen_demos, task_episodes  # noqa: E402
from fomtool.policies.factory import POLICIES, PRESETS, get_policy  # noqa: E402
from fomtool.policies.train import cache_spec, parse_settings  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-w", "--workspace", default=".")
    ap.add_argument("--task", required=True)
    ap.add_argument("--policy", required=True, choices=sorted(POLICIES))
    ap.add_argument("--masks", default="segmenter", choices=("segmenter", "oracle"))
    ap.add_argument("--preset", default="cpu", choices=PRESETS)
    ap.add_argument("--forward", action="store_true", help="first to last instead")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a setting, as train's --set (JSON value); repeatable")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    try:
        ws = Workspace.open(args.workspace)
        spec = get_policy(args.policy)
        config = spec.make_config(args.preset, parse_settings(args.set))
        masks = "fom" if args.masks == "segmenter" else "oracle"
        seg = None
        if spec.vision.segmenter:
            from fomtool.seg.sam3 import Segmenter

            seg = Segmenter.from_settings(ws.settings["segmenter"])
        builder = CacheBuilder(ws, args.task, cache_spec(spec, masks, config), seg)
        paths = task_episodes(ws, args.task)
        left_out, read = screen_demos(paths, args.task)  # as a new train run: never cached
        paths = [p for p in paths if p.name not in left_out]
        builder.build(paths if args.forward else list(reversed(paths)), read)
    except FomtoolError as e:
        print(f"fill_policy_cache: error: {e}", file=sys.stderr)
        return 1
    print(json.dumps({k: builder.stats[k] for k in ("episodes", "hits", "built", "seconds",
                                                   "folder")}))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
