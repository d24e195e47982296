"""Recorded episodes, one API for every reader and writer: the format (`format.py`), the
writer (`writer.py`), the reader (`reader.py`), validation and summaries (`validate.py`)."""

from fomtool.data.episodes.format import (
    ACTION_TOPIC,
    CAMERA_TOPIC,
    CAN_TOPIC,
    DETECTIONS_TOPIC,
    FLUSH_EVERY_S,
    JPEG_QUALITY,
    MASKS_TOPIC,
    PARTIAL,
    RATE_HZ,
    STATE_TOPIC,
    TICK_TOPIC,
    action_message,
    episode_index,
    ns,
    state_message,
    tick_message,
)  # fmt: skip
from fomtool.data.episodes.reader import (
    Episode,
    RawRecording,
    Sample,
    episode_paths,
    iter_episodes,
    iter_samples,
    read_episode,
    read_episode_meta,
    read_mcap,
)  # fmt: skip
from fomtool.data.episodes.validate import (
    ORPHAN_AFTER_S,
    demo_folders,
    demos_info,
    demos_report,
    validate_demos,
    validate_episode,
)  # fmt: skip
from fomtool.data.episodes.writer import EpisodeWriter, claim_episode, next_episode_path

__all__ = [
    "ACTION_TOPIC", "CAMERA_TOPIC", "CAN_TOPIC", "DETECTIONS_TOPIC", "FLUSH_EVERY_S",
    "JPEG_QUALITY", "MASKS_TOPIC",
    "ORPHAN_AFTER_S", "PARTIAL", "RATE_HZ", "STATE_TOPIC", "TICK_TOPIC", "action_message",
    "claim_episode", "demo_folders", "demos_info", "demos_report", "Episode", "episode_index",
    "episode_paths", "EpisodeWriter", "iter_episodes", "iter_samples", "next_episode_path", "ns",
    "RawRecording", "read_episode", "read_episode_meta", "read_mcap", "Sample", "state_message",
    "tick_message", "validate_demos", "validate_episode",
]  # fmt: skip
