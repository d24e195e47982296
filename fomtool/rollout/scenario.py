"""The paper's evaluation settings (IV-C) as scenes fixed per episode index and seed, and the
outcome of an episode.

- `demo`: the DemoFO alone with the passive object.
- `distractors`: the DemoFO + 2 distractors of other coarse categories.
- `similar`: the DemoFO + its SimilarFOs (up to 2 group mates) right beside it, 5-40 mm apart.
- `reuse`: a SimilarFO is the target (the runner swaps in its own memory; nothing is retrained)
  with the DemoFO right beside it as the confuser.

`scenario_for` is a pure draw: the scene depends on (seed, episode, setting) and the world only,
never on the method, so every policy meets the same scenes (the paper's marked desk positions).
The task's positions come from (seed, episode) alone, so one episode index puts the target and
the passive object on the same spots in every setting and only the confusers change. Footprints
are the world spec's (`ObjectSpec.footprint`, a little wider than the compiled geoms for cups),
so a scene needs no compiled model. `place` stands a scenario in the simulation.

The target FO is the object the arm moves, the task's active FO: the can (Collect_Can), the box
(Push_Box), the lid (Lid_Cup). In Lid_Cup the passive cup is an FO too (`passive_kind == "fo"`):
it is the cup the policy was trained with in every setting (the runner gives it its own memory,
never swapped) and its group mates are never placed, so each setting varies one FO ambiguity in
all three tasks alike; the issue's "the lid on the target cup" reads as the target lid on the
task's cup, and a confuser lid on the cup is a wrong object.

`outcome` applies the task's success check to the target and to every confuser of the target's
category (the look-alikes: "no other can in the basket", "no other box on the pad", "no other lid
on the cup"); a distractor of another category in the goal is reported in `moved_m` but is not by
itself a failure.
"""

from __future__ import annotations

import copy
import zlib
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from fomtool.errors import FomtoolError
from fomtool.sim.arm import Arm
from fomtool.sim.tasks import SETTINGS as COUNTS
from fomtool.sim.tasks import Task, TaskScene, apply_placements, distractors_for, draw_placements
from fomtool.sim.world import WorldSpec

SETTINGS = ("demo", "distractors", "similar", "reuse")
ATTEMPTS = 20  # draws of the confusers before a scene is given up (the task's spots stay)
MOVED_M = 0.01  # an object this far from where it was placed was touched and moved
_TASK_KEY = zlib.crc32(b"task")  # the rng stream of the task's positions, shared by all settings


@dataclass
class Scenario:
    """One episode's scene: which objects stand where, and which of them is the target."""

    task: str
    setting: str
    episode: int
    seed: int
    demo_fo: str  # the FO the policy was trained on (the DemoFO)
    target: str  # the FO to handle this episode: demo_fo, or (reuse) a SimilarFO of it
    passive: str
    confusers: list[str] = field(default_factory=list)  # the other objects on the table
    placements: dict[str, tuple[float, float, float]] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["placements"] = {k: list(v) for k, v in self.placements.items()}
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Scenario:
        try:
            s = cls(str(d["task"]), str(d["setting"]), int(d["episode"]), int(d["seed"]),
                    str(d["demo_fo"]), str(d["target"]), str(d["passive"]),
                    [str(c) for c in d["confusers"]],
                    {str(k): _pose(v) for k, v in d["placements"].items()})  # fmt: skip
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise FomtoolError(f"malformed scenario ({type(e).__name__}: {e})") from None
        _check_setting(s.setting)
        return s

    @classmethod
    def of_demonstration(cls, meta: dict[str, Any], episode: int = 0) -> Scenario:
        """The scene a simulated demonstration was recorded in (its metadata's task, FOs and
        placements), as the `demo` setting's episode `episode`: to roll a policy out on
        the scenes it trained on, or to replay the demonstration."""
        if "placements" not in meta:
            raise FomtoolError("the recording has no placements: only a simulated "
                               "demonstration's scene can be stood again")  # fmt: skip
        active, passive = str(meta["active"]), str(meta["passive"])
        placed = {str(k): _pose(v) for k, v in meta["placements"].items()}
        return cls(str(meta["task"]), "demo", episode, 0, active, active, passive,
                   [k for k in placed if k not in (active, passive)], placed)  # fmt: skip


def _pose(v: Any) -> tuple[float, float, float]:
    x, y, yaw = (float(c) for c in v)
    return x, y, yaw


def _check_setting(setting: str) -> None:
    if setting not in SETTINGS:
        raise FomtoolError(f"unknown setting {setting!r}: use one of {', '.join(SETTINGS)}")


def reuse_targets(task: Task, world: WorldSpec, demo_fo: str, passive: str) -> list[str]:
    """The SimilarFOs a policy trained on `demo_fo` can be reused for: its group mates of the
    task's active category (never the passive object)."""
    return [m.id for m in world.mates(demo_fo)
            if m.id != passive and m.category == task.active_category]  # fmt: skip


