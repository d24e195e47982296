"""The simulated PiPER arm: kinematics from the vendor's DH table, a parallel gripper, a wrist
camera, and inverse kinematics for scripted demonstrators.

Three things live here:
- `piper_fk(q)`: the vendor SDK's forward kinematics (`CalFK`) in numpy, the pose the real
  arm reports as its end pose (CAN 0x2A2-0x2A4).
- `arm_fragments()`: MJCF pieces (all names prefixed `arm/`) that the world puts into its
  scene; `arm_test_scene_xml()` wraps them in a small stand-alone scene.
- `Arm`: a handle on (model, data) with joint targets, gripper, poses, IK and Cartesian paths.

Grasping is by real contacts (elliptic friction cone, impratio 10, stiff contact solref,
torsional friction on the pads): a sweep of 96 grasps (x 0.2-0.48 m, y +-0.2 m, 0.1-0.3 kg,
50-60 mm cans, 80-120 mm tall) lifted every can 10 cm with < 5 mm slip, so there is no
weld-on-grasp shortcut.

Frames. The base frame is the DH frame 0: origin on the table top under joint 1, x forward,
z up. The flange frame is DH frame 6 (SDK convention). The TCP frame is the flange frame moved
`TCP_OFFSET_M` along its z axis (the approach direction, between the finger pads); its y axis
is the axis the fingers close along; the wrist camera sits on its -x side. Quaternions are
MuJoCo's (w, x, y, z).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import mujoco
import numpy as np

from fomtool.errors import FomtoolError

N_JOINTS = 6

# Modified (Craig) DH of the PiPER, vendor SDK `piper_fk.py`: link i is reached from link i-1
# by RotX(alpha) TransX(a) RotZ(q + theta_offset) TransZ(d). Metres and radians.
DH_A = (0.0, 0.0, 0.28503, -0.02198, 0.0, 0.0)
DH_ALPHA = (0.0, -math.pi / 2, 0.0, math.pi / 2, -math.pi / 2, math.pi / 2)
DH_D = (0.123, 0.0, 0.0, 0.25075, 0.0, 0.091)
# Joint offsets by firmware: dh_is_offset=1 is the current one (j2/j3 shifted by 2 deg).
DH_THETA_OFFSET = {
    1: tuple(math.radians(v) for v in (0.0, -172.22, -102.78, 0.0, 0.0, 0.0)),
    0: tuple(math.radians(v) for v in (0.0, -174.22, -100.78, 0.0, 0.0, 0.0)),
}

# Joint limits (rad) as the SDK tabulates them: J1 +-150, J2 0..180, J3 -170..0, J4 +-100,
# J5 +-70, J6 +-120 deg, rounded (j5 1.22 rad = 69.9 deg).
JOINT_LIMITS = np.array(
    [
        [-2.6179, 2.6179],
        [0.0, 3.14],
        [-2.967, 0.0],
        [-1.745, 1.745],
        [-1.22, 1.22],
        [-2.09439, 2.09439],
    ]
)
GRIPPER_MAX_M = 0.07  # full stroke; each finger travels half
TCP_OFFSET_M = 0.1358  # flange to the middle of the finger pads (PiPER URDF finger origin)

# A ready pose above the workspace: TCP at about (0.30, 0, 0.20) m, gripper pointing down and
# 30 deg forward, camera side up (found with `Arm.ik`, checked in the tests).
READY_Q = np.array([0.0, 1.2045, -1.0135, 0.0, 0.9434, 0.0])

# Position-servo gains per joint (N m/rad) and torque limits (N m). With gravity compensated
# (gravcomp) and critical damping, 10 Hz targets interpolated at 50 Hz are tracked with ~5 mm
# TCP lag at 0.19 m/s, settling to < 0.1 mm within 0.2 s (bench/benchmarks/bench_sim_arm.py).
JOINT_KP = (800.0, 1000.0, 800.0, 150.0, 150.0, 60.0)
JOINT_FORCE = (60.0, 60.0, 40.0, 10.0, 10.0, 6.0)
JOINT_ARMATURE = (0.1, 0.1, 0.1, 0.02, 0.02, 0.01)
GRIPPER_KP = 2000.0  # N/m on the finger slide
GRIPPER_FORCE_N = 10.0  # grip force limit (the notes hold 0.05-0.3 kg cans with 5-10 N)

# Contact settings from the grasping notes: the elliptic cone with impratio 10 holds a can that
# the pyramidal cone lets slip; implicitfast keeps the stiff position servos stable at 2 ms.
OPTION_XML = '<option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>'
# The joint ranges below are radians: the scene's compiler must say so (MJCF defaults to degrees).
COMPILER_XML = '<compiler angle="radian" autolimits="true"/>'
# The renderer's offscreen buffer must hold the largest frame the cameras render (504 x 504).
VISUAL_XML = '<visual><global offwidth="640" offheight="640"/></visual>'
CONTACT_SOLREF = "0.008 1"  # stiffer than the default: ~0.4 mm sink instead of millimetres

WRIST_FOVY_DEG = 75.0

# Actuator groups of the joint motors and the gripper motor (see `Arm.set_power`).
JOINT_GROUPS = (1, 2, 3, 4, 5, 6)
GRIPPER_GROUP = 7


# ---------------------------------------------------------------------------------------------
# Vendor forward kinematics (numpy, SDK conventions: mm, degrees, R = Rz(yaw) Ry(pitch) Rx(roll))


def _dh_link(alpha: float, a: float, theta: float, d: float) -> np.ndarray:
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def piper_fk_matrix(q: Sequence[float], dh_is_offset: int = 1) -> np.ndarray:
    """Homogeneous transform base -> flange (translation in mm) for joint angles q (rad)."""
    offsets = DH_THETA_OFFSET[dh_is_offset]
    t = np.eye(4)
    for i in range(N_JOINTS):
        t = t @ _dh_link(DH_ALPHA[i], DH_A[i] * 1000.0, q[i] + offsets[i], DH_D[i] * 1000.0)
    return t


def matrix_to_rpy_deg(r: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (deg) with R = Rz(yaw) Ry(pitch) Rx(roll), the SDK's branch rules."""
    if r[2, 0] < -1 + 1e-4:  # pitch +90: yaw folded into roll, as the SDK does
        return np.array([math.degrees(math.atan2(r[0, 1], r[1, 1])), 90.0, 0.0])
    if r[2, 0] > 1 - 1e-4:
        return np.array([-math.degrees(math.atan2(r[0, 1], r[1, 1])), -90.0, 0.0])
    pitch = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    c = math.cos(pitch)
    yaw = math.atan2(r[1, 0] / c, r[0, 0] / c)
    roll = math.atan2(r[2, 1] / c, r[2, 2] / c)
    return np.degrees([roll, pitch, yaw])


