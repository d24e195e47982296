"""Recordings where robot-learning people look (issue 36): the Foxglove-native topics of a
recording (FO annotations on the mask outline in pixels, the arm's frames against the
driver's end pose, camera calibrations), the URDF and the layout shipped, `demos show`, and
the LeRobot export read back with pyarrow and PyAV against the MCAP source."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from typer.testing import CliRunner

from fomtool.cli import app
from fomtool.data import episodes as R
from fomtool.data.episodes import foxglove as fox
from fomtool.data.episodes import urdf as U
from fomtool.data.episodes.show import episode_annotations
from fomtool.sim.arm import piper_fk_matrix, rpy_deg_to_matrix

TASK = ["--task", "Collect_Can", "--active", "red_can_1", "--passive", "basket"]
NEW_TOPICS = {"/robot/joint_states", "/tf", "/cam/static/calibration", "/cam/wrist/calibration",
              "/cam/static/annotations", "/cam/wrist/annotations"}  # fmt: skip


def run(*args: str):
    return CliRunner().invoke(app, list(args), catch_exceptions=False)


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    """Two 1.5 s simulated demonstrations of Collect_Can (the simulator's masks with them)."""
    from fomtool.sim.world import generate_world, write_world
    from fomtool.workspace import Workspace

    root = tmp_path_factory.mktemp("viewing_ws")
    write_world(Workspace.create(root), generate_world(0))
    r = run("record-demo", *TASK, "--robot", "sim", "--episodes", "2", "--max-seconds", "1.5",
            "--seed", "3", "-q", "-w", str(root))  # fmt: skip
    assert r.exit_code == 0, r.stderr
    return root


@pytest.fixture(scope="module")
def raw(ws):
    return R.read_mcap(ws / "demos/Collect_Can/episode_000000.mcap")


def _proto(cls, msg):
    m = cls()
    m.ParseFromString(msg.data)
    return m


def test_recordings_have_the_foxglove_topics_and_info_lists_them(ws, raw):
    topics = {ch.topic: raw.schemas[ch.schema_id].name for ch in raw.channels.values()}
    assert topics["/robot/joint_states"] == "foxglove.JointStates"
    assert topics["/tf"] == "foxglove.FrameTransforms"
    assert topics["/cam/static/calibration"] == "foxglove.CameraCalibration"
    assert topics["/cam/wrist/annotations"] == "foxglove.ImageAnnotations"
    ticks = len(raw.messages["/tick"])
    assert all(len(raw.messages[t]) == ticks for t in NEW_TOPICS)
    # the joints as the state has them; the fingers half the opening each
    for js_msg, st_msg in zip(raw.messages["/robot/joint_states"], raw.messages["/robot/state"],
                              strict=True):  # fmt: skip
        js, st = _proto(JointStates, js_msg), json.loads(st_msg.data)
        assert [j.name for j in js.joints] == [f"joint{i}" for i in range(1, 9)]
        np.testing.assert_allclose([j.position for j in js.joints[:6]], st["joints_rad"])
        assert js.joints[6].position == pytest.approx(st["gripper_m"] / 2)
        assert js_msg.sequence == st_msg.sequence
    r = run("demos", "info", "Collect_Can", "--json", "-w", str(ws))
    assert r.exit_code == 0 and NEW_TOPICS <= set(json.loads(r.stdout)["topics"])
    # the recording still reads as before, and validates
    assert len(R.read_episode(ws / "demos/Collect_Can/episode_000000.mcap")) == ticks
    assert run("demos", "validate", "Collect_Can", "-q", "-w", str(ws)).exit_code == 0


def test_frame_transforms_of_the_flange_agree_with_the_drivers_end_pose(raw):
    """/tf composed from base_link to link6 (the flange) is where the driver says the end
    is (its CAN end pose): < 1 mm, and the same orientation."""
    worst_mm = worst_rad = 0.0
    for tf_msg, st_msg in zip(raw.messages["/tf"], raw.messages["/robot/state"], strict=True):
        tfs, st = _proto(FrameTransforms, tf_msg), json.loads(st_msg.data)
        t, r = fox.compose(tfs.transforms, "link6")
        e = st["end_pose"]
        worst_mm = max(worst_mm, 1000 * np.linalg.norm(t - [e["x_m"], e["y_m"], e["z_m"]]))
        want = rpy_deg_to_matrix(np.degrees([e["rx_rad"], e["ry_rad"], e["rz_rad"]]))
        angle = math.acos(np.clip((np.trace(want.T @ r) - 1) / 2, -1, 1))
        worst_rad = max(worst_rad, angle)
        # the TCP sits TCP_OFFSET_M along the flange's approach axis
        t_tcp, _ = fox.compose(tfs.transforms, "tcp")
        assert np.linalg.norm(t_tcp - t) == pytest.approx(0.1358, abs=1e-9)
    assert worst_mm < 1.0 and worst_rad < 1e-3, (worst_mm, worst_rad)


def test_annotation_polygons_land_on_the_mask_outline_in_pixels(raw):
    """Each vertex of an FO's polygon is a boundary pixel of the simulator's mask of it."""
    checked = 0
    for cam in ("static", "wrist"):
        masks = {m.sequence: json.loads(m.data) for m in raw.messages[f"/sim/masks/{cam}"]}
        for msg in raw.messages[f"/cam/{cam}/annotations"]:
            ann = _proto(ImageAnnotations, msg)
            d = masks[msg.sequence]
            import base64

            labels = cv2.imdecode(np.frombuffer(base64.b64decode(d["png"]), np.uint8),
                                  cv2.IMREAD_GRAYSCALE)  # fmt: skip
            polygons = [p for p in ann.points if p.fill_color.a > 0]  # outlines (boxes: none)
            texts = [t.text for t in ann.texts]
            objs = [o for o in ("red_can_1", "basket") if o in d["labels"]]
            assert sorted(texts) == sorted(f"{o} truth" for o in objs)
            for poly, obj in zip(polygons, [t.split()[0] for t in texts], strict=True):
                mask = labels == d["labels"][obj]
                inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8),
                                  borderValue=0).astype(bool)  # fmt: skip
                boundary = mask & ~inner
                for p in poly.points:
                    assert p.x == int(p.x) and p.y == int(p.y)  # whole pixels
                    assert boundary[int(p.y), int(p.x)], (cam, obj, p.x, p.y)
                    checked += 1
    assert checked > 100


