"""A tiny FO world for the register / memory / eval-seg tests: a few FOs with synthetic
cutouts, a tiny random Sam3Model checkpoint, and test sets written from composed scenes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from fomtool.data import coco
from fomtool.data.compose import SceneComposer
from fomtool.data.images import write_image
from fomtool.workspace import Workspace, atomic_write_json, atomic_write_text, settings_toml

# Two look-alike "red can"s (same phrase, same group) told apart by their stripe, and a cup.
FOS = {
    "red_can_a": ("red can", "can", "red_cans", (210, 30, 30), (240, 240, 240)),
    "red_can_b": ("red can", "can", "red_cans", (210, 30, 30), (30, 30, 200)),
    "blue_cup": ("blue cup", "cup", None, (30, 60, 210), None),
}
IMAGE_SIZE = 56


def cutout(colour, stripe, h=60, w=36, pad=6, angle=0.0):
    img = np.zeros((h + 2 * pad, w + 2 * pad, 4), np.uint8)
    img[..., :3] = 255
    cx, cy = pad + w // 2, pad + h // 2
    cv2.ellipse(img, (cx, cy), (w // 2, h // 2), angle, 0, 360, (*colour, 255), -1)
    if stripe is not None:
        band = np.zeros(img.shape[:2], np.uint8)
        cv2.ellipse(band, (cx, cy), (w // 2, h // 2), angle, 0, 360, 255, -1)
        rows = slice(pad + int(0.4 * h), pad + int(0.6 * h))
        img[rows][band[rows] > 0, :3] = stripe
    return img


def tiny_checkpoint(
    path: Path, image_size: int = IMAGE_SIZE, seed: int = 0, visual: bool = False
) -> Path:
    """`visual`: the vocabulary also holds SAM3's word for a visual exemplar prompt."""
    import torch
    from transformers import Sam3Model

    from fomtool.seg.config import tiny_config
    from fomtool.seg.sam3 import ConceptTokenizer, Segmenter
    from fomtool.seg.vocabulary import concept_words

    path = Path(path)
    if (path / "model.safetensors").exists():
        return path
    torch.manual_seed(seed)
    tok = ConceptTokenizer.build_word_level(concept_words(visual=visual))
    model = Sam3Model(tiny_config(tok.vocab_size, image_size))
    Segmenter(model, tok, image_size, sha256="").save(path)
    return path


def make_world(
    root: Path, checkpoint: Path, fos=FOS, n_cutouts: int = 3, image_size: int = IMAGE_SIZE,
    captures: bool = False,
) -> Workspace:  # fmt: skip
    """image_size 0: the checkpoint's own input size. `captures`: each cutout's photo too
    (the object on a grey table, twice the cutout's size), named in its index item."""
    ws = Workspace.create(root)
    settings = ws.settings
    settings["segmenter"]["checkpoint"] = str(checkpoint)
    settings["segmenter"]["image_size"] = image_size
    settings["segmenter"]["device"] = "cpu"
    atomic_write_text(ws.root / "fomtool.toml", settings_toml(settings))
    ws = Workspace.open(root)
    for fo_id, (phrase, cat, group, colour, stripe) in fos.items():
        ws.upsert_card(fo_id, phrase=phrase, category=cat, similar_group=group)
        d = ws.cutouts_dir(fo_id)
        items = []
        for k in range(n_cutouts):
            rgba = cutout(colour, stripe, 60 + 8 * k, 36, angle=5 * k)
            item = {"file": f"{k:04d}.png", "flags": [], "ok": True}
            if captures:
                h, w = rgba.shape[:2]
                photo = np.full((2 * h, 2 * w, 3), 120, np.uint8)
                on = rgba[..., 3:] > 0
                photo[h // 2 : h // 2 + h, w : 2 * w] = np.where(on, rgba[..., :3], 120)
                write_image(ws.captures_dir(fo_id) / f"{k:04d}.jpg", photo)
                placed = np.zeros((2 * h, 2 * w, 4), np.uint8)
                placed[h // 2 : h // 2 + h, w : 2 * w] = rgba
                rgba, item["capture"] = placed, f"{k:04d}.jpg"
            write_image(d / f"{k:04d}.png", rgba)
            items.append(item)
        atomic_write_json(d / "index.json", {"method": "test", "items": items})
    return ws


def write_testset(
    ws: Workspace, name: str, images: int = 6, seed: int = 99, size: int = 64
) -> Path:
    """A test set in the sim's layout from composed scenes on other seeds (held out)."""
    comp = SceneComposer.from_workspace(ws, None, size=size, photometric=False)
    cards = ws.cards()
    cats = coco.categories(cards)
    cat_of = {c["name"]: c["id"] for c in cats}
    group_of = {c.id: c.similar_group for c in cards}
    out = ws.testset_dir(name)
    (out / "images").mkdir(parents=True, exist_ok=True)
    imgs, anns = [], []
    rng = np.random.default_rng(seed)
    ids = [c.id for c in cards]
    for i in range(images):
        scene = comp.scene(ids[i % len(ids)], bool(i % 4 != 3), rng)
        name_i = f"{i:06d}.jpg"
        write_image(out / "images" / name_i, scene.image)
        present = [inst.fo_id for inst in scene.instances]
        imgs.append({"id": i, "file_name": name_i, "width": size, "height": size,
                     "fo_ids": present})  # fmt: skip
        for inst in scene.instances:
            ann = coco.annotation(len(anns) + 1, i, cat_of[inst.fo_id], inst.mask)
            anns.append({**ann, "fo_id": inst.fo_id, "similar_group": group_of[inst.fo_id]})
    coco.write_coco(out / "annotations.json", imgs, anns, cats, {"description": name})
    return out
