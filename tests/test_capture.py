"""capture: sources (folder, video file, devices that do not open), frame selection, numbering,
metadata, the FO card, and no partial output on bad input."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from fomtool.cameras import open_camera
from fomtool.cameras.base import Frame
from fomtool.cameras.folder import ImageFolderCamera
from fomtool.cameras.opencv import OpenCVCamera
from fomtool.data.capture import capture, is_duplicate, sharpness, thumbnail
from fomtool.data.images import read_image, write_image
from fomtool.data.synthetic import PhotoSpec, photo, random_spec
from fomtool.errors import FomtoolError
from fomtool.workspace import Workspace


def _photos(n, seed=0, size=(240, 320)):
    rng = np.random.default_rng(seed)
    return [photo(random_spec(rng), *size, rng)[0] for _ in range(n)]


@pytest.fixture
def ws(tmp_path):
    return Workspace.create(tmp_path / "ws")


@pytest.fixture
def folder(tmp_path):
    """4 distinct sharp photos, then a blurred one and a near-duplicate of the last."""
    d = tmp_path / "phone"
    imgs = _photos(4)
    for i, im in enumerate(imgs):
        write_image(d / f"IMG_{i:03d}.jpg", im)
    write_image(d / "IMG_004.jpg", cv2.GaussianBlur(imgs[3], (0, 0), 3))
    write_image(d / "IMG_005.jpg", imgs[2])  # not a duplicate: the last kept is IMG_003
    write_image(d / "IMG_006.jpg", imgs[2])  # duplicate of IMG_005
    return d


def _one_line(stderr: str) -> bool:
    """One error line, last (a progress bar may have been drawn before it)."""
    lines = stderr.strip().splitlines()
    errors = [line for line in lines if line.startswith("fomtool:")]
    return len(errors) == 1 and lines[-1] == errors[0] and errors[0].startswith("fomtool: error: ")


def test_sharpness_and_duplicates():
    im = _photos(1)[0]
    assert sharpness(im) > 20 > sharpness(cv2.GaussianBlur(im, (0, 0), 2))
    noisy = np.clip(im.astype(int) + np.random.default_rng(0).integers(-3, 4, im.shape), 0, 255)
    t = thumbnail(im)
    assert is_duplicate(thumbnail(noisy.astype(np.uint8)), t, 4.0)
    assert not is_duplicate(thumbnail(_photos(1, seed=1)[0]), t, 4.0)
    assert not is_duplicate(t, None, 4.0)


def test_capture_folder_card_numbering_meta(cli, ws, folder):
    args = (
        "capture",
        "-w",
        ws.root,
        "--fo",
        "red_can_a",
        "--phrase",
        "red can",
        "--category",
        "can",
        "--similar-group",
        "red_cans",
        "--camera",
        folder,
    )
    r = cli(*args, "--count", "10", "--json")
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout)
    assert (out["kept"], out["skipped_blur"], out["skipped_duplicate"]) == (5, 1, 1)
    assert out["stopped"] == "exhausted" and out["source_kind"] == "folder"
    cap = ws.captures_dir("red_can_a")
    assert sorted(p.name for p in cap.glob("*.jpg")) == [f"{i:04d}.jpg" for i in range(5)]
    assert read_image(cap / "0000.jpg").shape == (240, 320, 3)
    card = ws.load_card("red_can_a")
    assert (card.phrase, card.category, card.similar_group) == ("red can", "can", "red_cans")

    # A second run adds photos after the existing ones; the card keeps what is not given.
    r = cli("capture", "-w", ws.root, "--fo", "red_can_a", "--camera", folder, "--count", "2")
    assert r.exit_code == 0, r.stderr
    assert sorted(p.name for p in cap.glob("*.jpg"))[-2:] == ["0005.jpg", "0006.jpg"]
    assert ws.load_card("red_can_a").phrase == "red can"
    meta = json.loads((cap / "meta.json").read_text())
    assert [run["files"] for run in meta["runs"]] == [
        [f"{i:04d}.jpg" for i in range(5)],
        ["0005.jpg", "0006.jpg"],
    ]
    run = meta["runs"][0]
    assert run["source"]["kind"] == "folder" and run["resolution"] == [320, 240]
    assert run["settings"]["count"] == 10 and run["status"] == "ok"
    assert run["frames"][0]["source_file"] == "IMG_000.jpg"


def test_capture_backgrounds(cli, ws, folder):
    r = cli("capture", "-w", ws.root, "--backgrounds", "--camera", folder, "--count", "3", "-q")
    assert r.exit_code == 0, r.stderr
    assert sorted(p.name for p in ws.backgrounds_dir.glob("*.jpg")) == [
        "0000.jpg",
        "0001.jpg",
        "0002.jpg",
    ]
    assert json.loads((ws.backgrounds_dir / "meta.json").read_text())["runs"][0]["kept"] == 3
    assert not ws.fos_dir.exists()


def test_capture_video_file_interval(cli, ws, tmp_path):
    path = tmp_path / "turntable.avi"
    rng = np.random.default_rng(0)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (320, 240))
    assert writer.isOpened()
    spec = random_spec(rng)
    for i in range(40):  # 4 s of an object sliding across
        spec.center = (0.3 + 0.01 * i, 0.5)
        writer.write(cv2.cvtColor(photo(spec, 240, 320, rng)[0], cv2.COLOR_RGB2BGR))
    writer.release()
    r = cli(
        "capture",
        "-w",
        ws.root,
        "--fo",
        "box_a",
        "--phrase",
        "blue box",
        "--category",
        "box",
        "--camera",
        path,
        "--count",
        "3",
        "--interval",
        "1.0",
        "--json",
    )
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["kept"] == 3 and out["source_kind"] == "video" and out["resolution"] == "320x240"
    meta = json.loads((ws.captures_dir("box_a") / "meta.json").read_text())
    stamps = [f["timestamp"] for f in meta["runs"][0]["frames"]]
    assert np.all(np.diff(stamps) >= 1.0 - 1e-6), stamps
    assert meta["runs"][0]["source"]["fps"] == pytest.approx(10, abs=0.01)


@pytest.mark.parametrize("spec", ["7", "/dev/video99"])
def test_camera_that_does_not_open(cli, ws, spec):
    r = cli(
        "capture",
        "-w",
        ws.root,
        "--fo",
        "x",
        "--phrase",
        "x",
        "--category",
        "can",
        "--camera",
        spec,
    )
    assert r.exit_code == 1 and _one_line(r.stderr)
    assert "cannot open camera" in r.stderr
    assert not ws.fos_dir.exists()
    with pytest.raises(FomtoolError, match="cannot open camera"):
        OpenCVCamera(spec, 640, 480, 30, "YUYV")


def test_bad_sources(cli, ws, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    base = ("capture", "-w", ws.root, "--fo", "x", "--phrase", "x", "--category", "can")
    cases = {
        empty: "no images in folder",
        tmp_path / "missing.mp4": "no such file or folder",
    }
    write_image(tmp_path / "one.jpg", _photos(1)[0])
    cases[tmp_path / "one.jpg"] = "a single image is not a source"
    (tmp_path / "junk.avi").write_bytes(b"not a video at all")
    cases[tmp_path / "junk.avi"] = "not a readable video file"
    for src, msg in cases.items():
        r = cli(*base, "--camera", src)
        assert r.exit_code == 1 and _one_line(r.stderr), (src, r.stderr)
        assert msg in r.stderr
    assert not ws.fos_dir.exists()


def test_corrupt_image_leaves_no_partial_output(cli, ws, tmp_path, folder):
    bad = tmp_path / "bad"
    for i, im in enumerate(_photos(2, seed=3)):
        write_image(bad / f"a{i}.jpg", im)
    (bad / "b_corrupt.jpg").write_bytes(b"\xff\xd8\xff garbage")
    base = ("capture", "-w", ws.root, "--fo", "can_b")
    r = cli(*base, "--phrase", "red can", "--category", "can", "--camera", bad)
    assert r.exit_code == 1 and _one_line(r.stderr)
    assert "b_corrupt.jpg" in r.stderr
    assert not ws.fo_dir("can_b").exists()  # neither photos nor card

    # An FO with photos: a failed run leaves its photos, metadata and card exactly as they were.
    assert (
        cli(*base, "--phrase", "red can", "--category", "can", "--camera", folder, "-q").exit_code
        == 0
    )
    cap = ws.captures_dir("can_b")
    before = {p.name: p.read_bytes() for p in ws.fo_dir("can_b").rglob("*") if p.is_file()}
    r = cli(*base, "--phrase", "green can", "--camera", bad)
    assert r.exit_code == 1
    after = {p.name: p.read_bytes() for p in ws.fo_dir("can_b").rglob("*") if p.is_file()}
    assert after == before and len(list(cap.glob("*.jpg"))) == 5


def test_nothing_kept_is_an_error(cli, ws, tmp_path):
    blurred = tmp_path / "blurred"
    for i, im in enumerate(_photos(3)):
        write_image(blurred / f"{i}.jpg", cv2.GaussianBlur(im, (0, 0), 4))
    r = cli(
        "capture",
        "-w",
        ws.root,
        "--fo",
        "x",
        "--phrase",
        "x",
        "--category",
        "can",
        "--camera",
        blurred,
    )
    assert r.exit_code == 1 and _one_line(r.stderr) and "no frame kept" in r.stderr
    assert "3 blurred" in r.stderr
    assert not ws.fos_dir.exists()


def test_card_input_errors(cli, ws, folder):
    base = ("capture", "-w", ws.root, "--camera", folder)
    for args, msg in [
        (("--fo", "new_fo"), "give --phrase and --category"),
        (("--fo", "Bad Id", "--phrase", "x", "--category", "can"), "invalid FO id"),
        (("--fo", "x", "--phrase", "x", "--category", "Big Can"), "invalid category"),
        (("--fo", "x", "--phrase", " ", "--category", "can"), "--phrase must not be empty"),
        ((), "give either --fo ID"),
        (("--fo", "x", "--backgrounds"), "give either --fo ID"),
        (("--backgrounds", "--phrase", "x"), "describe an FO"),
    ]:
        r = cli(*base, *args)
        assert r.exit_code == 1 and _one_line(r.stderr), (args, r.stderr)
        assert msg in r.stderr, (args, r.stderr)
    assert not ws.fos_dir.exists() and not ws.backgrounds_dir.exists()


class FakeLive:
    """A live camera with a controllable clock: 20 frames/s of a slowly moving scene."""

    live = True

    def __init__(self, n=60, fail_after=None):
        self.info = {"kind": "device", "spec": "fake", "width": 160, "height": 120, "fps": 20}
        self.i, self.n, self.fail_after = 0, n, fail_after
        rng = np.random.default_rng(0)
        self.base = photo(PhotoSpec(), 240, 320, rng)[0]

    def read(self):
        if self.fail_after is not None and self.i == self.fail_after:
            raise KeyboardInterrupt
        if self.i >= self.n:
            return None
        img = np.roll(self.base, 4 * self.i, axis=1)
        frame = Frame(img, timestamp=self.i * 0.05, index=self.i)
        self.i += 1
        return frame

    def close(self):
        pass


def test_live_camera_interval(ws, tmp_path):
    out = tmp_path / "caps"
    res = capture(ws, FakeLive(), out, count=4, interval=0.5)
    assert res.kept == 4
    stamps = [
        f["timestamp"] for f in json.loads((out / "meta.json").read_text())["runs"][0]["frames"]
    ]
    assert np.allclose(np.diff(stamps), 0.5)


def test_interrupt_keeps_finished_frames(ws, tmp_path):
    out = tmp_path / "caps"
    with pytest.raises(KeyboardInterrupt):
        capture(ws, FakeLive(fail_after=25), out, count=10, interval=0.5)
    assert sorted(p.name for p in out.glob("*.jpg")) == ["0000.jpg", "0001.jpg", "0002.jpg"]
    run = json.loads((out / "meta.json").read_text())["runs"][0]
    assert run["status"] == "interrupted" and run["kept"] == 3


def test_open_camera_kinds(ws, folder, tmp_path):
    cam = open_camera(str(folder))
    assert isinstance(cam, ImageFolderCamera) and not cam.live
    frame = cam.read()
    assert frame.image.shape == (240, 320, 3) and frame.meta["source_file"] == "IMG_000.jpg"
    cam.close()
    assert cam.read() is None
    with pytest.raises(FomtoolError, match="sim world"):
        open_camera("sim", workspace=ws, fo_id=None)
    with pytest.raises(FomtoolError, match="no such file or folder"):
        open_camera(str(Path(tmp_path) / "nothing"))


def test_malformed_meta_is_reported_before_writing(cli, ws, folder):
    ws.backgrounds_dir.mkdir()
    (ws.backgrounds_dir / "meta.json").write_text("[1, 2]")
    r = cli("capture", "-w", ws.root, "--backgrounds", "--camera", folder)
    assert r.exit_code == 1 and _one_line(r.stderr) and "malformed capture metadata" in r.stderr
    assert sorted(p.name for p in ws.backgrounds_dir.iterdir()) == ["meta.json"]
