"""Reading episodes (`format.py`): `read_episode` gives an `Episode` of aligned 10 Hz samples
(a file cut off by a crash up to its last complete chunk, a damaged one around its damage);
`read_mcap` everything readable in any MCAP file; `episode_paths` a folder's episode files.

    from fomtool.data.episodes import read_episode, iter_samples
    ep = read_episode("demos/Collect_Can/episode_000000.mcap")
    for s in iter_samples("demos/Collect_Can"):   # every aligned sample, episode by episode
        s.images["static"], s.joints_rad, s.action_joints_rad
"""

from __future__ import annotations

import base64
import io
import json
import math
import os
import struct
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import zstandard
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.exceptions import EndOfFile, InvalidMagic, McapError, RecordLengthLimitExceeded
from mcap.reader import make_reader
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.summary import Summary
from mcap.writer import MCAP0_MAGIC

from fomtool.data.episodes.format import (
    ACTION_TOPIC,
    CAMERA_TOPIC,
    CAN_TOPIC,
    EPISODE_GLOB,
    MASKS_TOPIC,
    PARTIAL,
    RATE_HZ,
    STATE_TOPIC,
    TICK_TOPIC,
    episode_index,
    meta_values,
)
from fomtool.data.images import contact_sheet, decode_image
from fomtool.errors import FomtoolError


@dataclass
class RawRecording:
    """Everything readable in one MCAP file."""

    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: dict[str, list[Message]]  # topic -> messages in file order
    metadata: dict[str, dict[str, str]]
    finished: bool  # footer, summary and closing magic are intact: the file was finished
    error: str | None  # why reading stopped early (a file cut off before its summary)
    damaged: list[str] = field(default_factory=list)  # unreadable parts of a finished file


_READ_ERRORS = (McapError, ValueError, struct.error, zstandard.ZstdError, MemoryError, EOFError)
FOOTER_BYTES = 1 + 8 + 20  # opcode, length, summary start, summary offset start, summary CRC


def describe_read_error(e: BaseException) -> str:
    """What a reading error means for the file, in words (no exception class names)."""
    if isinstance(e, EndOfFile | struct.error | EOFError):
        return "the file ends in the middle of a record: it was cut off"
    if isinstance(e, CRCValidationError):
        return "a checksum does not match (damaged data)"
    if isinstance(e, zstandard.ZstdError):
        return "a compressed chunk does not decompress (damaged data)"
    if isinstance(e, InvalidMagic):
        return "it does not start like an MCAP file"
    if isinstance(e, RecordLengthLimitExceeded | MemoryError):
        return "a record claims an impossible length (damaged data)"
    text = str(e).strip()
    return f"unreadable record ({text})" if text else "unreadable record (damaged data)"


def check_end(f: io.BufferedIOBase) -> tuple[Summary | None, str | None]:
    """(summary, problem) of a finished MCAP file: the closing magic, the footer, the summary
    CRC the footer holds and the summary's records. problem is None when all are intact."""
    size = f.seek(0, io.SEEK_END)
    if size < 2 * len(MCAP0_MAGIC) + FOOTER_BYTES:
        return None, "the file is too short for a finished MCAP file"
    f.seek(size - len(MCAP0_MAGIC) - FOOTER_BYTES)
    tail = f.read(FOOTER_BYTES + len(MCAP0_MAGIC))
    if tail[FOOTER_BYTES:] != MCAP0_MAGIC:
        return None, "the closing magic bytes are missing or wrong (the file was cut off)"
    opcode, length, summary_start, _, summary_crc = struct.unpack("<BQQQI", tail[:FOOTER_BYTES])
    footer_at = size - len(MCAP0_MAGIC) - FOOTER_BYTES
    if opcode != 0x02 or length != 20 or not 0 <= summary_start <= footer_at:
        return None, "the footer record is damaged"
    if summary_start == 0:
        return None, "the file has no summary"
    if summary_crc:
        f.seek(summary_start)
        covered = f.read(footer_at + 1 + 8 + 16 - summary_start)  # up to the CRC field
        if zlib.crc32(covered) != summary_crc:
            return None, "the summary's checksum does not match (damaged summary)"
    try:
        f.seek(0)
        summary = make_reader(f).get_summary()
    except _READ_ERRORS as e:
        return None, f"the summary is unreadable: {describe_read_error(e)}"
    return summary, None


def _chunk_records(f: io.BufferedIOBase, offset: int, length: int) -> list[Any]:
    """The records of the one chunk at `offset`, CRC-checked; raises what reading raises."""
    f.seek(offset)
    reader = StreamReader(io.BytesIO(f.read(length)), skip_magic=True, validate_crcs=True)
    out = []
    try:
        for record in reader.records:
            out.append(record)
    except EndOfFile:  # the end of the chunk's bytes
        if not out:
            raise
    return out


