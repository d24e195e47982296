"""The paper's three manipulation tasks in the simulated lab: which objects they take, where
episodes place them, how a scripted demonstrator does them, and the success check.

- `Collect_Can`: pick the active can, drop it into the passive basket.
- `Push_Box`: push the active box onto (or against) the passive goal pad.
- `Lid_Cup`: pick the active lid, put it on the passive cup.

A task's `script(scene, style)` is a generator of `Motion`s, evaluated lazily: each next motion
is planned from the simulation's ground truth at the moment the previous one ended (the
demonstrator "looks" before each move, as a person would). `style` carries the per-episode
human-like variation (speed, approach offsets, pauses). `success(scene)` reads ground truth.

Placement is a pure draw plus an apply step: `draw_placements` draws task-specific positions
for the active and passive objects, then optional distractors (other coarse categories, with
`fomtool.sim.scenes.draw_spots`) and similar FOs (group mates of the active FO) right beside
it; `apply_placements` stands them in the simulation. `place_episode` (record-demo) does both
from one rng; `fomtool.rollout.scenario` draws the rollout settings from (seed, episode,
setting). The evaluation settings of the paper map to these counts (`SETTINGS`).
"""

from __future__ import annotations

import abc
import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import mujoco
import numpy as np

from fomtool.errors import FomtoolError
from fomtool.sim.arm import GRIPPER_MAX_M, READY_Q, Arm, approach_quat, quat_to_mat
from fomtool.sim.render import ObjectHandle, object_handles
from fomtool.sim.scenes import REST_Z, draw_spots, footprints, park_all
from fomtool.sim.world import ObjectSpec, WorldSpec

# Evaluation settings (paper, IV-C): (distractors of other categories, similar FOs beside it)
SETTINGS: dict[str, tuple[int, int]] = {"demo": (0, 0), "distractors": (2, 0), "similar": (0, 2)}

OPEN_M = GRIPPER_MAX_M
READY_TCP_KEEP_OUT = (0.30, 0.0, 0.05)  # no tall distractor under the ready pose's gripper


# ---------------------------------------------------------------------------------------------
# Motions and the per-episode style


@dataclass
class Motion:
    """One move of the demonstrator. `pose` (TCP pos, quat in the world) or None to stay;
    `path` "joint" (free move, joint-space min-jerk) or "line" (straight TCP line, slerped
    orientation); `gripper_m` the opening at the end (linear over the move); `pause_s` of
    stillness after it. `duration_s` None: from the distance at the style's speed."""

    pose: tuple[np.ndarray, np.ndarray] | None
    path: str = "joint"
    gripper_m: float | None = None
    duration_s: float | None = None
    pause_s: float = 0.0
    name: str = ""
    track_m: float | None = None  # in contact: hold while the TCP trails by more than this


@dataclass
class Style:
    """Human-like variation of one demonstration (drawn by `Style.draw`)."""

    speed: float = 1.0  # multiplies the nominal speeds
    tilt_deg: float = 30.0  # approach tilt from vertical
    yaw_deg: float = 0.0  # heading offset from the radial direction
    offset_m: np.ndarray = field(default_factory=lambda: np.zeros(3))  # grasp point offset
    pause_scale: float = 1.0
    tremor_rad: float = 0.0015  # amplitude of slow joint wobble
    seed: int = 0

    @classmethod
    def draw(cls, rng: np.random.Generator) -> Style:
        return cls(
            speed=float(rng.uniform(0.8, 1.25)),
            tilt_deg=float(rng.uniform(26.0, 34.0)),
            yaw_deg=float(rng.uniform(-6.0, 6.0)),
            offset_m=np.array([*rng.uniform(-0.004, 0.004, 2), rng.uniform(-0.004, 0.004)]),
            pause_scale=float(rng.uniform(0.5, 1.6)),
            tremor_rad=float(rng.uniform(0.0005, 0.002)),
            seed=int(rng.integers(1 << 30)),
        )

    def pause(self, nominal_s: float) -> float:
        return nominal_s * self.pause_scale


