"""The segmenter adapter: one frozen `transformers.Sam3Model` with injectable prompt tokens.

The same lines serve the real SAM3 (a local checkpoint directory) and the embedded default
(`fomtool/seg/builtin/`, a small Sam3Model pretrained on the simulated world). The model is
wrapped, never edited: it is frozen, and concept tokens - from a phrase, or from an FO memory -
are injected where SAM3 puts its projected text features (`text_embeds`).

    seg = Segmenter.load("builtin")
    vis = seg.vision(seg.preprocess([image]))            # one vision pass, cacheable
    C, valid = seg.concept_tokens(["red can", "blue cup"])
    out = seg.forward(vis, C, valid)                      # 2 prompts share the vision pass
    dets = seg.detect(out, out_size=image.shape[:2])      # top-1 accepted detection per prompt
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from fomtool.errors import FomtoolError
from fomtool.seg.vocabulary import VISUAL_PROMPT
from fomtool.workspace import MAX_IMAGE_SIZE, file_sha256

BUILTIN_DIR = Path(__file__).parent / "builtin"
MAX_TOKENS = 32  # SAM3 pads every prompt to 32 text tokens
REAL_SAM3_IMAGE_SIZE = 504  # default input size for a real SAM3 checkpoint (evaluation)
BUILTIN_IMAGE_SIZE = 168  # the shipped embedded model's input size (fomtool.seg.pretrain)
FOMTOOL_META = "fomtool.json"  # written beside a checkpoint pretrained by fomtool
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


# ---------------------------------------------------------------------------------------------
# Vision features: computed once per image, reused across prompts and epochs.


@dataclass
class VisionFeatures:
    """The FPN maps of a batch of images. `fpn[i]` is (B, D, h_i, w_i) at scales x4, x2, x1,
    x0.5 of the stride-14 grid; `pos[i]` is its sine position encoding, (1, D, h_i, w_i),
    identical for every image, so it is stored once."""

    fpn: tuple[Tensor, ...]
    pos: tuple[Tensor, ...]

    def __len__(self) -> int:
        return self.fpn[0].shape[0]

    def to(self, device: Any = None, dtype: torch.dtype | None = None) -> VisionFeatures:
        return VisionFeatures(
            tuple(t.to(device=device, dtype=dtype) for t in self.fpn),
            tuple(t.to(device=device, dtype=dtype) for t in self.pos),
        )

    def select(self, index: int | list[int] | Tensor) -> VisionFeatures:
        """The features of some images of the batch (an int keeps a batch of one)."""
        if isinstance(index, int):
            index = [index]
        idx = torch.as_tensor(index, dtype=torch.long, device=self.fpn[0].device)
        return VisionFeatures(tuple(t.index_select(0, idx) for t in self.fpn), self.pos)

    def __getitem__(self, index: int | list[int] | Tensor) -> VisionFeatures:
        return self.select(index)

    def expand(self, batch: int) -> VisionFeatures:
        """One image's features viewed as a batch of `batch` (no copy): N prompts, one image."""
        if len(self) == batch:
            return self
        if len(self) != 1:
            raise ValueError(f"cannot broadcast vision batch {len(self)} to {batch}")
        return VisionFeatures(tuple(t.expand(batch, -1, -1, -1) for t in self.fpn), self.pos)

    def detach(self) -> VisionFeatures:
        return VisionFeatures(tuple(t.detach() for t in self.fpn), self.pos)

    @staticmethod
    def cat(items: list[VisionFeatures]) -> VisionFeatures:
        levels = zip(*(v.fpn for v in items), strict=True)
        return VisionFeatures(tuple(torch.cat(level, 0) for level in levels), items[0].pos)

    def mask_pooled(self, masks: Tensor, image_of: list[int] | Tensor) -> Tensor:
        """(N, 3 D): the x4, x2 and x1 maps averaged under each of N masks ((N, H, W) at any
        resolution; mask n lies on image `image_of[n]`), the levels side by side."""
        m = masks.float()[:, None]
        idx = torch.as_tensor(image_of, dtype=torch.long, device=self.fpn[0].device)
        pooled = []
        for f in self.fpn[:3]:
            w = F.interpolate(m, size=f.shape[-2:], mode="area").to(f)
            pooled.append((f.index_select(0, idx) * w).sum((2, 3)) / w.sum((2, 3)).clamp_min(1e-6))
        return torch.cat(pooled, 1)