def _read_indexed(f: io.BufferedIOBase, summary: Summary) -> tuple[list[Any], list[str]]:
    """Every record of a finished file through its summary (metadata and chunks one by one),
    skipping chunks that do not read: (records in file order, what was damaged)."""
    records: list[Any] = []
    damaged: list[str] = []
    for mi in summary.metadata_indexes:
        try:
            records += [(mi.offset, r) for r in _chunk_records(f, mi.offset, mi.length)]
        except _READ_ERRORS as e:
            damaged.append(f"metadata {mi.name!r}: {describe_read_error(e)}")
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    for k, ci in enumerate(chunks):
        try:
            got = _chunk_records(f, ci.chunk_start_offset, ci.chunk_length)
        except _READ_ERRORS as e:
            t0, t1 = ci.message_start_time / 1e9, ci.message_end_time / 1e9
            damaged.append(f"chunk {k + 1} of {len(chunks)} ({t0:.1f}-{t1:.1f} s) skipped: "
                           f"{describe_read_error(e)}")  # fmt: skip
            continue
        records += [(ci.chunk_start_offset, r) for r in got]
    records.sort(key=lambda item: item[0])  # stable: keeps each chunk's own order
    return [*summary.schemas.values(), *summary.channels.values(),
            *(r for _, r in records)], damaged  # fmt: skip


def read_mcap(path: Path) -> RawRecording:
    """Read a whole MCAP file, or as much of it as is intact: a file cut off by a crash yields
    every record up to its last complete chunk (`error` says where it stops); a finished file
    with a damaged chunk yields every other chunk, read through its chunk index, and names the
    damage in `damaged`, as it does a damaged footer or summary."""
    try:
        f = open(path, "rb")  # noqa: SIM115
    except OSError as e:
        raise FomtoolError(f"cannot read {path}: {e.strerror}") from None
    with f:
        records: list[Any] = []
        footer_seen, error = False, None
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                records.append(record)
                footer_seen |= isinstance(record, Footer)
        except _READ_ERRORS as e:
            error = describe_read_error(e)
        summary, end_problem = check_end(f)
        damaged: list[str] = []
        if error is not None and not footer_seen and summary is not None:
            records, damaged = _read_indexed(f, summary)  # damage inside a finished file
        elif footer_seen and end_problem is not None:
            damaged.append(end_problem)  # the data is all there, its end is not
    raw = _collect(records)
    if not raw.channels and not raw.metadata:
        raise FomtoolError(f"{path} is not a readable MCAP file ({error or end_problem})")
    raw.finished = summary is not None and end_problem is None
    raw.error = error if (error is not None and not footer_seen and summary is None) else None
    raw.damaged = damaged
    return raw


def _collect(records: list[Any]) -> RawRecording:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: dict[str, list[Message]] = {}
    metadata: dict[str, dict[str, str]] = {}
    for record in records:
        if isinstance(record, Message):
            ch = channels.get(record.channel_id)
            if ch is not None:
                messages.setdefault(ch.topic, []).append(record)
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Metadata):
            metadata[record.name] = dict(record.metadata)
    return RawRecording(schemas, channels, messages, metadata, False, None)


class _Images(Mapping[str, np.ndarray]):
    """The camera images of one sample, decoded when looked up."""

    def __init__(self, episode: Episode, i: int):
        self._episode, self._i = episode, i

    def __getitem__(self, camera: str) -> np.ndarray:
        return self._episode.image(camera, self._i)

    def __iter__(self) -> Iterator[str]:
        return iter(self._episode.cameras)

    def __len__(self) -> int:
        return len(self._episode.cameras)


@dataclass
class Sample:
    """One aligned 10 Hz sample: what the robot saw and did at one tick."""

    episode: str
    index: int  # position in the episode's aligned samples
    tick: int
    time_s: float  # scheduled tick time, seconds since the episode began
    joints_rad: np.ndarray  # (6,) follower
    gripper_m: float
    end_pose: np.ndarray  # (6,) x, y, z m, rx, ry, rz rad
    action_joints_rad: np.ndarray  # (6,) leader
    action_gripper_m: float
    images: Mapping[str, np.ndarray]  # camera -> RGB uint8 (decoded on access)


