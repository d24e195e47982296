"""Recorded episodes -> cached observations -> training windows, with min-max normalisation.

The segmenter is run once over every frame of both views (`build_cache`); what the policies
need is cached per episode under `cache/policies/<task>/<kind>-<key>/`, where the key hashes
the segmenter checksum, its image size, the FO memories' checksums and the cache options, so
a second run hits the cache and a changed segmenter or memory never reuses it.

Cache kinds:
- `fsae`: H_inFO (4, D, 16, 16) fp16, boxes (4, 4), present (4,) of the four FO-views
  [active@static, passive@static, active@wrist, passive@wrist]; masks from FOM-SAM3 (each
  FO's memory) or, `--masks oracle`, from the simulator's ground truth.
- `scene`: both views resized to a small square (uint8), for the scene-level baselines.
- `s2`: the same images plus, per view, the union of the segmenter's text-prompt masks of the
  active and passive FOs' category phrases (S2-Diffusion style).

Robot state (20 numbers): the flange pose as position (3, m) and rotation as the first two
columns of its rotation matrix (6), and the gripper opening (1, m), at the current tick and at
the previous one (the first tick repeats itself); with the setting `state=pose+joints`, also
the follower's six joint angles (rad) at both ticks (32 numbers), appended after the cache is
read. Action (7): the leader's six joint targets
(rad) and gripper (m) of `/robot/action`; with `joint_targets=relative` the model predicts the
joint targets as offsets from the follower's joints at the observation (`targets_in`).
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from scipy.spatial.transform import Rotation
from torch import Tensor

from fomtool.data.episodes import Episode, episode_paths, read_episode, validate_episode
from fomtool.errors import FomtoolError
from fomtool.policies.factory import FSAE_LEVELS, JOINTS_NOW
from fomtool.policies.fsae import ROI_SIZE, mask_box, roi_features
from fomtool.policies.vision import get_vision
from fomtool.progress import bar
from fomtool.workspace import Workspace, atomic_write_bytes, atomic_write_json, check_links

VIEWS = ("static", "wrist")
ROLES = ("active", "passive")
STATE_DIM, ACTION_DIM = 20, 7
CACHE_VERSION = 1
MASK_SOURCES = ("fom", "oracle")
DEFAULT_THRESHOLD = 0.5  # score below which an FO counts as not found in a view
FRAMES_PER_BATCH = 8
# `start_repeat`'s span: the ticks a rollout's first chunk covers (a Diffusion Policy's 16
# executed steps), planned from the resting arm, where only the cameras say where the target
# is and the state says nothing (docs/policies.md)
START_TICKS = 16


# ---------------------------------------------------------------------------------------------
# Episodes


def task_episodes(ws: Workspace, task: str) -> list[Path]:
    """The episode files of demos/<task>/, every one complete (else one clear error)."""
    from fomtool.sim.tasks import TASKS

    if task not in TASKS:
        raise FomtoolError(f"unknown task {task!r}: use one of {', '.join(TASKS)}")
    folder = ws.demos_dir(task)
    if not folder.is_dir() or not episode_paths(folder):
        raise FomtoolError(
            f"no demonstrations of {task} in {folder}: record some with `fomtool record-demo`"
        )
    paths = episode_paths(folder)
    for p in paths:
        if p.name.endswith(".partial"):
            raise FomtoolError(
                f"{p} is an incomplete episode (its recording was interrupted): delete it or "
                "move it out of the folder before training"
            )
    return paths


def screen_demos(paths: list[Path], task: str) -> tuple[dict[str, str], dict[Path, Episode]]:
    """(the demonstrations a new run leaves out, by file name with why; the others, read).

    Left out: a file `demos validate` flags (truncated, damaged, ticks or messages missing),
    one recorded for another task or a rollout's recording, and one cut short: stopped by a
    signal (Ctrl-C, SIGTERM), or its demonstrator failed, so it shows the task cut off or done
    wrong (the value is then its end reason); one recorded with `--noise` (DART) whose task
    failed; and a simulated one whose demonstrator finished its script and the task's check
    failed (a grasp a neighbour got in the way of, `record-demo --beside`: the recording shows
    the task done wrong, carried on as if done). An episode that reached its time cap, or one
    the operator ended with a key, is kept: it is the demonstration as its demonstrator meant
    it."""
    out: dict[str, str] = {}
    kept: dict[Path, Episode] = {}
    for p in paths:
        try:
            ep = read_episode(p)
        except FomtoolError as e:
            out[p.name] = f"unreadable: {e}"
            continue
        end = str(ep.meta.get("end_reason") or "")
        problems = validate_episode(ep)["problems"]
        if ep.meta.get("kind") == "rollout":
            out[p.name] = "a rollout's recording, not a demonstration"
        elif ep.meta.get("task") != task:
            out[p.name] = f"recorded for {ep.meta.get('task') or 'no task'}, not {task}"
        elif end.startswith(("signal ", "demonstrator failed")):
            out[p.name] = end
        elif ep.meta.get("noise") and ep.meta.get("success") is False:
            # DART data: the noise made the task fail, and the clean labels never show it
            # done (a missed grasp carried on as if held), so it teaches no recovery
            out[p.name] = "recorded with --noise and the task failed"
        elif end == "done" and ep.meta.get("success") is False:
            out[p.name] = "the demonstrator finished and the task failed (the simulator's check)"
        elif problems:
            out[p.name] = f"invalid: {problems[0]} (see `fomtool demos validate {task}`)"
        else:
            kept[p] = ep
    return out, kept


def pose_gripper(end_pose: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """(T, 10): flange position, the first two columns of its rotation, gripper."""
    rot = Rotation.from_euler("xyz", end_pose[:, 3:]).as_matrix()  # static axes ('sxyz')
    return np.concatenate([end_pose[:, :3], rot[:, :, 0], rot[:, :, 1], gripper[:, None]], 1)


def state_from(end_pose: np.ndarray, gripper_m: float) -> np.ndarray:
    """(10,) of one tick: the half of the 20-D state a live robot gives at each step."""
    if not (np.isfinite(end_pose).all() and np.isfinite(gripper_m)):
        raise FomtoolError("the robot state lacks the flange pose or the gripper opening")
    return pose_gripper(end_pose.reshape(1, 6), np.array([gripper_m]))[0].astype(np.float32)


def state_vectors(ep: Episode) -> np.ndarray:
    """(T, 20): pose (3 + 6) and gripper (1) at t and t - 1 (see the module docstring)."""
    if not (np.isfinite(ep.end_pose).all() and np.isfinite(ep.gripper).all()):
        raise FomtoolError(f"{ep.path}: the robot state lacks the flange pose or gripper")
    now = pose_gripper(ep.end_pose, ep.gripper)
    prev = np.concatenate([now[:1], now[:-1]], 0)
    return np.concatenate([now, prev], 1).astype(np.float32)


def joint_vectors(joints: np.ndarray) -> np.ndarray:
    """(T, 12): the follower's joints at t and t - 1, what state `pose+joints` appends to
    `state_vectors`."""
    if not np.isfinite(joints).all():
        raise FomtoolError("the robot state lacks the joint angles")
    prev = np.concatenate([joints[:1], joints[:-1]], 0)
    return np.concatenate([joints, prev], 1).astype(np.float32)


def with_joints(episodes: list[dict[str, Tensor]], joints: list[np.ndarray]
                ) -> list[dict[str, Tensor]]:  # fmt: skip
    """Cached episodes with each one's joints appended to its state (a new dict each: the
    cache's own tensors are never changed)."""
    out = []
    for ep, q in zip(episodes, joints, strict=True):
        if len(q) != len(ep["state"]):
            raise FomtoolError(f"{len(q)} joint readings for {len(ep['state'])} states")
        state = torch.cat([ep["state"], torch.from_numpy(joint_vectors(np.asarray(q)))], 1)
        out.append({**ep, "state": state})
    return out