def rpy_deg_to_matrix(rpy_deg: Sequence[float]) -> np.ndarray:
    """Inverse of `matrix_to_rpy_deg`: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    roll, pitch, yaw = np.radians(rpy_deg)
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def piper_fk(q: Sequence[float], dh_is_offset: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The SDK's `CalFK` flange pose for joints q (rad): (xyz in mm, roll/pitch/yaw in deg).

    This is the end pose the real arm reports on CAN 0x2A2-0x2A4 (no gripper offset).
    """
    t = piper_fk_matrix(q, dh_is_offset)
    return t[:3, 3].copy(), matrix_to_rpy_deg(t[:3, :3])


def piper_tcp(q: Sequence[float]) -> np.ndarray:
    """The TCP's position (m, the base frame) for joints q (rad): the flange's, moved
    TCP_OFFSET_M along its approach axis (between the finger pads)."""
    t = piper_fk_matrix(q)
    return t[:3, 3] / 1000.0 + t[:3, 2] * TCP_OFFSET_M


# ---------------------------------------------------------------------------------------------
# Small rotation helpers (MuJoCo quaternions, w first)


def mat_to_quat(r: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(r, dtype=float).reshape(9))
    return quat


def quat_to_mat(quat: Sequence[float]) -> np.ndarray:
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, np.asarray(quat, dtype=float))
    return r.reshape(3, 3)


def _rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def approach_quat(tilt_deg: float = 30.0, yaw_rad: float = 0.0) -> np.ndarray:
    """TCP orientation for a grasp from above: the approach axis points down, leaning
    `tilt_deg` from vertical towards the heading `yaw_rad` (0 = +x, away from the base), the
    fingers close horizontally (across the heading) and the wrist camera is on the upper side.

    Joint 5's +-70 deg limit leaves pure top-down grasps (tilt 0) a narrow band of TCP heights
    (0.13-0.16 m); tilt 30 reaches the table workspace down to a few cm.
    """
    t = math.radians(tilt_deg)
    heading = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    z = math.sin(t) * heading + np.array([0.0, 0.0, -math.cos(t)])
    y = np.array([-math.sin(yaw_rad), math.cos(yaw_rad), 0.0])
    x = np.cross(y, z)
    return mat_to_quat(np.column_stack([x, y, z]))


