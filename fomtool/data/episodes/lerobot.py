"""`fomtool demos export --format lerobot`: a task's demonstrations as a LeRobotDataset v3.0,
the format LeRobot's ACT and Diffusion Policy train from, written with pyarrow and PyAV (no
LeRobot install needed; its own reader loads the result: docs/demonstrations.md says how it
was checked).

Layout (LeRobot's `lerobot/datasets/utils.py`, codebase v3.0):

    meta/info.json                                   features, fps, counts, path templates
    meta/stats.json                                  mean/std/min/max/count/q01..q99 per feature
    meta/tasks.parquet                               task string -> task_index (pandas index)
    meta/episodes/chunk-000/file-000.parquet         one row per episode: its frame range,
                                                     data file, video files and time spans
    data/chunk-CCC/file-FFF.parquet                  one row per frame
    videos/observation.images.<camera>/chunk-CCC/file-FFF.mp4   the episodes back to back

Frames are the recording's aligned 10 Hz samples: `observation.state` (follower joints rad,
gripper m), `action` (leader joints rad, gripper m), one video per camera
(`observation.images.static`, `.wrist`), `timestamp` = frame_index / fps; `--with-masks` adds
`observation.masks.<camera>` images (PNG: red = the active FO, green = the passive object,
from the simulator's exact masks). The task string is the episode's FO and goal in words.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fomtool.data.episodes.format import MASKS_TOPIC
from fomtool.data.episodes.reader import Episode, check_end, episode_paths, read_episode
from fomtool.data.images import encode_image
from fomtool.errors import FomtoolError
from fomtool.progress import track
from fomtool.workspace import atomic_dir, check_writable

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's DEFAULT_CHUNK_SIZE)
DATA_FILE_MB = 100  # a data file is closed past this (DEFAULT_DATA_FILE_SIZE_IN_MB)
VIDEO_FILE_MB = 200  # a video file is closed past this (DEFAULT_VIDEO_FILE_SIZE_IN_MB)
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
STATE_NAMES = [*(f"joint{i + 1}" for i in range(6)), "gripper"]
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's q01 ... q99
IMAGE_STAT_FRAMES = 100  # frames per episode sampled for image statistics (LeRobot samples)
IMAGE_STAT_SIZE = 150  # ... downsampled to about this side
CODECS = {"av1": "libsvtav1", "h264": "libx264"}  # LeRobot's default is AV1 (libsvtav1)
# the three tasks in words (LeRobot's task string, what language-conditioned policies read)
TASK_WORDS = {"Collect_Can": ("put", "in"), "Push_Box": ("push", "onto"),
              "Lid_Cup": ("put", "on")}  # fmt: skip


def task_text(task: str, active: str, passive: str, names: Callable[[str], str]) -> str:
    """The episode's task in words: "put the red wontae can in the basket" (`names`: an
    object id -> how to say it, from its FO card)."""
    verb, prep = TASK_WORDS.get(task, ("move", "to"))
    return f"{verb} the {names(active)} {prep} the {names(passive)}"


def _next_file(chunk: int, file: int) -> tuple[int, int]:
    """LeRobot's `update_chunk_file_indices`: the next file, a new chunk every CHUNKS_SIZE."""
    file += 1
    return (chunk + 1, 0) if file == CHUNKS_SIZE else (chunk, file)


# ---------------------------------------------------------------------------------------------
# Statistics (LeRobot's compute_stats: per feature min, max, mean, std, count, quantiles)


def feature_stats(x: np.ndarray, image: bool = False) -> dict[str, np.ndarray]:
    """Stats over frames (axis 0) of (N, D) vectors, or per channel of (N, H, W, C) uint8
    images scaled to [0, 1] with LeRobot's (C, 1, 1) shapes."""
    if image:
        flat = x.reshape(-1, x.shape[-1]).astype(np.float64) / 255.0
        count = np.array([x.shape[0]])

        def shape(v: np.ndarray) -> np.ndarray:
            return v.reshape(-1, 1, 1)
    else:
        flat = x.reshape(x.shape[0], -1).astype(np.float64)
        count = np.array([x.shape[0]])

        def shape(v: np.ndarray) -> np.ndarray:
            return v.reshape(-1)

    out = {"min": shape(flat.min(0)), "max": shape(flat.max(0)), "mean": shape(flat.mean(0)),
           "std": shape(flat.std(0)), "count": count}  # fmt: skip
    for q, v in zip(QUANTILES, np.quantile(flat, QUANTILES, axis=0), strict=True):
        out[f"q{round(q * 100):02d}"] = shape(v)
    return out


