"""`open_camera(spec)`: one entry point from a `--camera` string to a `Camera`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fomtool.cameras.base import Camera
from fomtool.data.images import IMAGE_SUFFIXES
from fomtool.errors import FomtoolError

SPEC_HELP = "a camera index, a /dev/video path, a video file, a folder of images, or `sim`"


def open_camera(
    spec: str,
    *,
    width: int | None = None,
    height: int | None = None,
    fps: float | None = None,
    fourcc: str | None = None,
    workspace: Any = None,
    fo_id: str | None = None,
    seed: int = 0,
) -> Camera:
    """Open `spec`: an index ("0") or `/dev/...` path (OpenCV, V4L2; width/height/fps/fourcc
    requested), a video file, a folder of images, or "sim" (the simulated lab photographs FO
    `fo_id` on a plain table; fo_id None photographs the empty table, for backgrounds)."""
    spec = str(spec).strip()
    if spec == "sim":
        return _sim_camera(workspace, fo_id, seed)
    if spec.isdigit() or spec.startswith("/dev/"):
        from fomtool.cameras.opencv import OpenCVCamera

        return OpenCVCamera(spec, width=width, height=height, fps=fps, fourcc=fourcc)
    path = Path(spec).expanduser()
    if path.is_dir():
        from fomtool.cameras.folder import ImageFolderCamera

        return ImageFolderCamera(path)
    if path.is_file():
        if path.suffix.lower() in IMAGE_SUFFIXES:
            raise FomtoolError(
                f"cannot open camera {spec!r}: a single image is not a source; give the folder"
                " that holds it"
            )
        from fomtool.cameras.opencv import OpenCVCamera

        return OpenCVCamera(str(path))
    raise FomtoolError(f"cannot open camera {spec!r}: no such file or folder (give {SPEC_HELP})")


def _sim_camera(workspace: Any, fo_id: str | None, seed: int) -> Camera:
    if workspace is None:
        raise FomtoolError("the simulated camera needs a workspace (-w) with `fomtool sim world`")
    try:
        from fomtool.sim.photo import SimPhotoCamera
    except ModuleNotFoundError as e:
        if e.name != "fomtool.sim.photo":
            raise
        raise FomtoolError(
            "the simulated camera is not available in this build: it needs `fomtool sim world`"
            " first"
        ) from None
    return SimPhotoCamera(workspace, fo_id, seed=seed)