# ---------------------------------------------------------------------------------------------
# Outputs


@dataclass
class SegOutput:
    """Per prompt (B) and query (Q): the last decoder layer, plus every layer in `aux`.

    boxes are normalised to [0, 1] of the (square-resized) input, i.e. of the original image.
    """

    logits: Tensor  # (B, Q)
    presence_logits: Tensor  # (B, 1)
    boxes_xyxy: Tensor  # (B, Q, 4)
    boxes_cxcywh: Tensor  # (B, Q, 4)
    mask_logits: Tensor  # (B, Q, h, w), h = w = 4 * image_size / 14
    semantic_logits: Tensor | None = None  # (B, 1, h, w): the model's own semantic head
    aux: dict[str, Tensor] = field(default_factory=dict)  # per decoder layer: (L, B, ...)

    @property
    def scores(self) -> Tensor:
        return self.logits.sigmoid() * self.presence_logits.sigmoid()

    @property
    def presence(self) -> Tensor:
        return self.presence_logits.sigmoid()[:, 0]

    def __len__(self) -> int:
        return self.logits.shape[0]


@dataclass
class Detection:
    mask: np.ndarray  # (H, W) bool
    box_xyxy: tuple[float, float, float, float]  # pixels of the original image
    score: float
    presence: float
    query: int


# ---------------------------------------------------------------------------------------------
# Tokenizers: a word-level tokenizer for fomtool's own checkpoints, CLIP's for real SAM3.


class ConceptTokenizer:
    """Phrase -> (input_ids, attention_mask), both (B, 32)."""

    def __init__(self, tokenizer: Any, word_level: bool):
        self.tok = tokenizer
        self.word_level = word_level

    @classmethod
    def from_dir(cls, path: Path) -> ConceptTokenizer:
        path = Path(path)
        if (path / FOMTOOL_META).exists():
            from tokenizers import Tokenizer

            return cls(Tokenizer.from_file(str(path / "tokenizer.json")), word_level=True)
        from transformers import AutoTokenizer

        try:
            tok = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
        except Exception as e:
            raise FomtoolError(
                f"no usable tokenizer in {path} ({type(e).__name__}): a SAM3 checkpoint "
                "directory needs its CLIP tokenizer files (tokenizer.json or vocab.json + "
                "merges.txt, tokenizer_config.json)"
            ) from None
        return cls(tok, word_level=False)

    @classmethod
    def build_word_level(cls, words: list[str]) -> ConceptTokenizer:
        from tokenizers import Tokenizer, models, normalizers, pre_tokenizers

        from fomtool.seg.vocabulary import SPECIAL_TOKENS

        vocab = {w: i for i, w in enumerate([*SPECIAL_TOKENS, *words])}
        tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="[UNK]"))
        tok.normalizer = normalizers.Lowercase()
        tok.pre_tokenizer = pre_tokenizers.Whitespace()
        return cls(tok, word_level=True)

    @property
    def vocab_size(self) -> int:
        return self.tok.get_vocab_size() if self.word_level else len(self.tok)

    @property
    def words(self) -> list[str]:
        from fomtool.seg.vocabulary import SPECIAL_TOKENS

        vocab = self.tok.get_vocab()
        return [
            w for w, _ in sorted(vocab.items(), key=lambda kv: kv[1]) if w not in SPECIAL_TOKENS
        ]

    def save(self, path: Path) -> None:
        if self.word_level:
            self.tok.save(str(Path(path) / "tokenizer.json"))
        else:
            self.tok.save_pretrained(str(path))

    def __call__(self, phrases: list[str]) -> tuple[Tensor, Tensor]:
        if self.word_level:
            return self._encode_words(phrases)
        enc = self.tok(
            phrases, padding="max_length", max_length=MAX_TOKENS, truncation=True,
            return_tensors="pt",
        )  # fmt: skip
        return enc["input_ids"], enc["attention_mask"]

    def _encode_words(self, phrases: list[str]) -> tuple[Tensor, Tensor]:
        vocab = self.tok.get_vocab()
        bos, eos, pad = vocab["[BOS]"], vocab["[EOS]"], vocab["[PAD]"]
        ids = torch.full((len(phrases), MAX_TOKENS), pad, dtype=torch.long)
        mask = torch.zeros((len(phrases), MAX_TOKENS), dtype=torch.long)
        for i, phrase in enumerate(phrases):
            words = phrase.lower().split()
            unknown = [w for w in words if w not in vocab]
            if unknown or not words:
                what = f"unknown words {', '.join(unknown)}" if unknown else "empty"
                raise FomtoolError(
                    f"phrase {phrase!r}: {what}; the builtin segmenter knows: "
                    f"{' '.join(self.words)}"
                )
            row = [bos, *(vocab[w] for w in words), eos][:MAX_TOKENS]
            ids[i, : len(row)] = torch.tensor(row)
            mask[i, : len(row)] = 1
        return ids, mask


