"""Foxglove-native topics of a recording, beside fomtool's own JSON ones: what Foxglove draws
without a hand-built panel. `EpisodeWriter` derives them from what the recorders already give
it (a state, a camera frame, the simulator's masks, the policy's FO detections), so
record-demo and rollout both get them with no code of their own.

| topic | schema (protobuf) | one message per | content |
|---|---|---|---|
| /robot/joint_states | foxglove.JointStates | tick | joint1-6 (rad), joint7/8 fingers (m) |
| /tf | foxglove.FrameTransforms | tick | base_link -> link1 ... link6 -> tcp, fingers, cameras |
| /cam/<camera>/calibration | foxglove.CameraCalibration | tick | pinhole K, P (simulated cameras) |
| /cam/<camera>/annotations | foxglove.ImageAnnotations | tick | FO outline, box, id, score |

The frames are those of `fomtool/data/episodes/viewer/piper.urdf` (`urdf.py`): each link's
transform is the DH table's, as the simulated PiPER and the SDK's forward kinematics use it.
The camera frames are optical (z forward, x right, y down), named like the images' frame_id.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from google.protobuf.message import Message

from fomtool.sim.arm import (
    N_JOINTS,
    TCP_OFFSET_M,
    link_frames,
    mat_to_quat,
    quat_to_mat,
    rot_z,
)

JOINTS_TOPIC = "/robot/joint_states"
TF_TOPIC = "/tf"
CALIBRATION_TOPIC = "/cam/{}/calibration"
ANNOTATIONS_TOPIC = "/cam/{}/annotations"

BASE_FRAME = "base_link"
LINK_FRAMES = tuple(f"link{i + 1}" for i in range(N_JOINTS))
FINGER_FRAMES = ("link7", "link8")  # the two fingers, sliding along link6's +y and -y
TCP_FRAME = "tcp"
JOINT_NAMES = tuple(f"joint{i + 1}" for i in range(N_JOINTS + 2))  # joint7/8: the fingers

# What the annotations are drawn in: the target (active FO) green, where it goes blue.
ROLE_COLORS = {"active": (0.1, 0.9, 0.2), "passive": (0.2, 0.5, 1.0)}
OTHER_COLOR = (1.0, 0.6, 0.0)


def schemas() -> tuple[type[Message], ...]:
    """The protobuf message classes these topics use (the writer registers their schemas)."""
    return (JointStates, FrameTransforms, CameraCalibration, ImageAnnotations)


# ---------------------------------------------------------------------------------------------
# The arm: joint states and frame transforms


def _stamp(msg: Any, stamp_ns: int) -> None:
    msg.timestamp.FromNanoseconds(int(stamp_ns))


def joint_states(joints_rad: Sequence[float], gripper_m: float | None,
                 speeds_rad_s: Sequence[float] | None, stamp_ns: int) -> JointStates:  # fmt: skip
    """The six joints (rad) and the two fingers (m, each half the opening, as in the URDF)."""
    msg = JointStates()
    _stamp(msg, stamp_ns)
    for i, q in enumerate(joints_rad):
        js = msg.joints.add(name=JOINT_NAMES[i], position=float(q))
        if speeds_rad_s is not None and i < len(speeds_rad_s):
            js.velocity = float(speeds_rad_s[i])
    if gripper_m is not None:
        for name in JOINT_NAMES[N_JOINTS:]:
            msg.joints.append(JointState(name=name, position=float(gripper_m) / 2.0))
    return msg


def _xyzw(r: np.ndarray) -> tuple[float, float, float, float]:
    """A rotation matrix as Foxglove's quaternion order (x, y, z, w); MuJoCo's is w first."""
    w, x, y, z = (float(v) for v in mat_to_quat(r))
    return x, y, z, w


def _link_origins() -> list[tuple[np.ndarray, np.ndarray]]:
    """Each link's fixed origin in its parent (m, rotation), before its joint turns it: the
    DH table as `fomtool.sim.arm.link_frames` builds the simulated arm from it."""
    return [(pos, quat_to_mat(quat)) for pos, quat in link_frames()]


_ORIGINS: list[tuple[np.ndarray, np.ndarray]] | None = None


def link_transforms(joints_rad: Sequence[float], gripper_m: float | None
                    ) -> list[tuple[str, str, np.ndarray, np.ndarray]]:  # fmt: skip
    """(parent, child, translation m, rotation) of every arm frame for one joint reading:
    base_link -> link1 -> ... -> link6 (the flange) -> tcp and the fingers."""
    global _ORIGINS
    if _ORIGINS is None:
        _ORIGINS = _link_origins()
    out = []
    parent = BASE_FRAME
    for i, (pos, rot) in enumerate(_ORIGINS):
        out.append((parent, LINK_FRAMES[i], pos, rot @ rot_z(float(joints_rad[i]))))
        parent = LINK_FRAMES[i]
    out.append((parent, TCP_FRAME, np.array([0.0, 0.0, TCP_OFFSET_M]), np.eye(3)))
    half = 0.0 if gripper_m is None else float(gripper_m) / 2.0
    for frame, sign in zip(FINGER_FRAMES, (1.0, -1.0), strict=True):
        out.append((parent, frame, np.array([0.0, sign * half, 0.0]), np.eye(3)))
    return out


def frame_transforms(joints_rad: Sequence[float], gripper_m: float | None,
                     cameras: Mapping[str, Mapping[str, Any]], stamp_ns: int
                     ) -> FrameTransforms:  # fmt: skip
    """The arm's frames at one tick, and each camera's optical frame where its info holds
    an `extrinsics` (parent frame, xyz, quat_xyzw): what the 3D panel draws the arm with."""
    msg = FrameTransforms()
    fixed = []
    for name, info in cameras.items():
        ext = info.get("extrinsics") if isinstance(info, Mapping) else None
        if ext:
            fixed.append((ext["parent"], name, np.asarray(ext["xyz"], float),
                          quat_to_mat(np.roll(ext["quat_xyzw"], 1))))  # fmt: skip
    for parent, child, t, r in [*link_transforms(joints_rad, gripper_m), *fixed]:
        tf = msg.transforms.add(parent_frame_id=parent, child_frame_id=child)
        _stamp(tf, stamp_ns)
        tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in t)
        q = _xyzw(r)
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = q
    return msg


def compose(transforms: Sequence[FrameTransform], target: str,
            root: str = BASE_FRAME) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """`target`'s pose in `root` (translation m, rotation) through a message's transforms:
    how a viewer places it, and how the tests check it against the driver's end pose."""
    by_child = {tf.child_frame_id: tf for tf in transforms}
    chain = []
    frame = target
    while frame != root:
        if frame not in by_child:
            raise KeyError(f"no transform reaches {frame!r} from {root!r}")
        chain.append(by_child[frame])
        frame = by_child[frame].parent_frame_id
    t, r = np.zeros(3), np.eye(3)
    for tf in reversed(chain):
        q = (tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w)
        t = t + r @ np.array([tf.translation.x, tf.translation.y, tf.translation.z])
        r = r @ quat_to_mat(np.roll(q, 1))  # MuJoCo's order is w first
    return t, r


