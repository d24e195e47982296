"""capture: keep sharp, distinct frames from a camera as `NNNN.jpg`, plus a metadata log.

Frames are numbered after the ones already in the folder (a second run adds photos, never
overwrites), each written atomically. A run that fails on bad input removes what it wrote and
leaves the FO card as it was; a run interrupted by the user keeps the frames it finished and
logs them in `meta.json`.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fomtool import progress
from fomtool.cameras.base import Camera
from fomtool.data.images import write_image
from fomtool.errors import FomtoolError
from fomtool.workspace import (
    SLUG,
    Workspace,
    atomic_write_bytes,
    atomic_write_json,
    check_slug,
    check_writable,
    now_iso,
    read_json,
)

FRAME_NAME = re.compile(r"^(\d{4,})\.jpg$")
SHARPNESS_SIDE = 640  # blur is measured at this longest side, so the threshold is size-free
SHARPNESS_GRID = 8  # ... in the most detailed tiles of this grid
THUMB_WIDTH = 64  # near-duplicates are compared as grey thumbnails this wide
META_FILE = "meta.json"


@dataclass
class CaptureResult:
    out_dir: Path
    files: list[str] = field(default_factory=list)  # names written this run, in order
    skipped_blur: int = 0
    skipped_duplicate: int = 0
    frames_read: int = 0
    stopped: str = "count"  # count | exhausted | limit

    @property
    def kept(self) -> int:
        return len(self.files)


def sharpness(rgb: np.ndarray) -> float:
    """Variance of the Laplacian in the most detailed eighth of an 8x8 grid of tiles, at a
    longest side of at most 640 px. A photo on plain paper is mostly smooth, so the variance
    over the whole image would measure the object's size; its detailed tiles measure focus."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    scale = SHARPNESS_SIDE / max(grey.shape)
    if scale < 1:
        grey = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    lap = cv2.Laplacian(grey, cv2.CV_32F)
    h, w = lap.shape
    n = SHARPNESS_GRID
    tiles = [
        float(lap[i * h // n : (i + 1) * h // n, j * w // n : (j + 1) * w // n].var())
        for i in range(n)
        for j in range(n)
    ]
    return float(np.mean(sorted(tiles)[-(n * n // 8) :]))


def thumbnail(rgb: np.ndarray) -> np.ndarray:
    """Small grey float32 image for the near-duplicate test."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    size = (THUMB_WIDTH, max(1, round(THUMB_WIDTH * h / w)))
    return cv2.resize(grey, size, interpolation=cv2.INTER_AREA).astype(np.float32)


def is_duplicate(thumb: np.ndarray, last: np.ndarray | None, threshold: float) -> bool:
    if last is None or thumb.shape != last.shape:
        return False
    return float(np.abs(thumb - last).mean()) < threshold


def next_number(out_dir: Path) -> int:
    """1 + the highest NNNN.jpg in `out_dir` (0 for an empty or missing folder)."""
    if not out_dir.is_dir():
        return 0
    numbers = [int(m.group(1)) for p in out_dir.iterdir() if (m := FRAME_NAME.match(p.name))]
    return max(numbers, default=-1) + 1


def capture(
    ws: Workspace,
    camera: Camera,
    out_dir: Path,
    count: int | None = None,
    interval: float | None = None,
    blur_threshold: float | None = None,
    duplicate_threshold: float | None = None,
    before_write: Callable[[], Any] | None = None,
    max_candidates: int | None = None,
) -> CaptureResult:
    """Keep up to `count` frames from `camera` in `out_dir` (None: the workspace settings).

    A frame is kept when it is sharp (variance of the Laplacian >= blur_threshold) and not a
    near-duplicate of the last kept frame (mean abs. grey difference >= duplicate_threshold).
    For a live camera and a video file, kept frames are at least `interval` seconds apart on
    the source's clock; a folder or the simulator gives distinct photos, used as they come.
    `before_write` runs once, just before the first file is written (e.g. to save the FO
    card). A source that is exhausted, or `max_candidates` rejected candidates, ends the run.
    No frame kept is a FomtoolError, and nothing is written.
    """
    cfg = ws.settings["capture"]
    count = cfg["count"] if count is None else count
    interval = cfg["interval"] if interval is None else interval
    blur_threshold = cfg["blur_threshold"] if blur_threshold is None else blur_threshold
    dup_threshold = duplicate_threshold
    if dup_threshold is None:
        dup_threshold = cfg["duplicate_threshold"]
    if count < 1:
        raise FomtoolError(f"--count must be at least 1, got {count}")
    if interval < 0:
        raise FomtoolError(f"--interval must be >= 0 seconds, got {interval}")
    max_candidates = max_candidates or max(100, 10 * count)
    timed = camera.live or camera.info.get("kind") == "video"

    out_dir = Path(out_dir)
    _read_meta(out_dir)  # a malformed log is reported before anything is written
    existed = out_dir.exists()
    result = CaptureResult(out_dir=out_dir)
    frames: list[dict[str, Any]] = []
    number = next_number(out_dir)
    last_thumb: np.ndarray | None = None
    last_time: float | None = None
    rejected = 0
    started = now_iso()
    status = "ok"
    pending: tuple[str, dict[str, Any]] | None = None  # the photo being written, and its entry
    try:
        total = min(count, camera.info.get("images") or count)  # a folder's size is known
        with progress.bar(f"capture {out_dir.parent.name}/{out_dir.name}", total) as b:
            while result.kept < count:
                if rejected >= max_candidates:
                    result.stopped = "limit"
                    break
                frame = camera.read()
                if frame is None:
                    result.stopped = "exhausted"
                    break
                result.frames_read += 1
                if timed and last_time is not None and frame.timestamp - last_time < interval:
                    continue
                sharp = sharpness(frame.image)
                if sharp < blur_threshold:
                    result.skipped_blur += 1
                    rejected += 1
                    continue
                thumb = thumbnail(frame.image)
                if is_duplicate(thumb, last_thumb, dup_threshold):
                    result.skipped_duplicate += 1
                    rejected += 1
                    continue
                if before_write is not None and not result.files:
                    before_write()
                name = f"{number:04d}.jpg"
                pending = (name, _frame_entry(name, frame, sharp))
                write_image(out_dir / name, frame.image)
                number += 1
                result.files.append(name)
                frames.append(pending[1])
                pending = None
                last_thumb, last_time = thumb, frame.timestamp
                b.advance(sharpness=sharp)
    except KeyboardInterrupt:
        status = "interrupted"
        # a signal between writing a photo and noting it: the photo is there, so note it
        if pending is not None and (out_dir / pending[0]).is_file():
            if pending[0] not in result.files:
                result.files.append(pending[0])
            if pending[1] not in frames:
                frames.append(pending[1])
        raise
    except BaseException:
        # Bad input half-way (e.g. a corrupt photo): take back this run's files.
        for name in result.files:
            (out_dir / name).unlink(missing_ok=True)
        result.files.clear()
        if not existed:
            with contextlib.suppress(OSError):
                out_dir.rmdir()
        raise
    finally:
        if result.files:
            _append_meta(
                out_dir,
                camera,
                started,
                status,
                frames,
                result,
                {
                    "count": count,
                    "interval": interval,
                    "blur_threshold": blur_threshold,
                    "duplicate_threshold": dup_threshold,
                },
            )
    if not result.files:
        raise FomtoolError(
            f"no frame kept from {camera.info.get('spec')!r}: {result.frames_read} read,"
            f" {result.skipped_blur} blurred (variance of the Laplacian < {blur_threshold}),"
            f" {result.skipped_duplicate} near-duplicates; lower --blur-threshold or"
            " --duplicate-threshold, or check the source"
        )
    return result


def _frame_entry(name: str, frame: Any, sharp: float) -> dict[str, Any]:
    entry = {
        "file": name,
        "index": frame.index,
        "timestamp": round(float(frame.timestamp), 6),
        "sharpness": round(sharp, 2),
        "height": int(frame.image.shape[0]),
        "width": int(frame.image.shape[1]),
    }
    entry.update(_jsonable(frame.meta))
    return entry


def _append_meta(
    out_dir: Path,
    camera: Camera,
    started: str,
    status: str,
    frames: list[dict[str, Any]],
    result: CaptureResult,
    settings: dict[str, Any],
) -> None:
    meta = _read_meta(out_dir)
    sizes = {(f["width"], f["height"]) for f in frames}
    meta["runs"].append(
        {
            "started": started,
            "finished": now_iso(),
            "status": status,
            "source": _jsonable(camera.info),
            "resolution": [frames[0]["width"], frames[0]["height"]] if len(sizes) == 1 else None,
            "settings": settings,
            "kept": len(frames),
            "skipped_blur": result.skipped_blur,
            "skipped_duplicate": result.skipped_duplicate,
            "frames_read": result.frames_read,
            "files": [f["file"] for f in frames],
            "frames": frames,
        }
    )
    atomic_write_json(out_dir / META_FILE, meta)


def _read_meta(out_dir: Path) -> dict[str, Any]:
    path = out_dir / META_FILE
    meta = read_json(path, "capture metadata") if path.exists() else {"runs": []}
    if not isinstance(meta, dict) or not isinstance(meta.get("runs"), list):
        raise FomtoolError(
            f'malformed capture metadata {path}: expected {{"runs": [...]}}; fix or move it'
        )
    return meta


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, str | int | float | bool) or obj is None:
        return obj
    return str(obj)


# ---------------------------------------------------------------------------------------------
# The two uses: photos of one FO, and photos of the empty scene.


def check_card_inputs(
    ws: Workspace, fo_id: str, phrase: str | None, category: str | None, similar_group: str | None
) -> None:
    """Everything `upsert_card` would refuse, checked before the camera is even opened."""
    check_slug(fo_id)
    if phrase is not None and not phrase.strip():
        raise FomtoolError('--phrase must not be empty (e.g. --phrase "red can")')
    if category is not None and not SLUG.match(category):
        raise FomtoolError(
            f"invalid category {category!r}: one lower-case word, e.g. can, cup, lid, box"
        )
    if similar_group:
        check_slug(similar_group, "similar group")
    if not ws.card_path(fo_id).exists():
        if not phrase or not category:
            raise FomtoolError(
                f"FO {fo_id!r} is new: give --phrase and --category to create its card"
            )
    else:
        ws.load_card(fo_id)  # a malformed existing card is reported now, not half-way


def capture_fo(
    ws: Workspace,
    fo_id: str,
    camera: Camera,
    phrase: str | None = None,
    category: str | None = None,
    similar_group: str | None = None,
    **capture_args: Any,
) -> CaptureResult:
    """Capture photos of FO `fo_id` into `fos/<id>/captures/`, creating or updating its card
    just before the first photo is written. If nothing is kept the card stays as it was."""
    check_card_inputs(ws, fo_id, phrase, category, similar_group)
    card_path = ws.card_path(fo_id)
    old_card = card_path.read_bytes() if card_path.exists() else None

    def save_card() -> None:
        ws.upsert_card(fo_id, phrase=phrase, category=category, similar_group=similar_group)

    try:
        return capture(ws, camera, ws.captures_dir(fo_id), before_write=save_card, **capture_args)
    except KeyboardInterrupt:
        raise
    except BaseException:
        _restore(card_path, old_card)
        raise


def _restore(path: Path, old: bytes | None) -> None:
    if old is not None:
        atomic_write_bytes(path, old)
        return
    path.unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        path.parent.rmdir()  # only if this run created it and left it empty


def capture_backgrounds(ws: Workspace, camera: Camera, **capture_args: Any) -> CaptureResult:
    """Photos of the empty work scene into `backgrounds/`, for compose."""
    return capture(ws, camera, ws.backgrounds_dir, **capture_args)


def run_capture(
    ws: Workspace,
    camera: str | None = None,
    fo_id: str | None = None,
    backgrounds: bool = False,
    phrase: str | None = None,
    category: str | None = None,
    similar_group: str | None = None,
    width: int | None = None,
    height: int | None = None,
    fps: float | None = None,
    fourcc: str | None = None,
    seed: int = 0,
    **capture_args: Any,
) -> tuple[CaptureResult, dict[str, Any]]:
    """The `capture` stage: check the inputs, open `camera` (None: the workspace setting;
    mode arguments likewise), capture an FO's photos or backgrounds, close the camera.
    Returns the result and the camera's info (the mode it actually delivered)."""
    from fomtool.cameras.open import open_camera

    if bool(fo_id) == backgrounds:
        raise FomtoolError("give either --fo ID (photos of one FO) or --backgrounds")
    if backgrounds and (phrase or category or similar_group):
        raise FomtoolError("--phrase, --category and --similar-group describe an FO: use --fo")
    if fo_id:
        check_card_inputs(ws, fo_id, phrase, category, similar_group)
    cfg = ws.settings["capture"]
    spec = cfg["camera"] if camera is None else camera
    if not spec.strip():  # '' would open the current folder as an image folder
        raise FomtoolError(
            "--camera is empty: give a camera index, /dev/video path, video file, image folder"
            " or 'sim'"
        )
    check_writable(ws.captures_dir(fo_id) if fo_id else ws.backgrounds_dir, "capture folder")
    cam = open_camera(
        spec,
        width=cfg["width"] if width is None else width,
        height=cfg["height"] if height is None else height,
        fps=cfg["fps"] if fps is None else fps,
        fourcc=cfg["fourcc"] if fourcc is None else fourcc,
        workspace=ws,
        fo_id=fo_id,
        seed=seed,
    )
    try:
        if fo_id:
            result = capture_fo(ws, fo_id, cam, phrase, category, similar_group, **capture_args)
        else:
            result = capture_backgrounds(ws, cam, **capture_args)
        return result, dict(cam.info)
    finally:
        cam.close()