# ---------------------------------------------------------------------------------------------
# Checkpoint files and identity


def resolve_checkpoint(checkpoint: str | Path) -> Path:
    path = BUILTIN_DIR if str(checkpoint) == "builtin" else Path(checkpoint).expanduser()
    what = "the builtin segmenter" if str(checkpoint) == "builtin" else "segmenter checkpoint"
    if not path.is_dir():
        raise FomtoolError(
            f"{what} directory not found: {path} (expected a local SAM3 checkpoint directory "
            "holding config.json, model.safetensors and the tokenizer files)"
        )
    missing = [n for n in ("config.json",) if not (path / n).is_file()]
    if not weight_files(path):
        missing.append("model.safetensors")
    if missing:
        raise FomtoolError(
            f"{what} in {path} is incomplete: missing {', '.join(missing)} (a checkpoint "
            "directory holds config.json + model.safetensors (+ tokenizer files); nothing is "
            "downloaded)"
        )
    return path


def weight_files(path: Path) -> list[Path]:
    single = path / "model.safetensors"
    if single.is_file():
        return [single]
    index = path / "model.safetensors.index.json"
    if index.is_file():
        names = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        files = [path / n for n in names]
        return files if all(f.is_file() for f in files) else []
    return []


def checkpoint_sha256(path: Path) -> str:
    """The identity of a checkpoint's weights; for fomtool's own models with a packaged
    backbone, of the checkpoint's file and the backbone's weights together."""
    files = weight_files(Path(path))
    if len(files) == 1:
        digest = file_sha256(files[0])
    else:
        h = hashlib.sha256()
        for f in files:
            h.update(file_sha256(f).encode())
        digest = h.hexdigest()
    if "tower" in _read_meta(Path(path)):
        from fomtool.seg.efficientnet_lite import weights_path
        from fomtool.seg.tower import combined_sha256

        digest = combined_sha256(digest, file_sha256(weights_path()))
    return digest


def image_size_for(settings: dict[str, Any]) -> int:
    """The input size a segmenter of `ws.settings["segmenter"]` runs at, without loading it:
    `image_size`, or where that is 0 the checkpoint's own (builtin: its pretraining size; a
    real SAM3 directory: 504)."""
    size = int(settings.get("image_size", 0) or 0)
    if size:
        return size
    checkpoint = settings.get("checkpoint", "builtin")
    if str(checkpoint) == "builtin" and not (BUILTIN_DIR / FOMTOOL_META).is_file():
        return BUILTIN_IMAGE_SIZE  # before `make pretrain` has exported it
    path = resolve_checkpoint(checkpoint)
    return int(_read_meta(path).get("image_size", REAL_SAM3_IMAGE_SIZE))


def load_config(path: Path) -> Any:
    from transformers import Sam3Config

    raw = json.loads((path / "config.json").read_text())
    # The hub's facebook/sam3 is a sam3_video config; its detector is the Sam3Model.
    if isinstance(raw.get("detector_config"), dict):
        return Sam3Config(**raw["detector_config"])
    return Sam3Config.from_pretrained(str(path), local_files_only=True)


# ---------------------------------------------------------------------------------------------
# The adapter


