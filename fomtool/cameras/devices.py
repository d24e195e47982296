"""Which video devices this machine has (`fomtool cameras`): /dev/video* with their names from
sysfs, their /dev/v4l/by-id links, the pixel formats V4L2 says they offer, and which node of
a RealSense is its colour stream. `probe()` opens one and reports the mode it delivers.
"""

from __future__ import annotations

import fcntl
import os
import re
import struct
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from fomtool.errors import FomtoolError
from fomtool.progress import track

# V4L2 ioctls (linux/videodev2.h): _IOR('V', 0, v4l2_capability[104]),
# _IOWR('V', 2, v4l2_fmtdesc[64]).
VIDIOC_QUERYCAP = 0x80685600
VIDIOC_ENUM_FMT = 0xC0405602
BUF_TYPE_VIDEO_CAPTURE = 1
CAP_VIDEO_CAPTURE = 0x00000001
CAP_DEVICE_CAPS = 0x80000000

COLOUR_FORMATS = {"YUYV", "UYVY", "RGB3", "BGR3", "MJPG", "NV12", "YU12", "RGBP"}
DEPTH_FORMATS = {"Z16 "}
INFRARED_FORMATS = {"GREY", "Y8  ", "Y8I ", "Y12I", "Y16 "}


@dataclass
class VideoDevice:
    path: str  # /dev/videoN
    name: str  # the driver's name for it (sysfs), e.g. "Intel(R) RealSense(TM) Depth Ca"
    by_id: list[str] = field(default_factory=list)  # stable /dev/v4l/by-id links to it
    capture: bool | None = None  # V4L2 says it captures video; None: could not ask
    formats: list[str] = field(default_factory=list)  # FOURCCs offered (empty: unknown)
    realsense: bool = False
    role: str = ""  # RealSense nodes: colour | depth | infrared | metadata

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["formats"] = [f.strip() for f in self.formats]
        return d


def v4l2_formats(path: str | Path) -> tuple[bool | None, list[str]]:
    """(captures video?, pixel formats) from the device itself; (None, []) if it cannot say
    (not a V4L2 node, no permission)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_NONBLOCK)
    except OSError:
        return None, []
    try:
        cap = bytearray(104)
        fcntl.ioctl(fd, VIDIOC_QUERYCAP, cap)
        caps, device_caps = struct.unpack_from("=II", cap, 84)
        capture = bool((device_caps if caps & CAP_DEVICE_CAPS else caps) & CAP_VIDEO_CAPTURE)
        formats: list[str] = []
        for index in range(64) if capture else ():
            desc = bytearray(64)
            struct.pack_into("=II", desc, 0, index, BUF_TYPE_VIDEO_CAPTURE)
            try:
                fcntl.ioctl(fd, VIDIOC_ENUM_FMT, desc)
            except OSError:  # EINVAL past the last format
                break
            code = struct.unpack_from("=I", desc, 44)[0]
            formats.append(code.to_bytes(4, "little").decode("ascii", "replace"))
        return capture, formats
    except OSError:
        return None, []
    finally:
        os.close(fd)


def node_role(realsense: bool, capture: bool | None, formats: list[str]) -> str:
    """What a RealSense node streams, judged from its pixel formats ('' if not RealSense or
    unknown). The D405's colour stream is the node offering YUYV and no Z16."""
    if not realsense:
        return ""
    if capture is False:
        return "metadata"
    fs = set(formats)
    if fs & DEPTH_FORMATS:
        return "depth"
    if fs & COLOUR_FORMATS:
        return "colour"
    if fs & INFRARED_FORMATS:
        return "infrared"
    return ""


def _video_number(path: Path) -> int:
    m = re.search(r"(\d+)$", path.name)
    return int(m.group(1)) if m else -1


def list_video_devices(
    dev: str | Path = "/dev", sysfs: str | Path = "/sys/class/video4linux"
) -> list[VideoDevice]:
    """Every /dev/video* node, in number order."""
    dev, sysfs = Path(dev), Path(sysfs)
    by_id: dict[str, list[str]] = {}
    links = dev / "v4l" / "by-id"
    if links.is_dir():
        for link in sorted(links.iterdir()):
            target = link.resolve() if link.is_symlink() else link
            by_id.setdefault(target.name, []).append(str(link))
    devices = []
    for node in sorted(dev.glob("video*"), key=_video_number):
        if not node.name[5:].isdigit():
            continue
        name_file = sysfs / node.name / "name"
        name = name_file.read_text(errors="replace").strip() if name_file.exists() else ""
        capture, formats = v4l2_formats(node)
        realsense = "realsense" in name.lower()
        devices.append(
            VideoDevice(
                path=str(node),
                name=name,
                by_id=by_id.get(node.name, []),
                capture=capture,
                formats=formats,
                realsense=realsense,
                role=node_role(realsense, capture, formats),
            )
        )
    return devices


def probe(
    spec: str,
    width: int | None = None,
    height: int | None = None,
    fps: float | None = None,
    fourcc: str | None = None,
) -> dict[str, Any]:
    """Open `spec` (index, /dev path or video file), read one frame, report the mode it
    delivers. Returns the mode and the frame (key "frame", RGB); FomtoolError if unusable."""
    from fomtool.cameras.opencv import OpenCVCamera

    start = time.monotonic()
    cam = OpenCVCamera(spec, width=width, height=height, fps=fps, fourcc=fourcc)
    try:
        frame = cam.read()
        if frame is None:
            raise FomtoolError(f"camera {spec!r} opened but holds no frames")
        h, w = frame.image.shape[:2]
        return {
            "width": w,
            "height": h,
            "fps": cam.info.get("fps"),
            "fourcc": cam.info.get("fourcc"),
            "first_frame_s": round(time.monotonic() - start, 3),
            "frame": frame.image,
        }
    finally:
        cam.close()


def _mode(p: dict[str, Any]) -> str:
    return f"{p['width']}x{p['height']} @ {p['fps']:g} fps {p['fourcc'] or '?'}"


def survey(
    specs: list[str] | None = None,
    probe_devices: bool = False,
    mode: dict[str, Any] | None = None,
    dev: str | Path = "/dev",
    sysfs: str | Path = "/sys/class/video4linux",
) -> tuple[list[dict[str, Any]], list[tuple[str, Any]]]:
    """Rows for `fomtool cameras`, and the probed frames as (label, RGB image).

    With `specs`, only those are probed and one that cannot be opened is a FomtoolError. Else
    every /dev/video* node is listed, and with probe_devices each capture node is opened (a
    failure is reported in its row's "probe" field)."""
    mode = mode or {}
    rows: list[dict[str, Any]] = []
    frames: list[tuple[str, Any]] = []
    if specs:
        for spec in specs:
            p = probe(spec, **mode)
            frames.append((spec, p.pop("frame")))
            rows.append({"device": spec, "probe": _mode(p), **p})
        return rows, frames
    found = list_video_devices(dev, sysfs)
    for d in track(found, "probe cameras") if probe_devices else found:
        row: dict[str, Any] = {"device": d.path, **{k: v for k, v in d.to_dict().items()
                                                     if k != "path"}}  # fmt: skip
        if probe_devices and d.capture is not False:
            try:
                p = probe(d.path, **mode)
            except FomtoolError as e:
                row["probe"] = f"failed: {e}"
            else:
                frames.append((d.path, p.pop("frame")))
                row.update(probe=_mode(p), **{f"probed_{k}": v for k, v in p.items()})
        rows.append(row)
    return rows, frames
