"""Small `Sam3Config`s: the embedded default segmenter and the tiny models of the tests.

Same class as the real SAM3, only narrower and shallower, so every line of the adapter and the
FO memory runs unchanged on both. Sizes measured on 2 CPU cores: see
the builtin MODEL_CARD.md (fomtool/seg/builtin/).
"""

from __future__ import annotations

from typing import Any


def small_config(
    vocab_size: int,
    image_size: int = 168,
    vit_dim: int = 128,
    vit_layers: int = 4,
    vit_heads: int = 4,
    dim: int = 128,
    heads: int = 4,
    ffn: int = 512,
    encoder_layers: int = 3,
    decoder_layers: int = 4,
    queries: int = 10,
    text_dim: int = 128,
    text_layers: int = 2,
    vit_image_size: int | None = None,
) -> Any:
    """A Sam3Config of the given widths. `dim` is the prompt-token width D of the model.
    `vit_image_size`: the ViT's own input where it differs from the heads' grid (the third
    generation's frozen ViT reads 168 px under heads on a 32-cell grid)."""
    from transformers import Sam3Config

    grid = image_size // 14
    vit_size = vit_image_size or image_size
    return Sam3Config(
        vision_config={
            "backbone_config": {
                "model_type": "sam3_vit_model",
                "hidden_size": vit_dim,
                "intermediate_size": 4 * vit_dim,
                "num_hidden_layers": vit_layers,
                "num_attention_heads": vit_heads,
                "image_size": vit_size,
                "patch_size": 14,
                "window_size": max(vit_size // 28, 1),
                # the last layer of each half attends globally, as in SAM3 (every 8th of 32)
                "global_attn_indexes": sorted({vit_layers // 2 - 1, vit_layers - 1}),
                "pretrain_image_size": vit_size,
            },
            "fpn_hidden_size": dim,
            "backbone_feature_sizes": [[4 * grid] * 2, [2 * grid] * 2, [grid] * 2],
        },
        text_config={
            "vocab_size": vocab_size,
            "hidden_size": text_dim,
            "intermediate_size": 4 * text_dim,
            "projection_dim": text_dim,
            "num_hidden_layers": text_layers,
            "num_attention_heads": max(text_dim // 32, 1),
            "max_position_embeddings": 32,
            "pad_token_id": 0,
            "bos_token_id": 2,
            "eos_token_id": 3,
        },
        geometry_encoder_config={
            "hidden_size": dim, "num_layers": 1, "num_attention_heads": heads,
            "intermediate_size": ffn, "roi_size": 3,
        },
        detr_encoder_config={
            "hidden_size": dim, "num_layers": encoder_layers, "num_attention_heads": heads,
            "intermediate_size": ffn,
        },
        detr_decoder_config={
            "hidden_size": dim, "num_layers": decoder_layers, "num_queries": queries,
            "num_attention_heads": heads, "intermediate_size": ffn,
        },
        mask_decoder_config={"hidden_size": dim, "num_attention_heads": heads},
    )  # fmt: skip


def embedded_config(vocab_size: int, image_size: int = 336, dim: int = 128, **heads: Any) -> Any:
    """The Sam3Config of the embedded segmenter's heads and text encoder. Its vision encoder is
    replaced by a CNN tower (`fomtool.seg.tower.attach`), so the ViT it names is a placeholder
    of the smallest size, never trained, run nor saved."""
    return small_config(
        vocab_size, image_size=image_size, vit_dim=16, vit_layers=1, vit_heads=1, dim=dim,
        text_dim=heads.pop("text_dim", dim), **heads,
    )  # fmt: skip


def tiny_config(vocab_size: int, image_size: int = 56, vit_image_size: int | None = None) -> Any:
    """The smallest working model, for tests: ~0.3 M parameters, milliseconds per forward."""
    cfg = small_config(
        vocab_size, image_size=image_size, vit_dim=32, vit_layers=2, vit_heads=2, dim=32,
        heads=2, ffn=64, encoder_layers=1, decoder_layers=2, queries=5, text_dim=32,
        text_layers=1, vit_image_size=vit_image_size,
    )  # fmt: skip
    # Wider random weights than the 0.02 default, so outputs of a random tiny model respond
    # to its prompt tokens (with 0.02 presence and boxes barely move: tests would be vacuous).
    cfg.initializer_range = 0.2
    return cfg


def tiny_segmenter(
    seed: int = 0, image_size: int = 56, words: list[str] | None = None, tower: str = "vit"
):
    """A random tiny Segmenter over the concept vocabulary: for tests (no checkpoint needed).
    tower "vit": SAM3's own tower, as the real SAM3; "cnn": the packaged (pretrained, frozen)
    CNN under a random neck and heads; "fused": the embedded model's shape, a random ViT fused
    with the packaged CNN (random fusion weights: at their zero start the CNN would not
    show); "fine": the third generation's shape, heads on the CNN's stride-16 grid over a ViT
    of half that grid."""
    import torch
    from transformers import Sam3Model

    from fomtool.seg.sam3 import ConceptTokenizer, Segmenter
    from fomtool.seg.vocabulary import concept_words

    tok = ConceptTokenizer.build_word_level(words or concept_words())
    torch.manual_seed(seed)
    vit_size = image_size // 28 * 14 if tower == "fine" else None
    model = Sam3Model(tiny_config(tok.vocab_size, image_size=image_size, vit_image_size=vit_size))
    if tower in ("cnn", "fused", "fine"):
        from fomtool.seg.tower import attach

        spec = {"backbone": "efficientnet-lite0", "dim": 32, "fused_with_vit": tower != "cnn"}
        fused = attach(model, {**spec, **({"vit_size": vit_size} if vit_size else {})})
        if tower != "cnn":
            for conv in fused.fuse:
                torch.nn.init.normal_(conv.weight, std=0.05)
    return Segmenter(model, tok, image_size, sha256=f"random-tiny-{tower}-{seed}")