LINEAR_SPEED_M_S = 0.12  # nominal TCP speed of a careful teleoperator
JOINT_SPEED_RAD_S = 0.8


# ---------------------------------------------------------------------------------------------
# Ground truth of one episode


class TaskScene:
    """The simulation of one episode as a task sees it: arm, active and passive objects."""

    def __init__(self, arm: Arm, world: WorldSpec, active: str, passive: str):
        self.arm, self.world = arm, world
        self.model, self.data = arm.model, arm.data
        self.handles: dict[str, ObjectHandle] = object_handles(self.model)
        for obj_id in (active, passive):
            if obj_id not in self.handles:
                raise FomtoolError(f"object {obj_id!r} is not in the simulated scene")
        self.active, self.passive = world.get(active), world.get(passive)

    def position(self, obj: ObjectSpec | str) -> np.ndarray:
        """World position of an object's bottom centre (its body origin)."""
        return self.data.xpos[self.handles[_id(obj)].body].copy()

    def rotation(self, obj: ObjectSpec | str) -> np.ndarray:
        return self.data.xmat[self.handles[_id(obj)].body].reshape(3, 3).copy()

    def yaw(self, obj: ObjectSpec | str) -> float:
        r = self.rotation(obj)
        return math.atan2(r[1, 0], r[0, 0])

    def upright(self, obj: ObjectSpec | str) -> float:
        """Cosine of the object's tilt from upright (1 = standing straight)."""
        return float(self.rotation(obj)[2, 2])

    def speed(self, obj: ObjectSpec | str) -> float:
        h = self.handles[_id(obj)]
        return float(np.linalg.norm(self.data.qvel[h.dof : h.dof + 3]))

    def held(self, obj: ObjectSpec | str) -> bool:
        return self.handles[_id(obj)].body in self.arm.held_bodies()


def _id(obj: ObjectSpec | str) -> str:
    return obj if isinstance(obj, str) else obj.id


def local_xy(scene: TaskScene, obj: ObjectSpec, point: np.ndarray) -> np.ndarray:
    """`point` (world) in the object's horizontal frame: (along its x, along its y)."""
    d = point[:2] - scene.position(obj)[:2]
    yaw = scene.yaw(obj)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


def heading(p: np.ndarray) -> float:
    """The radial direction from the arm's base to p (rad)."""
    return math.atan2(p[1], p[0])


def tcp_pose(p: np.ndarray, style: Style, yaw: float | None = None) -> tuple:
    """TCP (pos, quat) at p for a grasp from above, tilted towards `yaw` (default radial)."""
    y = heading(p) if yaw is None else yaw
    return np.asarray(p, float), approach_quat(style.tilt_deg, y + math.radians(style.yaw_deg))


def lift(pose: tuple, dz: float) -> tuple:
    return pose[0] + np.array([0.0, 0.0, dz]), pose[1]


def back_off(pose: tuple, dist: float) -> tuple:
    """Move back along the approach axis (a pre-grasp pose)."""
    return pose[0] - dist * quat_to_mat(pose[1])[:, 2], pose[1]


def ready_pose(arm: Arm) -> tuple:
    return arm.fk(READY_Q)


# ---------------------------------------------------------------------------------------------
# Tasks


