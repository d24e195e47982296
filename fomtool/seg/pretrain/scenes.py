"""The scene cache: scenes rendered once from random simulated worlds, and the frozen tower
parts' maps of each scene computed once (both resumable)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fomtool.seg.pretrain.recipes import Recipe, render_size
from fomtool.seg.sam3 import Segmenter
from fomtool.seg.vocabulary import PATTERN_WORDS

MIN_PIXELS = 12  # instances with fewer visible pixels are dropped from the targets


def render_world_scenes(
    seed: int, n: int, size: int, n_objects: tuple[int, int], groups: int = 0
) -> list[dict]:
    """n scenes of the random world `seed`: dict(image, ids (H, W) uint8, instances); with
    `groups`, the FOs of that many of its similar groups only."""
    from fomtool.sim import scenes, world

    spec = world.generate_world(seed)
    model = world.build_model(spec)
    rng = np.random.default_rng(seed)
    pool = None
    if groups:
        names = sorted(spec.groups())
        keep = rng.choice(len(names), size=min(groups, len(names)), replace=False)
        pool = [o.id for k in sorted(keep) for o in spec.groups()[names[k]]]
    out = []
    for _ in range(n):
        s = scenes.random_scene(spec, model, rng, size=size, n_objects=n_objects, fo_pool=pool)
        ids = np.zeros(s["image"].shape[:2], np.uint8)
        inst = []
        for obj in s["instances"]:
            m = np.asarray(obj["mask"], bool)
            if m.sum() < MIN_PIXELS:
                continue
            inst.append({k: str(obj[k]) for k in ("fo_id", "phrase", "category", "colour")})
            inst[-1]["pattern"] = pattern_of(spec, obj["fo_id"])
            ids[m & (ids == 0)] = len(inst)
        out.append({"image": s["image"], "ids": ids, "instances": inst})
    return out


def pattern_of(spec: Any, fo_id: str) -> str | None:
    """The artwork adjective of an object of the world (None: no artwork, or not an FO)."""
    try:
        family = spec.get(fo_id).pattern
    except (KeyError, AttributeError, ValueError):
        return None
    return PATTERN_WORDS.get(family) if family else None


def attach_patterns(data: SceneSet, worlds: tuple[int, int], per_world: int) -> None:
    """Fill in the artwork of a cache rendered before it was recorded: shards hold the worlds
    in seed order, `per_world` scenes each, so scene i comes from world lo + i // per_world."""
    from fomtool.sim import world

    if all("pattern" in o for inst in data.instances for o in inst):
        return
    specs: dict[int, Any] = {}
    for i, inst in enumerate(data.instances):
        seed = worlds[0] + i // per_world
        if seed not in specs:
            specs[seed] = world.generate_world(seed)
        for o in inst:
            o.setdefault("pattern", pattern_of(specs[seed], o["fo_id"]))


def render_cache(
    cache: Path, split: str, worlds: tuple[int, int], per_world: int, size: int,
    n_objects: tuple[int, int], worlds_per_shard: int = 20, groups: int = 0,
) -> list[Path]:  # fmt: skip
    """Render shards `<split>_NNNN.npz` of `worlds_per_shard` worlds each; existing shards are
    kept, so an interrupted render resumes."""
    from fomtool.progress import track

    cache.mkdir(parents=True, exist_ok=True)
    starts = list(range(worlds[0], worlds[1], worlds_per_shard))
    shards = []
    for k, lo in enumerate(track(starts, f"render {split}")):
        path = cache / f"{split}_{k:04d}.npz"
        shards.append(path)
        if path.exists():
            continue
        scenes_ = []
        for seed in range(lo, min(lo + worlds_per_shard, worlds[1])):
            scenes_ += render_world_scenes(seed, per_world, size, n_objects, groups)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(
            tmp,
            images=np.stack([s["image"] for s in scenes_]),
            ids=np.stack([s["ids"] for s in scenes_]),
            instances=np.array(json.dumps([s["instances"] for s in scenes_])),
        )
        os.replace(tmp, path)
    return shards


