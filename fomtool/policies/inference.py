"""The policy API a rollout calls, the same for the simulated lab and the real arm:

    policy = Policy.load(ws, "policies/Collect_Can/dp/run1")     # or any run folder
    policy.set_fos(active_memory, passive_memory)                # FO memories (FSAE policies)
    policy.reset()                                               # a new episode
    action = policy.step({"static": rgb, "wrist": rgb}, end_pose, gripper_m)   # (7,)

`step` returns the action to execute now (6 leader joint targets in rad, gripper in m):
Diffusion Policy replans a chunk (DDIM, 35 steps) whenever its 16 executed actions run out;
ACT predicts a 30-action chunk at every observation and executes the temporally ensembled
current action. `chunk` returns a whole predicted chunk. The segmenter runs per frame here,
exactly as the training cache ran it (`dataset.encode_fsae`); a policy trained with
`--masks oracle` is fed the simulator's masks through `truth=`.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from fomtool.errors import FomtoolError
from fomtool.policies.dataset import (
    DEFAULT_THRESHOLD,
    VIEWS,
    encode_fsae,
    s2_masks,
    scene_images,
    state_from,
)
from fomtool.policies.train import build_model, config_from_dict, load_checkpoint
from fomtool.workspace import Workspace


class Policy:
    def __init__(self, ck: dict[str, Any], segmenter: Any = None, device: str = "cpu"):
        self.meta = {k: v for k, v in ck.items() if k not in ("model", "ema", "optimizer",
                                                              "scheduler", "rng")}  # fmt: skip
        self.family, self.vision = ck["family"], ck["vision"]
        self.config = config_from_dict(self.family, ck["config"])
        self.device = torch.device(device)
        model = build_model(self.family, self.config)
        # deployment uses the EMA weights where there are some (Diffusion Policy)
        model.load_state_dict(ck["ema"]["module"] if ck.get("ema") else ck["model"])
        self.model = model.to(self.device).eval()
        self.seg = segmenter
        if self.vision in ("fsae", "s2"):
            if segmenter is None:
                raise FomtoolError(f"the {ck['policy']} policy needs the segmenter it was "
                                   "trained with")  # fmt: skip
            want = (ck.get("segmenter") or {}).get("sha256")
            if want and segmenter.sha256 != want:
                raise FomtoolError(
                    f"this policy was trained on segmenter {want[:12]}, the segmenter given is "
                    f"{segmenter.sha256[:12]}: its FSAE features would not match; train again"
                )
        self.memories: list[Any] | None = None
        self.fo_ids: tuple[str, str] = ("active", "passive")
        self.phrases: list[str] = []
        self.threshold = DEFAULT_THRESHOLD
        self.generator = torch.Generator(device=self.device).manual_seed(0)
        self.reset()

    @classmethod
    def load(cls, ws: Workspace | None, run: str | Path, segmenter: Any = None,
             device: str = "cpu") -> Policy:  # fmt: skip
        """A trained run folder (or its last.pt). With a workspace and no segmenter, the
        workspace's segmenter is loaded for policies that need it."""
        path = Path(run)
        if ws is not None and not path.is_absolute() and not path.exists():
            path = ws.root / path
        ck = load_checkpoint(path / "last.pt" if path.is_dir() else path)
        if segmenter is None and ws is not None and ck["vision"] in ("fsae", "s2"):
            from fomtool.seg.sam3 import Segmenter

            segmenter = Segmenter.from_settings(ws.settings["segmenter"])
        return cls(ck, segmenter, device)

    def set_fos(self, active: Any, passive: Any) -> None:
        """The FOs of this rollout: their FO memories (fomtool.memory.bank.Memory). Any
        registered FO works, also one the demonstrations never showed."""
        self.memories = [active, passive]
        self.fo_ids = (active.fo_id, passive.fo_id)
        self.phrases = [active.phrase, passive.phrase]

    def reset(self) -> None:
        """A new episode: forget the previous state, the queued and the ensembled actions."""
        from fomtool.policies.act.modeling_act import ACTTemporalEnsembler

        self._prev: np.ndarray | None = None
        self._queue: deque[np.ndarray] = deque()
        self.ensembler = None
        if self.family == "act":
            self.ensembler = ACTTemporalEnsembler(self.config.temporal_ensemble_coeff,
                                                  self.config.chunk_size)  # fmt: skip

    # -- observations ---------------------------------------------------------------------------

    def observation(self, images: dict[str, np.ndarray], end_pose: Any, gripper_m: float,
                    truth: dict[str, dict[str, np.ndarray]] | None = None,
                    ) -> dict[str, Tensor]:  # fmt: skip
        """One observation as the model reads it (a batch of one)."""
        for v in VIEWS:
            if v not in images:
                raise FomtoolError(f"the policy needs both views {VIEWS}; {v!r} is missing")
        now = state_from(np.asarray(end_pose, np.float64), float(gripper_m))
        prev = now if self._prev is None else self._prev
        self._prev = now
        obs: dict[str, Tensor] = {"state": torch.from_numpy(np.concatenate([now, prev]))[None]}
        frames = {v: [images[v]] for v in VIEWS}
        if self.vision == "fsae":
            if truth is None and self.memories is None:
                raise FomtoolError("set the FOs' memories first (Policy.set_fos)")
            t = None if truth is None else {v: [truth[v]] for v in VIEWS}
            obs.update(encode_fsae(self.seg, frames, self.memories, self.fo_ids,
                                   self.threshold, t))  # fmt: skip
        else:
            obs["images"] = scene_images(frames, self.config.scene_size)
            if self.vision == "s2":
                if not self.phrases:
                    raise FomtoolError("set the FOs first (Policy.set_fos): dp-s2 prompts their "
                                       "category phrases")  # fmt: skip
                obs["s2mask"] = s2_masks(self.seg, frames, self.phrases, self.threshold,
                                         self.config.scene_size)  # fmt: skip
        return {k: v.to(self.device) for k, v in obs.items()}

    @torch.no_grad()
    def chunk(self, obs: dict[str, Tensor]) -> np.ndarray:
        """The predicted chunk (n, 7) in robot units: DP its n_action_steps (16) executed
        actions by DDIM, ACT its chunk_size (30) with latent zero."""
        if self.family == "diffusion":
            out = self.model.predict_chunk(obs, generator=self.generator)
        else:
            out = self.model.predict_chunk(obs)
        return out[0].cpu().numpy()

    def step(self, images: dict[str, np.ndarray], end_pose: Any, gripper_m: float,
             truth: dict[str, dict[str, np.ndarray]] | None = None) -> np.ndarray:  # fmt: skip
        """The action (7,) to execute now, from this observation."""
        if self.family == "diffusion" and self._queue:  # executing a chunk: no new plan
            self._prev = state_from(np.asarray(end_pose, np.float64), float(gripper_m))
            return self._queue.popleft()
        obs = self.observation(images, end_pose, gripper_m, truth)
        if self.family == "act":
            with torch.no_grad():
                chunk = self.model.predict_chunk(obs)
            return self.ensembler.update(chunk.cpu())[0].numpy()
        self._queue.extend(self.chunk(obs))
        return self._queue.popleft()