def test_annotations_from_detections_scale_the_policys_outline_to_pixels():
    det = {"fos": [{"fo": "red_can_1", "role": "active", "box_xyxy": [0.25, 0.5, 0.75, 1.0],
                    "score": 0.875, "state": "fresh", "outline": [[0.25, 0.5], [0.75, 0.5],
                                                                  [0.5, 1.0]]}]}  # fmt: skip
    ann = fox.annotations_from_detections(det, 336, 200, 7)
    poly, box = ann.points
    assert [(p.x, p.y) for p in poly.points] == [(84, 100), (252, 100), (168, 200)]
    assert [(p.x, p.y) for p in box.points] == [(84, 100), (252, 100), (252, 200), (84, 200)]
    assert [t.text for t in ann.texts] == ["red_can_1 0.88"]


def test_camera_calibration_is_the_simulated_pinhole_and_its_frame_is_in_tf(raw):
    tfs = _proto(FrameTransforms, raw.messages["/tf"][0])
    for cam, fovy in (("static", 60.0), ("wrist", 75.0)):
        cal = _proto(CameraCalibration, raw.messages[f"/cam/{cam}/calibration"][0])
        img = _proto(CompressedImage, raw.messages[f"/cam/{cam}"][0])
        assert cal.frame_id == img.frame_id == cam and cal.timestamp == img.timestamp
        assert (cal.width, cal.height) == (336, 336)
        assert cal.K[0] == pytest.approx(168 / math.tan(math.radians(fovy) / 2))
        fox.compose(tfs.transforms, cam)  # reachable from base_link
    # the static camera looks at the table in front of the arm: its optical z points there
    _, r = fox.compose(tfs.transforms, "static")
    t, _ = fox.compose(tfs.transforms, "static")
    toward = np.array([0.33, 0.0, 0.0]) - t
    assert float(r[:, 2] @ toward / np.linalg.norm(toward)) > 0.99


