"""Threaded newest-frame cameras, device listing and `fomtool cameras`."""

import json
import threading
import time

import cv2
import numpy as np
import pytest

from fomtool.cameras.base import Camera, Frame
from fomtool.cameras.devices import list_video_devices, node_role, survey
from fomtool.cameras.opencv import OpenCVCamera
from fomtool.cameras.threaded import ThreadedCamera, resize_square
from fomtool.errors import FomtoolError


def write_video(path, frames=12, fps=50.0, size=(64, 48)):
    """Frame i is filled with grey level 20*i, so a decoded frame tells which one it is."""
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    for i in range(frames):
        w.write(np.full((size[1], size[0], 3), 20 * i, np.uint8))
    w.release()
    return path


class CountingTestCamera:
    """Test double: a live source producing a numbered frame every `period` seconds."""

    live = True

    def __init__(self, period=0.002, fail_after=None):
        self.info = {"kind": "test", "spec": "counting", "fps": 1 / period}
        self.period, self.fail_after, self.n = period, fail_after, 0
        self.closed = False

    def read(self):
        time.sleep(self.period)
        if self.fail_after is not None and self.n >= self.fail_after:
            raise FomtoolError("USB cable pulled")
        img = np.full((30, 40, 3), self.n % 256, np.uint8)
        f = Frame(image=img, timestamp=time.monotonic(), index=self.n)
        self.n += 1
        return f

    def close(self):
        self.closed = True


class SilentTestCamera:
    """Test double: a device that opened but never delivers (read blocks until closed)."""

    live = True
    info = {"kind": "test", "spec": "/dev/video7"}

    def __init__(self):
        self.released = threading.Event()

    def read(self):
        self.released.wait()
        return None

    def close(self):
        self.released.set()


def test_video_file_through_opencv_camera(tmp_path):
    path = write_video(tmp_path / "clip.avi", frames=12, fps=50.0)
    cam = ThreadedCamera(OpenCVCamera(str(path)), size=336)
    assert isinstance(cam, Camera) and not cam.live
    frames = []
    while (f := cam.read()) is not None:
        frames.append(f)
    cam.close()
    assert len(frames) == 12  # paced at the file's 50 fps, the reader keeps up: no drops
    assert cam.dropped == 0
    assert all(f.image.shape == (336, 336, 3) and f.image.dtype == np.uint8 for f in frames)
    assert [f.index for f in frames] == list(range(12))
    assert [f.meta["counter"] for f in frames] == list(range(1, 13))
    assert frames[5].meta["source_size"] == (64, 48)
    assert abs(int(frames[5].image.mean()) - 100) <= 4  # frame 5 is grey 100 (JPEG-ish)
    stamps = [f.timestamp for f in frames]
    assert stamps == pytest.approx([i / 50.0 for i in range(12)])  # the file's own clock
    rx = [f.meta["receive_time"] for f in frames]
    assert all(b > a for a, b in zip(rx, rx[1:], strict=False))
    assert rx[-1] - rx[0] > 0.15  # paced like a camera (11 periods = 0.22 s), not read at once
    with pytest.raises(FomtoolError, match="has no more frames"):
        cam.latest(new=True)


def test_latest_keeps_only_the_newest_and_counts_drops():
    cam = ThreadedCamera(CountingTestCamera(period=0.002), size=None)
    first = cam.latest()
    time.sleep(0.1)
    second = cam.latest()
    stats = cam.stats()
    cam.close()
    assert second.index - first.index > 10  # not the next queued frame: the newest one
    assert cam.dropped >= second.index - first.index - 2
    assert second.meta["counter"] == second.index + 1
    assert stats["frames"] >= second.meta["counter"] and stats["fps"] > 50
    assert second.image.shape == (30, 40, 3)


def test_no_frame_within_timeout_is_clear():
    cam = ThreadedCamera(SilentTestCamera(), timeout_s=0.2)
    t = time.monotonic()
    with pytest.raises(FomtoolError, match=r"'/dev/video7' delivered no frame within 0.2 s"):
        cam.latest()
    assert time.monotonic() - t < 1.0
    cam.camera.released.set()  # let the blocked read return, then close
    cam.close()


def test_stuck_live_camera_is_not_silently_reused():
    src = CountingTestCamera(period=0.002)
    src.stall = threading.Event()
    read = src.read

    def stalling_read():
        if src.n >= 3:
            src.stall.wait()  # the device hangs after three frames
        return read()

    src.read = stalling_read
    cam = ThreadedCamera(src, timeout_s=0.2)
    assert cam.latest().index <= 2
    time.sleep(0.3)
    with pytest.raises(FomtoolError, match="'counting' delivered no frame within 0.2 s"):
        cam.latest()
    src.stall.set()
    assert cam.latest().index >= 3  # it recovers once frames flow again
    cam.close()


