"""compose speed: scenes/s at 504x504, in memory (what registration draws) and written to disk
(JPEG + RLE + COCO, what `fomtool compose` does). Everything printed is measured in this run.

Cutouts are synthetic photos (fomtool.data.synthetic) cut out with their exact masks: 10 FOs
in 5 similar groups, 6 cutouts each. One registration epoch in the paper is 320 scenes.

    .venv/bin/python bench/benchmarks/bench_compose.py [--scenes 200]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time

import numpy as np

from fomtool import progress
from fomtool.data import synthetic
from fomtool.data.compose import SceneComposer, compose_fo
from fomtool.data.images import write_image
from fomtool.workspace import Workspace, atomic_write_json

SIZE = 504
EPOCH = 320  # 256 present + 64 absent scenes (paper, section 4)


def make_workspace(root: str, rng: np.random.Generator) -> Workspace:
    ws = Workspace.create(root)
    for k in range(10):
        fo_id = f"fo_{k}"
        ws.upsert_card(fo_id, phrase="thing", category="can", similar_group=f"group_{k // 2}")
        items, spec = [], synthetic.random_spec(rng)  # one object, photographed 6 times
        for j in range(6):
            view = dataclasses.replace(
                spec, angle=rng.uniform(-30, 30), scale=rng.uniform(0.3, 0.5)
            )
            rgb, mask = synthetic.photo(view, 240, 320, rng)
            rgba = np.dstack([rgb, mask.astype(np.uint8) * 255])
            write_image(ws.cutouts_dir(fo_id) / f"{j:04d}.png", rgba)
            items.append({"file": f"{j:04d}.png", "flags": [], "ok": True})
        atomic_write_json(ws.cutouts_dir(fo_id) / "index.json", {"method": "exact", "items": items})
    return ws


def in_memory(comp: SceneComposer, n: int) -> str:
    """Scenes/s by the wall clock, and per CPU-second of this process (steadier on a machine
    shared with other jobs)."""
    list(comp.scenes("fo_0", 2, 1, seed=99))  # warm-up (noise field, caches)
    wall, cpu = time.perf_counter(), time.process_time()
    scenes = list(comp.scenes("fo_0", n - n // 5, n // 5, seed=0))
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return f"{len(scenes) / wall:.1f} scenes/s ({len(scenes) / cpu:.1f} per CPU-s)"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=200)
    n = ap.parse_args().scenes
    progress.set_enabled(False)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        ws = make_workspace(f"{tmp}/ws", rng)
        t = time.perf_counter()
        comp = SceneComposer.from_workspace(ws, size=SIZE)
        print(f"load 60 cutouts (320x240 PNG) into a composer: {time.perf_counter() - t:.2f} s")

        print(f"in memory, generated backgrounds, {SIZE}x{SIZE}: {in_memory(comp, n)}")
        plain = SceneComposer(comp.pool, comp.groups, [], SIZE, photometric=False)
        print(f"in memory, no photometric jitter: {in_memory(plain, n)}")
        photos = [(rng.random((720, 1280, 3)) * 255).astype(np.uint8) for _ in range(4)]
        with_photos = SceneComposer(comp.pool, comp.groups, photos, SIZE)
        print(f"in memory, 1280x720 background photos: {in_memory(with_photos, n)}")

        wall, cpu = time.perf_counter(), time.process_time()
        s = compose_fo(ws, "fo_0", n - n // 5, n // 5, seed=0, size=SIZE, composer=comp)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        print(
            f"to disk (JPEG, RLE, COCO, contact sheet): {s['scenes'] / wall:.1f} scenes/s"
            f" ({s['scenes'] / cpu:.1f} per CPU-s)"
        )
        print(f"one {EPOCH}-scene epoch to disk: {EPOCH * cpu / s['scenes']:.1f} CPU-s")
        print(
            f"  {s['instances']} instances, {s['occluded_instances']} partly occluded,"
            f" {s['dropped_instances']} dropped as hidden; absent scenes with a group mate:"
            f" {s['absent_with_group_mate']}"
        )


if __name__ == "__main__":
    main()