def scenario_for(
    task: Task,
    world: WorldSpec,
    demo_fo: str,
    passive: str,
    setting: str,
    episode: int,
    seed: int,
    reuse_target: str | None = None,
) -> Scenario:
    """The scene of episode `episode` (0, 1, ...) of `setting` under `seed`: a pure function of
    (seed, episode, setting) and the world. `reuse_target` picks the SimilarFO of the reuse
    setting (default: the DemoFO's first group mate)."""
    _check_setting(setting)
    task.check(world, demo_fo, passive)
    if episode < 0 or seed < 0:
        raise FomtoolError(f"episode and seed must be 0 or more (got {episode}, {seed})")
    mates = reuse_targets(task, world, demo_fo, passive)
    if setting != "reuse":
        if reuse_target is not None:
            raise FomtoolError(f"a reuse target only applies to the reuse setting, not {setting!r}")
        target, distractors = demo_fo, COUNTS[setting][0]
        beside = mates[: COUNTS[setting][1]]
    else:
        if not mates:
            raise FomtoolError(f"{demo_fo!r} has no SimilarFO (group mate) to reuse its policy for")
        target = mates[0] if reuse_target is None else reuse_target
        if target not in mates:
            raise FomtoolError(f"{target!r} is not a SimilarFO (group mate) of {demo_fo!r}; "
                               f"reuse it for one of: {', '.join(mates)}")  # fmt: skip
        distractors, beside = 0, [demo_fo]
    want = min(distractors, len(distractors_for(world, target))) + len(beside)
    radii = {o.id: o.footprint for o in world.objects}
    extra_rng = np.random.default_rng([seed, episode, zlib.crc32(setting.encode())])
    for _ in range(ATTEMPTS):
        # the task's spots from (seed, episode) alone: the same in every setting and attempt
        rng = np.random.default_rng([seed, episode, _TASK_KEY])
        placed = draw_placements(task, world, target, passive, rng, radii, distractors, beside,
                                 extra_rng)  # fmt: skip
        confusers = [i for i in placed if i not in (target, passive)]
        if len(confusers) == want:
            return Scenario(task.name, setting, episode, seed, demo_fo, target, passive,
                            confusers, placed)  # fmt: skip
    raise FomtoolError(f"no room for the {setting} setting's objects around {target!r} in "
                       f"episode {episode} (seed {seed}): try another seed")  # fmt: skip


def place(scenario: Scenario, arm: Arm) -> None:
    """Stand the scenario's objects in the simulation, park the rest, the arm at rest in its
    ready pose with the gripper open."""
    apply_placements(arm, scenario.placements)


def _as_active(scene: TaskScene, obj_id: str) -> TaskScene:
    """The same scene with another object in the active role (the check on a wrong FO)."""
    other = copy.copy(scene)
    other.active = scene.world.get(obj_id)
    return other


def outcome(task: Task, scene: TaskScene, scenario: Scenario, timed_out: bool) -> dict[str, Any]:
    """{"success", "reason", ...ground truth} of the episode as it stands now. `scene` is the
    TaskScene of (scenario.target, scenario.passive). `timed_out`: the episode's time ran out
    before it was over (a failure whatever the objects show). Reasons, first that applies:
    "wrong_object" (a look-alike of the target passes the task's check), "success",
    "timeout", "target_held" (still in the gripper), "target_not_in_goal"."""
    got = (task.name, scene.active.id, scene.passive.id)
    if got != (scenario.task, scenario.target, scenario.passive):
        raise FomtoolError(
            f"the scene ({task.name}: {scene.active.id} -> {scene.passive.id}) is not the "
            f"scenario's ({scenario.task}: {scenario.target} -> {scenario.passive})"
        )
    in_goal = task.success(scene)
    category = scene.active.category
    wrong = [c for c in scenario.confusers if scene.world.get(c).category == category
             and task.success(_as_active(scene, c))]  # fmt: skip
    moved = {i: round(float(np.linalg.norm(scene.position(i)[:2] - np.array(p[:2]))), 4)
             for i, p in scenario.placements.items()}  # fmt: skip
    if wrong:
        reason = "wrong_object"
    elif in_goal and not timed_out:
        reason = "success"
    elif timed_out:
        reason = "timeout"
    elif scene.held(scene.active):
        reason = "target_held"
    else:
        reason = "target_not_in_goal"
    return {
        "success": reason == "success",
        "reason": reason,
        "target": scenario.target,
        "target_in_goal": bool(in_goal),
        "wrong_in_goal": wrong,
        "confusers_moved": [c for c in scenario.confusers if moved[c] > MOVED_M],
        "moved_m": moved,
        **task.describe(scene),
    }