class Task(abc.ABC):
    name = ""
    description = ""
    active_category = ""
    passive_category = ""
    passive_kind = "passive"  # "passive" for task props, "fo" when the passive is an FO too

    def check(self, world: WorldSpec, active: str, passive: str) -> None:
        """FomtoolError unless active/passive exist in the world with this task's categories."""
        for role, obj_id, category, kinds in (
            ("active", active, self.active_category, ("fo",)),
            ("passive", passive, self.passive_category, (self.passive_kind,)),
        ):
            obj = world.get(obj_id)
            if obj.category != category or obj.kind not in kinds:
                options = [o.id for o in world.objects if o.category == category
                           and o.kind in kinds]  # fmt: skip
                raise FomtoolError(
                    f"{self.name} needs a {category} as the {role} object, but {obj_id!r} is a "
                    f"{obj.category}; choose one of: {', '.join(options)}"
                )
        if active == passive:
            raise FomtoolError("the active and passive objects must differ")

    # -- placement ----------------------------------------------------------------------------
    @abc.abstractmethod
    def draw_positions(
        self, active: ObjectSpec, passive: ObjectSpec, rng: np.random.Generator
    ) -> tuple:
        """((x, y, yaw) active, (x, y, yaw) passive) for one episode."""
        ...

    # -- demonstration and success ---------------------------------------------------------
    @abc.abstractmethod
    def script(self, scene: TaskScene, style: Style) -> Iterator[Motion]: ...

    @abc.abstractmethod
    def success(self, scene: TaskScene) -> bool: ...

    def describe(self, scene: TaskScene) -> dict:
        """Ground-truth numbers behind the success check (recorded in episode metadata)."""
        return {}


def rect_half_depth(size: dict, yaw: float, d: np.ndarray) -> float:
    """Half the extent along horizontal unit vector d of a box (size sx, sy) turned by yaw."""
    c, s = math.cos(yaw), math.sin(yaw)
    return 0.5 * (abs(c * d[0] + s * d[1]) * size["sx"] + abs(-s * d[0] + c * d[1]) * size["sy"])


def rect_reach(size: dict, yaw: float, d: np.ndarray) -> float:
    """Distance from a rectangle's centre to its edge along horizontal unit vector d."""
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = abs(c * d[0] + s * d[1]), abs(-s * d[0] + c * d[1])
    return min(size["sx"] / 2 / max(dx, 1e-9), size["sy"] / 2 / max(dy, 1e-9))


def _polar(rng: np.random.Generator, r: tuple, angle_deg: tuple) -> np.ndarray:
    rr, a = rng.uniform(*r), math.radians(rng.uniform(*angle_deg))
    return np.array([rr * math.cos(a), rr * math.sin(a)])


def _far_enough(rng, draw, other: np.ndarray, min_dist: float, tries: int = 200) -> np.ndarray:
    for _ in range(tries):
        p = draw()
        if np.linalg.norm(p - other) >= min_dist:
            return p
    raise FomtoolError("could not place the task's objects apart: the workspace is too small")


class CollectCan(Task):
    name = "Collect_Can"
    description = "pick the active can and drop it into the passive basket"
    active_category, passive_category = "can", "basket"
    CLEARANCE_M = 0.03  # the can's bottom passes this far above the basket's rim

    def draw_positions(self, active, passive, rng):
        basket = _polar(rng, (0.30, 0.40), (-40, 40))
        can = _far_enough(
            rng, lambda: _polar(rng, (0.22, 0.40), (-45, 45)), basket, 0.17
        )  # basket half-diagonal + can + a hand's width
        return (*can, rng.uniform(-math.pi, math.pi)), (*basket, rng.uniform(-math.pi, math.pi))

    def script(self, scene, style):
        can, basket = scene.active, scene.passive
        h = can.height
        p = scene.position(can) + np.array([0, 0, h - 0.025]) + style.offset_m
        grasp = tcp_pose(p, style)
        yield Motion(back_off(grasp, 0.08), "joint", OPEN_M, name="approach")
        yield Motion(grasp, "line", OPEN_M, pause_s=style.pause(0.15), name="descend")
        yield Motion(None, gripper_m=0.0, duration_s=0.6 / style.speed,
                     pause_s=style.pause(0.3), name="close")  # fmt: skip
        # carry height: the can's bottom clears the rim by CLEARANCE_M
        grip_depth = grasp[0][2] - scene.position(can)[2]
        z_carry = basket.size["sz"] + self.CLEARANCE_M + grip_depth
        lifted = (np.array([*grasp[0][:2], max(z_carry, grasp[0][2] + 0.06)]), grasp[1])
        yield Motion(lifted, "line", 0.0, name="lift")
        target = scene.position(basket)[:2] + style.offset_m[:2]
        above = tcp_pose(np.array([*target, lifted[0][2]]), style)
        yield Motion(above, "line", 0.0, pause_s=style.pause(0.2), name="carry")
        yield Motion(None, gripper_m=OPEN_M, duration_s=0.5 / style.speed,
                     pause_s=style.pause(0.3), name="release")  # fmt: skip
        yield Motion(lift(above, 0.05), "line", OPEN_M, name="retreat")
        yield Motion(ready_pose(scene.arm), "joint", OPEN_M, name="home")

    def _inside(self, scene) -> tuple[np.ndarray, float]:
        rel = local_xy(scene, scene.passive, scene.position(scene.active))
        dz = scene.position(scene.active)[2] - scene.position(scene.passive)[2]
        return rel, dz

    def success(self, scene):
        s = scene.passive.size
        rel, dz = self._inside(scene)
        inside = abs(rel[0]) < s["sx"] / 2 - s["wall"] and abs(rel[1]) < s["sy"] / 2 - s["wall"]
        return bool(inside and dz < s["sz"] and not scene.held(scene.active))

    def describe(self, scene):
        rel, dz = self._inside(scene)
        return {"can_in_basket_xy_m": rel.round(4).tolist(), "can_above_basket_floor_m":
                round(float(dz), 4), "held": scene.held(scene.active)}  # fmt: skip


