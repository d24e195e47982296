"""The frozen EfficientNet-Lite0 trunk with its BatchNorms folded and channels-last (what
`EfficientNetLite0.pretrained()` returns) against the same weights run layer by layer, in one
run: time per image and the largest difference of the four maps, relative to their scale.

    .venv/bin/python bench/benchmarks/bench_backbone.py [--sizes 384 512] [--batch 8] \
        [--reps 3] [--threads 1] [--json]

384 px is the shipped builtin's CNN input (12 cells x 32 px), 512 px the third generation's.
"""

from __future__ import annotations

import argparse
import json
import time

import torch


def per_image_ms(net: torch.nn.Module, x: torch.Tensor, reps: int) -> float:
    with torch.inference_mode():
        net(x)  # warm-up
        t = time.perf_counter()
        for _ in range(reps):
            net(x)
    return 1000 * (time.perf_counter() - t) / reps / len(x)


def main() -> None:
    from fomtool.seg.efficientnet_lite import EfficientNetLite0

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[384, 512])
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    folded = EfficientNetLite0.pretrained()
    plain = EfficientNetLite0()
    plain.load_state_dict(folded.state_dict())
    plain.eval().requires_grad_(False)
    rows = []
    for px in a.sizes:
        x = torch.randn(a.batch, 3, px, px, generator=torch.Generator().manual_seed(0))
        with torch.inference_mode():
            diff = max(float((p - f).abs().max() / p.abs().mean())
                       for p, f in zip(plain(x), folded(x), strict=True))  # fmt: skip
        # interleaved, so a change of the machine's load falls on both alike
        t_plain, t_folded = [], []
        for _ in range(2):
            t_plain.append(per_image_ms(plain, x, a.reps))
            t_folded.append(per_image_ms(folded, x, a.reps))
        p, f = min(t_plain), min(t_folded)
        rows.append({"px": px, "plain_ms": round(p, 1), "folded_ms": round(f, 1),
                     "speedup": round(p / f, 2), "max_rel_diff": diff})  # fmt: skip
    if a.json:
        print(json.dumps({"threads": a.threads, "batch": a.batch, "rows": rows}, indent=2))
        return
    print(f"EfficientNet-Lite0 trunk, batch {a.batch}, {a.threads} thread(s), ms per image")
    for r in rows:
        print(f"  {r['px']:4d} px  plain {r['plain_ms']:7.1f}  folded+channels-last "
              f"{r['folded_ms']:7.1f}  x{r['speedup']:.2f}  max diff {r['max_rel_diff']:.1e} "
              "of the maps' mean |value|")


if __name__ == "__main__":
    main()