@dataclass
class Episode:
    """One recorded episode, aligned on ticks that have state, action and every camera."""

    path: Path
    meta: dict[str, Any]
    complete: bool
    finished: bool  # the file has its MCAP summary (not cut off)
    read_error: str | None  # where a file cut off (interrupted) stops
    cameras: tuple[str, ...]
    ticks: np.ndarray  # (T,) tick index of each aligned sample
    times: np.ndarray  # (T,) scheduled time (s)
    joints: np.ndarray  # (T, 6)
    gripper: np.ndarray  # (T,)
    end_pose: np.ndarray  # (T, 6)
    action_joints: np.ndarray  # (T, 6)
    action_gripper: np.ndarray  # (T,)
    tick_records: list[dict[str, Any]]  # every /tick message
    topic_counts: dict[str, int]
    damaged: list[str] = field(default_factory=list)  # damage found in a finished file
    _jpeg: dict[str, list[bytes]] = field(default_factory=dict, repr=False)
    _masks: dict[str, list[bytes | None]] = field(default_factory=dict, repr=False)
    _can: list[Message] = field(default_factory=list, repr=False)

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def success(self) -> bool | None:
        v = self.meta.get("success")
        return v if isinstance(v, bool) else None

    @property
    def duration_s(self) -> float:
        """Seconds the aligned samples cover (each tick stands for one period)."""
        return len(self.ticks) / float(self.meta.get("rate_hz", RATE_HZ))

    def __len__(self) -> int:
        return len(self.ticks)

    def image(self, camera: str, i: int) -> np.ndarray:
        """RGB image of `camera` at aligned sample i."""
        if camera not in self._jpeg:
            raise FomtoolError(f"{self.name} has no camera {camera!r} (it has {self.cameras})")
        return decode_image(self._jpeg[camera][i])

    def jpeg(self, camera: str, i: int) -> bytes:
        return self._jpeg[camera][i]

    @property
    def has_masks(self) -> bool:
        """Whether every aligned sample of every camera has ground-truth masks (simulation)."""
        return bool(self.cameras) and all(
            c in self._masks and all(m is not None for m in self._masks[c]) for c in self.cameras
        )

    def masks(self, camera: str, i: int) -> dict[str, np.ndarray]:
        """Ground-truth visible mask (bool HxW) of every object seen by `camera` at sample i."""
        raw = self._masks.get(camera, [None] * len(self))[i]
        if raw is None:
            raise FomtoolError(
                f"{self.name} has no ground-truth masks for camera {camera!r} at sample {i} "
                "(only simulated recordings made by this version store them)"
            )
        d = json.loads(raw)
        png = np.frombuffer(base64.b64decode(d["png"]), np.uint8)
        labels = cv2.imdecode(png, cv2.IMREAD_GRAYSCALE)
        return {obj: labels == v for obj, v in d["labels"].items()}

    def __getitem__(self, i: int) -> Sample:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i %= len(self)
        return Sample(self.name, i, int(self.ticks[i]), float(self.times[i]), self.joints[i],
                      float(self.gripper[i]), self.end_pose[i], self.action_joints[i],
                      float(self.action_gripper[i]), _Images(self, i))  # fmt: skip

    def __iter__(self) -> Iterator[Sample]:
        return (self[i] for i in range(len(self)))

    def strip(self, camera: str | None = None, frames: int = 8, tile: int = 200) -> np.ndarray:
        """An episode at a glance: `frames` evenly spaced frames of `camera` (default: the
        static one, else the first), each captioned with its time and the gripper opening."""
        camera = camera or ("static" if "static" in self.cameras else self.cameras[0])
        if not len(self):
            raise FomtoolError(f"{self.name} has no aligned samples to show")
        idx = np.unique(np.linspace(0, len(self) - 1, frames).round().astype(int))
        tiles = [self.image(camera, int(i)) for i in idx]
        labels = [f"{self.times[i]:.1f} s, grip {self.gripper[i] * 1000:.0f} mm" for i in idx]
        return contact_sheet(tiles, labels, tile=tile, cols=len(tiles))

    def can_frames(self) -> Iterator[tuple[float, int, bytes]]:
        """(log time s, arbitration id, payload) of every raw CAN frame, in file order."""
        for m in self._can:
            d = json.loads(m.data)
            yield m.log_time / 1e9, int(d["id"]), bytes.fromhex(d["data"])


def _json_by_tick(msgs: list[Message]) -> dict[int, dict[str, Any]]:
    return {m.sequence: json.loads(m.data) for m in msgs}


def _pose6(pose: Any) -> list[float]:
    if not isinstance(pose, dict):
        return [math.nan] * 6
    return [float(pose.get(k, math.nan)) for k in ("x_m", "y_m", "z_m", "rx_rad", "ry_rad",
                                                       "rz_rad")]  # fmt: skip