class Segmenter:
    def __init__(
        self,
        model: Any,
        tokenizer: ConceptTokenizer,
        image_size: int,
        sha256: str,
        checkpoint: str = "",
    ):
        self.model = model.eval().requires_grad_(False)
        self.tokenizer = tokenizer
        self.image_size = int(image_size)
        self.sha256 = sha256
        self.checkpoint = checkpoint
        self.hidden_size = int(model.config.detr_encoder_config.hidden_size)
        from fomtool.seg.tower import CnnTower

        # the vision tower: SAM3's own ViT, or (fomtool's embedded model) one with a frozen
        # CNN that reads `px_per_cell` pixels per cell of the same stride-14 grid
        tower = model.vision_encoder
        self.tower = tower if isinstance(tower, CnnTower) else None
        # the first of the x4, x2, x1 levels the mask decoder reads (0 for SAM3's own tower)
        self.mask_from = int(getattr(self.tower, "mask_from", 0))
        grid = self.image_size // 14
        self.pixel_size = grid * tower.px_per_cell if self.tower is not None else self.image_size
        p = next(model.parameters())
        self.device, self.dtype = p.device, p.dtype

    # -- construction -----------------------------------------------------------------------

    @classmethod
    def load(
        cls,
        checkpoint: str | Path = "builtin",
        image_size: int | None = None,
        device: str = "auto",
        dtype: str = "fp32",
    ) -> Segmenter:
        from transformers import Sam3Model

        path = resolve_checkpoint(checkpoint)
        if dtype not in DTYPES:
            raise FomtoolError(f"segmenter dtype {dtype!r}: use one of {', '.join(DTYPES)}")
        meta = _read_meta(path)
        config = load_config(path)
        size = int(image_size or 0) or int(meta.get("image_size", REAL_SAM3_IMAGE_SIZE))
        patch = int(config.vision_config.backbone_config.patch_size)
        if size % patch or not 2 * patch <= size <= MAX_IMAGE_SIZE:
            raise FomtoolError(f"segmenter image_size {size} must be a multiple of {patch} "
                               f"from {2 * patch} to {MAX_IMAGE_SIZE}")  # fmt: skip
        # the config's image size is its ViT's input: the third generation's ViT keeps its own
        config.image_size = int(meta.get("tower", {}).get("vit_size") or size)
        tokenizer = ConceptTokenizer.from_dir(path)
        if "tower" in meta:  # fomtool's own: SAM3's heads over a packaged CNN + trained neck
            from fomtool.seg import tower

            model = Sam3Model(config)
            tower.attach(model, meta["tower"])
            tower.load_weights(model, weight_files(path)[0])
            model.to(resolve_device(device), DTYPES[dtype])
        else:
            with _quiet_transformers():
                model = Sam3Model.from_pretrained(
                    str(path), config=config, local_files_only=True, dtype=DTYPES[dtype]
                )
            model.to(resolve_device(device))
        return cls(model, tokenizer, size, checkpoint_sha256(path), str(checkpoint))

    @classmethod
    def from_settings(cls, settings: dict[str, Any]) -> Segmenter:
        """From `ws.settings["segmenter"]` (checkpoint, image_size (0 = its own), device, dtype)."""
        return cls.load(
            settings.get("checkpoint", "builtin"),
            int(settings.get("image_size", 0) or 0) or None,
            settings.get("device", "auto"),
            settings.get("dtype", "fp32"),
        )

    def save(self, path: Path, meta: dict[str, Any] | None = None) -> Path:
        """Write a checkpoint directory `load` reads back (config, weights, tokenizer)."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        info = {"image_size": self.image_size, "tokenizer": "word-level", **(meta or {})}
        if self.tower is not None:
            from safetensors.torch import save_file

            from fomtool.seg.tower import tower_state

            self.model.config.to_json_file(str(path / "config.json"))
            save_file(tower_state(self.model), str(path / "model.safetensors"))
            info["tower"] = self.tower.spec()
        else:
            with _quiet_transformers():
                self.model.save_pretrained(str(path))
        self.tokenizer.save(path)
        if self.tokenizer.word_level:
            (path / FOMTOOL_META).write_text(json.dumps(info, indent=2) + "\n")
        self.sha256 = checkpoint_sha256(path)
        return path

    # -- the pipeline -----------------------------------------------------------------------

    def preprocess(self, images: list[np.ndarray]) -> Tensor:
        """RGB uint8 (H, W, 3) images -> pixel_values (B, 3, P, P): resize, /255, mean=std=0.5.
        P is the tower's input size: `image_size` for SAM3's ViT (14 px per grid cell), 16 px
        per cell for the embedded CNN tower."""
        s = self.pixel_size
        out = np.empty((len(images), s, s, 3), dtype=np.float32)
        for i, im in enumerate(images):
            if im.ndim != 3 or im.shape[2] != 3:
                raise FomtoolError(f"expected an RGB image (H, W, 3), got shape {im.shape}")
            shrink = im.shape[0] > s or im.shape[1] > s
            interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
            out[i] = cv2.resize(im, (s, s), interpolation=interp)
        pixels = torch.from_numpy(out).permute(0, 3, 1, 2).div_(255.0).sub_(0.5).div_(0.5)
        return pixels.to(self.device, self.dtype)

    def vision(self, pixel_values: Tensor) -> VisionFeatures:
        """The vision pass (the tower: ViT or CNN, + FPN neck). No gradients reach a frozen
        model."""
        v = self.model.vision_encoder(pixel_values.to(self.device, self.dtype))
        return VisionFeatures(
            tuple(v.fpn_hidden_states), tuple(p[:1] for p in v.fpn_position_encoding)
        )

    def concept_tokens(self, phrases: list[str]) -> tuple[Tensor, Tensor]:
        """Phrases -> C (B, 32, D), SAM3's projected text tokens, and valid (B, 32) bool."""
        ids, mask = self.tokenizer(list(phrases))
        ids, mask = ids.to(self.device), mask.to(self.device)
        text = self.model.text_encoder(input_ids=ids, attention_mask=mask, return_dict=True)
        return self.model.text_projection(text.last_hidden_state), mask.bool()

    def exemplar_tokens(
        self,
        vision: VisionFeatures,
        boxes_xyxy: Tensor,
        labels: Tensor,
        phrase: str = VISUAL_PROMPT,
    ) -> tuple[Tensor, Tensor]:
        """Visual exemplar prompts through SAM3's own geometry encoder: boxes (B, K, 4), xyxy
        normalised to [0, 1] of the images of `vision` (one per prompt, or one for all),
        labels (B, K): 1 positive, 0 negative, -10 padding. Returns the prompt tokens as
        `Sam3Model.forward` builds them (the phrase's text tokens, then the geometry
        tokens) and their valid mask, for `forward` on any image: the exemplar may lie on
        another view than the one searched, which is how an FO's cutouts prompt it."""
        from transformers.models.sam3 import modeling_sam3

        m = self.model
        b = boxes_xyxy.shape[0]
        vision = vision.expand(b)
        text, text_valid = self.concept_tokens([phrase] * b)
        labels = labels.to(self.device).long()
        boxes = xyxy_to_cxcywh(boxes_xyxy.to(self.device, self.dtype))
        if not hasattr(modeling_sam3, "torchvision"):  # its box pooling, from torch alone
            modeling_sam3.torchvision = _TorchvisionOps
        geo = m.geometry_encoder(
            box_embeddings=boxes,
            box_mask=labels != -10,
            box_labels=torch.where(labels == -10, 0, labels),
            img_feats=vision.fpn[:-1],
            img_pos_embeds=tuple(p.expand(b, -1, -1, -1) for p in vision.pos[:-1]),
        )
        tokens = torch.cat([text, geo.last_hidden_state.to(text.dtype)], 1)
        return tokens, torch.cat([text_valid, geo.attention_mask.bool()], 1)

    def forward(self, vision: VisionFeatures, tokens: Tensor, valid: Tensor) -> SegOutput:
        """The heads on injected prompt tokens (B, T, D); gradients flow back to `tokens`.

        Mirrors `Sam3Model.forward` for text-only prompts (a test checks it is identical),
        and also returns every decoder layer's boxes, logits and presence in `aux`.
        """
        m = self.model
        b = tokens.shape[0]
        vision = vision.expand(b)
        tokens = tokens.to(self.dtype)
        valid = valid.to(tokens.device).bool()
        fpn = list(vision.fpn[:-1])  # SAM3's heads use the x4, x2 and x1 levels
        pos = vision.pos[-2].expand(b, -1, -1, -1)
        enc = m.detr_encoder(
            vision_features=[fpn[-1]],
            text_features=tokens,
            vision_pos_embeds=[pos],
            text_mask=valid,
        )
        dec = m.detr_decoder(
            vision_features=enc.last_hidden_state,
            text_features=enc.text_features,
            vision_pos_encoding=enc.pos_embeds_flattened,
            text_mask=valid,
            spatial_shapes=enc.spatial_shapes,
        )
        hidden = dec.intermediate_hidden_states  # (L, B, Q, D)
        offsets = m.detr_decoder.box_head(hidden)
        cxcywh = (_inverse_sigmoid(dec.reference_boxes) + offsets).sigmoid()
        xyxy = cxcywh_to_xyxy(cxcywh)
        logits = m.dot_product_scoring(
            decoder_hidden_states=hidden, text_features=enc.text_features, text_mask=valid
        ).squeeze(-1)
        masks = m.mask_decoder(
            decoder_queries=hidden[-1],
            backbone_features=fpn[self.mask_from :],
            encoder_hidden_states=enc.last_hidden_state,
            prompt_features=tokens,
            prompt_mask=valid,
        )
        return SegOutput(
            logits=logits[-1],
            presence_logits=dec.presence_logits[-1],
            boxes_xyxy=xyxy[-1],
            boxes_cxcywh=cxcywh[-1],
            mask_logits=masks.pred_masks,
            semantic_logits=masks.semantic_seg,
            aux={
                "logits": logits,
                "presence_logits": dec.presence_logits,
                "boxes_xyxy": xyxy,
                "boxes_cxcywh": cxcywh,
            },
        )

    @torch.no_grad()
    def segment(self, images: list[np.ndarray], phrases: list[str]) -> SegOutput:
        """Text-prompt mode: every phrase on every image (B = images x phrases, image-major)."""
        vis = self.vision(self.preprocess(images))
        c, valid = self.concept_tokens(phrases)
        n = len(phrases)
        vis = vis.select([i for i in range(len(images)) for _ in range(n)])
        return self.forward(vis, c.repeat(len(images), 1, 1), valid.repeat(len(images), 1))

    def fpn_features(self, vision: VisionFeatures, level: int = 2) -> Tensor:
        """One FPN level, (B, D, h, w): level 2 is the stride-14 map (24x24 at 336 px)."""
        return vision.fpn[level]

    # -- post-processing as the paper's authors do it ----------------------------------------

    def detect(
        self,
        out: SegOutput,
        threshold: float = 0.5,
        nms_iou: float = 0.8,
        out_size: tuple[int, int] | None = None,
    ) -> list[Detection | None]:
        """The top accepted detection of every prompt, or None where nothing is accepted."""
        return [d[0] if d else None for d in self.detections(out, threshold, nms_iou, out_size)]

    def detections(
        self,
        out: SegOutput,
        threshold: float = 0.5,
        nms_iou: float = 0.8,
        out_size: tuple[int, int] | None = None,
    ) -> list[list[Detection]]:
        """All accepted detections per prompt after mask-NMS, best first."""
        h, w = out_size or (self.image_size, self.image_size)
        scores = out.scores.float()
        presence = out.presence.float()
        result = []
        for b in range(len(out)):
            keep = torch.nonzero(scores[b] >= threshold).flatten()
            keep = keep[scores[b, keep].argsort(descending=True)]
            dets: list[Detection] = []
            if len(keep):
                probs = F.interpolate(
                    out.mask_logits[b, keep][None].float(), size=(h, w), mode="bilinear",
                    align_corners=False,
                )[0].sigmoid()  # fmt: skip
                masks = probs > 0.5
                for j in mask_nms(masks, nms_iou):
                    q = int(keep[j])
                    box = out.boxes_xyxy[b, q].float().clamp(0, 1) * torch.tensor([w, h, w, h])
                    dets.append(
                        Detection(
                            mask=masks[j].cpu().numpy(),
                            box_xyxy=tuple(float(x) for x in box.tolist()),
                            score=float(scores[b, q]),
                            presence=float(presence[b]),
                            query=q,
                        )
                    )
            result.append(dets)
        return result