def _sample_images(n: int, frame: Callable[[int], np.ndarray]) -> np.ndarray:
    """Evenly spaced frames of n, downsampled (LeRobot's `sample_images`): image statistics."""
    idx = np.unique(np.linspace(0, n - 1, min(n, IMAGE_STAT_FRAMES)).round().astype(int))
    out = []
    for i in idx:
        img = frame(int(i))
        s = max(1, round(max(img.shape[:2]) / IMAGE_STAT_SIZE))
        out.append(img[::s, ::s])
    return np.stack(out)


def _json_stats(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {k: {s: v.tolist() for s, v in d.items()} for k, d in stats.items()}


# ---------------------------------------------------------------------------------------------
# Writers: videos and parquet files that roll over at LeRobot's sizes


class _VideoFiles:
    """One camera's video files: each episode's frames appended to the current mp4 (pts
    continuing), a new file once the current one is past VIDEO_FILE_MB."""

    def __init__(self, root: Path, key: str, fps: int, size: tuple[int, int], codec: str):
        self.root, self.key, self.fps, self.codec = root, key, fps, codec
        self.width, self.height = size
        self.chunk, self.file = 0, -1
        self.container: Any = None
        self.bytes = 0
        self.frames = 0  # frames in the current file

    def _open(self) -> None:
        if self.container is not None:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file)
        else:
            self.file = 0
        path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=self.chunk,
                                             file_index=self.file)  # fmt: skip
        path.parent.mkdir(parents=True, exist_ok=True)
        # SVT-AV1 prints its whole configuration to stderr at every encoder start unless told
        # otherwise (1: errors only); a user's own SVT_LOG wins
        os.environ.setdefault("SVT_LOG", "1")
        self.container = av.open(str(path), "w")
        # LeRobot's encoding: yuv420p, a keyframe every 2 frames (fast random access), crf 30
        options = {"g": "2", "crf": "30"}
        if self.codec == "libsvtav1":
            options["preset"] = "12"
        self.stream = self.container.add_stream(self.codec, rate=self.fps, options=options)
        self.stream.width, self.stream.height = self.width, self.height
        self.stream.pix_fmt = "yuv420p"
        self.stream.time_base = Fraction(1, self.fps)
        self.bytes = self.frames = 0

    def episode(self, frames: Iterator[np.ndarray]) -> dict[str, Any]:
        """Append one episode's RGB frames; its file and time span within the file."""
        if self.container is None or self.bytes >= VIDEO_FILE_MB * 1e6:
            self._open()
        start = self.frames
        for rgb in frames:
            if rgb.shape[:2] != (self.height, self.width):
                raise FomtoolError(f"{self.key}: a frame of {rgb.shape[1]}x{rgb.shape[0]} in "
                                   f"a {self.width}x{self.height} video")  # fmt: skip
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
            frame.pts = self.frames
            self._mux(self.stream.encode(frame))
            self.frames += 1
        k = f"videos/{self.key}/"
        return {k + "chunk_index": self.chunk, k + "file_index": self.file,
                k + "from_timestamp": start / self.fps,
                k + "to_timestamp": self.frames / self.fps}  # fmt: skip

    def _mux(self, packets: list[Any]) -> None:
        for p in packets:
            self.bytes += p.size
            self.container.mux(p)

    def close(self) -> None:
        if self.container is not None:
            self._mux(self.stream.encode(None))  # flush the encoder's delayed frames
            self.container.close()