# ---------------------------------------------------------------------------------------------
# Cameras: calibration


def camera_calibration(name: str, info: Mapping[str, Any], stamp_ns: int
                       ) -> CameraCalibration | None:  # fmt: skip
    """A pinhole calibration of a camera whose info holds its vertical field of view (the
    simulated cameras: square pixels, centred, no distortion); None for a camera without one
    (a real camera never calibrated: no intrinsics are invented for it)."""
    fovy = info.get("fovy_deg")
    width, height = info.get("width"), info.get("height")
    if not (fovy and width and height):
        return None
    f = (float(height) / 2.0) / math.tan(math.radians(float(fovy)) / 2.0)
    cx, cy = (float(width) - 1.0) / 2.0, (float(height) - 1.0) / 2.0  # pixel centres at integers
    msg = CameraCalibration(frame_id=name, width=int(width), height=int(height),
                            distortion_model="plumb_bob", D=[0.0] * 5,
                            K=[f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0],
                            R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                            P=[f, 0.0, cx, 0.0, 0.0, f, cy, 0.0, 0.0, 0.0, 1.0, 0.0])  # fmt: skip
    _stamp(msg, stamp_ns)
    return msg


# ---------------------------------------------------------------------------------------------
# FO annotations on the images


def outline_px(mask: np.ndarray, max_points: int = 96) -> list[tuple[float, float]]:
    """The largest outer contour of a boolean mask in image pixels (x, y): the boundary
    pixels cv2 traces, thinned to at most `max_points` vertices that stay on it."""
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []
    c = max(contours, key=cv2.contourArea).reshape(-1, 2)
    if len(c) > max_points:  # every k-th vertex: each kept point is still a boundary pixel
        c = c[:: math.ceil(len(c) / max_points)]
    return [(float(x), float(y)) for x, y in c]