# ---------------------------------------------------------------------------------------------
# Helpers


def mask_nms(masks: Tensor, iou_threshold: float) -> list[int]:
    """Greedy NMS on masks (N, H, W) bool sorted best first: indices kept."""
    flat = masks.flatten(1).float()
    inter = flat @ flat.T
    area = flat.sum(1)
    iou = inter / (area[:, None] + area[None, :] - inter).clamp(min=1)
    kept: list[int] = []
    for i in range(len(masks)):
        if all(iou[i, k] <= iou_threshold for k in kept):
            kept.append(i)
    return kept


def cxcywh_to_xyxy(b: Tensor) -> Tensor:
    cx, cy, w, h = b.unbind(-1)
    return torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], -1)


def xyxy_to_cxcywh(b: Tensor) -> Tensor:
    x0, y0, x1, y1 = b.unbind(-1)
    return torch.stack([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0], -1)


def roi_align(features: Tensor, boxes: list[Tensor], output_size: int) -> Tensor:
    """torchvision.ops.roi_align (spatial_scale 1, sampling_ratio -1, aligned False) in torch
    alone: torchvision does not import beside the CPU torch this project installs, and SAM3's
    geometry encoder pools its box prompts with it. boxes: per image, (K, 4) xyxy in the
    map's cells. Each of the P x P bins averages ceil(box side / P) bilinear samples a side;
    the samples form a grid, so the interpolation is two matrix products."""
    p = int(output_size)
    out = []
    h, w = features.shape[-2:]
    for b, per_image in enumerate(boxes):
        for x0, y0, x1, y1 in per_image.float().tolist():
            wy = _bilinear_rows(y0, max(y1 - y0, 1.0), p, h).to(features)
            wx = _bilinear_rows(x0, max(x1 - x0, 1.0), p, w).to(features)
            samples = wy @ features[b] @ wx.T  # (C, P * gy, P * gx)
            out.append(F.avg_pool2d(samples[None], (len(wy) // p, len(wx) // p))[0])
    return torch.stack(out) if out else features.new_zeros(0, features.shape[1], p, p)


def _bilinear_rows(start: float, length: float, bins: int, size: int) -> Tensor:
    """(bins * g, size): bilinear weights of the sample coordinates of one box side, with
    torchvision's rules at the border (beyond one cell outside: 0; else clamped)."""
    import math

    g = max(math.ceil(length / bins), 1)
    step = length / bins
    coords = [start + i * step + (j + 0.5) * step / g for i in range(bins) for j in range(g)]
    rows = torch.zeros(len(coords), size, dtype=torch.float64)
    for r, y in enumerate(coords):
        if y < -1.0 or y > size:
            continue
        y = max(y, 0.0)
        lo = int(y)
        if lo >= size - 1:
            rows[r, size - 1] = 1.0
            continue
        rows[r, lo] += 1.0 - (y - lo)
        rows[r, lo + 1] += y - lo
    return rows


class _TorchvisionOps:
    """Stands in for the `torchvision` module SAM3's geometry encoder calls, where it is not
    installed: only `ops.roi_align`, with torchvision's semantics."""

    class ops:
        @staticmethod
        def roi_align(features: Tensor, boxes: Any, output_size: int) -> Tensor:
            return roi_align(features, list(boxes), output_size)


def _inverse_sigmoid(x: Tensor, eps: float = 1e-3) -> Tensor:
    # Same as transformers' SAM3 helper, so `forward` matches the model exactly.
    x = x.clamp(min=0, max=1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


def resolve_device(device: str) -> torch.device:
    from fomtool.device import resolve_device as resolve

    return resolve(device, "segmenter device")


def _read_meta(path: Path) -> dict[str, Any]:
    f = path / FOMTOOL_META
    return json.loads(f.read_text()) if f.is_file() else {}


class _quiet_transformers:
    """Silence transformers' load-report chatter (unused tracker weights of sam3_video)."""

    def __enter__(self) -> None:
        from transformers.utils import logging

        self._level = logging.get_verbosity()
        self._bars = logging.is_progress_bar_enabled()
        logging.set_verbosity_error()
        logging.disable_progress_bar()  # "Loading weights" bars are not ours to show
        os.environ.setdefault("HF_HUB_OFFLINE", "1")

    def __exit__(self, *exc: object) -> None:
        from transformers.utils import logging

        logging.set_verbosity(self._level)
        if self._bars:
            logging.enable_progress_bar()
