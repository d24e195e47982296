"""Writing an episode (`format.py`): `EpisodeWriter` through a `.partial` file that a clean
finish renames, and `claim_episode`, the free episode number taken exclusively. The writer
also derives the Foxglove-native topics (`foxglove.py`) from what it is given, so every
recorder gets them without code of its own."""

from __future__ import annotations

import base64
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from fomtool import __version__
from fomtool.data.episodes import foxglove as fox
from fomtool.data.episodes.format import (
    CAMERA_TOPIC,
    CAN_TOPIC,
    CHUNK_BYTES,
    DETECTIONS_TOPIC,
    EPISODE_GLOB,
    MASKS_SCHEMA,
    MASKS_TOPIC,
    PARTIAL,
    SCHEMAS,
    STATE_TOPIC,
    episode_index,
    meta_strings,
)
from fomtool.data.images import encode_image
from fomtool.errors import FomtoolError
from fomtool.workspace import naming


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
        self._foxglove_channels(meta, cameras, masks, extra or {})
        self.counts: dict[str, int] = dict.fromkeys(self.channels, 0)
        self._writer.add_metadata("episode", meta_strings({**meta, "complete": False}))
        self._file.flush()
        self._closed = False

    def _foxglove_channels(self, meta: Mapping[str, Any], cameras: list[str], masks: bool,
                           extra: Mapping[str, Any]) -> None:  # fmt: skip
        """Channels of the Foxglove-native topics: joints and frames always; a camera's
        calibration where its info gives one (simulated cameras); its FO annotations where
        the recording has something to draw (the simulator's masks, the policy's detections)."""
        sids = {}
        for cls in fox.schemas():
            sids[cls.DESCRIPTOR.full_name] = self._writer.register_schema(
                cls.DESCRIPTOR.full_name, "protobuf",
                build_file_descriptor_set(cls).SerializeToString())  # fmt: skip

        def channel(topic: str, cls: type) -> None:
            self.channels[topic] = self._writer.register_channel(
                topic, "protobuf", sids[cls.DESCRIPTOR.full_name])

        channel(fox.JOINTS_TOPIC, fox.JointStates)
        channel(fox.TF_TOPIC, fox.FrameTransforms)
        info = meta.get("cameras") or {}
        self._camera_info: dict[str, Mapping[str, Any]] = {
            c: info.get(c, {}) if isinstance(info.get(c), Mapping) else {} for c in cameras}
        for c in cameras:
            if fox.camera_calibration(c, self._camera_info[c], 0) is not None:
                channel(fox.CALIBRATION_TOPIC.format(c), fox.CameraCalibration)
            if masks or DETECTIONS_TOPIC.format(c) in extra:
                channel(fox.ANNOTATIONS_TOPIC.format(c), fox.ImageAnnotations)
        # the task's FOs, drawn from the simulator's masks of a demonstration
        self._roles = {str(meta[k]): k for k in ("passive", "active") if meta.get(k)}
        self._detections = {DETECTIONS_TOPIC.format(c): c for c in cameras}

    def _proto(self, topic: str, msg: Any, log_ns: int, pub_ns: int, sequence: int) -> None:
        if topic in self.channels:
            self._add(topic, msg.SerializeToString(), log_ns, pub_ns, sequence)

    def _add(self, topic: str, data: bytes, log_ns: int, pub_ns: int, sequence: int) -> None:
        with naming(self.partial):  # a full disk: the line names the episode file
            self._writer.add_message(self.channels[topic], log_ns, data, pub_ns, sequence)
        self.counts[topic] += 1

    def image(self, camera: str, tick: int, jpeg: bytes, log_ns: int, pub_ns: int) -> None:
        msg = CompressedImage(frame_id=camera, data=jpeg, format="jpeg")
        msg.timestamp.FromNanoseconds(pub_ns)
        self._add(CAMERA_TOPIC.format(camera), msg.SerializeToString(), log_ns, pub_ns, tick)
        # stamped like the image: Foxglove pairs a calibration with the frame it describes
        calib = fox.camera_calibration(camera, self._camera_info.get(camera, {}), pub_ns)
        if calib is not None:
            self._proto(fox.CALIBRATION_TOPIC.format(camera), calib, log_ns, pub_ns, tick)

    def json(self, topic: str, tick: int, obj: Mapping[str, Any], log_ns: int, pub_ns: int) -> None:
        self._add(topic, json.dumps(obj, separators=(",", ":")).encode(), log_ns, pub_ns, tick)
        if topic == STATE_TOPIC and obj.get("joints_rad"):
            q, g = obj["joints_rad"], obj.get("gripper_m")
            self._proto(fox.JOINTS_TOPIC, fox.joint_states(q, g, obj.get("joint_speeds_rad_s"),
                                                           log_ns), log_ns, pub_ns, tick)
            self._proto(fox.TF_TOPIC, fox.frame_transforms(q, g, self._camera_info, log_ns),
                        log_ns, pub_ns, tick)  # fmt: skip
        elif topic in self._detections:
            camera = self._detections[topic]
            info = self._camera_info.get(camera, {})
            if info.get("width") and info.get("height"):
                msg = fox.annotations_from_detections(obj, int(info["width"]),
                                                      int(info["height"]), pub_ns)  # fmt: skip
                self._proto(fox.ANNOTATIONS_TOPIC.format(camera), msg, log_ns, pub_ns, tick)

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
        if self._roles:
            seen = {obj: objmap == ids.index(obj) for obj in self._roles if obj in ids}
            self._proto(fox.ANNOTATIONS_TOPIC.format(camera),
                        fox.annotations_from_masks(seen, self._roles, log_ns), log_ns, log_ns,
                        tick)  # fmt: skip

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
                                          meta_strings({**end, "complete": complete}))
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
    n = episode_index(first or next_episode_path(folder)) or 0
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
    taken = [episode_index(p) for p in Path(folder).glob(EPISODE_GLOB)]
    n = max((i for i in taken if i is not None), default=-1) + 1
    return Path(folder) / f"episode_{n:06d}.mcap"
