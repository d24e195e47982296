"""Demonstration recordings: one MCAP file per episode, written crash-safe, read back as
aligned 10 Hz samples.

Layout of `demos/<task>/episode_NNNNNN.mcap` (docs/demonstrations.md):

| topic | encoding | one message per | content |
|---|---|---|---|
| /cam/static, /cam/wrist | protobuf foxglove.CompressedImage | tick | JPEG, frame_id = camera |
| /robot/state | JSON (jsonschema) | tick | follower joints (rad), gripper (m), end pose (m, rad) |
| /robot/action | JSON (jsonschema) | tick | leader joint targets (rad), gripper (m) |
| /can/raw | JSON (jsonschema) | CAN frame | id, data (hex), bus timestamp |
| /tick | JSON (jsonschema) | tick | index, scheduled and actual time, overrun flag |
| /sim/masks/<camera> | JSON (jsonschema) | tick | simulation only: instance masks (PNG labels) |

Every per-tick message carries the tick index as its MCAP `sequence`, which is how the reader
aligns them. `log_time` is the host receive time on the recording's timeline (simulated time
from 0 in simulation, Unix time on the real robot), `publish_time` the source's own stamp.
Metadata `episode` (task, FO ids, setting, robot, cameras, seed, version...) is written first;
`episode_end` (complete, reason, ticks, success...) only by a clean finish, together with the
MCAP summary. The file is `*.mcap.partial` until then: a killed recording leaves the partial
file, whose completed chunks (flushed every second) the reader still reads.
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
from typing import Any, BinaryIO

import cv2
import numpy as np
import zstandard
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.exceptions import EndOfFile, InvalidMagic, McapError, RecordLengthLimitExceeded
from mcap.reader import make_reader
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.summary import Summary
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from fomtool import __version__
from fomtool.data.images import contact_sheet, decode_image, encode_image
from fomtool.errors import FomtoolError
from fomtool.workspace import check_links, naming

RATE_HZ = 10.0
CAMERA_TOPIC = "/cam/{}"
STATE_TOPIC, ACTION_TOPIC = "/robot/state", "/robot/action"
CAN_TOPIC, TICK_TOPIC = "/can/raw", "/tick"
MASKS_TOPIC = "/sim/masks/{}"  # simulation only; recordings without it stay readable
PARTIAL = ".partial"
CHUNK_BYTES = 4 * 1024 * 1024  # chunks also close every FLUSH_EVERY_S: what a kill can lose
FLUSH_EVERY_S = 1.0
EPISODE_GLOB = "episode_*.mcap*"

_NUM6 = {"type": "array", "items": {"type": "number"}, "minItems": 6, "maxItems": 6}
_NULLABLE_NUM = {"type": ["number", "null"]}
SCHEMAS: dict[str, dict[str, Any]] = {
    STATE_TOPIC: {
        "title": "fomtool.RobotState",
        "description": "The follower arm's newest feedback at one 10 Hz tick.",
        "type": "object",
        "properties": {
            "tick": {"type": "integer"},
            "joints_rad": _NUM6,
            "joint_speeds_rad_s": {"type": ["array", "null"], "items": {"type": "number"}},
            "gripper_m": _NULLABLE_NUM,
            "end_pose": {
                "type": ["object", "null"],
                "description": "flange pose: metres and Euler 'sxyz' radians (CAN 0x2A2-0x2A4)",
                "properties": {
                    k: {"type": "number"}
                    for k in ("x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad")
                },  # fmt: skip
            },
            "status": {"type": ["string", "null"]},
            "age_s": {"type": "number", "description": "tick time minus the feedback's time"},
        },
        "required": ["tick", "joints_rad", "gripper_m"],
    },
    ACTION_TOPIC: {
        "title": "fomtool.RobotAction",
        "description": "The leader arm's newest command at one tick: the demonstrated action.",
        "type": "object",
        "properties": {
            "tick": {"type": "integer"},
            "joints_rad": _NUM6,
            "gripper_m": _NULLABLE_NUM,
            "speed_percent": {"type": ["integer", "null"]},
            "age_s": {"type": "number"},
        },
        "required": ["tick", "joints_rad", "gripper_m"],
    },
    CAN_TOPIC: {
        "title": "fomtool.CanFrame",
        "description": "One raw CAN frame seen on the bus.",
        "type": "object",
        "properties": {
            "id": {"type": "integer"},
            "data": {"type": "string", "description": "payload, hex"},
            "t": {"type": "number", "description": "the frame's bus timestamp (s)"},
        },
        "required": ["id", "data", "t"],
    },
    TICK_TOPIC: {
        "title": "fomtool.Tick",
        "description": "One 10 Hz control tick of the recording loop.",
        "type": "object",
        "properties": {
            "index": {"type": "integer"},
            "scheduled_s": {"type": "number"},
            "actual_s": {"type": "number"},
            "lag_s": {"type": "number"},
            "overrun": {"type": "boolean"},
            "wall_s": {"type": "number", "description": "wall-clock seconds since the start"},
        },
        "required": ["index", "scheduled_s", "actual_s", "overrun"],
    },
}
MASKS_SCHEMA: dict[str, Any] = {
    "title": "fomtool.InstanceMasks",
    "description": "The simulator's exact visible-instance masks of one camera frame.",
    "type": "object",
    "properties": {
        "tick": {"type": "integer"},
        "camera": {"type": "string"},
        "png": {"type": "string", "description": "base64 PNG, uint8 label per pixel, 0 = none"},
        "labels": {"type": "object", "additionalProperties": {"type": "integer"},
                   "description": "object id -> its label in the map (visible objects only)"},
    },
    "required": ["tick", "camera", "png", "labels"],
}  # fmt: skip


def ns(seconds: float) -> int:
    return max(0, round(seconds * 1e9))


def _meta_strings(meta: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata holds strings: strings stay, everything else is JSON."""
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()}


