"""The policy API a rollout calls, the same for the simulated lab and the real arm:

    policy = Policy.load(ws, "policies/Collect_Can/dp/run1")     # or any run folder
    policy.set_fos(active_memory, passive_memory)                # FO memories (FSAE policies)
    policy.reset()                                               # a new episode
    action = policy.step({"static": rgb, "wrist": rgb}, end_pose, gripper_m)   # (7,)
    # a run trained with --set state=pose+joints also reads the follower's joints:
    action = policy.step(images, end_pose, gripper_m, joints=joints_rad)

`step` returns the action to execute now (6 leader joint targets in rad, gripper in m), as
the model's own `select_action` runs it: Diffusion Policy replans a chunk (DDIM, 35 steps)
whenever its 16 executed actions run out; ACT predicts a 30-action chunk at every
observation and executes the temporally ensembled current action. `chunk` returns a whole
predicted chunk. What the policy reads comes from the registry (fomtool/policies/factory.py).
The segmenter runs per frame here, exactly as the training cache ran it
(`dataset.encode_fsae`); a policy trained with `--masks oracle` is fed the simulator's masks
through `truth=`.

A rollout (fomtool/rollout/runner.py) adds `policy.hold = DetectionHold(ticks)`: a lost FO
keeps its last detection for a few ticks, the segmenter then searches the whole frame again
(re-localisation), and the observation runs at every step, also while DP executes a chunk,
so every tick's detections are current. `timings` holds the seconds of the last step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor

from fomtool.device import resolve_device
from fomtool.errors import FomtoolError
from fomtool.policies.checkpoints import load_checkpoint
from fomtool.policies.dataset import (
    DEFAULT_THRESHOLD,
    VIEWS,
    encode_fsae,
    s2_masks,
    scene_images,
    state_from,
)
from fomtool.policies.factory import get_policy
from fomtool.policies.run import Run
from fomtool.workspace import Workspace


@dataclass
class HeldDetection:
    """What the policy saw of one FO in one view at the last step."""

    box_xyxy: tuple[float, float, float, float] | None  # normalised to the frame, [0, 1]
    score: float | None
    state: str  # fresh | held | lost | oracle | text
    age: int  # steps since the segmenter last found it (0 = this step)
    outline: list[list[float]]  # the mask's largest contour, normalised (x, y)


def mask_outline(mask: np.ndarray, max_points: int = 64) -> list[list[float]]:
    """The largest outer contour of a boolean mask, simplified, in [0, 1] coordinates."""
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []
    c = max(contours, key=cv2.contourArea)
    eps = 0.5
    while len(c) > max_points:  # coarser until it fits: a recording, not a measurement
        c = cv2.approxPolyDP(c, eps, True)
        eps *= 2
    h, w = m.shape
    return [[round(float(x) / w, 4), round(float(y) / h, 4)] for x, y in c.reshape(-1, 2)]


class DetectionHold:
    """Keeps each (view, FO)'s last detection for `ticks` steps after the segmenter loses it
    (a hand passing in front, motion blur), so one missed frame does not flip the policy's
    FSAE input to "absent"; after that the FO counts as lost and the next detection anywhere
    in the frame re-localises it. `seen` holds what each FO-view got at the last step.

    dp-s2 prompts its FOs' category phrases instead (no memory, nothing held): `prompted`
    holds every detection of the phrase per FO-view, at the steps it plans only."""

    def __init__(self, ticks: int = 3):
        if ticks < 0:
            raise FomtoolError(f"the detection hold must be 0 or more ticks, got {ticks}")
        self.ticks = ticks
        self.reset()

    def reset(self) -> None:
        self._last: dict[tuple[str, str], tuple[Any, int]] = {}
        self.seen: dict[tuple[str, str], HeldDetection] = {}
        self.prompted: dict[tuple[str, str], list[HeldDetection]] = {}
        self.counts = {"fresh": 0, "held": 0, "lost": 0, "relocalised": 0, "oracle": 0,
                       "text": 0}  # fmt: skip

    def update(self, view: str, fo: str, det: Any) -> Any:
        """This step's detection (a `Segmenter.detect` result or None) -> the one to use."""
        key = (view, fo)
        last = self._last.get(key)
        if det is not None:
            if last is None and self.seen.get(key, None) is not None:
                self.counts["relocalised"] += 1  # found again after it was lost
            self._last[key] = (det, 0)
            self._see(key, det, "fresh", 0)
            return det
        if last is not None and last[1] < self.ticks:
            held, age = last[0], last[1] + 1
            self._last[key] = (held, age)
            self._see(key, held, "held", age)
            return held
        self._last.pop(key, None)
        self.counts["lost"] += 1
        self.seen[key] = HeldDetection(None, None, "lost", -1, [])
        return None

    def oracle(self, view: str, fo: str, mask: np.ndarray | None) -> None:
        """Record a ground-truth mask (`--masks oracle`): nothing is held."""
        if mask is None or not mask.any():
            self.seen[(view, fo)] = HeldDetection(None, None, "lost", -1, [])
            self.counts["lost"] += 1
            return
        ys, xs = np.nonzero(mask)
        h, w = mask.shape
        box = (xs.min() / w, ys.min() / h, (xs.max() + 1) / w, (ys.max() + 1) / h)
        self.seen[(view, fo)] = HeldDetection(tuple(round(float(v), 4) for v in box), 1.0,
                                              "oracle", 0, mask_outline(mask))  # fmt: skip
        self.counts["oracle"] += 1

    def prompt(self, view: str, fo: str, dets: list[Any]) -> None:
        """Record a text prompt's detections of one FO's category phrase (dp-s2): all of
        them, look-alikes included, as the policy's mask channel unites them; none found is
        one "lost" entry."""
        if not dets:
            self.prompted[(view, fo)] = [HeldDetection(None, None, "lost", -1, [])]
            self.counts["lost"] += 1
            return
        self.prompted[(view, fo)] = [_held(dt, "text", 0) for dt in dets]
        self.counts["text"] += 1

    def _see(self, key: tuple[str, str], det: Any, state: str, age: int) -> None:
        self.seen[key] = _held(det, state, age)
        self.counts[state] += 1


