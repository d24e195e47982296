"""The adapter at the real SAM3's size, on this CPU: transformers' default `Sam3Config` (the
released model's shapes: ViT-L/14 at 1008 px, 72 x 72 read level, 288 x 288 masks, DETR 256-d,
200 queries) with random weights, saved as a local checkpoint directory and run through the
same stages a user runs on the real one: `fomtool locate` on one 1008 px image and one
`fomtool register` epoch on two composed scenes. Wall time and peak memory of each stage, as
separate processes (peak resident set from the kernel's accounting of each child).

    .venv/bin/python bench/benchmarks/bench_real_sam3.py [--dir runs/real-sam3] [--threads 1] \
        [--json]

Random weights say nothing of quality; they prove the adapter, the FO memory and the
registration loop at the real shapes, which the tiny configs of the tests cannot. The text
encoder is read through fomtool's word-level tokenizer (the CLIP tokenizer files cannot be
had offline); its ids are valid CLIP ids, and the token count is SAM3's 32.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SIZE = 1008  # transformers' Sam3Config default: the released model's input


def build_checkpoint(path: Path) -> dict:
    """A random real-size Sam3Model saved as a checkpoint directory (once; kept)."""
    import torch
    from transformers import Sam3Config, Sam3Model

    from fomtool.seg.sam3 import FOMTOOL_META, ConceptTokenizer
    from fomtool.seg.vocabulary import concept_words

    if (path / "model.safetensors").exists():
        return json.loads((path / "bench.json").read_text())
    path.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    torch.manual_seed(0)
    cfg = Sam3Config()
    cfg.image_size = SIZE
    model = Sam3Model(cfg).eval()
    params = sum(p.numel() for p in model.parameters())
    model.save_pretrained(str(path))
    ConceptTokenizer.build_word_level(concept_words()).save(path)
    (path / FOMTOOL_META).write_text(json.dumps({"image_size": SIZE, "tokenizer": "word-level"}))
    info = {"parameters": params, "build_s": round(time.perf_counter() - t, 1),
            "read_level": SIZE // 14, "mask_side": 4 * (SIZE // 14)}  # fmt: skip
    (path / "bench.json").write_text(json.dumps(info))
    return info


def run(args: list[str], threads: int, log: Path) -> dict:
    """One fomtool stage as a child process: wall time, peak resident memory (the kernel's
    rusage of that child), its --json summary."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": str(threads)}
    t = time.perf_counter()
    with open(log, "w") as out, open(log.with_suffix(".err"), "w") as err:
        child = subprocess.Popen([sys.executable, "-m", "fomtool.cli", *args], env=env,
                                 stdout=out, stderr=err)  # fmt: skip
        _, status, usage = os.wait4(child.pid, 0)
    wall = time.perf_counter() - t
    if os.waitstatus_to_exitcode(status):
        tail = log.with_suffix(".err").read_text()[-2000:]
        raise SystemExit(f"fomtool {' '.join(args)} failed:\n{tail}")
    return {"wall_s": round(wall, 1), "peak_rss_gib": round(usage.ru_maxrss / 2**20, 2),
            "summary": json.loads(log.read_text().strip().splitlines()[-1])}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dir", type=Path, default=Path("runs/real-sam3"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    ckpt = a.dir / "checkpoint"
    info = build_checkpoint(ckpt)
    ws = a.dir / "ws"
    fo = ["--fo", "red_stripe_can"]
    photos = str(ROOT / "fixtures/photos/red_stripe_can")
    if not (ws / "fomtool.toml").exists():
        for step in (
            ["init", str(ws)],
            ["capture", "-w", str(ws), *fo, "--phrase", "red can", "--category", "can",
             "--camera", photos, "--count", "3", "-q"],
            ["capture", "-w", str(ws), "--backgrounds", "--camera",
             str(ROOT / "fixtures/backgrounds"), "-q"],
            ["cutout", "-w", str(ws), *fo],
        ):  # fmt: skip
            subprocess.run([sys.executable, "-m", "fomtool.cli", *step], check=True,
                           capture_output=True)  # fmt: skip
        toml = (ws / "fomtool.toml").read_text()
        toml = toml.replace('checkpoint = "builtin"', f'checkpoint = "{ckpt.resolve()}"')
        (ws / "fomtool.toml").write_text(toml)
    image = sorted((ROOT / "fixtures/photos/red_stripe_can").iterdir())[0]
    rows = {
        "locate": run(["locate", "-w", str(ws), str(image), "--phrase", "red can", "--json"],
                      a.threads, a.dir / "locate.log"),
        "register_one_epoch_two_scenes": run(
            ["register", "-w", str(ws), *fo, "--epochs", "1", "--present", "2", "--absent", "0",
             "--val-present", "1", "--val-absent", "0", "--batch", "2", "--json"], a.threads,
            a.dir / "register.log"),
    }  # fmt: skip
    out = {"model": info, "threads": a.threads, "image_size": SIZE, **rows}
    if a.json:
        print(json.dumps(out))
        return
    print(f"random Sam3Config(): {info['parameters'] / 1e6:.0f} M parameters, {SIZE} px, read "
          f"level {info['read_level']} x {info['read_level']}, masks {info['mask_side']} px; "
          f"{a.threads} thread(s)")  # fmt: skip
    for name, r in rows.items():
        print(f"  {name:32s} {r['wall_s']:8.1f} s   peak {r['peak_rss_gib']:.2f} GiB")


if __name__ == "__main__":
    main()