def _meta_values(meta: Mapping[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in meta.items():
        try:
            out[k] = json.loads(v)
        except (json.JSONDecodeError, TypeError):
            out[k] = v
    return out


# ---------------------------------------------------------------------------------------------
# Writing


class EpisodeWriter:
    """Writes one episode to `path` (an `episode_NNNNNN.mcap` name) through `path.partial`.

    `finish(end)` writes `episode_end` and the summary; a complete episode is then renamed
    to `path`, an incomplete one (ended by an error) keeps the `.partial` name. `discard()`
    deletes the file (a re-recorded episode). Never overwrites an existing file."""

    def __init__(self, path: Path, meta: Mapping[str, Any], cameras: list[str],
                 file: BinaryIO | None = None, masks: bool = False,
                 extra: Mapping[str, Mapping[str, Any]] | None = None):  # fmt: skip
        """`file`: the `.partial` file `claim_episode` created (opened here when None);
        `extra`: topic -> JSON schema of further JSON topics (a rollout's policy chunk and
        FO detections), written with `json()` like the others."""
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + PARTIAL)
        if self.path.exists():
            if file is not None:
                file.close()
            raise FomtoolError(f"{self.path} exists: record-demo never overwrites an episode")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if file is None:
            try:
                file = open(self.partial, "xb")  # noqa: SIM115 - closed by finish/discard
            except FileExistsError:
                raise FomtoolError(
                    f"{self.partial} exists: another recording holds this episode number"
                ) from None
        self._file = file
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES,
                              compression=CompressionType.ZSTD)  # fmt: skip
        self._writer.start(profile="", library=f"fomtool {__version__}")
        self.channels: dict[str, int] = {}
        image_schema = self._writer.register_schema(
            CompressedImage.DESCRIPTOR.full_name,
            "protobuf",
            build_file_descriptor_set(CompressedImage).SerializeToString(),
        )
        for name in cameras:
            topic = CAMERA_TOPIC.format(name)
            self.channels[topic] = self._writer.register_channel(topic, "protobuf", image_schema)
        for topic, schema in SCHEMAS.items():
            sid = self._writer.register_schema(schema["title"], "jsonschema",
                                               json.dumps(schema).encode())  # fmt: skip
            self.channels[topic] = self._writer.register_channel(topic, "json", sid)
        self.masks_enabled = masks
        if masks:
            sid = self._writer.register_schema(MASKS_SCHEMA["title"], "jsonschema",
                                               json.dumps(MASKS_SCHEMA).encode())  # fmt: skip
            for name in cameras:
                topic = MASKS_TOPIC.format(name)
                self.channels[topic] = self._writer.register_channel(topic, "json", sid)
        for topic, schema in (extra or {}).items():
            sid = self._writer.register_schema(schema["title"], "jsonschema",
                                               json.dumps(schema).encode())  # fmt: skip
            self.channels[topic] = self._writer.register_channel(topic, "json", sid)
        self.counts: dict[str, int] = dict.fromkeys(self.channels, 0)
        self._writer.add_metadata("episode", _meta_strings({**meta, "complete": False}))
        self._file.flush()
        self._closed = False

    def _add(self, topic: str, data: bytes, log_ns: int, pub_ns: int, sequence: int) -> None:
        with naming(self.partial):  # a full disk: the line names the episode file
            self._writer.add_message(self.channels[topic], log_ns, data, pub_ns, sequence)
        self.counts[topic] += 1

    def image(self, camera: str, tick: int, jpeg: bytes, log_ns: int, pub_ns: int) -> None:
        msg = CompressedImage(frame_id=camera, data=jpeg, format="jpeg")
        msg.timestamp.FromNanoseconds(pub_ns)
        self._add(CAMERA_TOPIC.format(camera), msg.SerializeToString(), log_ns, pub_ns, tick)

    def json(self, topic: str, tick: int, obj: Mapping[str, Any], log_ns: int, pub_ns: int) -> None:
        self._add(topic, json.dumps(obj, separators=(",", ":")).encode(), log_ns, pub_ns, tick)

    def masks(self, camera: str, tick: int, objmap: np.ndarray, ids: list[str],
              log_ns: int) -> None:  # fmt: skip
        """Ground-truth instance masks of one frame: `objmap` holds an index into `ids` per
        pixel (-1 none), stored as one PNG of labels index + 1."""
        labels = objmap.astype(np.int32) + 1
        if labels.max(initial=0) > 255:
            raise FomtoolError("more than 255 objects in one scene: masks do not fit a uint8 map")
        present = np.unique(labels[labels > 0])
        png = encode_image(labels.astype(np.uint8), ".png")
        body = {"tick": tick, "camera": camera, "png": base64.b64encode(png).decode("ascii"),
                "labels": {ids[int(v) - 1]: int(v) for v in present}}  # fmt: skip
        self.json(MASKS_TOPIC.format(camera), tick, body, log_ns, log_ns)

    def can(self, arbitration_id: int, data: bytes, bus_time: float, log_ns: int,
            pub_ns: int) -> None:  # fmt: skip
        body = f'{{"id":{arbitration_id},"data":"{bytes(data).hex()}","t":{bus_time:.6f}}}'
        self._add(CAN_TOPIC, body.encode(), log_ns, pub_ns, self.counts[CAN_TOPIC])

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the OS: a kill after this keeps it."""
        with naming(self.partial):
            self._writer.flush()
            os.fsync(self._file.fileno())

    def finish(self, end: Mapping[str, Any]) -> Path:
        """Write `episode_end` and the summary; returns the file's final path."""
        complete = bool(end.get("complete", False))
        try:
            with naming(self.partial):
                self._writer.add_metadata("episode_end",
                                          _meta_strings({**end, "complete": complete}))
                self._writer.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
        finally:  # a full disk: the partial file stays, closed, for a resume to run again
            self._file.close()
            self._closed = True
        if complete:
            os.replace(self.partial, self.path)
            return self.path
        return self.partial

    def discard(self) -> None:
        if not self._closed:
            self._file.close()
            self._closed = True
        self.partial.unlink(missing_ok=True)

    def abandon(self) -> None:
        """Close without a summary (what a crash leaves), keeping the partial file."""
        if not self._closed:
            self._file.close()
            self._closed = True