class _ParquetFiles:
    """Rows appended to `pattern` files, a new file once the current one is past `max_mb`."""

    def __init__(self, root: Path, pattern: str, max_mb: float):
        self.root, self.pattern, self.max_bytes = root, pattern, max_mb * 1e6
        self.chunk, self.file, self.bytes = 0, 0, 0
        self.writer: pq.ParquetWriter | None = None

    def append(self, table: pa.Table) -> tuple[int, int]:
        if self.writer is not None and self.bytes >= self.max_bytes:
            self.writer.close()
            self.writer = None
            self.chunk, self.file = _next_file(self.chunk, self.file)
        if self.writer is None:
            path = self.root / self.pattern.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(path, table.schema, compression="snappy")
            self.bytes = 0
        self.writer.write_table(table)
        self.bytes += table.nbytes
        return self.chunk, self.file

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


# ---------------------------------------------------------------------------------------------
# The export


@dataclass
class ExportPlan:
    """What `export_lerobot` writes: the episode files, how each is said, which masks."""

    folder: Path
    out: Path
    task_of: Callable[[Episode], str]
    with_masks: bool = False
    codec: str = "av1"
    robot_type: str = "piper"
    skipped: list[str] = field(default_factory=list)


def _features(cameras: Sequence[str], size: tuple[int, int], fps: int, codec: str,
              with_masks: bool) -> dict[str, Any]:  # fmt: skip
    w, h = size
    vec = {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": STATE_NAMES}
    feats: dict[str, Any] = {"observation.state": dict(vec), "action": dict(vec)}
    for cam in cameras:
        feats[f"observation.images.{cam}"] = {
            "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": h, "video.width": w,
                     "video.codec": "av1" if codec == "libsvtav1" else "h264",
                     "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                     "video.channels": 3, "has_audio": False},
        }  # fmt: skip
    if with_masks:
        for cam in cameras:
            feats[f"observation.masks.{cam}"] = {"dtype": "image", "shape": [h, w, 3],
                                                 "names": ["height", "width", "channels"]}
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        feats[key] = {"dtype": "float32" if key == "timestamp" else "int64", "shape": [1],
                      "names": None}  # fmt: skip
    return feats


def _mask_rgb(ep: Episode, camera: str, i: int) -> np.ndarray:
    """The FO masks of one frame as RGB: red = the active FO, green = the passive object."""
    masks = ep.masks(camera, i)
    h, w = ep.image(camera, i).shape[:2] if not masks else next(iter(masks.values())).shape
    rgb = np.zeros((h, w, 3), np.uint8)
    for channel, role in enumerate(("active", "passive")):
        m = masks.get(str(ep.meta.get(role)))
        if m is not None:
            rgb[..., channel][m] = 255
    return rgb


def _frame_table(ep: Episode, plan: ExportPlan, first_index: int, episode_index: int,
                 task_index: int, fps: int) -> pa.Table:  # fmt: skip
    """The episode's frames as the data file's rows (LeRobot's column types)."""
    n = len(ep)
    state = np.column_stack([ep.joints, ep.gripper]).astype(np.float32)
    action = np.column_stack([ep.action_joints, ep.action_gripper]).astype(np.float32)
    cols: dict[str, pa.Array] = {
        "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)),
                                                              len(STATE_NAMES)),
        "action": pa.FixedSizeListArray.from_arrays(pa.array(action.reshape(-1)),
                                                   len(STATE_NAMES)),
    }  # fmt: skip
    if plan.with_masks:
        image = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        for cam in ep.cameras:
            cols[f"observation.masks.{cam}"] = pa.array(
                [{"bytes": encode_image(_mask_rgb(ep, cam, i), ".png"), "path": None}
                 for i in range(n)], type=image)
    frame_index = np.arange(n, dtype=np.int64)
    cols["timestamp"] = pa.array((frame_index / fps).astype(np.float32))
    cols["frame_index"] = pa.array(frame_index)
    cols["episode_index"] = pa.array(np.full(n, episode_index, np.int64))
    cols["index"] = pa.array(first_index + frame_index)
    cols["task_index"] = pa.array(np.full(n, task_index, np.int64))
    return pa.table(cols)


