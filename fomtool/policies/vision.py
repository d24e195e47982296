"""What a policy reads: its vision, the observation its model is conditioned on. The registry
(`fomtool/policies/factory.py`) gives each policy one; the dataset cache, the models and the
rollout ask it what to do rather than test its name.

- `fsae`: FSAE features of the four FO-views (the FOs' masks from FOM-SAM3 with each FO's
  memory, or the simulator's with `--masks oracle`): `fsae`, `boxes`, `present`.
- `scene`: both views as small images (the scene-level baselines): `images`.
- `s2`: the same images plus the segmenter's text-prompt masks of the FOs' category phrases
  (S2-Diffusion style): `images`, `s2mask`.
"""

from __future__ import annotations

from dataclasses import dataclass

from fomtool.errors import FomtoolError


@dataclass(frozen=True)
class Vision:
    name: str  # the cache kind and the model configuration's `vision`
    reads: tuple[str, ...]  # the observation's parts, as the cache stores them
    segmenter: bool  # the segmenter runs on its frames (the cache, every rollout tick)
    memories: bool  # it is told its FOs by their FO memories (a memory swapped in: reuse)
    phrases: bool  # ... by their category phrases (an FO's memory where one is registered)
    note: str = ""  # for the help text

    @property
    def fsae(self) -> bool:
        """FSAE features, whose masks come from a source: the segmenter or the simulator."""
        return "fsae" in self.reads

    @property
    def told_fos(self) -> bool:
        """It can be told which FO to handle (the reuse setting needs it)."""
        return self.memories or self.phrases


FSAE = Vision("fsae", ("fsae", "boxes", "present"), True, True, False, "FOM-SAM3 + FSAE")
SCENE = Vision("scene", ("images",), False, False, False)
S2 = Vision("s2", ("images", "s2mask"), True, False, True)
VISIONS = {v.name: v for v in (FSAE, SCENE, S2)}


def get_vision(name: str, allowed: tuple[str, ...] = tuple(VISIONS)) -> Vision:
    if name not in allowed:
        raise FomtoolError(f"unknown vision {name!r}: use one of {allowed}")
    return VISIONS[name]