def claim_episode(folder: Path, first: Path | None = None) -> tuple[Path, BinaryIO]:
    """Take the first free episode number from `first` (default: `next_episode_path`) by
    creating its `.partial` file exclusively (O_EXCL): two recordings on one folder that chose
    the same number get different ones. Returns (final path, the open partial file)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    n = _episode_index(first or next_episode_path(folder)) or 0
    for _ in range(100_000):
        path = folder / f"episode_{n:06d}.mcap"
        partial = path.with_name(path.name + PARTIAL)
        try:
            f = open(partial, "xb")  # noqa: SIM115 - handed to EpisodeWriter
        except FileExistsError:  # another recording holds it
            n += 1
            continue
        if path.exists():  # finished (renamed) by another recording meanwhile
            f.close()
            partial.unlink(missing_ok=True)
            n += 1
            continue
        return path, f
    raise FomtoolError(f"no free episode number in {folder}")


def next_episode_path(folder: Path) -> Path:
    """The first free `episode_NNNNNN.mcap` after every episode already there (partial too)."""
    taken = [_episode_index(p) for p in Path(folder).glob(EPISODE_GLOB)]
    n = max((i for i in taken if i is not None), default=-1) + 1
    return Path(folder) / f"episode_{n:06d}.mcap"


def _episode_index(path: Path) -> int | None:
    stem = path.name.split(".")[0]
    try:
        return int(stem.removeprefix("episode_"))
    except ValueError:
        return None


# ---------------------------------------------------------------------------------------------
# Reading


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
    meta = _meta_values(raw.metadata["episode"])
    end = _meta_values(raw.metadata.get("episode_end", {}))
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
    return {**_meta_values(metadata["episode"]), **_meta_values(metadata.get("episode_end", {}))}


def episode_paths(folder: str | os.PathLike[str]) -> list[Path]:
    """The episode files of a demos folder (complete and partial), in episode order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FomtoolError(f"no demonstrations folder {folder}")
    suffixes = (".mcap", ".mcap" + PARTIAL)
    paths = [p for p in folder.glob(EPISODE_GLOB)
             if p.name.endswith(suffixes) and _episode_index(p) is not None]  # fmt: skip
    return sorted(paths, key=lambda p: (_episode_index(p), p.name))