def grasp_pose(
    position: Sequence[float], tilt_deg: float = 30.0, back_m: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """TCP pose (pos, quat) for grasping at `position` (world m) from above, heading radially
    away from the base, `tilt_deg` from vertical; `back_m` > 0 backs off along the approach
    axis (a pre-grasp pose). With tilt 30 the palm's lowest corner is 36 mm above the TCP and
    the fingertips reach 26 mm below it: grasp a can about 25 mm below its top."""
    p = np.asarray(position, float)
    quat = approach_quat(tilt_deg, math.atan2(p[1], p[0]))
    return p - back_m * quat_to_mat(quat)[:, 2], quat


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions, shortest way round."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(dot)
    return (math.sin((1 - s) * theta) * q0 + math.sin(s * theta) * q1) / math.sin(theta)


# ---------------------------------------------------------------------------------------------
# MJCF


def _f(values: Sequence[float] | np.ndarray) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.asarray(values, dtype=float).reshape(-1))


def link_frames() -> list[tuple[np.ndarray, np.ndarray]]:
    """(pos m, quat) of each link body in its parent, from the DH table (current firmware).

    pos = (a, 0, 0) + RotX(alpha) (0, 0, d), quat = RotX(alpha) RotZ(theta_offset); the hinge
    is the body's z axis. This reproduces `piper_fk` exactly (tested).
    """
    frames = []
    for i in range(N_JOINTS):
        rx = _rot_x(DH_ALPHA[i])
        pos = np.array([DH_A[i], 0.0, 0.0]) + rx @ np.array([0.0, 0.0, DH_D[i]])
        frames.append((pos, mat_to_quat(rx @ rot_z(DH_THETA_OFFSET[1][i]))))
    return frames


# Link inertial properties: (mass kg, centre of mass in the link frame m). The PiPER weighs
# about 4.2 kg; gravity is compensated (gravcomp) so these mainly shape the dynamics.
_LINK_MASS = (0.7, 1.0, 0.6, 0.4, 0.3, 0.45)


def _capsule(p0: np.ndarray, p1: np.ndarray, radius: float, material: str) -> str:
    return (
        f'<geom class="arm/visual" type="capsule" fromto="{_f(p0)} {_f(p1)}" '
        f'size="{radius:.4g}" material="{material}"/>'
    )


def _link_visuals(i: int, child_pos: np.ndarray | None) -> str:
    """Capsule from this link's joint to the next joint, plus a short drum on the hinge axis."""
    radius = (0.045, 0.04, 0.035, 0.03, 0.028, 0.028)[i]
    geoms = [
        f'<geom class="arm/visual" type="cylinder" pos="0 0 0" size="{radius:.4g} {radius:.4g}" '
        f'material="arm/joint"/>'
    ]
    if child_pos is not None and np.linalg.norm(child_pos) > 0.01:
        geoms.append(_capsule(np.zeros(3), child_pos, radius * 0.8, "arm/link"))
    return "".join(geoms)


def _inertial(i: int, child_pos: np.ndarray | None) -> str:
    com = 0.5 * child_pos if child_pos is not None else np.array([0.0, 0.0, 0.05])
    m = _LINK_MASS[i]
    length = max(float(np.linalg.norm(com)) * 2, 0.08)
    inertia = m * length**2 / 12 + m * 0.03**2 / 4
    return (
        f'<inertial pos="{_f(com)}" mass="{m}" '
        f'diaginertia="{inertia:.5g} {inertia:.5g} {m * 0.03**2 / 2:.5g}"/>'
    )