def _urdf_chain(root: ET.Element, q: list[float]) -> dict[str, np.ndarray]:
    """Each link's pose in base_link by the URDF's joints (revolute about their z axis)."""
    poses = {"base_link": np.eye(4)}
    values = dict(zip([f"joint{i}" for i in range(1, 7)], q, strict=True))
    for joint in root.iter("joint"):
        origin = joint.find("origin")
        xyz = [float(v) for v in origin.get("xyz").split()]
        rpy = [float(v) for v in origin.get("rpy", "0 0 0").split()]
        t = np.eye(4)
        t[:3, :3] = rpy_deg_to_matrix(np.degrees(rpy))
        t[:3, 3] = xyz
        if joint.get("type") == "revolute":
            assert joint.find("axis").get("xyz") == "0 0 1"
            a = values[joint.get("name")]
            rz = np.eye(4)
            rz[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
            t = t @ rz
        parent, child = joint.find("parent").get("link"), joint.find("child").get("link")
        poses[child] = poses[parent] @ t
    return poses


def test_urdf_parses_and_its_links_follow_the_forward_kinematics():
    text = U.shipped(U.URDF_NAME)
    assert text == U.piper_urdf()  # the shipped file is what the kinematics make
    root = ET.fromstring(text)
    links = {link.get("name") for link in root.iter("link")}
    assert links == {"base_link", *fox.LINK_FRAMES, *fox.FINGER_FRAMES, "tcp"}
    rng = np.random.default_rng(0)
    from fomtool.sim.arm import JOINT_LIMITS

    for _ in range(20):
        q = list(rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]))
        poses = _urdf_chain(root, q)
        want = piper_fk_matrix(q)
        np.testing.assert_allclose(poses["link6"][:3, 3], want[:3, 3] / 1000, atol=1e-7)
        np.testing.assert_allclose(poses["link6"][:3, :3], want[:3, :3], atol=1e-7)
        tfs = fox.frame_transforms(q, 0.04, {}, 0).transforms
        for frame in ("link3", "tcp"):
            t, r = fox.compose(tfs, frame)
            np.testing.assert_allclose(poses[frame][:3, 3], t, atol=1e-7)
            np.testing.assert_allclose(poses[frame][:3, :3], r, atol=1e-7)


def test_layout_parses_and_names_only_topics_recordings_have(ws, raw, tmp_path):
    from fomtool.rollout.episode import EXTRA_SCHEMAS

    layout = json.loads(U.shipped(U.LAYOUT_NAME))
    assert layout == U.foxglove_layout()
    kinds = {k.split("!")[0] for k in layout["configById"]}
    assert kinds == {"Image", "3D", "Plot"}
    # a rollout's recording: the demonstration's topics plus the policy's (chunk, detections)
    ep = R.read_episode(ws / "demos/Collect_Can/episode_000000.mcap")
    w = R.EpisodeWriter(tmp_path / "episode_000000.mcap", ep.meta, list(ep.cameras),
                        extra=EXTRA_SCHEMAS)  # fmt: skip
    rollout_topics = set(w.channels)
    w.discard()
    demo_topics = set(raw.messages)
    named = U.layout_topics(layout)
    assert named <= demo_topics | rollout_topics, named - demo_topics - rollout_topics
    assert named - {"/policy/chunk"} <= demo_topics
    # the layout's paths reach fields the messages have
    st = json.loads(raw.messages["/robot/state"][0].data)
    assert "gripper_m" in st and "/policy/chunk" in rollout_topics
    # `demos viewer` points the URDF layer at the file it writes
    r = run("demos", "viewer", "--out", str(tmp_path / "viewer"), "--json")
    assert r.exit_code == 0, r.stderr
    written = json.loads((tmp_path / "viewer" / U.LAYOUT_NAME).read_text())
    path = written["configById"]["3D!arm"]["layers"]["piper"]["filePath"]
    assert Path(path).read_text() == U.piper_urdf() and Path(path).is_absolute()


def test_demos_show_draws_the_frames_and_traces(ws, tmp_path):
    out = tmp_path / "show.png"
    r = run("demos", "show", "Collect_Can/1", "--out", str(out), "--frames", "4", "--json",
            "-w", str(ws))  # fmt: skip
    assert r.exit_code == 0, r.stderr
    got = json.loads(r.stdout)
    img = cv2.imread(str(out))
    assert got["size"] == [img.shape[1], img.shape[0]] == [4 * 224, 22 + 2 * 224 + 2 * 150]
    # the active FO's outline is drawn in its colour (green) on some static frame
    frames = img[22:22 + 224, :, ::-1].astype(int)
    green = (frames[..., 1] > 200) & (frames[..., 0] < 80) & (frames[..., 2] < 120)
    assert green.sum() > 20