def action_vectors(ep: Episode) -> np.ndarray:
    """(T, 7): leader joint targets and gripper."""
    act = np.concatenate([ep.action_joints, ep.action_gripper[:, None]], 1)
    if not np.isfinite(act).all():
        raise FomtoolError(f"{ep.path}: the recorded action has missing values")
    return act.astype(np.float32)


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# The cache


@dataclass
class CacheSpec:
    kind: str  # fsae | scene | s2
    masks: str = "fom"  # fsae: fom | oracle
    scene_size: int = 96  # scene, s2: side of the cached images
    threshold: float = DEFAULT_THRESHOLD
    fsae_level: str = "x1"  # fsae: the FPN level (factory.FSAE_LEVELS)


def _episode_fos(ep: Episode) -> tuple[str, str]:
    active, passive = ep.meta.get("active"), ep.meta.get("passive")
    if not active or not passive:
        raise FomtoolError(f"{ep.path}: the episode metadata names no active/passive FO")
    return str(active), str(passive)


def _resize(img: np.ndarray, size: int) -> np.ndarray:
    interp = cv2.INTER_AREA if img.shape[0] > size else cv2.INTER_LINEAR
    return cv2.resize(img, (size, size), interpolation=interp)


class CacheBuilder:
    """Computes (or finds) the cache of every episode of a task for one CacheSpec."""

    def __init__(self, ws: Workspace, task: str, spec: CacheSpec, segmenter: Any = None):
        self.ws, self.task, self.spec, self.seg = ws, task, spec, segmenter
        self.vision = get_vision(spec.kind)
        self.episode_fos: list[tuple[str, str]] = []  # (active, passive) of each built episode
        self.memories: dict[str, Any] = {}
        self.memory_sha: dict[str, str] = {}
        self.stats = {"episodes": 0, "hits": 0, "built": 0, "frames": 0, "seconds": 0.0,
                      "absent": 0, "fo_views": 0}  # fmt: skip

    def _memory(self, fo: str) -> Any:
        from fomtool.memory import bank

        if fo not in self.memories:
            if not bank.exists(self.ws, fo):
                raise FomtoolError(
                    f"FO {fo!r} of the demonstrations has no FO memory "
                    f"({bank.memory_path(self.ws, fo)} is missing): register it with "
                    f"`fomtool register --fo {fo}`, or train with --masks oracle (simulation)"
                )
            self.memories[fo] = bank.load(self.ws, fo, self.seg)
            self.memory_sha[fo] = file_sha256(bank.memory_path(self.ws, fo))
        return self.memories[fo]

    def key(self, fos: list[str]) -> dict[str, Any]:
        s, vision = self.spec, self.vision
        key: dict[str, Any] = {"version": CACHE_VERSION, "kind": s.kind}
        if "images" in vision.reads:
            key["scene_size"] = s.scene_size
        if vision.segmenter:
            key.update(segmenter=self.seg.sha256, image_size=int(self.seg.image_size),
                       threshold=s.threshold)  # fmt: skip
        if vision.fsae:
            key["masks"] = s.masks
            if s.fsae_level != "x1":  # keyed only when not the paper's: older caches keep theirs
                key["fsae_level"] = s.fsae_level
            if s.masks == "fom":
                key["memories"] = {fo: self.memory_sha[fo] for fo in sorted(set(fos))}
        return key

    def folder(self, key: dict[str, Any]) -> Path:
        digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
        return self.ws.root / "cache" / "policies" / self.task / f"{self.spec.kind}-{digest}"

    def build(self, paths: list[Path], read: dict[Path, Episode] | None = None
              ) -> list[dict[str, Tensor]]:  # fmt: skip
        """Every episode's cached tensors (read from the cache, or computed and written).
        `read`: episodes already read (by `screen_demos`), so no file is read twice."""
        t0 = time.perf_counter()
        episodes = [(read or {}).get(p) or read_episode(p) for p in paths]
        self.episode_fos = [_episode_fos(ep) for ep in episodes]
        fos = [fo for pair in self.episode_fos for fo in pair]
        fsae = self.vision.fsae
        for ep in episodes:
            if fsae and self.spec.masks == "oracle" and not ep.has_masks:
                raise FomtoolError(
                    f"{ep.path} has no ground-truth masks: --masks oracle needs simulated "
                    "recordings made by this version of record-demo"
                )
        if fsae and self.spec.masks == "fom":
            for fo in fos:
                self._memory(fo)
        key = self.key(fos)
        folder = self.folder(key)
        check_links(folder / "key.json")  # a link out refused now, not after minutes of work
        out = []
        todo = sum(len(ep) for ep in episodes)
        with bar(f"cache {self.spec.kind}", total=todo) as b:
            for path, ep in zip(paths, episodes, strict=True):
                name = f"{path.name.split('.')[0]}-{file_sha256(path)[:16]}.safetensors"
                target = folder / name
                self.stats["episodes"] += 1
                if target.is_file():
                    self.stats["hits"] += 1
                    out.append(st_load(target.read_bytes()))
                    b.advance(len(ep))
                    continue
                tensors = self._episode(ep, b)
                meta = {"key": json.dumps(key), "episode": path.name}
                atomic_write_bytes(target, st_save(tensors, metadata=meta))
                atomic_write_json(folder / "key.json", key)  # in place, a link would be followed
                self.stats["built"] += 1
                out.append(tensors)
        self.stats["seconds"] = round(time.perf_counter() - t0, 3)
        self.stats["folder"] = str(folder)
        return out

    # -- one episode -----------------------------------------------------------------------

    def _episode(self, ep: Episode, b: Any) -> dict[str, Tensor]:
        for view in VIEWS:
            if view not in ep.cameras:
                raise FomtoolError(f"{ep.path} has no {view!r} camera (it has {ep.cameras})")
        tensors = {"state": torch.from_numpy(state_vectors(ep)),
                   "action": torch.from_numpy(action_vectors(ep))}  # fmt: skip
        parts: dict[str, list[Tensor]] = {}
        t0 = time.perf_counter()
        for start in range(0, len(ep), FRAMES_PER_BATCH):
            idx = list(range(start, min(start + FRAMES_PER_BATCH, len(ep))))
            for k, v in self._frames(ep, idx).items():
                parts.setdefault(k, []).append(v)
            b.advance(len(idx))
        self.stats["frames"] += len(ep) * len(VIEWS)
        self.stats.setdefault("compute_s", 0.0)
        self.stats["compute_s"] += time.perf_counter() - t0
        tensors.update({k: torch.cat(v) for k, v in parts.items()})
        return {k: v.contiguous() for k, v in tensors.items()}

    def _frames(self, ep: Episode, idx: list[int]) -> dict[str, Tensor]:
        reads = self.vision.reads
        images = {v: [ep.image(v, i) for i in idx] for v in VIEWS}
        out: dict[str, Tensor] = {}
        if "images" in reads:
            out["images"] = scene_images(images, self.spec.scene_size)
        if "fsae" in reads:
            out.update(self._fsae(ep, idx, images))
        if "s2mask" in reads:
            out["s2mask"] = self._s2(ep, images)
        return out

    def _fsae(self, ep: Episode, idx: list[int], images: dict[str, list]) -> dict[str, Tensor]:
        fos = _episode_fos(ep)
        truth = None
        if self.spec.masks == "oracle":
            truth = {v: [ep.masks(v, i) for i in idx] for v in VIEWS}
        memories = None if truth is not None else [self.memories[fo] for fo in fos]
        out = encode_fsae(self.seg, images, memories, fos, self.spec.threshold, truth,
                          level=self.spec.fsae_level)  # fmt: skip
        self.stats["fo_views"] += out["present"].numel()
        self.stats["absent"] += int((out["present"] == 0).sum())
        return out

    def _s2(self, ep: Episode, images: dict[str, list]) -> Tensor:
        phrases = [self._phrase(fo) for fo in _episode_fos(ep)]
        return s2_masks(self.seg, images, phrases, self.spec.threshold, self.spec.scene_size)

    def _phrase(self, fo: str) -> str:
        """The category phrase of an FO: its card's, else the simulated world's."""
        if self.ws.card_path(fo).exists():
            return self.ws.load_card(fo).phrase
        from fomtool.sim.world import load_spec, world_exists

        if world_exists(self.ws):
            obj = next((o for o in load_spec(self.ws).objects if o.id == fo), None)
            if obj is not None and getattr(obj, "phrase", ""):
                return obj.phrase
        raise FomtoolError(f"FO {fo!r} has no card and no category phrase for the text prompt")