def _gripper_xml() -> str:
    """Palm, two fingers on slides along the flange y axis, TCP site and the wrist camera."""
    pad_half = (0.011, 0.004, 0.03)  # across, thickness, along the approach axis
    pad_z = 0.13  # pads span z 0.10-0.16 m from the flange; TCP at 0.1358
    fingers = []
    for side, sign in (("finger1", 1), ("finger2", -1)):
        fingers.append(
            f'<body name="arm/{side}" pos="0 0 0" gravcomp="1">'
            f'<inertial pos="0 {sign * 0.01} {pad_z}" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>'
            f'<joint name="arm/{side}" class="arm/finger" axis="0 {sign} 0"/>'
            f'<geom name="arm/{side}_pad" class="arm/pad" type="box" '
            f'pos="0 {sign * pad_half[1]} {pad_z}" size="{_f(pad_half)}"/>'
            f'<geom class="arm/pad" type="box" pos="0 {sign * (pad_half[1] + 0.008)} 0.088" '
            f'size="0.011 0.012 0.012"/>'
            "</body>"
        )
    # The wrist camera sits on the palm's -x side, level with the palm's end, and leans 18 deg
    # in, so the fingers stay in the lower corners of its image. MuJoCo cameras look along
    # their -z with +y up.
    lean = math.radians(18.0)
    view = np.array([math.sin(lean), 0.0, math.cos(lean)])
    up = np.array([-math.cos(lean), 0.0, math.sin(lean)])
    cam_x = np.cross(up, -view)
    cam = (
        f'<camera name="arm/wrist" mode="fixed" pos="-0.052 0 0.092" '
        f'xyaxes="{_f(cam_x)} {_f(up)}" fovy="{WRIST_FOVY_DEG}"/>'
    )
    return (
        '<geom name="arm/palm" class="arm/hull" type="box" pos="0 0 0.0425" '
        'size="0.025 0.05 0.0375"/>'
        '<geom class="arm/visual" type="box" pos="-0.042 0 0.07" size="0.012 0.022 0.02" '
        'material="arm/joint"/>'
        + cam
        + f'<site name="arm/tcp" pos="0 0 {TCP_OFFSET_M}" size="0.006" rgba="1 0.2 0.2 0.6" '
        'group="4"/>'
        '<site name="arm/flange" pos="0 0 0" size="0.006" rgba="0.2 0.2 1 0.6" group="4"/>'
        + "".join(fingers)
    )


def arm_fragments() -> dict[str, str]:
    """MJCF fragments for the arm, keyed by the section they go into.

    Each value is the inner XML of that section, except "compiler", "option" and "visual",
    which are whole elements (`COMPILER_XML`: angles in radians, required; `OPTION_XML`:
    the grasping contact settings; `VISUAL_XML`: an offscreen buffer for 504 x 504 frames).
    Every name and default class starts with `arm/`. The base body `arm/base` is at the world
    origin.
    """
    frames = link_frames()
    # Build the chain from the wrist out: each link body nests the next.
    inner = _gripper_xml()
    for i in reversed(range(N_JOINTS)):
        pos, quat = frames[i]
        child_pos = frames[i + 1][0] if i + 1 < N_JOINTS else None
        lo, hi = JOINT_LIMITS[i]
        inner = (
            f'<body name="arm/link{i + 1}" pos="{_f(pos)}" quat="{_f(quat)}" gravcomp="1">'
            + _inertial(i, child_pos)
            + f'<joint name="arm/joint{i + 1}" class="arm/joint" range="{lo} {hi}" '
            f'armature="{JOINT_ARMATURE[i]}"/>' + _link_visuals(i, child_pos) + inner + "</body>"
        )
    worldbody = (
        '<body name="arm/base" pos="0 0 0">'
        '<geom class="arm/visual" type="cylinder" pos="0 0 0.03" size="0.06 0.03" '
        'material="arm/link"/>'
        '<geom class="arm/visual" type="cylinder" pos="0 0 0.08" size="0.045 0.03" '
        'material="arm/joint"/>' + inner + "</body>"
    )
    default = (
        '<default class="arm/visual">'
        '<geom contype="0" conaffinity="0" group="1" mass="0"/>'
        "</default>"
        '<default class="arm/joint">'
        '<joint type="hinge" axis="0 0 1" damping="1" frictionloss="0.05" limited="true"/>'
        '<position ctrllimited="true" forcelimited="true" dampratio="1"/>'
        "</default>"
        '<default class="arm/finger">'
        '<joint type="slide" range="0 0.035" damping="2" armature="0.01" limited="true"/>'
        "</default>"
        '<default class="arm/pad">'
        f'<geom material="arm/pad" condim="4" friction="1.2 0.02 0.002" solref="{CONTACT_SOLREF}" '
        'group="0" mass="0"/>'
        "</default>"
        '<default class="arm/hull">'
        f'<geom material="arm/link" condim="3" friction="0.8 0.01 0.001" '
        f'solref="{CONTACT_SOLREF}" group="0" mass="0"/>'
        "</default>"
    )
    asset = (
        '<material name="arm/link" rgba="0.82 0.83 0.85 1" specular="0.4" shininess="0.5"/>'
        '<material name="arm/joint" rgba="0.15 0.15 0.17 1" specular="0.3"/>'
        '<material name="arm/pad" rgba="0.08 0.08 0.08 1" specular="0.1"/>'
    )
    # Each motor in its own actuator group, so a power cut can switch it off alone
    # (`Arm.set_power`, MuJoCo's opt.disableactuator bits).
    actuator = "".join(
        f'<position name="arm/joint{i + 1}" class="arm/joint" joint="arm/joint{i + 1}" '
        f'kp="{JOINT_KP[i]}" ctrlrange="{JOINT_LIMITS[i, 0]} {JOINT_LIMITS[i, 1]}" '
        f'forcerange="{-JOINT_FORCE[i]} {JOINT_FORCE[i]}" group="{JOINT_GROUPS[i]}"/>'
        for i in range(N_JOINTS)
    ) + (
        f'<position name="arm/gripper" joint="arm/finger1" kp="{GRIPPER_KP}" dampratio="1" '
        f'ctrlrange="0 {GRIPPER_MAX_M / 2}" forcerange="{-GRIPPER_FORCE_N} {GRIPPER_FORCE_N}" '
        f'group="{GRIPPER_GROUP}"/>'
    )
    equality = (
        '<joint name="arm/finger_coupling" joint1="arm/finger2" joint2="arm/finger1" '
        'polycoef="0 1 0 0 0" solref="0.005 1"/>'
    )
    contact = '<exclude body1="arm/finger1" body2="arm/finger2"/>'
    return {
        "compiler": COMPILER_XML,
        "option": OPTION_XML,
        "visual": VISUAL_XML,
        "asset": asset,
        "default": default,
        "worldbody": worldbody,
        "actuator": actuator,
        "equality": equality,
        "contact": contact,
        "sensor": "",
    }


