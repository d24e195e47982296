"""Prompts: what a phrase or a visual exemplar names in a scene, and a training batch."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from fomtool.seg.losses import Target
from fomtool.seg.pretrain.recipes import Recipe
from fomtool.seg.pretrain.scenes import MIN_PIXELS, SceneSet
from fomtool.seg.sam3 import Segmenter
from fomtool.seg.vocabulary import COLOURS, PATTERN_WORDS

ARTWORK = tuple(PATTERN_WORDS.values())


def concept_of(phrase: str) -> tuple[str | None, str, str | None]:
    """(colour or None, category, artwork or None) of a prompt phrase."""
    words = phrase.split()
    colour = next((w for w in words if w in COLOURS), None)
    artwork = next((w for w in words[:-1] if w in ARTWORK), None)
    return colour, words[-1], artwork


def matching(instances: list[dict], phrase: str) -> list[int]:
    """1-based instance ids a phrase names: same category, and same colour and artwork if it
    names them."""
    colour, category, artwork = concept_of(phrase)
    return [
        i + 1
        for i, o in enumerate(instances)
        if o["category"] == category
        and (colour is None or o["colour"] == colour)
        and (artwork is None or o.get("pattern") == artwork)
    ]


def sample_prompt(instances: list[dict], rng: np.random.Generator, r: Recipe) -> str:
    """A training phrase: a present concept, or an absent one (mostly a near miss)."""
    cats = sorted({o["category"] for o in instances})
    all_cats = sorted(set(cats) | set(all_categories()))
    if instances and rng.random() >= r.absent_frac:
        o = instances[int(rng.integers(len(instances)))]
        if rng.random() < r.category_only_frac:
            return o["category"]
        if r.pattern_frac and o.get("pattern") and rng.random() < r.pattern_frac:
            return f"{o['pattern']} {o['colour']} {o['category']}"
        return f"{o['colour']} {o['category']}"
    if r.pattern_near_miss and instances and rng.random() < r.pattern_near_miss:
        # the scene's own colour + category with artwork none of its instances wears
        o = instances[int(rng.integers(len(instances)))]
        others = [
            w for w in ARTWORK if not matching(instances, f"{w} {o['colour']} {o['category']}")
        ]
        if others:
            return f"{rng.choice(others)} {o['colour']} {o['category']}"
    colours = sorted({o["colour"] for o in instances})
    for _ in range(20):
        u = rng.random()
        if colours and u < r.colour_near_miss:  # a present colour on another category
            phrase = f"{rng.choice(colours)} {rng.choice(all_cats)}"
        elif cats and u < r.colour_near_miss + 0.7 * (1 - r.colour_near_miss):
            # a present category in another colour
            phrase = f"{rng.choice(COLOURS)} {rng.choice(cats)}"
        elif rng.random() < 0.8:
            phrase = f"{rng.choice(COLOURS)} {rng.choice(all_cats)}"
        else:
            phrase = str(rng.choice(all_cats))
        if not matching(instances, phrase):
            return phrase
    return str(rng.choice(all_cats))  # pragma: no cover - a scene holding every concept


def all_categories() -> list[str]:
    """Every object category a scene can hold (FOs and distractors)."""
    try:
        from fomtool.sim.world import DISTRACTOR_CATEGORIES, FO_CATEGORIES
    except ImportError:
        from fomtool.workspace import CATEGORIES as FO_CATEGORIES

        DISTRACTOR_CATEGORIES = ()
    return [*FO_CATEGORIES, *DISTRACTOR_CATEGORIES]


def target_for(ids: np.ndarray, instances: list[dict], phrase: str) -> Target:
    hits = matching(instances, phrase)
    if not hits:
        return Target.absent(ids.shape)
    masks = torch.from_numpy(np.stack([ids == k for k in hits])).float()
    return Target(masks)


def make_batch(data: SceneSet, seg: Segmenter, rng: np.random.Generator, r: Recipe) -> Batch:
    idx = list(rng.integers(len(data), size=r.batch_scenes))
    images, flips, scene_of, prompts, targets = [], [], [], [], []
    views: list[int] = []  # the scenes exemplar boxes lie on
    for j, i in enumerate(idx):
        if data.maps is None:
            im, ids = augment(data.images[i], data.ids[i], rng)
            images.append(im)
        else:  # cached backbone maps: a flip of the maps stands in for a flip of the image
            flips.append(bool(rng.random() < 0.5))
            ids = np.ascontiguousarray(data.ids[i][:, ::-1] if flips[-1] else data.ids[i])
        for _ in range(r.prompts_per_scene):
            ex = None
            if r.exemplar_frac and rng.random() < r.exemplar_frac:
                ex = sample_exemplar(data, int(i), rng, r.scenes_per_world,
                                     rng.random() < r.absent_frac,
                                     rng.random() < r.exemplar_negative)  # fmt: skip
            scene_of.append(j)
            if ex is None:
                phrase = sample_prompt(data.instances[i], rng, r)
                prompts.append(phrase)
                targets.append(target_for(ids, data.instances[i], phrase))
                continue
            view, boxes, labels, named, _ = ex
            if view not in views:  # the exemplar's scene rides along after the batch, unflipped
                views.append(view)
            prompts.append(Exemplar(r.batch_scenes + views.index(view), boxes, labels))
            hit = [k for k, o in enumerate(data.instances[i], 1) if o["fo_id"] == named]
            targets.append(Target(torch.from_numpy(np.stack([ids == k for k in hit])).float())
                           if hit else Target.absent(ids.shape))  # fmt: skip
    idx += views
    flips += [False] * len(views)
    if data.maps is None:
        images += [data.images[v] for v in views]
        return Batch(seg.preprocess(images), scene_of, prompts, targets)
    maps = []
    for level in data.maps:
        m = torch.from_numpy(np.stack([level[i] for i in idx]).astype(np.float32))
        flip = torch.tensor(flips)[:, None, None, None]
        maps.append(torch.where(flip, m.flip(-1), m).to(seg.device))
    return Batch(tuple(maps), scene_of, prompts, targets)


@dataclass
class Exemplar:
    """A visual exemplar prompt: boxes (K, 4) xyxy normalised on scene `view` of the batch,
    labels (K,) 1 positive, 0 negative, -10 padding."""

    view: int
    boxes: np.ndarray
    labels: np.ndarray


@dataclass
class Batch:
    inputs: torch.Tensor | tuple  # pixels, or the cached frozen maps, of every scene used
    scene_of: list[int]  # per prompt: the scene it searches
    prompts: list[str | Exemplar]
    targets: list[Target]


EXEMPLAR_PIXELS = 64  # an exemplar box is drawn only around an object at least this visible


def lookalike(a: dict, b: dict) -> bool:
    """Two instances of one similar group: same category and colour, different objects."""
    same = a["category"] == b["category"] and a["colour"] == b["colour"]
    return same and a["fo_id"] != b["fo_id"]


def sample_exemplar(
    data: SceneSet, i: int, rng: np.random.Generator, per_world: int, absent: bool,
    negative: bool,
) -> tuple[int, np.ndarray, np.ndarray, str | None, dict] | None:  # fmt: skip
    """An exemplar prompt for scene i from another scene of its world: (that scene, boxes
    (2, 4), labels (2,), the object it names in scene i or None when `absent`, the instance
    the positive box shows). Present: an
    object of scene i as seen in the other scene. Absent: an object of the other scene that
    scene i does not hold, a look-alike of one it holds where there is one (7 in 10). With
    `negative`, a look-alike's box in the exemplar's scene is added as a negative. None when
    the world offers no such view."""
    w0 = i // per_world * per_world
    here = data.instances[i]
    names = {o["fo_id"] for o in here}
    views = [
        (j, k) for j in range(w0, min(w0 + per_world, len(data))) if j != i
        for k in range(1, len(data.instances[j]) + 1) if data.pixels(j)[k] >= EXEMPLAR_PIXELS
    ]  # fmt: skip

    def obj(v: tuple[int, int]) -> dict:
        return data.instances[v[0]][v[1] - 1]

    if absent:
        views = [v for v in views if obj(v)["fo_id"] not in names]
        near = [v for v in views if any(lookalike(obj(v), o) for o in here)]
        views = near if near and rng.random() < 0.7 else views
    else:
        views = [v for v in views if obj(v)["fo_id"] in names]
    if not views:
        return None
    j, k = views[int(rng.integers(len(views)))]
    o = obj((j, k))
    boxes = np.zeros((2, 4), np.float32)
    labels = np.array([1, -10])
    boxes[0] = box_of(data.ids[j] == k)
    mates = [
        m for m, p in enumerate(data.instances[j], 1)
        if lookalike(p, o) and data.pixels(j)[m] >= EXEMPLAR_PIXELS
    ]  # fmt: skip
    if negative and mates:
        boxes[1] = box_of(data.ids[j] == mates[int(rng.integers(len(mates)))])
        labels[1] = 0
    return j, boxes, labels, None if absent else o["fo_id"], o


def box_of(mask: np.ndarray) -> np.ndarray:
    """The tight xyxy box of a mask, normalised to [0, 1] (pixel edges)."""
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    return np.array([xs.min() / w, ys.min() / h, (xs.max() + 1) / w, (ys.max() + 1) / h],
                    np.float32)  # fmt: skip


def prompt_tokens(
    seg: Segmenter, vis: Any, prompts: list[str | Exemplar]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Tokens of a batch of phrase and exemplar prompts, one row each; phrase rows are padded
    (invalid tokens) to the exemplar rows' length."""
    text = [p for p in prompts if isinstance(p, str)]
    shown = [p for p in prompts if isinstance(p, Exemplar)]
    rows: list[tuple[torch.Tensor, torch.Tensor]] = []
    if text:
        rows += list(zip(*seg.concept_tokens(text), strict=True))
    if shown:
        boxes = torch.from_numpy(np.stack([p.boxes for p in shown]))
        labels = torch.from_numpy(np.stack([p.labels for p in shown]))
        tokens, valid = seg.exemplar_tokens(vis.select([p.view for p in shown]), boxes, labels)
        rows += list(zip(tokens, valid, strict=True))
    length = max(t.shape[0] for t, _ in rows)
    order = [i for i, p in enumerate(prompts) if isinstance(p, str)]
    order += [i for i, p in enumerate(prompts) if isinstance(p, Exemplar)]
    out_t, out_v = [None] * len(prompts), [None] * len(prompts)
    for i, (t, v) in zip(order, rows, strict=True):
        pad = length - t.shape[0]
        out_t[i] = F.pad(t, (0, 0, 0, pad))
        out_v[i] = F.pad(v, (0, pad), value=False)
    return torch.stack(out_t), torch.stack(out_v)