def iter_episodes(folder: str | os.PathLike[str], complete_only: bool = False) -> Iterator[Episode]:
    for p in episode_paths(folder):
        ep = read_episode(p)
        if ep.complete or not complete_only:
            yield ep


def iter_samples(folder: str | os.PathLike[str], complete_only: bool = False) -> Iterator[Sample]:
    """Every aligned 10 Hz sample of every episode in `folder`, episode by episode."""
    for ep in iter_episodes(folder, complete_only):
        yield from ep


# ---------------------------------------------------------------------------------------------
# Summaries: `fomtool demos info|validate`


def episode_end(ep: Episode) -> str | None:
    """How the episode ended: its end reason, or "damaged" / "interrupted"."""
    if ep.damaged:
        return "damaged"
    if not ep.finished:
        return "interrupted"
    return ep.meta.get("end_reason")


def episode_row(ep: Episode) -> dict[str, Any]:
    m = ep.meta
    return {
        "episode": ep.name,
        "complete": ep.complete,
        "ticks": len(ep),
        "duration_s": round(ep.duration_s, 2),
        "success": ep.success,
        "active": m.get("active"),
        "passive": m.get("passive"),
        "setting": m.get("setting"),
        "robot": m.get("robot"),
        "end": episode_end(ep),
        "can_frames": ep.topic_counts.get(CAN_TOPIC, 0),
        "overruns": sum(1 for t in ep.tick_records if t.get("overrun")),
    }


def _unreadable_row(path: Path, error: FomtoolError) -> dict[str, Any]:
    return {"episode": path.name, "complete": False, "ticks": 0, "duration_s": 0.0,
            "success": None, "end": "unreadable", "error": str(error)}  # fmt: skip