def look_at_xyaxes(eye: Sequence[float], target: Sequence[float]) -> str:
    """MJCF `xyaxes` for a camera at `eye` looking at `target` with the world z up."""
    forward = np.asarray(target, float) - np.asarray(eye, float)
    forward /= np.linalg.norm(forward)
    x = np.cross(forward, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return _f(np.concatenate([x, np.cross(x, forward)]))


STATIC_EYE = (1.0, -0.6, 0.7)
STATIC_TARGET = (0.28, 0.0, 0.12)


def arm_test_scene_xml(extra_worldbody: str = "", extra_asset: str = "") -> str:
    """A stand-alone scene: table plane at z = 0, lights without shadows, a static camera
    `static` on the workspace, the arm, and any extra bodies (e.g. a can to grasp)."""
    frag = arm_fragments()
    return (
        '<mujoco model="arm_test">'
        + frag["compiler"]
        + frag["option"]
        + frag["visual"]
        + '<asset><texture name="table" type="2d" builtin="checker" width="256" height="256" '
        'rgb1="0.62 0.52 0.42" rgb2="0.55 0.46 0.37"/>'
        '<material name="table" texture="table" texrepeat="8 8"/>'
        + frag["asset"]
        + extra_asset
        + "</asset>"
        + "<default>"
        + frag["default"]
        + "</default>"
        + "<worldbody>"
        '<light name="key" directional="true" pos="0.4 -0.6 1.5" dir="-0.2 0.5 -1" '
        'castshadow="false" diffuse="0.7 0.7 0.7"/>'
        '<light name="fill" directional="true" pos="0 0 2" dir="0 0 -1" castshadow="false" '
        'diffuse="0.35 0.35 0.35"/>'
        f'<geom name="table" type="plane" size="1 1 0.1" material="table" '
        f'solref="{CONTACT_SOLREF}"/>'
        f'<camera name="static" pos="{_f(STATIC_EYE)}" '
        f'xyaxes="{look_at_xyaxes(STATIC_EYE, STATIC_TARGET)}" fovy="50"/>'
        + frag["worldbody"]
        + extra_worldbody
        + "</worldbody>"
        + "".join(
            f"<{k}>{frag[k]}</{k}>"
            for k in ("actuator", "equality", "contact", "sensor")
            if frag[k]
        )
        + "</mujoco>"
    )


def can_xml(
    name: str = "can",
    pos: Sequence[float] = (0.3, 0.0, 0.0),
    diameter: float = 0.055,
    height: float = 0.11,
    mass: float = 0.2,
) -> str:
    """A free upright cylinder standing on the table at `pos` (x, y; z is ignored)."""
    return (
        f'<body name="{name}" pos="{pos[0]} {pos[1]} {height / 2 + 1e-4}">'
        f'<freejoint name="{name}"/>'
        f'<geom name="{name}" type="cylinder" size="{diameter / 2} {height / 2}" mass="{mass}" '
        f'rgba="0.8 0.15 0.1 1" friction="1 0.01 0.001" solref="{CONTACT_SOLREF}" condim="4"/>'
        "</body>"
    )


# ---------------------------------------------------------------------------------------------
# The arm in a running simulation


class IKResult(NamedTuple):
    q: np.ndarray  # joint angles (rad), within the limits
    success: bool
    pos_err: float  # metres, TCP position error at q
    rot_err: float  # radians, TCP orientation error at q (0 when no orientation was asked)


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise FomtoolError(
            f"the MuJoCo model has no {kind.name[6:].lower()} named {name!r}: "
            "build the scene from fomtool.sim.arm.arm_fragments()"
        )
    return i


class Arm:
    """The PiPER in a MuJoCo (model, data): joint and gripper targets, poses, IK.

    Joint targets go to position servos; `step` advances physics. IK and `fk` run on a private
    MjData, so they never disturb the simulation.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData):
        self.model, self.data = model, data
        joint = mujoco.mjtObj.mjOBJ_JOINT
        self.joint_ids = np.array([_id(model, joint, f"arm/joint{i + 1}") for i in range(6)])
        self.qpos_adr = model.jnt_qposadr[self.joint_ids]
        self.dof_adr = model.jnt_dofadr[self.joint_ids]
        act = mujoco.mjtObj.mjOBJ_ACTUATOR
        self.actuator_ids = np.array([_id(model, act, f"arm/joint{i + 1}") for i in range(6)])
        self.gripper_actuator = _id(model, act, "arm/gripper")
        self.finger_ids = [_id(model, joint, f"arm/finger{i}") for i in (1, 2)]
        self.finger_qpos_adr = model.jnt_qposadr[self.finger_ids]
        self.finger_dof_adr = model.jnt_dofadr[self.finger_ids]
        self.tcp_site = _id(model, mujoco.mjtObj.mjOBJ_SITE, "arm/tcp")
        body = mujoco.mjtObj.mjOBJ_BODY
        self.base_body = _id(model, body, "arm/base")
        self.flange_body = _id(model, body, "arm/link6")
        self.finger_bodies = {_id(model, body, "arm/finger1"), _id(model, body, "arm/finger2")}
        self.lower, self.upper = model.jnt_range[self.joint_ids].T.copy()
        if not np.allclose(model.jnt_range[self.joint_ids], JOINT_LIMITS, atol=1e-6):
            raise FomtoolError(
                "the arm's joint ranges are not the PiPER limits: the scene needs "
                f"{COMPILER_XML} (MJCF reads angles in degrees by default)"
            )
        self._ik_data = mujoco.MjData(model)
        self._rng = np.random.default_rng(0)
        self._unpowered = np.zeros(N_JOINTS, dtype=bool)
        self.set_power([True] * N_JOINTS, True)

    # -- state -----------------------------------------------------------------------------

    def joint_positions(self) -> np.ndarray:
        return self.data.qpos[self.qpos_adr].copy()

    def gripper_opening(self) -> float:
        """Distance between the finger pads (m), 0 .. 0.07."""
        return float(self.data.qpos[self.finger_qpos_adr].sum())

    def set_joint_targets(self, q: Sequence[float], gripper_m: float | None = None) -> None:
        """Servo targets: joints (rad, clipped to the limits) and gripper opening (m, 0-0.07;
        None keeps the current gripper target)."""
        self.data.ctrl[self.actuator_ids] = np.clip(np.asarray(q, float), self.lower, self.upper)
        if gripper_m is not None:
            self.data.ctrl[self.gripper_actuator] = np.clip(gripper_m, 0.0, GRIPPER_MAX_M) / 2

    def joint_targets(self) -> np.ndarray:
        return self.data.ctrl[self.actuator_ids].copy()

    def reset(self, q: Sequence[float] = READY_Q, gripper_m: float = GRIPPER_MAX_M) -> None:
        """Teleport the arm to q at rest with the gripper at `gripper_m`, targets to match."""
        q = np.clip(np.asarray(q, float), self.lower, self.upper)
        self.data.qpos[self.qpos_adr] = q
        self.data.qvel[self.dof_adr] = 0.0
        half = np.clip(gripper_m, 0.0, GRIPPER_MAX_M) / 2
        self.data.qpos[self.finger_qpos_adr] = half
        self.data.qvel[self.finger_dof_adr] = 0.0
        self.set_joint_targets(q, gripper_m)
        self.set_power([True] * N_JOINTS, True)
        mujoco.mj_forward(self.model, self.data)

    def set_power(self, joints: Sequence[bool], gripper: bool) -> None:
        """Motor power per joint and for the gripper. An unpowered joint has no servo torque
        and no gravity compensation (the links are gravity-compensated as the real motors do
        it), so it sinks under gravity against its own damping and friction."""
        bits = sum(1 << g for g, on in zip(JOINT_GROUPS, joints, strict=True) if not on)
        bits |= 0 if gripper else 1 << GRIPPER_GROUP
        self.model.opt.disableactuator = bits
        self._unpowered = ~np.asarray(joints, dtype=bool)
        self.data.qfrc_applied[self.dof_adr] = 0.0

    def powered(self) -> tuple[list[bool], bool]:
        bits = int(self.model.opt.disableactuator)
        return [not bits >> g & 1 for g in JOINT_GROUPS], not bits >> GRIPPER_GROUP & 1

    def step(self, n: int = 1) -> None:
        """n physics steps. Afterwards the poses (xpos, xmat, sites) are those of the new
        joint positions: mj_step leaves them from before its last step, which would put the
        flange pose and the joints of one feedback frame a step apart."""
        m, d = self.model, self.data
        if self._unpowered.any():
            dofs = self.dof_adr[self._unpowered]
            for _ in range(n):  # cancel the compensation of the joints without power
                d.qfrc_applied[dofs] = -d.qfrc_gravcomp[dofs]
                mujoco.mj_step(m, d)
        else:
            mujoco.mj_step(m, d, nstep=n)
        mujoco.mj_kinematics(m, d)

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """TCP (between the finger pads) in the world: (pos m, quat)."""
        return (
            self.data.site_xpos[self.tcp_site].copy(),
            mat_to_quat(self.data.site_xmat[self.tcp_site].reshape(3, 3)),
        )

    def flange_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Flange in the arm's base frame in the SDK's convention: (xyz mm, rpy deg), i.e.
        what the real arm reports as its end pose."""
        rb = self.data.xmat[self.base_body].reshape(3, 3)
        pb = self.data.xpos[self.base_body]
        r = rb.T @ self.data.xmat[self.flange_body].reshape(3, 3)
        p = rb.T @ (self.data.xpos[self.flange_body] - pb)
        return p * 1000.0, matrix_to_rpy_deg(r)

    def held_bodies(self) -> set[int]:
        """Bodies touched by both fingers right now (a grasped object)."""
        touching: dict[int, set[int]] = {}
        for c in self.data.contact[: self.data.ncon]:
            b1, b2 = self.model.geom_bodyid[c.geom1], self.model.geom_bodyid[c.geom2]
            for finger, other in ((b1, b2), (b2, b1)):
                if finger in self.finger_bodies and other not in self.finger_bodies:
                    touching.setdefault(int(other), set()).add(int(finger))
        return {b for b, fingers in touching.items() if len(fingers) == 2}

    # -- kinematics ----------------------------------------------------------------------

    def fk(self, q: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """TCP pose (world pos m, quat) at joints q, without touching the simulation."""
        d = self._ik_data
        self._set_ik_q(np.asarray(q, float))
        return d.site_xpos[self.tcp_site].copy(), mat_to_quat(d.site_xmat[self.tcp_site])

    def _set_ik_q(self, q: np.ndarray) -> None:
        d = self._ik_data
        d.qpos[:] = self.data.qpos
        d.qpos[self.qpos_adr] = q
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)

    def ik(
        self,
        target_pos: Sequence[float],
        target_quat: Sequence[float] | None = None,
        q_init: Sequence[float] | None = None,
        *,
        tol_pos: float = 2e-4,
        tol_rot: float = 2e-3,
        max_iters: int = 150,
        restarts: int = 6,
    ) -> IKResult:
        """Joint angles that put the TCP at `target_pos` (world, m) and, if given, at
        `target_quat`. Damped least squares on `mj_jacSite` with the orientation error from
        `mju_subQuat`; joints stay inside their limits (clipped each step). Starts from q_init
        (default: the current joints), then READY_Q, then random restarts; returns the best."""
        target_pos = np.asarray(target_pos, float)
        tq = None if target_quat is None else np.asarray(target_quat, float)
        if tq is not None:
            tq = tq / np.linalg.norm(tq)
        starts = [self.joint_positions() if q_init is None else np.asarray(q_init, float), READY_Q]
        best: IKResult | None = None
        for k in range(restarts + 2):
            q0 = starts[k] if k < len(starts) else self._rng.uniform(self.lower, self.upper)
            result = self._dls(
                np.clip(q0, self.lower, self.upper), target_pos, tq, tol_pos, tol_rot, max_iters
            )
            if best is None or _ik_cost(result) < _ik_cost(best):
                best = result
            if result.success:
                break
        return best

    def _dls(self, q, target_pos, tq, tol_pos, tol_rot, max_iters) -> IKResult:
        d, m = self._ik_data, self.model
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        rot_weight = 0.3  # metres per radian: balances mm against mrad in one error vector
        damping = 1e-3
        pos_err = rot_err = math.inf
        for _ in range(max_iters):
            self._set_ik_q(q)
            e_pos = target_pos - d.site_xpos[self.tcp_site]
            pos_err = float(np.linalg.norm(e_pos))
            mujoco.mj_jacSite(m, d, jacp, jacr, self.tcp_site)
            if tq is None:
                err, jac, rot_err = e_pos, jacp[:, self.dof_adr], 0.0
            else:
                cur = mat_to_quat(d.site_xmat[self.tcp_site])
                e_rot_local = np.zeros(3)
                mujoco.mju_subQuat(e_rot_local, tq, cur)  # in the current TCP frame
                e_rot = d.site_xmat[self.tcp_site].reshape(3, 3) @ e_rot_local
                rot_err = float(np.linalg.norm(e_rot))
                err = np.concatenate([e_pos, rot_weight * e_rot])
                jac = np.vstack([jacp[:, self.dof_adr], rot_weight * jacr[:, self.dof_adr]])
            if pos_err < tol_pos and rot_err < tol_rot:
                return IKResult(q.copy(), True, pos_err, rot_err)
            dq = jac.T @ np.linalg.solve(jac @ jac.T + damping * np.eye(len(err)), err)
            norm = np.linalg.norm(dq)
            if norm > 0.3:  # keep steps small so the linearisation holds
                dq *= 0.3 / norm
            q = np.clip(q + dq, self.lower, self.upper)
        return IKResult(q.copy(), pos_err < tol_pos and rot_err < tol_rot, pos_err, rot_err)

    def plan_cartesian(
        self,
        start_pose: tuple[Sequence[float], Sequence[float]],
        goal_pose: tuple[Sequence[float], Sequence[float]],
        steps: int,
        q_init: Sequence[float] | None = None,
    ) -> np.ndarray:
        """Joint waypoints (steps, 6) along a straight TCP line with slerped orientation from
        start_pose to goal_pose ((pos, quat) each), each solved from the previous waypoint.
        Raises FomtoolError when a waypoint has no IK solution."""
        p0, q0 = (np.asarray(v, float) for v in start_pose)
        p1, q1 = (np.asarray(v, float) for v in goal_pose)
        q = self.joint_positions() if q_init is None else np.asarray(q_init, float)
        path = []
        for k in range(1, steps + 1):
            s = k / steps
            target = (1 - s) * p0 + s * p1
            res = self.ik(target, slerp(q0, q1, s), q, restarts=0)
            if not res.success:
                raise FomtoolError(
                    f"no IK solution for waypoint {k}/{steps} at {np.round(target, 3).tolist()} m "
                    f"(error {res.pos_err * 1000:.1f} mm): choose a reachable pose"
                )
            path.append(res.q)
            q = res.q
        return np.array(path)

    def follow(
        self,
        path: np.ndarray,
        gripper_m: float | None = None,
        hz: float = 50.0,
        settle_s: float = 0.0,
    ) -> None:
        """Send each joint waypoint as the servo target for 1/hz s of physics, then hold the
        last for settle_s."""
        n = max(1, round(1.0 / (hz * self.model.opt.timestep)))
        for q in np.atleast_2d(path):
            self.set_joint_targets(q, gripper_m)
            self.step(n)
        if settle_s > 0:
            self.step(round(settle_s / self.model.opt.timestep))

    def move_joints(
        self,
        q_goal: Sequence[float],
        duration_s: float,
        gripper_m: float | None = None,
        hz: float = 50.0,
        settle_s: float = 0.0,
    ) -> None:
        """Linear joint-space move from the current targets to q_goal over duration_s."""
        q_start = self.joint_targets()
        n = max(1, round(duration_s * hz))
        s = np.linspace(1.0 / n, 1.0, n)[:, None]
        self.follow(q_start + s * (np.asarray(q_goal, float) - q_start), gripper_m, hz, settle_s)


def _ik_cost(r: IKResult) -> float:
    return r.pos_err + 0.3 * r.rot_err