# ---------------------------------------------------------------------------------------------
# Per-frame encodings: the cache and the policy API (`inference.py`) share them


@torch.no_grad()
def encode_fsae(
    seg: Any,
    images: dict[str, list[np.ndarray]],
    memories: list[Any] | None,
    fos: tuple[str, str] | list[str],
    threshold: float = DEFAULT_THRESHOLD,
    truth: dict[str, list[dict[str, np.ndarray]]] | None = None,
    hold: Any = None,
    timings: dict[str, float] | None = None,
    level: str = "x1",
) -> dict[str, Tensor]:
    """FSAE inputs of n frames: `images` view -> n RGB frames; the FOs' masks from FOM-SAM3
    (`memories`, in the order of `fos`) or from `truth` (view -> per frame {fo: mask}); the
    features from the FPN level `level` (factory.FSAE_LEVELS).
    Returns fsae (n, 4, D, 16, 16) fp16, boxes (n, 4, 4), present (n, 4) uint8, the FO-views
    ordered [active@static, passive@static, active@wrist, passive@wrist].

    Rollouts only: `hold` (`inference.DetectionHold`) sees each frame's detections in order
    and may keep a lost FO's last one; `timings` accumulates `segment_s` (backbone, FO
    prompts, post-processing) and `fsae_s` (mask boxes and ROIAlign)."""
    n = len(images[VIEWS[0]])
    h_in, boxes, present = [], [], []
    clock = time.perf_counter
    for view in VIEWS:
        t0 = clock()
        vis = seg.vision(seg.preprocess(images[view]))
        fpn = seg.fpn_features(vis, FSAE_LEVELS[level]).float()  # (n, D, h, w): from the model
        k = len(fos)
        if truth is None:
            toks = [m.batch(seg.device) for m in memories]
            tokens = torch.cat([t for t, _ in toks]).repeat(n, 1, 1)
            valid = torch.cat([v for _, v in toks]).repeat(n, 1)
            sel = vis.select([i for i in range(n) for _ in fos])
            dets = seg.detect(seg.forward(sel, tokens, valid), threshold)
            if hold is not None:
                dets = [hold.update(view, fos[i % k], dt) for i, dt in enumerate(dets)]
            masks = [[None if dt is None else torch.from_numpy(dt.mask)
                      for dt in dets[j * k:(j + 1) * k]] for j in range(n)]  # fmt: skip
        else:
            masks = [[torch.from_numpy(t[fo]) if fo in t else None for fo in fos]
                     for t in truth[view]]  # fmt: skip
            if hold is not None:
                for row in masks:
                    for fo, m in zip(fos, row, strict=True):
                        hold.oracle(view, fo, None if m is None else m.numpy())
        t1 = clock()
        if timings is not None:
            timings["segment_s"] = timings.get("segment_s", 0.0) + t1 - t0
        d = fpn.shape[1]
        for j in range(n):
            for m in masks[j]:
                box = None if m is None else mask_box(m)
                if box is None:  # not found: a defined encoding (the model adds "absent")
                    h_in.append(torch.zeros(d, ROI_SIZE, ROI_SIZE))
                    boxes.append(torch.zeros(4))
                    present.append(False)
                else:
                    h_in.append(roi_features(fpn[j], m.float(), box).cpu())
                    boxes.append(box)
                    present.append(True)
        if timings is not None:
            timings["fsae_s"] = timings.get("fsae_s", 0.0) + clock() - t1
    d = h_in[0].shape[0]
    k = len(fos)
    h = torch.stack(h_in).reshape(len(VIEWS), n, k, d, ROI_SIZE, ROI_SIZE)
    bx = torch.stack(boxes).reshape(len(VIEWS), n, k, 4)
    pr = torch.tensor(present).reshape(len(VIEWS), n, k)
    # collected view-major (view, frame, FO) -> (frame, view * FO)
    return {
        "fsae": h.transpose(0, 1).reshape(n, len(VIEWS) * k, d, ROI_SIZE, ROI_SIZE).half(),
        "boxes": bx.transpose(0, 1).reshape(n, len(VIEWS) * k, 4).float(),
        "present": pr.transpose(0, 1).reshape(n, len(VIEWS) * k).to(torch.uint8),
    }