def test_source_error_reaches_the_reader():
    cam = ThreadedCamera(CountingTestCamera(fail_after=3))
    with pytest.raises(FomtoolError, match="camera 'counting' stopped: USB cable pulled"):
        for _ in range(20):
            cam.latest(new=True)
    cam.close()
    assert cam.camera.closed


def test_resize_square():
    img = np.zeros((480, 640, 3), np.uint8)
    assert resize_square(img, 336).shape == (336, 336, 3)
    small = np.zeros((100, 120, 3), np.uint8)
    assert resize_square(small, 336).shape == (336, 336, 3)
    same = np.zeros((336, 336, 3), np.uint8)
    assert resize_square(same, 336) is same


def fake_v4l(tmp_path):
    """A fake /dev and /sys/class/video4linux: a RealSense D405 and a webcam."""
    dev, sysfs = tmp_path / "dev", tmp_path / "sys"
    (dev / "v4l" / "by-id").mkdir(parents=True)
    names = {0: "Intel(R) RealSense(TM) Depth Ca", 1: "Intel(R) RealSense(TM) Depth Ca",
             2: "HD Webcam: HD Webcam", 10: "HD Webcam: HD Webcam"}  # fmt: skip
    for n, name in names.items():
        (dev / f"video{n}").write_text("")
        (sysfs / f"video{n}").mkdir(parents=True)
        (sysfs / f"video{n}" / "name").write_text(name + "\n")
    (dev / "v4l/by-id/usb-Intel_RealSense_D405-video-index0").symlink_to(dev / "video0")
    (dev / "v4l/by-id/usb-Webcam-video-index0").symlink_to(dev / "video2")
    (dev / "videodev").write_text("")  # not a node
    return dev, sysfs


def test_list_video_devices_from_sysfs(tmp_path):
    dev, sysfs = fake_v4l(tmp_path)
    devices = list_video_devices(dev, sysfs)
    assert [d.path for d in devices] == [str(dev / f"video{n}") for n in (0, 1, 2, 10)]
    assert devices[0].realsense and devices[0].name.startswith("Intel(R) RealSense")
    assert devices[0].by_id == [str(dev / "v4l/by-id/usb-Intel_RealSense_D405-video-index0")]
    assert not devices[2].realsense and devices[2].by_id[0].endswith("usb-Webcam-video-index0")
    # plain files are not V4L2 nodes: the formats are unknown, not invented
    assert devices[0].capture is None and devices[0].formats == [] and devices[0].role == ""


def test_node_role_from_formats():
    assert node_role(True, True, ["YUYV"]) == "colour"  # the D405 colour node
    assert node_role(True, True, ["Z16 "]) == "depth"
    assert node_role(True, True, ["GREY", "Y8I "]) == "infrared"
    assert node_role(True, False, []) == "metadata"
    assert node_role(False, True, ["YUYV"]) == ""


def test_survey_probe_failure_is_reported_per_device(tmp_path):
    dev, sysfs = fake_v4l(tmp_path)
    rows, frames = survey(None, probe_devices=True, dev=dev, sysfs=sysfs)
    assert len(rows) == 4 and frames == []
    assert all(r["probe"].startswith("failed: cannot open camera") for r in rows)


def test_cameras_cli_no_devices(cli, tmp_path, monkeypatch):
    import fomtool.cameras.devices as devices

    monkeypatch.setattr(devices, "list_video_devices", lambda *a, **k: [])
    r = cli("cameras", "-w", tmp_path)
    assert r.exit_code == 0 and r.stdout.strip() == "no video devices found"
    r = cli("cameras", "--probe", "--json", "-w", tmp_path)
    assert r.exit_code == 0
    out = json.loads(r.stdout)
    assert out["items"] == [] and out["devices"] == 0


def test_cameras_cli_probe_video_and_sheet(cli, tmp_path):
    path = write_video(tmp_path / "clip.avi", fps=20.0)
    sheet = tmp_path / "sheet.png"
    r = cli("cameras", path, "--sheet", sheet, "--json", "-w", tmp_path)
    assert r.exit_code == 0, r.stderr
    item = json.loads(r.stdout)["items"][0]
    assert (item["width"], item["height"], item["fps"]) == (64, 48, 20.0)
    assert item["probe"] == "64x48 @ 20 fps MJPG"
    assert cv2.imread(str(sheet)).shape[1] == 240


def test_cameras_cli_missing_camera_one_line(cli, tmp_path):
    r = cli("cameras", "/dev/video97", "-w", tmp_path)
    assert r.exit_code == 1
    assert r.stderr.strip().splitlines() == [
        "fomtool: error: cannot open camera '/dev/video97': no such device"
    ]
