"""A camera read in a background thread that keeps only its newest frame.

A control loop at 10 Hz wants the frame of *now* from every camera, not the oldest one queued
in a driver buffer: `ThreadedCamera(camera).latest()` returns the newest frame, resized to
336x336 (the policies' input), with the host receive time, a frame counter and how many frames
were dropped unseen. It wraps any `Camera` (OpenCV devices and files, the simulator) and is
itself a `Camera`, so it plugs in wherever one does.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

import cv2
import numpy as np

from fomtool.cameras.base import Camera, Frame
from fomtool.errors import FomtoolError


def resize_square(image: np.ndarray, size: int) -> np.ndarray:
    """Resize to size x size (the aspect ratio is not kept, as in the paper's 336x336)."""
    h, w = image.shape[:2]
    if (h, w) == (size, size):
        return image
    shrink = size < min(h, w)
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA if shrink else
                      cv2.INTER_LINEAR)  # fmt: skip


class ThreadedCamera:
    """Reads `camera` continuously in a daemon thread (started at once).

    `size`: output side in px (None keeps the source size). `timeout_s`: how long `latest()`
    waits for a first/new frame before a clear FomtoolError. A source that is not live (a
    video file) is paced at its own fps (`info["fps"]`, else `default_fps`), so it plays like
    a camera instead of being read to its end in a blink.

    Each frame's `meta` gains `receive_time` (time.monotonic() when it arrived, the clock the
    robot driver stamps its state with), `counter` (frames received so far, from 1) and
    `source_size` (w, h before resizing).
    """

    def __init__(
        self,
        camera: Camera,
        size: int | None = 336,
        timeout_s: float = 2.0,
        default_fps: float = 30.0,
    ):
        self.camera = camera
        self.size = size
        self.timeout_s = timeout_s
        self.live = camera.live
        self.info: dict[str, Any] = {**camera.info, "threaded": True, "output_size": size}
        self.name = str(camera.info.get("spec", "camera"))
        fps = float(camera.info.get("fps") or 0) or default_fps
        self._period = 0.0 if camera.live else 1.0 / fps
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._counter = 0  # frames received
        self._taken = 0  # counter of the last frame handed out
        self.dropped = 0  # frames replaced before anyone took them
        self._times: collections.deque[float] = collections.deque(maxlen=31)
        self._error: BaseException | None = None
        self._ended = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"camera {self.name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_t = time.monotonic()
        try:
            while not self._stop.is_set():
                frame = self.camera.read()
                if frame is None:
                    break
                self._put(frame)
                if self._period:
                    next_t += self._period
                    self._stop.wait(max(0.0, next_t - time.monotonic()))
        except BaseException as e:  # noqa: BLE001 - handed to the reader by latest()
            self._error = e
        finally:
            with self._cond:
                self._ended = True
                self._cond.notify_all()

    def _put(self, frame: Frame) -> None:
        t = time.monotonic()
        h, w = frame.image.shape[:2]
        image = frame.image if self.size is None else resize_square(frame.image, self.size)
        with self._cond:
            self._counter += 1
            meta = {**frame.meta, "receive_time": t, "counter": self._counter,
                    "source_size": (w, h)}  # fmt: skip
            if self._frame is not None and self._counter - 1 > self._taken:
                self.dropped += 1
            self._frame = Frame(image=image, timestamp=frame.timestamp, index=frame.index,
                                meta=meta)  # fmt: skip
            self._times.append(t)
            self._cond.notify_all()

    def latest(self, new: bool = False, timeout: float | None = None) -> Frame:
        """The newest frame; new=True waits for one not returned before. A live camera's
        frame older than the timeout counts as none (a stuck device is not silently reused);
        after a file ended only unseen frames are returned. FomtoolError when nothing
        arrives within the timeout, the source failed, or it ended."""
        timeout = self.timeout_s if timeout is None else timeout

        def fresh() -> bool:
            f = self._frame
            if f is None:
                return False
            if new or self._ended:
                return self._counter > self._taken
            return not self.live or time.monotonic() - f.meta["receive_time"] <= timeout

        with self._cond:
            self._cond.wait_for(lambda: fresh() or self._error is not None or self._ended,
                                timeout)  # fmt: skip
            if self._error is not None or not fresh():
                self._raise_unavailable(timeout)
            self._taken = self._counter
            return self._frame  # type: ignore[return-value]

    def _raise_unavailable(self, timeout: float) -> None:
        if self._error is not None:
            why = str(self._error) if isinstance(self._error, FomtoolError) else repr(self._error)
            raise FomtoolError(f"camera {self.name!r} stopped: {why}")
        if self._ended:
            raise FomtoolError(f"camera {self.name!r} has no more frames")
        raise FomtoolError(
            f"camera {self.name!r} delivered no frame within {timeout:g} s (unplugged, busy, "
            "or a mode it cannot stream?)"
        )

    def read(self) -> Frame | None:
        """`Camera.read`: the next new frame, None once the source has ended."""
        with self._cond:
            if self._ended and self._error is None and self._counter <= self._taken:
                return None
        try:
            return self.latest(new=True)
        except FomtoolError:
            with self._cond:
                if self._ended and self._error is None:
                    return None
            raise

    def stats(self) -> dict[str, Any]:
        """frames received, dropped unseen, measured fps over the last 30 frames, newest age."""
        with self._cond:
            times = list(self._times)
            frames, dropped = self._counter, self.dropped
        fps = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else 0.0
        age = time.monotonic() - times[-1] if times else None
        return {"frames": frames, "dropped": dropped, "fps": fps, "age_s": age}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.camera.close()

    def __enter__(self) -> ThreadedCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