@torch.no_grad()
def s2_masks(seg: Any, images: dict[str, list[np.ndarray]], phrases: list[str],
             threshold: float, size: int,
             found: dict[tuple[str, int], list[Any]] | None = None) -> Tensor:  # fmt: skip
    """(n, 2, size, size) uint8: per view, the union of every detection of the phrases.
    `found`, when given, receives the last frame's detections per (view, phrase index): what
    a rollout records of the text prompt."""
    out = []
    for view in VIEWS:
        res = seg.detections(seg.segment(images[view], phrases), threshold)
        for j in range(len(images[view])):
            union = np.zeros((seg.image_size, seg.image_size), bool)
            for i, dets in enumerate(res[j * len(phrases):(j + 1) * len(phrases)]):
                if found is not None and j == len(images[view]) - 1:
                    found[(view, i)] = list(dets)
                for dt in dets:
                    union |= dt.mask
            out.append(_resize(union.astype(np.uint8) * 255, size))
    n = len(images[VIEWS[0]])
    return torch.from_numpy(np.stack(out)).reshape(len(VIEWS), n, size, size).transpose(0, 1)


def scene_images(images: dict[str, list[np.ndarray]], size: int) -> Tensor:
    """(n, 2, 3, size, size) uint8: both views resized for the scene encoders."""
    n = len(images[VIEWS[0]])
    small = [[_resize(images[v][j], size) for v in VIEWS] for j in range(n)]
    return torch.from_numpy(np.stack(small)).permute(0, 1, 4, 2, 3).contiguous()