class PushBox(Task):
    name = "Push_Box"
    description = "push the active box onto or against the passive goal pad"
    active_category, passive_category = "box", "pad"
    PUSH_GRIPPER_M = 0.03  # fingers a little apart: two contact points on the box face
    # TCP height while pushing: the fingertips touch the box ~2 cm above the table. With the
    # table's friction of 1 a box tips when pushed above half its depth (2-3 cm), so low it is.
    PUSH_HEIGHT_M = 0.04
    TOUCH_M = 0.01  # slack of "against the pad"
    PUSH_INTO_M = 0.0  # the push ends with the box touching the pad (climbing it tips boxes)
    PUSH_SPEED_M_S = 0.06
    TRACK_M = 0.004  # a person watching the box waits when the arm lags behind the hand
    MIN_GAP_M = 0.03  # the box starts 3-6 cm from the pad

    def _pad_reach(self, scene, d: np.ndarray) -> float:
        return rect_reach(scene.passive.size, scene.yaw(scene.passive), d)

    def _half_depth(self, scene, d: np.ndarray) -> float:
        return rect_half_depth(scene.active.size, scene.yaw(scene.active), d)

    def draw_positions(self, active, passive, rng):
        box = _polar(rng, (0.24, 0.30), (-30, 30))
        direction = heading(box) + math.radians(rng.uniform(-12, 12))
        d = np.array([math.cos(direction), math.sin(direction)])
        box_yaw = direction + math.radians(rng.uniform(-15, 15)) + (math.pi / 2) * rng.integers(4)
        pad_yaw = rng.uniform(-math.pi, math.pi)
        dist = (rect_half_depth(active.size, box_yaw, d) + rect_reach(passive.size, pad_yaw, d)
                + rng.uniform(self.MIN_GAP_M, 2 * self.MIN_GAP_M))  # fmt: skip
        return (*box, box_yaw), (*(box + dist * d), pad_yaw)

    def script(self, scene, style):
        box, pad = scene.position(scene.active), scene.position(scene.passive)
        d = (pad - box)[:2]
        dist = float(np.linalg.norm(d))
        d /= dist
        yaw = math.atan2(d[1], d[0])  # lean into the push, fingers across it
        lead = 0.022  # the fingertips lead the TCP by ~2 cm at a 30 deg tilt
        standoff = 0.03
        touch = self._half_depth(scene, d) + lead  # TCP behind the box centre at contact
        behind = touch + standoff
        z = self.PUSH_HEIGHT_M + style.offset_m[2]
        start = tcp_pose(np.array([*(box[:2] - behind * d), z]), style, yaw)
        high = lift(start, scene.active.height + 0.03 - z)
        yield Motion(high, "joint", self.PUSH_GRIPPER_M, name="approach")
        yield Motion(start, "line", self.PUSH_GRIPPER_M, pause_s=style.pause(0.2), name="lower")
        # push until the box's leading face is PUSH_INTO_M past the pad's edge
        travel = dist - self._pad_reach(scene, d) - self._half_depth(scene, d) + self.PUSH_INTO_M
        end = tcp_pose(np.array([*(box[:2] + (travel - touch) * d), z]), style, yaw)
        yield Motion(end, "line", self.PUSH_GRIPPER_M, duration_s=(travel + standoff) /
                     (self.PUSH_SPEED_M_S * style.speed), pause_s=style.pause(0.3),
                     name="push", track_m=self.TRACK_M)  # fmt: skip
        yield Motion(back_off(lift(end, 0.06), 0.03), "line", self.PUSH_GRIPPER_M, name="retreat")
        yield Motion(ready_pose(scene.arm), "joint", OPEN_M, name="home")

    def _gap(self, scene) -> tuple[np.ndarray, float]:
        """Box centre in the pad's frame and the gap between their outlines (<= 0 overlap)."""
        box = scene.position(scene.active)
        rel = local_xy(scene, scene.passive, box)
        pad = scene.passive.size
        towards = (box - scene.position(scene.passive))[:2]
        r = self._half_depth(scene, towards / max(float(np.linalg.norm(towards)), 1e-9))
        outside = np.maximum(np.abs(rel) - np.array([pad["sx"], pad["sy"]]) / 2, 0.0)
        return rel, float(np.linalg.norm(outside)) - r

    def success(self, scene):
        _, gap = self._gap(scene)
        return bool(gap < self.TOUCH_M and scene.upright(scene.active) > 0.9)

    def describe(self, scene):
        rel, gap = self._gap(scene)
        return {"box_in_pad_xy_m": rel.round(4).tolist(), "box_pad_gap_m": round(gap, 4),
                "box_upright": round(scene.upright(scene.active), 3)}  # fmt: skip