def read_episode(path: str | os.PathLike[str]) -> Episode:
    """Read one episode file (`.mcap`, or a `.mcap.partial` left by a crash: read up to its last
    complete chunk). Samples are the ticks that have state, action and every camera image."""
    path = Path(path)
    raw = read_mcap(path)
    if "episode" not in raw.metadata:
        raise FomtoolError(f"{path} is not a fomtool episode (no 'episode' metadata)")
    meta = meta_values(raw.metadata["episode"])
    end = meta_values(raw.metadata.get("episode_end", {}))
    meta.update(end)
    complete = bool(end.get("complete")) and raw.finished and not raw.damaged
    meta["complete"] = complete
    cameras = tuple(meta.get("camera_names") or [
        t.removeprefix("/cam/") for t in raw.messages if t.startswith("/cam/")])  # fmt: skip
    states = _json_by_tick(raw.messages.get(STATE_TOPIC, []))
    actions = _json_by_tick(raw.messages.get(ACTION_TOPIC, []))
    ticks_json = [json.loads(m.data) for m in raw.messages.get(TICK_TOPIC, [])]
    images: dict[str, dict[int, bytes]] = {}
    for cam in cameras:
        by_tick = {}
        for m in raw.messages.get(CAMERA_TOPIC.format(cam), []):
            img = CompressedImage()
            img.ParseFromString(m.data)
            by_tick[m.sequence] = img.data
        images[cam] = by_tick
    masks: dict[str, dict[int, bytes]] = {}
    for cam in cameras:
        msgs = raw.messages.get(MASKS_TOPIC.format(cam))
        if msgs:
            masks[cam] = {m.sequence: m.data for m in msgs}
    scheduled = {t["index"]: float(t["scheduled_s"]) for t in ticks_json}
    aligned = sorted(k for k in scheduled if k in states and k in actions
                     and all(k in images[c] for c in cameras))  # fmt: skip
    nan6 = [math.nan] * 6

    def col(source: dict, key: str, default: Any) -> list:
        return [source[k].get(key) if source[k].get(key) is not None else default
                for k in aligned]  # fmt: skip

    return Episode(
        path=path,
        meta=meta,
        complete=complete,
        finished=raw.finished,
        read_error=raw.error,
        cameras=cameras,
        ticks=np.array(aligned, dtype=np.int64),
        times=np.array([scheduled[k] for k in aligned], dtype=np.float64),
        joints=np.array(col(states, "joints_rad", nan6), dtype=np.float64).reshape(-1, 6),
        gripper=np.array(col(states, "gripper_m", math.nan), dtype=np.float64),
        end_pose=np.array(
            [_pose6(states[k].get("end_pose")) for k in aligned], dtype=np.float64
        ).reshape(-1, 6),  # fmt: skip
        action_joints=np.array(col(actions, "joints_rad", nan6), dtype=np.float64).reshape(-1, 6),
        action_gripper=np.array(col(actions, "gripper_m", math.nan), dtype=np.float64),
        tick_records=ticks_json,
        topic_counts={t: len(v) for t, v in raw.messages.items()},
        damaged=raw.damaged,
        _jpeg={c: [images[c][k] for k in aligned] for c in cameras},
        _masks={c: [m.get(k) for k in aligned] for c, m in masks.items()},
        _can=raw.messages.get(CAN_TOPIC, []),
    )


def read_episode_meta(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The start and end metadata of a finished episode file, read through its MCAP summary
    without its messages (milliseconds, where `read_episode` decodes every tick); None where
    the file has no intact summary (read it with `read_episode` to learn more)."""
    try:
        with open(path, "rb") as f:
            summary, problem = check_end(f)
            if summary is None or problem is not None:
                return None
            records, damaged = [], []
            for mi in summary.metadata_indexes:
                try:
                    records += _chunk_records(f, mi.offset, mi.length)
                except _READ_ERRORS as e:
                    damaged.append(describe_read_error(e))
    except OSError:
        return None
    if damaged:
        return None
    metadata = _collect(records).metadata
    if "episode" not in metadata:
        return None
    return {**meta_values(metadata["episode"]), **meta_values(metadata.get("episode_end", {}))}


def episode_paths(folder: str | os.PathLike[str]) -> list[Path]:
    """The episode files of a demos folder (complete and partial), in episode order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FomtoolError(f"no demonstrations folder {folder}")
    suffixes = (".mcap", ".mcap" + PARTIAL)
    paths = [p for p in folder.glob(EPISODE_GLOB)
             if p.name.endswith(suffixes) and episode_index(p) is not None]  # fmt: skip
    return sorted(paths, key=lambda p: (episode_index(p), p.name))


def iter_episodes(folder: str | os.PathLike[str], complete_only: bool = False) -> Iterator[Episode]:
    for p in episode_paths(folder):
        ep = read_episode(p)
        if ep.complete or not complete_only:
            yield ep


def iter_samples(folder: str | os.PathLike[str], complete_only: bool = False) -> Iterator[Sample]:
    """Every aligned 10 Hz sample of every episode in `folder`, episode by episode."""
    for ep in iter_episodes(folder, complete_only):
        yield from ep