# ---------------------------------------------------------------------------------------------
# Normalisation and training windows


class Normalizer(torch.nn.Module):
    """Min-max to [-1, 1]; statistics are buffers, so they travel inside the checkpoint."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("lo", torch.zeros(dim))
        self.register_buffer("hi", torch.ones(dim))

    def fit(self, x: Tensor) -> Normalizer:
        self.lo.copy_(x.min(0).values)
        self.hi.copy_(x.max(0).values)
        return self

    def _span(self) -> Tensor:
        span = self.hi - self.lo
        return torch.where(span < 1e-6, torch.ones_like(span), span)  # a constant stays 0

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.lo) / self._span() * 2 - 1

    def inverse(self, x: Tensor) -> Tensor:
        return (x + 1) / 2 * self._span() + self.lo


class BoxNormalizer(Normalizer):
    """Min-max of each FO-view's box [cx, cy, w, h] to [-1, 1] (`box_norm`), fitted on the
    boxes of the FO-views that were found (an absent one's zeros are no box): an FO's box
    spans a few hundredths of the frame across placements (the can's cy in the static view,
    std 0.057), where the normalised state spans [-1, 1]."""

    def __init__(self, fo_views: int):
        super().__init__(fo_views * 4)
        self.fo_views = fo_views

    def fit_present(self, boxes: Tensor, present: Tensor) -> BoxNormalizer:
        """boxes (N, V, 4), present (N, V): each FO-view's range over the rows it was found."""
        lo, hi = torch.zeros(self.fo_views, 4), torch.ones(self.fo_views, 4)
        for v in range(self.fo_views):
            found = boxes[present[:, v].bool(), v].float()
            if len(found):
                lo[v], hi[v] = found.min(0).values, found.max(0).values
        self.lo.copy_(lo.flatten())
        self.hi.copy_(hi.flatten())
        return self

    def forward(self, boxes: Tensor) -> Tensor:
        return super().forward(boxes.flatten(-2)).reshape(boxes.shape)


def binary_gripper(actions: Tensor, norm: Normalizer) -> Tensor:
    """`actions` (robot units) with the gripper, the last column, at the open or the closed
    end of its training range, whichever is nearer: `gripper=binary`'s labels and outputs
    (the demonstrator ramps its command over a few ticks; a regressed width lands between)."""
    lo, hi = norm.lo[-1].to(actions.device), norm.hi[-1].to(actions.device)
    g = actions[..., -1:]
    snapped = torch.where(g >= (lo + hi) / 2, hi, lo).to(actions.dtype)
    return torch.cat([actions[..., :-1], snapped], -1)


def gripper_as(mode: str, actions: Tensor, norm: Normalizer) -> Tensor:
    """`actions` (robot units) in the gripper representation `mode` (factory.GRIPPER_MODES): as
    recorded ("width") or snapped open or closed ("binary")."""
    return binary_gripper(actions, norm) if mode == "binary" else actions


def targets_in(mode: str, actions: Tensor, state: Tensor) -> Tensor:
    """Action chunks (B, H, 7), robot units, in the frame the model predicts them in: as they
    are, or (`relative`) with the joints at the observation (`state`, raw, pose+joints)
    subtracted from the six joint columns."""
    if mode != "relative":
        return actions
    now = state[..., JOINTS_NOW].unsqueeze(-2).to(actions.dtype)
    return torch.cat([actions[..., :6] - now, actions[..., 6:]], -1)


def targets_out(mode: str, actions: Tensor, state: Tensor) -> Tensor:
    """The inverse of `targets_in`: predicted chunks back to joint targets the arm runs."""
    if mode != "relative":
        return actions
    now = state[..., JOINTS_NOW].unsqueeze(-2).to(actions.dtype)
    return torch.cat([actions[..., :6] + now, actions[..., 6:]], -1)


def model_labels(episodes: list[dict[str, Tensor]], horizon: int, mode: str) -> Tensor:
    """(N, 7) every label the model is trained on, in its frame (what its action normaliser
    is fitted to): the actions; with `relative`, each of a chunk's `horizon` steps against the
    joints of the tick that predicts it (further steps reach further)."""
    if mode != "relative":
        return torch.cat([ep["action"] for ep in episodes])
    out = []
    for ep in episodes:
        n = len(ep["action"])
        ahead = torch.arange(n)[:, None] + torch.arange(horizon)[None]
        chunks = ep["action"][ahead.clamp(max=n - 1)]  # (n, horizon, 7), as Windows pads
        out.append(targets_in(mode, chunks, ep["state"]).reshape(-1, chunks.shape[-1]))
    return torch.cat(out)


class Windows(torch.utils.data.Dataset):
    """One item per tick of every episode: its observation and the next `horizon` actions
    (past the episode's end the last action repeats; `action_is_pad` marks those). With
    `start_repeat` k, the windows of an episode's first START_TICKS ticks are k items each."""

    def __init__(self, episodes: list[dict[str, Tensor]], horizon: int, start_repeat: int = 1):
        if start_repeat < 1:
            raise FomtoolError(f"start_repeat must be at least 1, got {start_repeat}")
        self.episodes, self.horizon = episodes, horizon
        self.index = [(e, t) for e, ep in enumerate(episodes) for t in range(len(ep["state"]))
                      for _ in range(start_repeat if t < START_TICKS else 1)]  # fmt: skip

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        e, t = self.index[i]
        ep = self.episodes[e]
        n = len(ep["action"])
        steps = torch.arange(t, t + self.horizon)
        item = {k: v[t] for k, v in ep.items() if k != "action"}
        item["action"] = ep["action"][steps.clamp(max=n - 1)]
        item["action_is_pad"] = steps >= n
        return item


def split_episodes(n: int, val_episodes: int | None) -> tuple[list[int], list[int]]:
    """Held-out split: the last `val_episodes` (default: a tenth, at least one when there are
    two or more) are validation, the others training."""
    if val_episodes is None:
        val_episodes = max(1, round(n / 10)) if n >= 2 else 0
    if val_episodes < 0 or val_episodes >= n:
        raise FomtoolError(
            f"--val-episodes {val_episodes}: need at least one training episode of {n}"
        )
    return list(range(n - val_episodes)), list(range(n - val_episodes, n))