class LidCup(Task):
    name = "Lid_Cup"
    description = "pick the active lid and put it on the passive cup"
    active_category, passive_category = "lid", "cup"
    passive_kind = "fo"
    GRASP_Z_M = 0.030  # TCP height over the table for a lid: fingertips just above the table
    CENTRE_TOL_M = 0.012

    def draw_positions(self, active, passive, rng):
        cup = _polar(rng, (0.28, 0.40), (-40, 40))
        lid = _far_enough(rng, lambda: _polar(rng, (0.24, 0.36), (-40, 40)), cup, 0.13)
        return (*lid, rng.uniform(-math.pi, math.pi)), (*cup, rng.uniform(-math.pi, math.pi))

    def script(self, scene, style):
        lid, cup = scene.active, scene.passive
        p = scene.position(lid)
        p[:2] += style.offset_m[:2] * 0.5
        p[2] = self.GRASP_Z_M + max(style.offset_m[2], 0.0) * 0.5
        grasp = tcp_pose(p, style)
        yield Motion(back_off(grasp, 0.08), "joint", OPEN_M, name="approach")
        yield Motion(grasp, "line", OPEN_M, pause_s=style.pause(0.15), name="descend")
        yield Motion(None, gripper_m=0.0, duration_s=0.6 / style.speed,
                     pause_s=style.pause(0.3), name="close")  # fmt: skip
        grip_depth = grasp[0][2] - scene.position(lid)[2]
        z_carry = cup.height + 0.04 + grip_depth
        lifted = (np.array([*grasp[0][:2], z_carry]), grasp[1])
        yield Motion(lifted, "line", 0.0, name="lift")
        c = scene.position(cup)
        above = tcp_pose(np.array([*c[:2], z_carry]), style)
        yield Motion(above, "line", 0.0, pause_s=style.pause(0.2), name="carry")
        place = tcp_pose(np.array([*c[:2], cup.height + 0.006 + grip_depth]), style)
        yield Motion(place, "line", 0.0, pause_s=style.pause(0.2), name="lower")
        yield Motion(None, gripper_m=OPEN_M, duration_s=0.5 / style.speed,
                     pause_s=style.pause(0.3), name="release")  # fmt: skip
        yield Motion(back_off(place, 0.06), "line", OPEN_M, name="retreat")
        yield Motion(ready_pose(scene.arm), "joint", OPEN_M, name="home")

    def _fit(self, scene) -> tuple[float, float]:
        lid, cup = scene.position(scene.active), scene.position(scene.passive)
        return float(np.linalg.norm(lid[:2] - cup[:2])), float(lid[2] - cup[2])

    def success(self, scene):
        off, dz = self._fit(scene)
        h = scene.passive.height
        on_top = h - 0.006 < dz < h + 0.01
        return bool(off < self.CENTRE_TOL_M and on_top and scene.upright(scene.active) > 0.94
                    and not scene.held(scene.active))  # fmt: skip

    def describe(self, scene):
        off, dz = self._fit(scene)
        return {"lid_off_centre_m": round(off, 4), "lid_above_cup_base_m": round(dz, 4),
                "cup_height_m": scene.passive.height,
                "lid_upright": round(scene.upright(scene.active), 3)}  # fmt: skip


