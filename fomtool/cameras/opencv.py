"""OpenCV frame sources: a camera index, a V4L2 device path (e.g. a RealSense D405 colour node)
or a video file. `read()` is a plain blocking read; a threaded newest-frame wrapper goes on top."""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fomtool.cameras.base import Frame
from fomtool.errors import FomtoolError

# A device's first reads may fail while it starts streaming; after this many we give up.
READ_RETRIES = 10


@contextlib.contextmanager
def quiet_opencv() -> Iterator[None]:
    """OpenCV logs its own multi-line warnings when a device does not open; we say it once."""
    log = cv2.utils.logging
    old = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_ERROR)
    try:
        yield
    finally:
        log.setLogLevel(old)


def fourcc_code(fourcc: str) -> int:
    if len(fourcc) != 4:
        raise FomtoolError(f"FOURCC must be 4 characters (e.g. MJPG, YUYV), got {fourcc!r}")
    return cv2.VideoWriter_fourcc(*fourcc)


def fourcc_text(code: float) -> str:
    c = int(code)
    text = "".join(chr((c >> (8 * i)) & 0xFF) for i in range(4))
    return text if text.isprintable() and text.strip() else ""


class OpenCVCamera:
    """`spec`: a camera index ("0"), a `/dev/...` path (opened with V4L2), or a video file.

    Devices are `live`; width, height, fps and FOURCC are requested (FOURCC first: it decides
    which sizes a UVC camera offers) and the mode the device actually chose is read back into
    `info`. A video file is read frame by frame at its own resolution (not live).
    """

    def __init__(
        self,
        spec: str | int,
        width: int | None = None,
        height: int | None = None,
        fps: float | None = None,
        fourcc: str | None = None,
    ):
        self.spec = str(spec)
        if fourcc:
            fourcc_code(fourcc)  # a bad FOURCC is reported before the device is opened
        self.kind = _kind(self.spec)
        self.live = self.kind == "device"
        self._index = 0
        with quiet_opencv():
            self._cap = self._open(width, height, fps, fourcc)
        self.info: dict[str, Any] = self._read_mode()
        if self.live:
            self.info["requested"] = {
                "width": width,
                "height": height,
                "fps": fps,
                "fourcc": fourcc,
            }

    def _open(self, width, height, fps, fourcc) -> cv2.VideoCapture:
        if self.kind == "video":
            cap = cv2.VideoCapture(self.spec)
            if not cap.isOpened():
                raise FomtoolError(f"cannot open camera {self.spec!r}: not a readable video file")
            return cap
        if self.spec.startswith("/dev/") and not Path(self.spec).exists():
            raise FomtoolError(f"cannot open camera {self.spec!r}: no such device")
        source: str | int = int(self.spec) if self.spec.isdigit() else self.spec
        backend = cv2.CAP_V4L2 if sys.platform.startswith("linux") else cv2.CAP_ANY
        cap = cv2.VideoCapture(source, backend)
        if not cap.isOpened():
            raise FomtoolError(
                f"cannot open camera {self.spec!r}: no such device, or it is busy"
                " (see `v4l2-ctl --list-devices`)"
            )
        # Order matters for UVC devices: the pixel format decides which sizes/rates exist.
        if fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, fourcc_code(fourcc))
        if width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(width))
        if height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(height))
        if fps:
            cap.set(cv2.CAP_PROP_FPS, float(fps))
        return cap

    def _read_mode(self) -> dict[str, Any]:
        cap = self._cap
        info: dict[str, Any] = {
            "kind": self.kind,
            "spec": self.spec,
            "width": int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            "height": int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            "fps": round(float(cap.get(cv2.CAP_PROP_FPS)), 3),
            "fourcc": fourcc_text(cap.get(cv2.CAP_PROP_FOURCC)),
            "backend": cap.getBackendName(),
        }
        if self.kind == "video":
            info["frames"] = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        return info

    def read(self) -> Frame | None:
        """The next frame (RGB). None at the end of a video file; a device that stops
        delivering frames is a FomtoolError."""
        tries = READ_RETRIES if self.live else 1
        for _ in range(tries):
            ok, bgr = self._cap.read()
            if ok and bgr is not None:
                return self._frame(bgr)
        if self.live:
            raise FomtoolError(
                f"camera {self.spec!r} opened but delivers no frames (unplugged, busy, or a mode"
                f" it cannot stream: try another --fourcc/--width/--height)"
            )
        return None

    def _frame(self, bgr: np.ndarray) -> Frame:
        if bgr.ndim == 2:
            rgb = cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
        else:
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if self.live:
            # V4L2 reports the buffer's monotonic timestamp; some backends report 0.
            ms = self._cap.get(cv2.CAP_PROP_POS_MSEC)
            stamp = ms / 1000.0 if ms > 0 else time.monotonic()
        else:
            fps = self.info.get("fps") or 0.0
            stamp = self._index / fps if fps > 0 else self._cap.get(cv2.CAP_PROP_POS_MSEC) / 1e3
        frame = Frame(image=rgb, timestamp=stamp, index=self._index)
        self._index += 1
        return frame

    def close(self) -> None:
        self._cap.release()

    def __enter__(self) -> OpenCVCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _kind(spec: str) -> str:
    if spec.isdigit() or spec.startswith("/dev/"):
        return "device"
    return "video"