def _episode_stats(ep: Episode, table: pa.Table, plan: ExportPlan,
                   samples: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:  # fmt: skip
    stats = {}
    for key in ("observation.state", "action"):
        stats[key] = feature_stats(np.asarray(table[key].to_pylist(), np.float64))
    for key, x in samples.items():
        stats[key] = feature_stats(x, image=True)
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        stats[key] = feature_stats(table[key].to_numpy().reshape(-1, 1))
    return stats


def _tasks_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet as pandas writes a frame indexed by the task strings (LeRobot reads
    it with pandas and looks tasks up by that index)."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})  # fmt: skip
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                     "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }  # fmt: skip
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _merge_stats(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """LeRobot's `aggregate_stats`: count-weighted mean and variance, min of mins, max of
    maxes, count-weighted quantiles."""
    w = np.array([float(p["count"][0]) for p in parts])
    total = w.sum()

    def wavg(key: str) -> np.ndarray:
        return sum(p[key] * wi for p, wi in zip(parts, w, strict=True)) / total

    mean = wavg("mean")
    var = sum((p["std"] ** 2 + (p["mean"] - mean) ** 2) * wi
              for p, wi in zip(parts, w, strict=True)) / total  # fmt: skip
    out = {"min": np.min([p["min"] for p in parts], axis=0),
           "max": np.max([p["max"] for p in parts], axis=0), "mean": mean,
           "std": np.sqrt(var), "count": np.array([int(total)])}  # fmt: skip
    for q in QUANTILES:
        key = f"q{round(q * 100):02d}"
        out[key] = wavg(key)
    return out


def _precheck(paths: list[Path], with_masks: bool) -> None:
    """What would stop the export half-way, found from the files' MCAP summaries before any
    work: one camera set across the episodes, and the masks where --with-masks asks for them
    (an interrupted file has no summary: the export skips it anyway)."""
    first: tuple[str, ...] | None = None
    for path in paths:
        with open(path, "rb") as f:
            summary, problem = check_end(f)
        if summary is None or problem is not None:
            continue
        stats = summary.statistics  # a channel registered without a message does not count
        topics = {ch.topic for cid, ch in summary.channels.items()
                  if stats is None or stats.channel_message_counts.get(cid, 0)}  # fmt: skip
        cameras = tuple(sorted(t.removeprefix("/cam/") for t in topics
                               if t.startswith("/cam/") and t.count("/") == 2))  # fmt: skip
        if first is not None and cameras != first:
            raise FomtoolError(f"{path.name} has cameras {cameras}, the first episode {first}: "
                               "one dataset holds one camera set")  # fmt: skip
        first = cameras
        if with_masks and not all(MASKS_TOPIC.format(c) in topics for c in cameras):
            raise FomtoolError(f"{path.name} has no FO masks (only simulated recordings "
                               "store them): export without --with-masks")  # fmt: skip


def export_lerobot(plan: ExportPlan, force: bool = False) -> dict[str, Any]:
    """Write the complete episodes of `plan.folder` as a LeRobotDataset v3.0 at `plan.out`
    (built in a temp folder beside it, swapped in when done). Refuses a non-empty `out`
    unless `force`. Returns the summary."""
    out = check_writable(Path(plan.out))
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not force:
        raise FomtoolError(f"{out} exists and is not empty: give another --out, or --force "
                           "to replace it")  # fmt: skip
    codec = CODECS[plan.codec]
    try:
        av.codec.Codec(codec, "w")
    except Exception:  # PyAV built without it
        raise FomtoolError(f"this PyAV has no {codec} encoder: try --codec h264") from None
    paths = episode_paths(plan.folder)
    if not paths:
        raise FomtoolError(f"no episodes in {plan.folder}")
    _precheck(paths, plan.with_masks)
    with atomic_dir(out) as tmp:
        summary = _write(plan, paths, tmp, codec)
    sizes = {p.relative_to(out).as_posix(): p.stat().st_size for p in out.rglob("*")
             if p.is_file()}  # fmt: skip
    summary["mb"] = round(sum(sizes.values()) / 1e6, 2)
    summary["video_mb"] = round(sum(v for k, v in sizes.items()
                                    if k.startswith("videos/")) / 1e6, 2)  # fmt: skip
    summary["out"] = str(out)
    return summary


def _write(plan: ExportPlan, paths: list[Path], root: Path, codec: str) -> dict[str, Any]:
    tasks: list[str] = []
    rows: list[dict[str, Any]] = []
    all_stats: list[dict[str, dict[str, np.ndarray]]] = []
    videos: dict[str, _VideoFiles] = {}
    data = _ParquetFiles(root, DATA_PATH, DATA_FILE_MB)
    cameras: tuple[str, ...] | None = None
    size: tuple[int, int] | None = None
    fps = 0
    total = 0
    gaps = 0
    try:
        for path in track(paths, "export", total=len(paths)):
            ep = read_episode(path)
            if not ep.complete or not len(ep):
                plan.skipped.append(path.name)
                continue
            rate = float(ep.meta.get("rate_hz", 10.0))
            if cameras is None:
                cameras, fps = ep.cameras, round(rate)
                h, w = ep.image(cameras[0], 0).shape[:2]
                size = (w, h)
                videos = {c: _VideoFiles(root, f"observation.images.{c}", fps, size, codec)
                          for c in cameras}  # fmt: skip
            if ep.cameras != cameras or round(rate) != fps or not math.isclose(rate, fps):
                raise FomtoolError(f"{path.name}: cameras {ep.cameras} at {rate:g} Hz, where the "
                                   f"first episode has {cameras} at {fps} Hz: one dataset "
                                   "holds one camera set at one rate")  # fmt: skip
            if plan.with_masks and not ep.has_masks:
                raise FomtoolError(f"{path.name} has no FO masks (only simulated recordings "
                                   "store them): export without --with-masks")  # fmt: skip
            gaps += int(ep.ticks[-1] - ep.ticks[0] + 1 - len(ep))
            text = plan.task_of(ep)
            if text not in tasks:
                tasks.append(text)
            episode_index = len(rows)
            table = _frame_table(ep, plan, total, episode_index, tasks.index(text), fps)
            chunk, file = data.append(table)
            row: dict[str, Any] = {"episode_index": episode_index, "tasks": [text],
                                   "length": len(ep), "data/chunk_index": chunk,
                                   "data/file_index": file, "dataset_from_index": total,
                                   "dataset_to_index": total + len(ep)}  # fmt: skip
            samples = {}
            for cam in cameras:
                frames = [ep.image(cam, i) for i in range(len(ep))]
                row.update(videos[cam].episode(iter(frames)))
                samples[f"observation.images.{cam}"] = _sample_images(len(ep), frames.__getitem__)
                if plan.with_masks:
                    samples[f"observation.masks.{cam}"] = _sample_images(
                        len(ep), lambda i, cam=cam, ep=ep: _mask_rgb(ep, cam, i))
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            stats = _episode_stats(ep, table, plan, samples)
            for key, s in stats.items():
                for name, v in s.items():
                    row[f"stats/{key}/{name}"] = v.tolist()
            rows.append(row)
            all_stats.append(stats)
            total += len(ep)
    finally:
        for v in videos.values():
            v.close()
        data.close()
    if not rows:
        raise FomtoolError(f"no complete episode in {plan.folder} to export "
                           f"({len(plan.skipped)} incomplete)")  # fmt: skip
    assert cameras is not None and size is not None
    episodes_path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), episodes_path, compression="snappy")
    pq.write_table(_tasks_table(tasks), root / "meta" / "tasks.parquet")
    features = _features(cameras, size, fps, codec, plan.with_masks)
    stats = {k: _merge_stats([s[k] for s in all_stats]) for k in all_stats[0]}
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": plan.robot_type,
        "total_episodes": len(rows), "total_frames": total, "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": VIDEO_FILE_MB, "fps": fps,
        "splits": {"train": f"0:{len(rows)}"}, "data_path": DATA_PATH,
        "video_path": VIDEO_PATH, "features": features,
    }  # fmt: skip
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    (root / "meta" / "stats.json").write_text(json.dumps(_json_stats(stats), indent=4) + "\n")
    return {"format": f"lerobot {CODEBASE_VERSION}", "folder": str(plan.folder),
            "episodes": len(rows), "frames": total, "fps": fps, "tasks": tasks,
            "cameras": list(cameras), "codec": features[f"observation.images.{cameras[0]}"]
            ["info"]["video.codec"], "masks": plan.with_masks, "skipped": plan.skipped,
            "gap_ticks": gaps}  # fmt: skip