TASKS: dict[str, Task] = {t.name: t for t in (CollectCan(), PushBox(), LidCup())}


def get_task(name: str) -> Task:
    if name not in TASKS:
        raise FomtoolError(f"unknown task {name!r}: use one of {', '.join(TASKS)}")
    return TASKS[name]


# ---------------------------------------------------------------------------------------------
# Placing an episode


def _set_pose(model, data, h: ObjectHandle, x: float, y: float, yaw: float) -> None:
    data.qpos[h.qpos : h.qpos + 3] = (x, y, REST_Z)
    data.qpos[h.qpos + 3 : h.qpos + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    data.qvel[h.dof : h.dof + 6] = 0.0


def distractors_for(world: WorldSpec, active: str) -> list[str]:
    """Ids of the world's distractors that may stand beside `active`: other coarse categories."""
    category = world.get(active).category
    return [o.id for o in world.distractors if o.category != category]


def place_episode(
    task: Task,
    arm: Arm,
    world: WorldSpec,
    active: str,
    passive: str,
    rng: np.random.Generator,
    distractors: int = 0,
    similar: int = 0,
    radii: dict[str, float] | None = None,
    beside: int = 0,
) -> dict[str, tuple[float, float, float]]:
    """Arrange one episode: the arm at its ready pose, the active and passive objects where the
    task wants them, `distractors` objects of other coarse categories elsewhere on the table,
    `similar` group mates of the active FO and `beside` objects of other categories 5-40 mm
    beside it, everything else parked. Returns id -> (x, y, yaw)."""
    task.check(world, active, passive)
    mates = [m.id for m in world.mates(active) if m.id != passive][:similar]
    placed = draw_placements(task, world, active, passive, rng, radii or footprints(arm.model),
                             distractors, mates, others_beside=beside)  # fmt: skip
    apply_placements(arm, placed)
    return placed


def draw_placements(
    task: Task,
    world: WorldSpec,
    active: str,
    passive: str,
    rng: np.random.Generator,
    radii: dict[str, float],
    distractors: int = 0,
    beside: list[str] | tuple[str, ...] = (),
    extra_rng: np.random.Generator | None = None,
    others_beside: int = 0,
) -> dict[str, tuple[float, float, float]]:
    """The poses of one episode (pure: no simulation): the active and passive objects where
    the task wants them (drawn from `rng`), `distractors` objects of other coarse categories
    clear of them, the objects `beside` (e.g. group mates) 5-40 mm beside the active one and
    after them `others_beside` more objects of other categories (drawn from `extra_rng`,
    default `rng`: a caller that keeps the task's positions fixed while the rest varies
    passes its own). Returns id -> (x, y, yaw); an object that finds no room is left out."""
    extra_rng = rng if extra_rng is None else extra_rng
    a, p = task.draw_positions(world.get(active), world.get(passive), rng)
    keep_out = [(a[0], a[1], radii[active] + 0.03), (p[0], p[1], radii[passive] + 0.03),
                READY_TCP_KEEP_OUT]  # fmt: skip
    others = distractors_for(world, active)
    chosen = [str(i) for i in extra_rng.choice(
        others, size=min(distractors + others_beside, len(others)), replace=False)]  # fmt: skip
    extra, near = chosen[:distractors], chosen[distractors:]
    # the distractors stand clear of the task's objects
    placed = draw_spots(extra, radii, extra_rng, keep_out=keep_out)
    discs = keep_out[1:] + [(x, y, radii[i]) for i, (x, y, _) in placed.items()]
    # similar FOs right beside the active one, as the paper's setting has them; then others
    for m in [*beside, *near]:
        spot = _spot_beside(a, radii[active], radii[m], discs, extra_rng)
        if spot is not None:
            discs.append((spot[0], spot[1], radii[m]))
            placed[m] = spot
    placed.update({active: tuple(map(float, a)), passive: tuple(map(float, p))})
    return placed


def apply_placements(arm: Arm, placed: dict[str, tuple[float, float, float]]) -> None:
    """Stand the objects of `placed` (id -> (x, y, yaw)) at rest on the table, park and freeze
    the rest, the arm at rest in its ready pose with the gripper open; mj_forward."""
    model, data = arm.model, arm.data
    handles = object_handles(model)
    missing = sorted(set(placed) - set(handles))
    if missing:
        raise FomtoolError(f"object(s) {', '.join(missing)} are not in the simulated scene")
    park_all(model, data)
    for obj_id, pose in placed.items():
        _set_pose(model, data, handles[obj_id], *pose)
    freeze_parked(model, handles, set(placed))
    arm.reset(READY_Q, OPEN_M)
    mujoco.mj_forward(model, data)


_COMPILED: dict[int, tuple] = {}  # id(model) -> (model, compiled contact settings)


def freeze_parked(model: mujoco.MjModel, handles: dict[str, ObjectHandle], live: set[str]) -> None:
    """Objects parked out of view neither collide nor fall (gravity compensated): the world
    holds ~45 objects and their resting contacts on the floor would triple the cost of each
    physics step. Objects in `live` get their compiled contact settings back."""
    key = id(model)
    if key not in _COMPILED:  # the model is held in the entry, so its id stays unique
        _COMPILED[key] = (model, model.geom_contype.copy(), model.geom_conaffinity.copy(),
                          model.body_gravcomp.copy())  # fmt: skip
    _, contype, conaffinity, gravcomp = _COMPILED[key]
    for obj_id, h in handles.items():
        geoms = model.geom_bodyid == h.body
        on = obj_id in live
        model.geom_contype[geoms] = contype[geoms] if on else 0
        model.geom_conaffinity[geoms] = conaffinity[geoms] if on else 0
        model.body_gravcomp[h.body] = gravcomp[h.body] if on else 1.0


def _spot_beside(anchor, r_anchor: float, r: float, discs, rng, tries: int = 300):
    """(x, y, yaw) 5-40 mm beside the anchor object, clear of `discs`, in reach; or None."""
    for _ in range(tries):
        ang = rng.uniform(-math.pi, math.pi)
        dist = r_anchor + r + rng.uniform(0.005, 0.04)
        x, y = anchor[0] + dist * math.cos(ang), anchor[1] + dist * math.sin(ang)
        if 0.15 <= math.hypot(x, y) <= 0.5 and all(
            math.hypot(x - dx, y - dy) >= r + dr + 0.004 for dx, dy, dr in discs
        ):
            return (float(x), float(y), float(rng.uniform(-math.pi, math.pi)))
    return None