def _held(det: Any, state: str, age: int) -> HeldDetection:
    h, w = det.mask.shape
    box = tuple(round(float(v), 4) for v in np.divide(det.box_xyxy, (w, h, w, h)))
    return HeldDetection(box, round(float(det.score), 4), state, age,  # type: ignore[arg-type]
                         mask_outline(det.mask))  # fmt: skip


class Policy:
    def __init__(self, ck: dict[str, Any], segmenter: Any = None, device: str = "cpu"):
        self.meta = {k: v for k, v in ck.items() if k not in ("model", "ema", "optimizer",
                                                              "scheduler", "rng")}  # fmt: skip
        self.spec = get_policy(ck["policy"])
        self.vision = self.spec.vision
        self.config = self.spec.config_from_dict(ck["config"])
        self.device = resolve_device(device)
        model = self.spec.build_model(self.config)
        # deployment uses the EMA weights where there are some (Diffusion Policy)
        model.load_state_dict(ck["ema"]["module"] if ck.get("ema") else ck["model"])
        self.model = model.to(self.device).eval()
        self.seg = segmenter
        if self.vision.segmenter:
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
        self.hold: DetectionHold | None = None
        self.timings: dict[str, float] = {}
        self.last_chunk: np.ndarray | None = None  # the chunk predicted at the last step
        self.replanned = False  # whether the last step predicted a new chunk
        self.reset()

    @classmethod
    def load(cls, ws: Workspace | None, run: str | Path, segmenter: Any = None,
             device: str = "cpu") -> Policy:  # fmt: skip
        """A trained run folder (or its last.pt). With a workspace and no segmenter, the
        workspace's segmenter is loaded for policies that need it."""
        path = Path(run)
        if ws is not None and not path.is_absolute() and not path.exists():
            path = ws.root / path
        ck = load_checkpoint(Run(path).last if path.is_dir() else path)
        if segmenter is None and ws is not None and get_policy(ck["policy"]).vision.segmenter:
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
        self._prev: np.ndarray | None = None
        self.last_chunk, self.replanned = None, False
        if self.hold is not None:
            self.hold.reset()
        self.model.reset()

    # -- observations ---------------------------------------------------------------------------

    def robot_state(self, end_pose: Any, gripper_m: float, joints: Any = None) -> np.ndarray:
        """This tick's state (the model reads it beside the previous tick's): the flange pose
        and gripper, and the joints where the run's `state` reads them."""
        now = state_from(np.asarray(end_pose, np.float64), float(gripper_m))
        if self.config.state == "pose":
            return now
        if joints is None:
            raise FomtoolError(f"this policy reads the arm's joints (state {self.config.state}): "
                               "the robot state lacks them")  # fmt: skip
        q = np.asarray(joints, np.float32).reshape(6)
        if not np.isfinite(q).all():
            raise FomtoolError("the robot state's joint angles are not finite")
        return np.concatenate([now, q])

    def observation(self, images: dict[str, np.ndarray], end_pose: Any, gripper_m: float,
                    truth: dict[str, dict[str, np.ndarray]] | None = None, joints: Any = None,
                    ) -> dict[str, Tensor]:  # fmt: skip
        """One observation as the model reads it (a batch of one)."""
        for v in VIEWS:
            if v not in images:
                raise FomtoolError(f"the policy needs both views {VIEWS}; {v!r} is missing")
        now = self.robot_state(end_pose, gripper_m, joints)
        prev = now if self._prev is None else self._prev
        self._prev = now
        # the layout training reads (dataset.state_vectors, then joint_vectors): pose and
        # gripper now and before, then joints now and before
        state = np.concatenate([now[:10], prev[:10], now[10:], prev[10:]]).astype(np.float32)
        obs: dict[str, Tensor] = {"state": torch.from_numpy(state)[None]}
        frames = {v: [images[v]] for v in VIEWS}
        reads = self.vision.reads
        if "fsae" in reads:
            if truth is None and self.memories is None:
                raise FomtoolError("set the FOs' memories first (Policy.set_fos)")
            t = None if truth is None else {v: [truth[v]] for v in VIEWS}
            obs.update(encode_fsae(self.seg, frames, self.memories, self.fo_ids,
                                   self.threshold, t, self.hold, self.timings,
                                   self.config.fsae_level))  # fmt: skip
        if "images" in reads:
            obs["images"] = scene_images(frames, self.config.scene_size)
            if "s2mask" in reads:
                if not self.phrases:
                    raise FomtoolError("set the FOs first (Policy.set_fos): dp-s2 prompts their "
                                       "category phrases")  # fmt: skip
                t0 = time.perf_counter()
                found: dict[tuple[str, int], list[Any]] = {}
                obs["s2mask"] = s2_masks(self.seg, frames, self.phrases, self.threshold,
                                         self.config.scene_size, found)  # fmt: skip
                self.timings["segment_s"] = time.perf_counter() - t0
                if self.hold is not None:
                    for (view, i), dets in found.items():
                        self.hold.prompt(view, self.fo_ids[i], dets)
        return {k: v.to(self.device) for k, v in obs.items()}

    @torch.no_grad()
    def chunk(self, obs: dict[str, Tensor]) -> np.ndarray:
        """The predicted chunk (n, 7) in robot units: DP its n_action_steps (16) executed
        actions by DDIM, ACT its chunk_size (30) with latent zero."""
        return self.model.predict_chunk(obs, generator=self.generator)[0].cpu().numpy()

    def step(self, images: dict[str, np.ndarray], end_pose: Any, gripper_m: float,
             truth: dict[str, dict[str, np.ndarray]] | None = None, joints: Any = None,
             ) -> np.ndarray:  # fmt: skip
        """The action (7,) to execute now, from this observation (`joints`: the follower's
        six angles, rad; needed by a run whose state reads them)."""
        self.timings = {}
        self.replanned = False
        obs = None
        if not self.model.plans_next:  # executing a chunk: no new plan
            if self.hold is not None and self.vision.memories:
                self.observation(images, end_pose, gripper_m, truth, joints)  # the hold current
            else:
                self._prev = self.robot_state(end_pose, gripper_m, joints)
                if self.hold is not None:
                    self.hold.prompted = {}  # dp-s2 prompts only when it plans
        else:
            obs = self.observation(images, end_pose, gripper_m, truth, joints)
        t0 = time.perf_counter()
        action, chunk = self.model.select_action(obs, generator=self.generator)
        if chunk is not None:
            self.replanned = True
            self.last_chunk = chunk[0].cpu().numpy()
            self.timings["policy_s"] = time.perf_counter() - t0
        return action[0].cpu().numpy()
