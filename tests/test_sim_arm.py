"""The simulated PiPER: vendor FK, MJCF chain, IK over the table workspace, gripper, grasping,
headless cameras."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from fomtool.errors import FomtoolError
from fomtool.sim import arm as A

# (q rad) -> flange (x, y, z mm, roll, pitch, yaw deg), computed with the vendor SDK
# piper_sdk 0.6.2 `C_PiperForwardKinematics(dh_is_offset=1).CalFK(q)[-1]`.
SDK_VECTORS = [
    ((0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (56.127512, 0.0, 213.266268, 0.0, 85.0, 0.0)),
    (
        (0.3, 1.2, -0.8, 0.4, -0.5, 1.0),
        (260.410421, 62.770664, 357.628009, 81.213291, 10.570871, 94.679479),
    ),
    (
        (-1.0, 0.5, -1.5, -1.2, 0.9, -2.0),
        (-100.780358, 33.991043, 562.549566, -52.513574, -46.568428, 130.091174),
    ),
    (
        (2.0, 2.5, -2.5, 1.5, 1.1, 0.3),
        (-297.795757, 456.300962, 302.73392, 91.357738, -10.889597, -92.89014),
    ),
]


def angle_diff_deg(a, b) -> np.ndarray:
    return np.abs((np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0)


def make(extra: str = "") -> tuple[mujoco.MjModel, mujoco.MjData, A.Arm]:
    model = mujoco.MjModel.from_xml_string(A.arm_test_scene_xml(extra))
    data = mujoco.MjData(model)
    arm = A.Arm(model, data)
    arm.reset()
    return model, data, arm


@pytest.fixture(scope="module")
def sim():
    return make()


def test_piper_fk_zero_pose_is_the_documented_one():
    xyz, rpy = A.piper_fk(np.zeros(6))
    np.testing.assert_allclose(xyz, [56.128, 0.0, 213.266], atol=1e-3)
    np.testing.assert_allclose(rpy, [0.0, 85.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("q,pose", SDK_VECTORS)
def test_piper_fk_matches_vendor_sdk(q, pose):
    xyz, rpy = A.piper_fk(q)
    np.testing.assert_allclose(xyz, pose[:3], atol=1e-5)
    assert angle_diff_deg(rpy, pose[3:]).max() < 1e-5


def test_old_firmware_offsets_differ_by_two_degrees():
    xyz_new, _ = A.piper_fk(np.zeros(6), dh_is_offset=1)
    xyz_old, rpy_old = A.piper_fk(np.zeros(6), dh_is_offset=0)
    assert np.linalg.norm(xyz_new - xyz_old) > 5.0  # mm: the 2 deg shift is visible
    assert rpy_old[1] == pytest.approx(85.0, abs=1e-9)  # j2 + j3 offsets sum is unchanged


def test_rpy_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(20):
        rpy = rng.uniform([-179, -89, -179], [179, 89, 179])
        r = A.rpy_deg_to_matrix(rpy)
        np.testing.assert_allclose(A.matrix_to_rpy_deg(r), rpy, atol=1e-9)


def test_mjcf_flange_matches_vendor_fk(sim):
    _, _, arm = sim
    rng = np.random.default_rng(0)
    qs = [np.array(q) for q, _ in SDK_VECTORS] + [
        rng.uniform(arm.lower, arm.upper) for _ in range(12)
    ]
    for q in qs:
        arm.reset(q)
        xyz, rpy = arm.flange_pose()
        ref_xyz, ref_rpy = A.piper_fk(q)
        assert np.abs(xyz - ref_xyz).max() < 1e-3  # mm
        assert angle_diff_deg(rpy, ref_rpy).max() < 1e-5


def test_joint_limits_are_the_pipers(sim):
    model, data, arm = sim
    # The SDK's radian table rounds the degree limits (j5 1.22 rad = 69.9 deg).
    deg = np.degrees(A.JOINT_LIMITS)
    np.testing.assert_allclose(
        deg, [[-150, 150], [0, 180], [-170, 0], [-100, 100], [-70, 70], [-120, 120]], atol=0.11
    )
    np.testing.assert_allclose(model.jnt_range[arm.joint_ids], A.JOINT_LIMITS)
    arm.set_joint_targets(np.full(6, 10.0), 1.0)
    np.testing.assert_allclose(arm.joint_targets(), A.JOINT_LIMITS[:, 1])
    assert data.ctrl[arm.gripper_actuator] == pytest.approx(A.GRIPPER_MAX_M / 2)
    arm.reset()


def test_fragments_are_prefixed_and_complete():
    frag = A.arm_fragments()
    assert {
        "asset",
        "default",
        "worldbody",
        "actuator",
        "equality",
        "contact",
        "sensor",
        "option",
        "compiler",
    } <= set(frag)
    names = []
    for key in ("asset", "default", "worldbody", "actuator", "equality", "contact"):
        root = ET.fromstring(f"<{key}>{frag[key]}</{key}>")
        for el in root.iter():
            names += [el.get(a) for a in ("name", "class") if el.get(a) is not None]
    assert names and all(n.startswith("arm/") for n in names)
    body = ET.fromstring(frag["worldbody"])
    assert body.get("name") == "arm/base" and body.get("pos") == "0 0 0"
    assert 'cone="elliptic"' in frag["option"] and 'impratio="10"' in frag["option"]


def test_scene_without_radian_compiler_is_refused():
    xml = A.arm_test_scene_xml().replace(A.COMPILER_XML, '<compiler autolimits="true"/>')
    model = mujoco.MjModel.from_xml_string(xml)
    with pytest.raises(FomtoolError, match="angle"):
        A.Arm(model, mujoco.MjData(model))


def test_ready_pose_is_above_the_workspace(sim):
    _, _, arm = sim
    pos, quat = arm.fk(A.READY_Q)
    np.testing.assert_allclose(pos, [0.30, 0.0, 0.20], atol=1e-3)
    approach = A.quat_to_mat(quat)[:, 2]
    assert math.degrees(math.acos(-approach[2])) == pytest.approx(30.0, abs=0.1)


def test_ik_reaches_the_table_workspace(sim):
    """Every point of a grid over the table workspace is reached within 2 mm with a 30, 45 or
    60 deg approach; where 30 deg fails, a joint is pinned at its limit (not a solver miss)."""
    _, _, arm = sim
    grid = [
        (x, y, z)
        for x in np.linspace(0.2, 0.5, 4)
        for y in np.linspace(-0.2, 0.2, 5)
        for z in np.linspace(0.05, 0.25, 5)
    ]
    reached_30 = 0
    for p in grid:
        for tilt in (30.0, 45.0, 60.0):
            quat = A.approach_quat(tilt, math.atan2(p[1], p[0]))
            res = arm.ik(p, quat, A.READY_Q)
            assert np.all(res.q >= arm.lower) and np.all(res.q <= arm.upper)
            if tilt == 30.0 and not res.success:
                at_limit = np.minimum(res.q - arm.lower, arm.upper - res.q).min()
                assert at_limit < 1e-6, f"IK missed a reachable-looking point {p}"
            if res.success:
                break
        assert res.success, f"no approach reaches {p}"
        reached_30 += tilt == 30.0
        pos, got = arm.fk(res.q)  # check the answer independently of the solver's bookkeeping
        assert np.linalg.norm(pos - p) < 2e-3
        assert A.quat_to_mat(got)[:, 2] @ A.quat_to_mat(quat)[:, 2] > math.cos(0.01)
    assert reached_30 >= 0.9 * len(grid)


def test_ik_position_only_and_unreachable(sim):
    _, _, arm = sim
    res = arm.ik([0.35, 0.1, 0.15])
    assert res.success and res.rot_err == 0.0
    assert np.linalg.norm(arm.fk(res.q)[0] - [0.35, 0.1, 0.15]) < 1e-3
    far = arm.ik([1.5, 0.0, 0.2], restarts=1)
    assert not far.success and far.pos_err > 0.5
    with pytest.raises(FomtoolError, match="no IK solution"):
        arm.plan_cartesian(
            A.grasp_pose((0.3, 0, 0.1)), A.grasp_pose((1.2, 0, 0.1)), 5, q_init=A.READY_Q
        )


def test_servos_track_and_settle(sim):
    _, _, arm = sim
    arm.reset()
    goal = arm.ik(*A.grasp_pose((0.4, -0.1, 0.12))).q
    arm.move_joints(goal, 1.0, settle_s=0.3)
    assert np.abs(arm.joint_positions() - goal).max() < 2e-3
    np.testing.assert_allclose(arm.tcp_pose()[0], [0.4, -0.1, 0.12], atol=1.5e-3)
    arm.reset()


def test_gripper_stroke_is_0_to_70_mm(sim):
    _, _, arm = sim
    arm.reset(gripper_m=0.0)
    for opening in (0.07, 0.035, 0.0, 0.07):
        arm.set_joint_targets(A.READY_Q, opening)
        arm.step(250)
        assert arm.gripper_opening() == pytest.approx(opening, abs=1e-3)
        q1, q2 = arm.data.qpos[arm.finger_qpos_adr]
        assert q1 == pytest.approx(q2, abs=5e-4)  # the equality couples the fingers
    arm.set_joint_targets(A.READY_Q, 0.2)  # beyond the stroke: clipped to 70 mm
    arm.step(250)
    assert arm.gripper_opening() == pytest.approx(0.07, abs=1e-3)
    arm.reset()


@pytest.mark.parametrize("mass", [0.1, 0.3])
def test_grasp_and_lift_a_can(mass):
    """Real contacts: open, pre-grasp, descend at 30 deg, close, lift 10 cm."""
    model, data, arm = make(A.can_xml("can", (0.3, 0.0), diameter=0.055, height=0.11, mass=mass))
    can = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "can")
    arm.step(50)
    grasp = A.grasp_pose((0.3, 0.0, 0.085))
    pre = A.grasp_pose((0.3, 0.0, 0.085), back_m=0.08)
    arm.move_joints(arm.ik(*pre).q, 1.5, gripper_m=0.07, settle_s=0.3)
    arm.follow(arm.plan_cartesian(pre, grasp, 40), settle_s=0.3)
    assert np.linalg.norm(data.xpos[can][:2] - [0.3, 0.0]) < 2e-3  # the approach did not push
    arm.set_joint_targets(arm.joint_targets(), 0.0)
    arm.step(300)
    assert can in arm.held_bodies()
    assert arm.gripper_opening() == pytest.approx(0.055, abs=2e-3)  # stopped by the can
    can0, tcp0 = data.xpos[can].copy(), arm.tcp_pose()[0]
    lifted = (grasp[0] + [0.0, 0.0, 0.10], grasp[1])
    arm.follow(arm.plan_cartesian(grasp, lifted, 50), settle_s=0.5)
    can1, tcp1 = data.xpos[can].copy(), arm.tcp_pose()[0]
    assert can1[2] - can0[2] > 0.09
    assert np.linalg.norm((tcp1 - tcp0) - (can1 - can0)) < 5e-3  # slip in the fingers


def test_cameras_render_headless_at_336():
    model, data, arm = make(A.can_xml("can", (0.34, 0.0)))
    arm.reset()
    can = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "can")
    arm_bodies = {b for b in range(model.nbody) if model.body(b).name.startswith("arm/")}
    with mujoco.Renderer(model, 336, 336) as r:
        for camera in ("static", "arm/wrist"):
            r.update_scene(data, camera=camera)
            rgb = r.render()
            assert rgb.shape == (336, 336, 3) and rgb.dtype == np.uint8
            assert rgb.std() > 10.0
            r.enable_segmentation_rendering()
            seg = r.render()
            r.disable_segmentation_rendering()
            geom = np.where(seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, seg[..., 0], -1)
            body = np.where(geom >= 0, model.geom_bodyid[np.maximum(geom, 0)], -1)
            arm_px = np.isin(body, list(arm_bodies)).mean()
            can_px = (body == can).mean()
            if camera == "static":
                assert 0.01 < arm_px < 0.5 and can_px > 0.001
            else:
                assert arm_px < 0.25  # the fingers do not fill the wrist view
                assert can_px > 0.005  # the can below the gripper is in view
