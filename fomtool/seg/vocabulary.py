"""The concept vocabulary of the embedded segmenter: the one place its words are listed.

The simulated world draws its object colours and categories from here (or defines its own
`CONCEPT_VOCABULARY` and the tokenizer built below covers it), so every phrase a simulated
scene can produce is a phrase the builtin model can read.
"""

from __future__ import annotations

from fomtool.workspace import CATEGORIES

COLOURS = (
    "red", "orange", "yellow", "green", "blue", "purple", "pink", "brown",
    "black", "white", "grey", "cyan",
)  # fmt: skip
# A few words a user may put in a phrase; the pretraining recipe uses some of them as fillers.
MODIFIERS = ("a", "the", "small", "large", "dark", "light", "striped", "plain")
SPECIAL_TOKENS = ("[PAD]", "[UNK]", "[BOS]", "[EOS]")
# The simulated world's label-artwork families (`fomtool.sim.textures.FAMILIES`) as adjectives.
# Only a pretraining recipe with pattern prompts puts them in the tokenizer (after every other
# word, so a checkpoint without them warm-starts into one with them); FO phrases never carry
# them, so the text prompt of an FO cannot name its artwork.
PATTERN_WORDS = {
    "dots": "dotted", "stripes": "striped", "chevron": "zigzag", "checker": "checkered",
    "bands": "banded", "logo": "logo", "two_tone": "twotone",
}  # fmt: skip


# SAM3's text for a prompt that is only visual (exemplar boxes): the model reads the boxes
# beside this one word (the official SAM3 uses the same word).
VISUAL_PROMPT = "visual"


def concept_words(patterns: bool = False, visual: bool = False) -> list[str]:
    """Every word of the builtin tokenizer, specials excluded, in a fixed order; with
    `patterns`, the artwork adjectives at the end; with `visual`, then VISUAL_PROMPT."""
    words: list[str] = []
    extra = (*(PATTERN_WORDS.values() if patterns else ()), *((VISUAL_PROMPT,) if visual else ()))
    for w in (*CATEGORIES, *COLOURS, *MODIFIERS, *_sim_words(), *extra):
        if w not in words:
            words.append(w)
    return words


def _sim_words() -> tuple[str, ...]:
    # The simulated world may extend the vocabulary; import lazily so seg never needs mujoco.
    try:
        from fomtool.sim.world import CONCEPT_VOCABULARY  # type: ignore[attr-defined]
    except Exception:
        return ()
    words: list[str] = []
    for item in CONCEPT_VOCABULARY:
        words.extend(str(item).lower().split())
    return tuple(words)