def demos_info(folder: str | os.PathLike[str]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(summary, one row per episode file) of a demos folder. The totals count complete
    episodes only; partial (interrupted, damaged, ended by an error) ones are summed apart,
    and files that cannot be read are listed under `unreadable`."""
    rows, topics = [], {}
    for path in episode_paths(folder):
        try:
            ep = read_episode(path)
        except FomtoolError as e:
            rows.append(_unreadable_row(path, e))
            continue
        rows.append(episode_row(ep))
        if ep.complete:
            for t, n in ep.topic_counts.items():
                topics[t] = topics.get(t, 0) + n
    if not rows:
        raise FomtoolError(f"no episodes in {folder} (record some with `fomtool record-demo`)")
    done = [r for r in rows if r["complete"]]
    partial = [r for r in rows if not r["complete"] and r["end"] != "unreadable"]
    successes = [r["success"] for r in done if r["success"] is not None]
    summary = {
        "folder": str(folder),
        "episodes": len(done),
        "complete": len(done),
        "ticks": sum(r["ticks"] for r in done),
        "duration_s": round(sum(r["duration_s"] for r in done), 2),
        "success_rate": round(sum(successes) / len(successes), 3) if successes else None,
        "topics": topics,
        "partial": {"episodes": len(partial), "ticks": sum(r["ticks"] for r in partial),
                    "duration_s": round(sum(r["duration_s"] for r in partial), 2)},
        "unreadable": [r["episode"] for r in rows if r["end"] == "unreadable"],
    }  # fmt: skip
    return summary, rows


PRUNE_HINT = "remove it, or run `fomtool demos validate --prune`"
# A recording that is still running writes its partial file at least every FLUSH_EVERY_S;
# one untouched this long is not being written (what --prune may delete).
ORPHAN_AFTER_S = 60.0


def _stale(path: Path) -> bool:
    import time

    return time.time() - path.stat().st_mtime > ORPHAN_AFTER_S


def is_orphan(ep: Episode) -> bool:
    """A partial file that holds no tick and is not being written: the recording died before
    its first chunk."""
    return ep.path.name.endswith(PARTIAL) and not ep.tick_records and _stale(ep.path)


def validate_episode(ep: Episode, rate_hz: float = RATE_HZ) -> dict[str, Any]:
    """Timing, counts and completeness of one episode: a row with `problems` (empty = valid)."""
    problems: list[str] = [f"damaged: {d}" for d in ep.damaged]
    if ep.damaged:
        pass  # damage says more than "incomplete"
    elif not ep.finished:
        problems.append(f"incomplete: interrupted; read up to its last complete chunk"
                        f" ({ep.read_error or 'no summary'})")  # fmt: skip
    elif not ep.complete:
        problems.append(f"incomplete: ended by {ep.meta.get('end_reason', 'an error')}")
    period = 1.0 / float(ep.meta.get("rate_hz", rate_hz))
    idx = np.array([t["index"] for t in ep.tick_records], dtype=np.int64)
    sched = np.array([t["scheduled_s"] for t in ep.tick_records], dtype=np.float64)
    actual = np.array([t["actual_s"] for t in ep.tick_records], dtype=np.float64)
    if len(idx) == 0:
        orphan = f": an orphan partial file; {PRUNE_HINT}" if is_orphan(ep) else ""
        problems.append(f"no ticks recorded{orphan}")
    else:
        if np.any(np.diff(idx) <= 0):
            problems.append("tick indices do not increase")
        gaps = int((idx.max() - idx.min() + 1) - len(idx))
        if gaps:
            why = "in the damaged part" if ep.damaged else "the loop fell more than a period behind"
            problems.append(f"{gaps} ticks missing ({why})")
        off_grid = np.abs(sched - idx * period).max()
        if off_grid > 1e-6:
            problems.append(f"scheduled tick times off the {1 / period:g} Hz grid by "
                            f"{off_grid * 1000:.3f} ms")  # fmt: skip
    per_tick = [STATE_TOPIC, ACTION_TOPIC, *[CAMERA_TOPIC.format(c) for c in ep.cameras]]
    for topic in per_tick:
        n = ep.topic_counts.get(topic, 0)
        if n != len(idx):
            problems.append(f"{topic}: {n} messages for {len(idx)} ticks")
    if len(ep) and not (np.isfinite(ep.joints).all() and np.isfinite(ep.action_joints).all()):
        problems.append("state or action holds missing values")
    if ep.topic_counts.get(CAN_TOPIC, 0) == 0 and len(idx):
        problems.append("no raw CAN frames")
    lag = actual - sched if len(idx) else np.zeros(0)
    row = episode_row(ep)
    row.update(
        {
            "rate_hz": round(float((len(idx) - 1) / (sched[-1] - sched[0])), 3)
            if len(idx) > 1
            else None,
            "lag_max_ms": round(float(lag.max()) * 1000, 3) if len(lag) else None,
            "lag_mean_ms": round(float(lag.mean()) * 1000, 3) if len(lag) else None,
            "problems": problems,
        }
    )
    return row


def validate_demos(
    folder: str | os.PathLike[str], prune: bool = False
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Validate every episode file of a folder; prune=True deletes orphan partial files (no
    tick recorded, untouched for ORPHAN_AFTER_S) instead of reporting them."""
    rows, pruned = [], []
    if prune:  # it deletes: not through a link out of the workspace
        check_links(Path(folder))
    for p in episode_paths(folder):
        if p.name.endswith(PARTIAL) and p.stat().st_size == 0 and _stale(p):  # never written
            if prune:
                p.unlink(missing_ok=True)
                pruned.append(p.name)
            else:
                rows.append({"episode": p.name, "complete": False, "ticks": 0,
                             "problems": [f"empty: an orphan partial file; {PRUNE_HINT}"]})
            continue
        try:
            ep = read_episode(p)
        except FomtoolError as e:
            rows.append({"episode": p.name, "complete": False, "problems": [str(e)]})
            continue
        if prune and is_orphan(ep):
            p.unlink(missing_ok=True)
            pruned.append(p.name)
            continue
        rows.append(validate_episode(ep))
    if not rows and not pruned:
        raise FomtoolError(f"no episodes in {folder} (record some with `fomtool record-demo`)")
    bad = [r["episode"] for r in rows if r["problems"]]
    summary = {"folder": str(folder), "episodes": len(rows), "valid": len(rows) - len(bad),
               "invalid": bad}  # fmt: skip
    if prune:
        summary["pruned"] = pruned
    return summary, rows


def demo_folders(demos_root: Path, target: str | None) -> list[Path]:
    """The demos folders `target` names: a task (demos/<task>), a folder path, or None for
    every task folder under demos_root that holds episodes."""
    if target is None:
        found = sorted(p for p in Path(demos_root).glob("*") if p.is_dir()
                       and any(p.glob(EPISODE_GLOB)))  # fmt: skip
        if not found:
            raise FomtoolError(
                f"no demonstrations in {demos_root} (record some with `fomtool record-demo`)"
            )
        return found
    for candidate in (Path(demos_root) / target, Path(target)):
        if candidate.is_dir():
            return [candidate]
    raise FomtoolError(
        f"no demonstrations {target!r}: give a task name with episodes in {demos_root} or a "
        "folder of episode files"
    )


def demos_report(
    folders: list[Path], validate: bool = False, prune: bool = False
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """`demos info` (validate False) or `demos validate` (prune: delete orphan partial files)
    over several folders: a summary and one row per episode (with its task folder)."""
    rows: list[dict[str, Any]] = []
    summaries = []
    for folder in folders:
        summary, items = validate_demos(folder, prune) if validate else demos_info(folder)
        summaries.append(summary)
        rows += [{"task": folder.name, **r} for r in items]
    if len(summaries) == 1:
        return summaries[0], rows
    total: dict[str, Any] = {"folders": [str(f) for f in folders]}
    if validate:
        bad = [f"{r['task']}/{r['episode']}" for r in rows if r["problems"]]
        total.update({"episodes": len(rows), "valid": len(rows) - len(bad), "invalid": bad})
        if prune:
            total["pruned"] = [f"{f.name}/{n}" for f, s in zip(folders, summaries, strict=True)
                               for n in s["pruned"]]  # fmt: skip
        return total, rows
    for key in ("episodes", "complete", "ticks", "duration_s"):
        total[key] = round(sum(s[key] for s in summaries), 2)
    total["partial"] = {k: round(sum(s["partial"][k] for s in summaries), 2)
                        for k in ("episodes", "ticks", "duration_s")}  # fmt: skip
    total["unreadable"] = [f"{f.name}/{n}" for f, s in zip(folders, summaries, strict=True)
                           for n in s["unreadable"]]  # fmt: skip
    return total, rows
