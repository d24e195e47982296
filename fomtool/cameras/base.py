"""The camera interface every frame source implements: real devices, files, folders, simulation."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass
class Frame:
    image: np.ndarray  # RGB uint8, HxWx3
    timestamp: float  # seconds on the source's clock (monotonic for live cameras)
    index: int  # running frame number from this source
    meta: dict[str, Any] = field(default_factory=dict)  # e.g. the simulator's camera pose


@runtime_checkable
class Camera(Protocol):
    """A frame source. `live` sources (devices) produce frames in real time, so capture waits
    `--interval` between kept frames; files, folders and the simulator are read as fast as asked."""

    live: bool
    info: dict[str, Any]  # kind, spec, width, height, fps: recorded in capture metadata

    def read(self) -> Frame | None:
        """The next frame, or None when the source is exhausted (end of file/folder)."""
        ...

    def close(self) -> None: ...