def augment(
    image: np.ndarray, ids: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A random horizontal flip and brightness gain (brightness only: hue is the concept)."""
    if rng.random() < 0.5:
        image, ids = image[:, ::-1], ids[:, ::-1]
    gain = rng.uniform(0.85, 1.15)
    return np.clip(image.astype(np.float32) * gain, 0, 255).astype(np.uint8), ids


def instance_batch(
    data: SceneSet, seg: Segmenter, rng: np.random.Generator, r: Recipe
) -> tuple[torch.Tensor, torch.Tensor, list[int], list[str]]:
    """Up to `instance_scenes` augmented scenes of one random world (pixels, or with cached
    maps those maps, unflipped), and every instance's mask, scene, object id and artwork (None:
    none): the same object recurs across scenes, its mates beside it."""
    worlds = len(data) // r.scenes_per_world
    first = int(rng.integers(worlds)) * r.scenes_per_world
    picked = rng.permutation(r.scenes_per_world)[: r.instance_scenes]
    images, masks, scene_of, labels, artwork = [], [], [], [], []
    for j, i in enumerate(first + picked):
        if data.maps is None:
            im, ids = augment(data.images[i], data.ids[i], rng)
            images.append(im)
        else:
            ids = data.ids[i]
        for k, o in enumerate(data.instances[i], start=1):
            m = ids == k
            if m.sum() >= MIN_PIXELS:
                masks.append(m)
                scene_of.append(j)
                labels.append(o["fo_id"])
                artwork.append(o.get("pattern"))
    stacked = torch.from_numpy(np.stack(masks)) if masks else torch.zeros(0, *ids.shape, dtype=bool)
    if data.maps is not None:
        scenes = list(first + picked)
        maps = tuple(
            torch.from_numpy(np.stack([level[i] for i in scenes]).astype(np.float32)).to(seg.device)
            for level in data.maps
        )
        return maps, stacked, scene_of, labels, artwork
    return seg.preprocess(images), stacked, scene_of, labels, artwork
