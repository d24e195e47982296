"""The episode format: one MCAP file per episode (a demonstration or a rollout), its topics,
schemas and metadata. `writer.py` writes it crash-safe, `reader.py` reads it back as aligned
10 Hz samples, `validate.py` checks it.

Layout of `demos/<task>/episode_NNNNNN.mcap` (docs/demonstrations.md):

| topic | encoding | one message per | content |
|---|---|---|---|
| /cam/static, /cam/wrist | protobuf foxglove.CompressedImage | tick | JPEG, frame_id = camera |
| /robot/state | JSON (jsonschema) | tick | follower joints (rad), gripper (m), end pose (m, rad) |
| /robot/action | JSON (jsonschema) | tick | leader joint targets (rad), gripper (m) |
| /can/raw | JSON (jsonschema) | CAN frame | id, data (hex), bus timestamp |
| /tick | JSON (jsonschema) | tick | index, scheduled and actual time, overrun flag |
| /sim/masks/<camera> | JSON (jsonschema) | tick | simulation only: instance masks (PNG labels) |
| /robot/joint_states, /tf | protobuf foxglove.JointStates, FrameTransforms | tick | `foxglove.py` |
| /cam/<camera>/calibration | protobuf foxglove.CameraCalibration | tick | simulated cameras |
| /cam/<camera>/annotations | protobuf foxglove.ImageAnnotations | tick | FO outlines, boxes |

Every per-tick message carries the tick index as its MCAP `sequence`, which is how the reader
aligns them. `log_time` is the host receive time on the recording's timeline (simulated time
from 0 in simulation, Unix time on the real robot), `publish_time` the source's own stamp.
Metadata `episode` (task, FO ids, setting, robot, cameras, seed, version...) is written first;
`episode_end` (complete, reason, ticks, success...) only by a clean finish, together with the
MCAP summary. The file is `*.mcap.partial` until then: a killed recording leaves the partial
file, whose completed chunks (flushed every second) the reader still reads.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

RATE_HZ = 10.0
CAMERA_TOPIC = "/cam/{}"
STATE_TOPIC, ACTION_TOPIC = "/robot/state", "/robot/action"
CAN_TOPIC, TICK_TOPIC = "/can/raw", "/tick"
MASKS_TOPIC = "/sim/masks/{}"  # simulation only; recordings without it stay readable
DETECTIONS_TOPIC = "/fo/detections/{}"  # a rollout's FO detections (fomtool/rollout/episode.py)
PARTIAL = ".partial"
CHUNK_BYTES = 4 * 1024 * 1024  # chunks also close every FLUSH_EVERY_S: what a kill can lose
FLUSH_EVERY_S = 1.0
EPISODE_GLOB = "episode_*.mcap*"
JPEG_QUALITY = 90  # of the camera frames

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


def meta_strings(meta: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata holds strings: strings stay, everything else is JSON."""
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()}


def meta_values(meta: Mapping[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in meta.items():
        try:
            out[k] = json.loads(v)
        except (json.JSONDecodeError, TypeError):
            out[k] = v
    return out


def episode_index(path: Path) -> int | None:
    """N of an `episode_NNNNNN.mcap[.partial]` name; None for any other name."""
    stem = path.name.split(".")[0]
    try:
        return int(stem.removeprefix("episode_"))
    except ValueError:
        return None


# ---------------------------------------------------------------------------------------------
# The per-tick messages


def state_message(tick: int, s: Any, now_bus: float) -> dict[str, Any]:
    """/robot/state of one tick from a `PiperState` (`now_bus`: the tick on the bus clock)."""
    pose = s.end_pose
    return {
        "tick": tick,
        "joints_rad": list(s.joints_rad or ()),
        "joint_speeds_rad_s": None if s.joint_speeds_rad_s is None else list(s.joint_speeds_rad_s),
        "gripper_m": s.gripper_m,
        "end_pose": None if pose is None else dict(zip(
            ("x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad"), pose.as_tuple(), strict=True)),
        "status": None if s.status is None else s.status.describe(),
        "age_s": round(now_bus - s.bus_time["joints"], 6),
    }  # fmt: skip


def action_message(tick: int, joints_rad: Any, gripper_m: float | None,
                   speed_percent: int | None, age_s: float) -> dict[str, Any]:  # fmt: skip
    """/robot/action of one tick: the leader's (or the policy's) joint targets and gripper."""
    return {"tick": tick, "joints_rad": list(joints_rad), "gripper_m": gripper_m,
            "speed_percent": speed_percent, "age_s": age_s}  # fmt: skip


def tick_message(index: int, scheduled_s: float, actual_s: float, lag_s: float, overrun: bool,
                 wall_s: float) -> dict[str, Any]:  # fmt: skip
    """/tick of one tick of the 10 Hz loop."""
    return {"index": index, "scheduled_s": round(scheduled_s, 9), "actual_s": round(actual_s, 9),
            "lag_s": round(lag_s, 6), "overrun": overrun, "wall_s": round(wall_s, 4)}  # fmt: skip