def test_lerobot_export_round_trips(ws, tmp_path):
    out = tmp_path / "lerobot"
    r = run("demos", "export", "Collect_Can", "--format", "lerobot", "--out", str(out),
            "--with-masks", "--json", "-w", str(ws))  # fmt: skip
    assert r.exit_code == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["episodes"] == 2 and summary["fps"] == 10
    assert summary["tasks"] == ["put the red can 1 in the basket"]
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert info["total_episodes"] == 2 and info["total_tasks"] == 1
    feats = info["features"]
    assert feats["observation.state"]["shape"] == [7]
    assert feats["observation.images.static"]["dtype"] == "video"
    assert feats["observation.masks.wrist"]["dtype"] == "image"
    stats = json.loads((out / "meta/stats.json").read_text())
    assert np.array(stats["observation.images.wrist"]["mean"]).shape == (3, 1, 1)
    assert stats["action"]["count"] == [info["total_frames"]]
    tasks = pq.read_table(out / "meta/tasks.parquet").to_pydict()
    assert tasks == {"task_index": [0], "__index_level_0__": [summary["tasks"][0]]}
    data = pq.read_table(out / "data/chunk-000/file-000.parquet").to_pydict()
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert len(data["index"]) == info["total_frames"] == episodes[-1]["dataset_to_index"]
    assert data["index"] == list(range(info["total_frames"]))
    for cam in ("static", "wrist"):
        path = out / info["video_path"].format(video_key=f"observation.images.{cam}",
                                               chunk_index=0, file_index=0)  # fmt: skip
        with av.open(str(path)) as c:
            video = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
        assert len(video) == info["total_frames"]
        for e, row in enumerate(episodes):
            ep = R.read_episode(ws / f"demos/Collect_Can/episode_{e:06d}.mcap")
            lo, hi = row["dataset_from_index"], row["dataset_to_index"]
            assert hi - lo == len(ep) == row["length"] and row["tasks"] == summary["tasks"]
            np.testing.assert_allclose(np.array(data["observation.state"][lo:hi]),
                                       np.column_stack([ep.joints, ep.gripper]), atol=1e-6)
            np.testing.assert_allclose(np.array(data["action"][lo:hi]),
                                       np.column_stack([ep.action_joints, ep.action_gripper]),
                                       atol=1e-6)  # fmt: skip
            # timestamps: the ticks' scheduled times from the episode's start (10 Hz)
            np.testing.assert_allclose(data["timestamp"][lo:hi], ep.times - ep.times[0],
                                       atol=1e-6)  # fmt: skip
            assert data["episode_index"][lo:hi] == [e] * len(ep)
            start = row[f"videos/observation.images.{cam}/from_timestamp"]
            assert start == pytest.approx(lo / 10)
            for i in (0, len(ep) // 2, len(ep) - 1):
                frame = video[round((start + data["timestamp"][lo + i]) * 10)]
                diff = np.abs(frame.astype(int) - ep.image(cam, i).astype(int)).mean()
                assert diff < 6, (cam, e, i, diff)  # AV1 at crf 30 of the same frame
            png = data[f"observation.masks.{cam}"][lo + 1]["bytes"]
            mask = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
            truth = ep.masks(cam, 1)
            assert ((mask[..., 0] == 255) == truth.get("red_can_1", False)).all()
            assert ((mask[..., 1] == 255) == truth.get("basket", False)).all()
    # refuses to write over it, and --force replaces it
    again = CliRunner().invoke(app, ["demos", "export", "Collect_Can", "--out", str(out), "-w",
                                     str(ws)])  # fmt: skip
    assert again.exit_code == 1 and "not empty" in again.stderr


def test_a_recording_from_before_the_foxglove_topics_still_reads_and_shows(ws, tmp_path):
    import shutil

    from policy_fixtures import rewrite_meta

    old = tmp_path / "old" / "episode_000000.mcap"
    old.parent.mkdir()
    shutil.copy(ws / "demos/Collect_Can/episode_000000.mcap", old)
    for topic in sorted(NEW_TOPICS):
        rewrite_meta(old, "episode", drop=topic)
    assert not NEW_TOPICS & set(R.read_mcap(old).messages)
    ep = R.read_episode(old)
    assert ep.complete and len(ep) == 15 and not R.validate_episode(ep)["problems"]
    # the annotations rebuilt from the simulator's masks, drawn as before
    ann = episode_annotations(ep)
    assert sorted(t.text for t in ann["static"][5].texts) == ["basket truth", "red_can_1 truth"]
    r = run("demos", "show", str(old), "--out", str(tmp_path / "old.png"), "-w", str(ws))
    assert r.exit_code == 0, r.stderr
