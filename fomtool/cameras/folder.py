"""A folder of photos as a frame source (import photos taken with a phone or another tool)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fomtool.cameras.base import Frame
from fomtool.data.images import list_images, read_image
from fomtool.errors import FomtoolError


class ImageFolderCamera:
    """The images of a folder in sorted name order, one frame each (not live).

    A corrupt or unreadable image is a FomtoolError naming the file."""

    live = False

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FomtoolError(f"cannot open camera {str(folder)!r}: not a folder")
        self.files = list_images(self.folder)
        if not self.files:
            raise FomtoolError(
                f"no images in folder {str(self.folder)!r} (looked for .jpg, .png, .bmp, .tif,"
                " .webp)"
            )
        self._next = 0
        self.info: dict[str, Any] = {
            "kind": "folder",
            "spec": str(self.folder),
            "images": len(self.files),
            "width": None,  # set from the first image read; photos may differ in size
            "height": None,
            "fps": None,
        }

    def read(self) -> Frame | None:
        if self._next >= len(self.files):
            return None
        path = self.files[self._next]
        image = read_image(path)
        if self.info["width"] is None:
            self.info["height"], self.info["width"] = image.shape[:2]
        frame = Frame(
            image=image,
            timestamp=float(self._next),
            index=self._next,
            meta={"source_file": path.name},
        )
        self._next += 1
        return frame

    def close(self) -> None:
        self._next = len(self.files)
