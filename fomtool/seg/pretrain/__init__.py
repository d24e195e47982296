"""Pretraining of the embedded segmenter (`make pretrain`, `python -m fomtool.seg.pretrain`).

A small Sam3Model (`fomtool.seg.config.small_config`) is trained on scenes rendered from many
random simulated worlds (seeds >= 1000; never seed 0, SYN-30, nor the held-out evaluation
seeds), prompted with category nouns, colour + category phrases, label artwork, absent
concepts and (the third generation) visual exemplars. Like SAM3 it learns to find what a
prompt names; telling one FO from its look-alikes is the FO memory's job.

    recipes     the Recipe and the generations' presets
    scenes      the scene cache (rendered once) and the frozen parts' maps (cached once)
    prompts     what a prompt names in a scene; a training batch
    training    the loop: warm start, steps, last.pt and best/, the curve
    evaluation  the held-out quality bar, artwork and exemplar presence AUCs
    export      best/ -> fomtool/seg/builtin/ with MODEL_CARD.md (from model_card.md)

Steps (each resumable, all under the run folder):
1. render  cache/train_NNNN.npz and cache/eval_NNNN.npz (images, instance-id maps, phrases)
2. train   time-budgeted, cosine lr over the whole budget, last.pt every few minutes,
           curve.jsonl, best/ (by the held-out quality score)
3. export  best/ -> fomtool/seg/builtin/ with MODEL_CARD.md

    python -m fomtool.seg.pretrain --minutes 85            # all three steps, resumes itself
    python -m fomtool.seg.pretrain --export-only           # re-export runs/pretrain/best
"""