def _color(rgb: Sequence[float], a: float = 1.0) -> Color:
    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def _add_fo(msg: ImageAnnotations, label: str, color: Sequence[float],
            outline: Sequence[Sequence[float]], box: Sequence[float] | None,
            stamp_ns: int) -> None:  # fmt: skip
    """One FO: its outline as a closed polygon, its box, and its label above the box."""
    if len(outline) >= 2:
        pa = msg.points.add(type=PointsAnnotation.LINE_LOOP, thickness=2.0,
                            outline_color=_color(color), fill_color=_color(color, 0.25))
        _stamp(pa, stamp_ns)
        pa.points.extend(Point2(x=float(x), y=float(y)) for x, y in outline)
    if box is not None:
        x0, y0, x1, y1 = (float(v) for v in box)
        pb = msg.points.add(type=PointsAnnotation.LINE_LOOP, thickness=1.0,
                            outline_color=_color(color))  # fmt: skip
        _stamp(pb, stamp_ns)
        pb.points.extend(Point2(x=x, y=y) for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1)))
        anchor = (x0, max(0.0, y0 - 4.0))
    elif outline:
        anchor = (min(p[0] for p in outline), min(p[1] for p in outline))
    else:
        return
    text = msg.texts.add(text=label, font_size=12.0, text_color=_color(color),
                         background_color=Color(r=0, g=0, b=0, a=0.6))  # fmt: skip
    _stamp(text, stamp_ns)
    text.position.x, text.position.y = anchor


def annotations_from_detections(detections: Mapping[str, Any], width: int, height: int,
                                stamp_ns: int) -> ImageAnnotations:  # fmt: skip
    """ImageAnnotations of one `/fo/detections/<camera>` message (a rollout): the policy's
    normalised outline and box of each FO scaled to pixels, labelled "<FO id> <score>"."""
    msg = ImageAnnotations()
    for d in detections.get("fos", []):
        color = ROLE_COLORS.get(d.get("role", ""), OTHER_COLOR)
        outline = [(x * width, y * height) for x, y in d.get("outline") or []]
        b = d.get("box_xyxy")
        box = None if b is None else (b[0] * width, b[1] * height, b[2] * width, b[3] * height)
        score = d.get("score")
        label = f"{d.get('fo', '?')} {score:.2f}" if score is not None else str(d.get("fo", "?"))
        if d.get("state") not in (None, "fresh"):
            label += f" ({d['state']})"
        _add_fo(msg, label, color, outline, box, stamp_ns)
    return msg


def annotations_from_masks(masks: Mapping[str, np.ndarray], roles: Mapping[str, str],
                           stamp_ns: int) -> ImageAnnotations:  # fmt: skip
    """ImageAnnotations of the simulator's exact masks (a simulated demonstration): the
    task's FOs (`roles`: object id -> active / passive), labelled "<FO id> truth"."""
    msg = ImageAnnotations()
    for obj, role in roles.items():
        mask = masks.get(obj)
        if mask is None or not mask.any():
            continue
        ys, xs = np.nonzero(mask)
        box = (float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max()))
        _add_fo(msg, f"{obj} truth", ROLE_COLORS.get(role, OTHER_COLOR), outline_px(mask), box,
                stamp_ns)
    return msg