def render_caches(r: Recipe, cache: Path) -> tuple[list[Path], list[Path]]:
    """The recipe's training and held-out shards (rendered where missing)."""
    size, n_obj, g = render_size(r), r.n_objects, r.world_groups
    train = render_cache(cache, "train", r.train_worlds, r.scenes_per_world, size, n_obj, groups=g)
    held_out = render_cache(
        cache, "eval", r.eval_worlds, r.eval_scenes_per_world, size, n_obj, groups=g
    )
    return train, held_out


class ShardedMaps:
    """One level's maps of every scene, as the shards' memory-mapped arrays: `maps[i]` reads
    scene i from its shard's file (a concatenation would read them all into memory)."""

    def __init__(self, shards: list[np.ndarray]):
        self.shards = shards
        self.starts = np.cumsum([0, *(len(a) for a in shards)])

    def __len__(self) -> int:
        return int(self.starts[-1])

    def __getitem__(self, i: int) -> np.ndarray:
        k = int(np.searchsorted(self.starts, i, side="right")) - 1
        return self.shards[k][int(i) - int(self.starts[k])]


@dataclass
class SceneSet:
    images: np.ndarray  # (N, S, S, 3) uint8
    ids: np.ndarray  # (N, S, S) uint8, 0 background, k = instance k
    instances: list[list[dict]]
    # the frozen parts' maps, fp16, one per level: memory-mapped from the cache, never read in
    # whole (4,000 scenes of the third generation hold 8.4 GB of them)
    maps: tuple[ShardedMaps, ...] | None = None

    @classmethod
    def load(cls, shards: list[Path], maps: list[list[Path]] | None = None) -> SceneSet:
        ims, ids, inst = [], [], []
        for p in shards:
            z = np.load(p)
            ims.append(z["images"])
            ids.append(z["ids"])
            inst += json.loads(str(z["instances"]))
        levels = None
        if maps:
            levels = tuple(
                ShardedMaps([np.load(m[k], mmap_mode="r") for m in maps])
                for k in range(len(maps[0]))
            )
        return cls(np.concatenate(ims), np.concatenate(ids), inst, levels)

    def __len__(self) -> int:
        return len(self.images)

    def pixels(self, i: int) -> np.ndarray:
        """Visible pixels of each instance of scene i (index 0: background)."""
        if not hasattr(self, "_pixels"):
            self._pixels: dict[int, np.ndarray] = {}
        if i not in self._pixels:
            n = len(self.instances[i]) + 1
            self._pixels[i] = np.bincount(self.ids[i].ravel(), minlength=n)
        return self._pixels[i]


def map_cache(seg: Segmenter, shards: list[Path], batch: int = 16) -> list[list[Path]]:
    """The frozen tower parts' maps of every cached scene (`tower.map_names`), fp16, one `.npy`
    per shard and map beside the shard (memory-mapped when loaded); existing ones are kept
    (resumable). Maps of a frozen ViT carry its weights' digest in their name."""
    from fomtool.progress import track

    tag = ""
    if hasattr(seg.tower, "vit"):
        tag = "-" + module_digest(seg.tower.vit)[:10]
    names = [n + (tag if n.startswith("vit") else "") for n in seg.tower.map_names]
    out = []
    for shard in track(shards, "frozen maps"):
        paths = [shard.with_suffix(f".{n}.npy") for n in names]
        out.append(paths)
        if all(p.exists() for p in paths):
            continue
        images = np.load(shard)["images"]
        levels: list[list[np.ndarray]] = [[] for _ in names]
        for lo in range(0, len(images), batch):
            maps = seg.tower.frozen_maps(seg.preprocess(list(images[lo : lo + batch])))
            for k, m in enumerate(maps):
                levels[k].append(m.half().cpu().numpy())
        for p, chunks in zip(paths, levels, strict=True):
            tmp = p.with_suffix(f".{os.getpid()}.tmp.npy")  # a second process may race us
            np.save(tmp, np.concatenate(chunks))
            os.replace(tmp, p)
    return out


def module_digest(module: torch.nn.Module) -> str:
    """sha256 of a module's weights (names, shapes and values)."""
    import hashlib

    h = hashlib.sha256()
    for k, v in sorted(module.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()
