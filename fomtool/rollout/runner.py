"""`fomtool rollout`: a trained policy drives the simulated PiPER (or a real one), episode by
episode, each recorded to MCAP in the demonstration schema.

Every 10 Hz tick: the follower's state and both cameras' newest frames; the policy API
(`fomtool.policies.inference.Policy`) runs the segmenter with the FO memories on both views
(a lost FO keeps its last detection for `--hold` ticks, then the whole frame is searched
again), FSAE and the policy (DP replans a chunk when its 16 executed actions run out, ACT
executes its temporally ensembled action); the action becomes five 50 Hz commands
(`interpolate.py`) sent through `PiperDriver`, whose safety caps apply (limits, 0.05 rad per
command from the measured position, the watchdog). The same loop serves both robots; what
differs is the clock:

- `--robot sim`: simulated time. Each command steps the simulation 20 ms (physics, the
  follower's 200 Hz feedback) and waits until the driver has received every frame, so the
  recording's timeline is simulated time and the policy's thinking takes none of it. With
  `--paced` the loop is also held to the wall clock, as on a real arm: ticks that start late
  are overruns, a tick a whole period late is skipped, and each tick's commands keep 20 ms
  wall-clock slots from the moment its action is ready (the simulation stands still in
  between, so this measures the loop, not a world moving on).
- `--robot piper`: the wall clock (`record.WallClock`); a tick or command that starts late is
  counted as an overrun and the lateness of the 50 Hz commands is reported.

An episode ends when the task's check holds (simulation), when its time limit runs out (a
failure), or on Ctrl-C / SIGTERM: the arm is stopped where it is (held at its measured
position), the episode file is finished and readable, and the run exits 130 / 143. After any
other ending the arm returns to its initial pose. Output: `rollouts/<task>/<policy>/<setting>/`
(`<policy>-oracle` with `--masks oracle`): `episode_NNNNNN.mcap` and `summary.json`.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fomtool import __version__
from fomtool.data.episodes import (
    RATE_HZ,
    EpisodeWriter,
    episode_paths,
    read_episode,
    read_episode_meta,
)
from fomtool.data.images import write_image
from fomtool.device import resolve_device
from fomtool.errors import FomtoolError
from fomtool.policies.factory import get_policy, policy_names
from fomtool.policies.run import find_run, trained_fos
from fomtool.progress import bar
from fomtool.robots.controls import Controls
from fomtool.robots.interpolate import COMMAND_HZ
from fomtool.robots.loop import PERIOD_S
from fomtool.robots.open import open_robot
from fomtool.robots.piper.driver import MAX_LEAD_RAD
from fomtool.robots.robot import ROBOTS, Robot
from fomtool.rollout.episode import (
    EXTRA_SCHEMAS,
    EpisodeResult,
    OperatorScene,
    SimScene,
    run_episode,
)
from fomtool.workspace import (
    Workspace,
    atomic_write_json,
    check_writable,
    now_iso,
    read_json,
    remove_path,
)

MASKS = ("segmenter", "oracle")
# Time limits per task (simulated s): about twice a scripted demonstration at the driver's
# capped speed; a policy that has not finished by then has failed.
TIME_LIMIT_S = {"Collect_Can": 40.0, "Push_Box": 40.0, "Lid_Cup": 45.0}
HOLD_TICKS = 3
# what a rollout summary written before the runner had them ran with: no action offset, and
# the driver's step cap measured from the arm (no lead cap: fomtool/robots/piper/driver.py)
BEFORE_RUNNER = {"action_offset": 0, "max_lead_rad": None}
# and a Diffusion Policy's sampler before 2026-12-24 (diffusers' DDIMScheduler: its 35 steps
# entered the schedule at t = 68, modeling_diffusion.ddim_timesteps); ACT samples nothing
BEFORE_SAMPLER = "diffusers-ddim"

@dataclass
class RolloutOptions:
    policy: str
    task: str
    run: str | None = None  # default: the latest run
    robot: str = "sim"
    setting: str = "demo"
    active: str | None = None  # the target (reuse: the SimilarFO); default the DemoFO
    passive: str | None = None  # default: the demonstrations' passive object
    episodes: int = 10
    seed: int = 0
    masks: str = "segmenter"
    time_limit_s: float | None = None  # default TIME_LIMIT_S[task]
    hold_ticks: int = HOLD_TICKS
    resume: bool = False
    paced: bool = False  # simulation: hold the loop to the wall clock
    device: str = "cpu"
    threads: int = 0
    action_steps: int | None = None  # actions executed per chunk; None: the run's own
    ensemble_coeff: float | None = None  # ACT's temporal ensemble weights; None: the run's
    step: int | None = None  # roll out the run's checkpoint of this step; None: last.pt


# ---------------------------------------------------------------------------------------------
# Inputs: the run, the FOs, the memories


def _fo_handle(ws: Workspace, fo: str, world: Any) -> Any:
    """What dp-s2 needs of an FO without a memory: its id and category phrase."""
    phrase = ws.load_card(fo).phrase if ws.card_path(fo).exists() else ""
    if not phrase and world is not None:
        phrase = getattr(world.get(fo), "phrase", "")
    if not phrase:
        raise FomtoolError(f"FO {fo!r} has no card and no category phrase for the text prompt")
    return types.SimpleNamespace(fo_id=fo, phrase=phrase)


def output_dir(ws: Workspace, task: str, policy: str, masks: str, setting: str) -> Path:
    return ws.rollout_dir(task, f"{policy}-oracle" if masks == "oracle" else policy, setting)


def _prepare(ws: Workspace, opts: RolloutOptions) -> dict[str, Any]:
    """Every check that needs no model, cheapest first; returns what the run needs."""
    from fomtool.rollout.scenario import SETTINGS
    from fomtool.sim.tasks import get_task

    task = get_task(opts.task)
    spec = get_policy(opts.policy)
    if opts.setting not in SETTINGS:
        raise FomtoolError(f"unknown setting {opts.setting!r}: use one of {', '.join(SETTINGS)}")
    if opts.robot not in ROBOTS:
        raise FomtoolError(f"unknown robot {opts.robot!r}: use one of {', '.join(ROBOTS)}")
    if opts.masks not in MASKS:
        raise FomtoolError(f"unknown --masks {opts.masks!r}: use one of {', '.join(MASKS)}")
    vision = spec.vision
    if opts.masks == "oracle" and (opts.robot != "sim" or not vision.fsae):
        raise FomtoolError("--masks oracle feeds FSAE the simulator's masks: it needs --robot "
                           f"sim and an FSAE policy ({policy_names(lambda p: p.vision.fsae)}), "
                           f"not {opts.robot} {opts.policy}")  # fmt: skip
    if opts.setting == "reuse" and not vision.told_fos:
        raise FomtoolError(f"{opts.policy} sees the whole scene and cannot be told which FO to "
                           "handle: the reuse setting needs "
                           f"{policy_names(lambda p: p.vision.told_fos, ' or ')}")  # fmt: skip
    if opts.episodes < 1:
        raise FomtoolError("--episodes must be at least 1")
    if opts.hold_ticks < 0:
        raise FomtoolError("--hold must be 0 or more ticks")
    limit = opts.time_limit_s if opts.time_limit_s is not None else TIME_LIMIT_S[task.name]
    if not (math.isfinite(limit) and limit > 0):
        raise FomtoolError(f"--time-limit {limit}: give a positive number of seconds")
    world = None
    if opts.robot == "sim":
        from fomtool.sim.world import load_spec

        world = load_spec(ws)
        for fo in (opts.active, opts.passive):
            if fo is not None and fo not in {o.id for o in world.objects}:
                raise FomtoolError(f"FO {fo!r} is not in the simulated world")
        if opts.active is not None and opts.setting != "reuse":
            task.check(world, opts.active, opts.passive or _default_passive(task, world))
    resolve_device(opts.device)
    run = find_run(ws, opts.task, opts.policy, opts.run)
    checkpoint = run.last
    if opts.step is not None:  # a point of the training curve: success against steps
        checkpoint = run.step_file(opts.step)
        if not checkpoint.is_file():
            have = ", ".join(str(int(p.stem.removeprefix("step_"))) for p in run.saved_steps())
            raise FomtoolError(f"--step {opts.step}: {run.folder} has no checkpoint of that step "
                               f"(it has {have or 'none'}; train --checkpoint-every sets them)")
    # before the segmenter and the policy load: a folder that cannot be written fails now
    check_writable(output_dir(ws, opts.task, opts.policy, opts.masks, opts.setting),
                   "rollouts folder")  # fmt: skip
    return {"task": task, "vision": vision, "world": world, "run_dir": run.folder,
            "checkpoint": checkpoint, "time_limit_s": float(limit)}  # fmt: skip


def _default_passive(task: Any, world: Any) -> str:
    return next(o.id for o in world.objects if o.category == task.passive_category)


def _fos(ws: Workspace, opts: RolloutOptions, p: dict[str, Any], meta: dict[str, Any]
         ) -> tuple[tuple[str, str, str], list[Any]]:  # fmt: skip
    """((DemoFO, target, passive), the scenarios of every episode): the FOs the run was
    trained on (its policy.json), those --active / --passive name instead, the setting's
    target; in simulation the scenes first, so a setting that cannot be placed fails now."""
    from fomtool.rollout.scenario import scenario_for

    task, world = p["task"], p["world"]
    demo_active, demo_passive = trained_fos(meta)
    passive = opts.passive or demo_passive
    if opts.setting == "reuse":
        demo_fo, reuse_target = demo_active, opts.active
    else:
        demo_fo, reuse_target = opts.active or demo_active, None
    if demo_fo is None or passive is None:
        raise FomtoolError(f"{p['run_dir']} was trained by an older fomtool: its policy.json "
                           "does not name the FOs it was trained on; name them with --active "
                           "and --passive (or train it again)")  # fmt: skip
    if world is not None:
        scenarios = [scenario_for(task, world, demo_fo, passive, opts.setting, i, opts.seed,
                                  reuse_target) for i in range(opts.episodes)]  # fmt: skip
        return (demo_fo, scenarios[0].target, passive), scenarios
    target = reuse_target or demo_fo
    if opts.setting == "reuse" and reuse_target is None:
        raise FomtoolError("--setting reuse on the real arm: name the SimilarFO with --active")
    for role, fo in (("active", target), ("passive", passive)):
        if ws.card_path(fo).exists():
            card = ws.load_card(fo)
            want = task.active_category if role == "active" else task.passive_category
            if card.category != want:
                raise FomtoolError(f"{task.name} needs a {want} as the {role} object, but "
                                   f"{fo!r} is a {card.category}")  # fmt: skip
    return (demo_fo, target, passive), []


def _load_policy(ws: Workspace, opts: RolloutOptions, p: dict[str, Any], segmenter: Any) -> Any:
    """The trained policy (and the workspace's segmenter where it reads one)."""
    from fomtool.policies.inference import Policy

    if opts.threads:
        import torch

        torch.set_num_threads(opts.threads)
    if segmenter is None and p["vision"].segmenter:
        from fomtool.seg.sam3 import Segmenter

        segmenter = Segmenter.from_settings(ws.settings["segmenter"])
    return Policy.load(ws, p["checkpoint"], segmenter if p["vision"].segmenter else None,
                       opts.device)  # fmt: skip


def set_action_steps(policy: Any, k: int | None) -> int:
    """How the model runs its chunks (`--action-steps`): DP executes k of its horizon's
    actions before it replans (1 to the horizon less the action offset); ACT predicts a chunk
    at every tick and ensembles them (0) or executes k of each chunk (1 to its chunk size
    less the offset). None keeps the run's. Returns the value in force."""
    cfg = policy.model.config
    horizon = int(getattr(cfg, "horizon", getattr(cfg, "chunk_size", 0))) - cfg.action_offset
    low = 0 if hasattr(cfg, "chunk_size") else 1
    if k is not None:
        if not low <= k <= horizon:
            what = "0 (temporal ensembling) or 1" if low == 0 else "1"
            raise FomtoolError(f"--action-steps {k}: this run takes {what} to {horizon}")
        cfg.n_action_steps = k
        policy.model.reset()
    return int(cfg.n_action_steps)


# the ensemble's weights exp(-m i) over ACT's 29 overlapping chunks stay finite and distinct
ENSEMBLE_COEFF_RANGE = (-1.0, 1.0)


def set_ensemble_coeff(policy: Any, m: float | None) -> float | None:
    """ACT's temporal ensemble (`--ensemble-coeff`): the chunk i ticks younger than the oldest
    one still overlapping weighs exp(-m i), so m > 0 leans on the older chunks (the paper's and
    LeRobot's 0.01: nearly alike) and m < 0 on the newer. None keeps the run's. Returns the value
    in force; None where the run ensembles nothing (DP, or ACT executing its chunks)."""
    cfg = policy.model.config
    ensembles = hasattr(cfg, "temporal_ensemble_coeff") and cfg.n_action_steps == 0
    if m is not None:
        if not ensembles:
            raise FomtoolError(f"--ensemble-coeff {m:g}: only ACT's temporal ensemble "
                               "(--action-steps 0) has one")  # fmt: skip
        low, high = ENSEMBLE_COEFF_RANGE
        if not low <= m <= high:
            raise FomtoolError(f"--ensemble-coeff {m:g}: must be between {low:g} and {high:g}")
        cfg.temporal_ensemble_coeff = float(m)
        policy.model.reset()
    return float(cfg.temporal_ensemble_coeff) if ensembles else None


def _tell_fos(ws: Workspace, policy: Any, p: dict[str, Any], fos: tuple[str, str],
              oracle: bool, hold_ticks: int) -> None:  # fmt: skip
    """Give the policy this rollout's FOs (target, passive): their memories (the target's own:
    nothing retrained), or their category phrases; and the detection hold."""
    from fomtool.memory import bank
    from fomtool.policies.inference import DetectionHold

    vision = p["vision"]
    if vision.memories and not oracle:
        policy.set_fos(*(bank.load(ws, fo, policy.seg) for fo in fos))
    elif vision.phrases:
        policy.set_fos(*(bank.load(ws, fo, policy.seg) if bank.exists(ws, fo)
                         else _fo_handle(ws, fo, p["world"]) for fo in fos))  # fmt: skip
    if vision.segmenter:
        policy.hold = DetectionHold(hold_ticks)


def run_rollouts(
    ws: Workspace,
    opts: RolloutOptions,
    segmenter: Any = None,
    keys: bool | None = None,
    arm: Robot | None = None,
    scenes: list[Any] | None = None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Run `opts.episodes` episodes; returns (summary, one row per episode). The summary is
    also `rollouts/<task>/<policy>/<setting>/summary.json`, rewritten after every episode.
    `arm`: an unconnected robot to use instead of the one `opts.robot` names. `scenes`
    (simulation, the demo setting): the scenarios of the episodes instead of the setting's
    draws, one per episode, each with the run's FOs (a diagnostic's: the scenes of the
    demonstrations it trained on, `Scenario.of_demonstration`)."""
    p = _prepare(ws, opts)
    policy = _load_policy(ws, opts, p, segmenter)
    action_steps = set_action_steps(policy, opts.action_steps)
    ensemble_coeff = set_ensemble_coeff(policy, opts.ensemble_coeff)
    (demo_fo, target, passive), scenarios = _fos(ws, opts, p, policy.meta)
    if scenes is not None:
        wrong = [s.episode for s in scenes if (s.target, s.passive) != (target, passive)]
        if opts.setting != "demo" or len(scenes) != opts.episodes or wrong:
            raise FomtoolError(f"scenes for the demo setting, {opts.episodes} of them, with "
                               f"{target} and {passive}")  # fmt: skip
        scenarios = scenes
    oracle = opts.masks == "oracle"
    _tell_fos(ws, policy, p, (target, passive), oracle, opts.hold_ticks)
    labels = dict(zip(policy.fo_ids, (("active", target), ("passive", passive)), strict=True))
    folder = output_dir(ws, opts.task, opts.policy, opts.masks, opts.setting)
    summary = _start_summary(folder, opts, p["run_dir"], (demo_fo, target, passive),
                             p["time_limit_s"], opts.masks if p["vision"].fsae else None,
                             action_steps, policy.model.config.action_offset,
                             getattr(policy.model, "sampler", None), ensemble_coeff)  # fmt: skip
    arm = arm or open_robot(ws, opts.robot, drive=True, paced=opts.paced, segmented=oracle)
    keys = os.isatty(0) if keys is None else keys
    wall0 = time.monotonic()
    rows: list[dict[str, Any]] = []
    lags: list[float] = []
    timing: dict[str, list[float]] = {}
    done = {e["index"] for e in summary["episodes"]}
    try:
        arm.connect()
        with Controls(keys=False) as controls, bar(f"rollout {opts.policy} {opts.setting}",
                                             total=opts.episodes) as b:  # fmt: skip
            b.advance(len(done))
            for i in (i for i in range(opts.episodes) if i not in done):
                scene = (SimScene(arm, p["task"], scenarios[i]) if arm.simulated
                         else OperatorScene(p["task"], target, passive, keys))  # fmt: skip
                res, row = _one_episode(arm, policy, scene, folder, i, opts, summary,
                                        (p["time_limit_s"], controls, oracle, labels))
                lags += res.command_lags
                for key, v in res.timing.items():
                    timing.setdefault(key, []).extend(v)
                if res.stop:
                    summary["stopped_by"] = res.end_reason
                    atomic_write_json(folder / "summary.json", summary)
                    break
                rows.append(row)
                summary["episodes"].append(row)
                _totals(summary)
                atomic_write_json(folder / "summary.json", summary)
                write_image(folder / f"episode_{i:06d}.png",  # for a person to look at
                            read_episode(folder / row["file"]).strip())  # fmt: skip
                b.advance(1, ok=f"{summary['successes']}/{summary['n']}")
    finally:
        arm.disconnect()
    summary["wall_s"] = round(time.monotonic() - wall0, 2)
    summary["complete"] = summary["n"] >= opts.episodes and not summary.get("stopped_by")
    summary["timing_ms"] = {k: round(float(np.mean(v)) * 1000, 2) for k, v in timing.items() if v}
    if lags:
        summary["command_lag_ms"] = {"mean": round(float(np.mean(lags)) * 1000, 3),
                                     "max": round(float(np.max(lags)) * 1000, 3)}  # fmt: skip
    atomic_write_json(folder / "summary.json", summary)
    return summary, rows


def _start_summary(folder: Path, opts: RolloutOptions, run_dir: Path,
                   fos: tuple[str, str, str], limit: float, masks: str | None,
                   action_steps: int | None = None, action_offset: int = 1,
                   sampler: str | None = None,
                   ensemble_coeff: float | None = None) -> dict[str, Any]:  # fmt: skip
    """A fresh summary, or (--resume) the earlier one, whose settings must match. `masks`:
    where FSAE's masks come from (None: a policy without FSAE), as train's summary says;
    `action_steps`: the actions executed per chunk, and `step` the checkpoint's (None:
    last.pt); a summary written before they were recorded has neither, and is continued as
    it was. One written before the runner's action offset and joint lead cap (RUNNER) was
    made by a runner without them (BEFORE_RUNNER), and is not continued by this one; nor is
    a Diffusion Policy's written before its sampler was recorded (BEFORE_SAMPLER). `sampler`:
    how the policy draws its chunks (None: it draws none); `ensemble_coeff`: ACT's temporal
    ensemble's (None: no ensemble), which a summary written before it was recorded ran at the
    run's own."""
    demo_fo, target, passive = fos
    base = {"task": opts.task, "policy": opts.policy, "run": run_dir.name,
            "setting": opts.setting, "masks": masks, "demo_fo": demo_fo,
            "target": target, "passive": passive, "seed": opts.seed, "robot": opts.robot,
            "time_limit_s": limit, "hold_ticks": opts.hold_ticks,
            "action_steps": action_steps, "step": opts.step,
            "action_offset": action_offset, "max_lead_rad": MAX_LEAD_RAD,
            "sampler": sampler, "ensemble_coeff": ensemble_coeff}  # fmt: skip
    path = folder / "summary.json"
    existing = folder.is_dir() and (path.exists() or episode_paths(folder))
    if existing and not opts.resume:
        raise FomtoolError(f"{folder} holds an earlier rollout: continue it with --resume or "
                           "move it away")  # fmt: skip
    if not existing:
        return {**base, "episodes": [], "successes": 0, "n": 0, "stopped_by": None}
    old = read_json(path, "rollout summary") if path.exists() else {"episodes": []}
    old = {**BEFORE_RUNNER, "sampler": BEFORE_SAMPLER if sampler else None, **old}
    changed = [k for k, v in base.items() if k in old and old[k] != v]
    if changed:
        raise FomtoolError(f"--resume continues {folder} with its own settings; "
                           f"{', '.join(changed)} differ")  # fmt: skip
    episodes = list(old.get("episodes", []))
    listed = {e["file"] for e in episodes}
    unlisted = []  # files of this stage's that the summary does not count
    for f in episode_paths(folder):
        if f.name in listed:
            continue
        end = read_episode_meta(f) if not f.name.endswith(".partial") else None
        if end and end.get("complete") and not str(end.get("end_reason", "")).startswith("signal"):
            # finished, but killed before the summary counted it: counted now, not run again
            episodes.append(episode_row(int(end.get("episode", -1)), f.name, end))
        else:
            unlisted.append(f)  # unfinished, or stopped by a signal: run again
    beyond = sorted(e["index"] for e in episodes if e["index"] >= opts.episodes)
    if beyond:
        raise FomtoolError(
            f"{folder} holds {len(episodes)} finished episodes, {len(beyond)} of them beyond "
            f"--episodes {opts.episodes} (episode_{beyond[0]:06d} on): resume with --episodes "
            f"{max(beyond) + 1} to keep them, or move the folder away to start again"
        )
    for f in unlisted:
        remove_path(f)
    summary = {**base, "episodes": sorted(episodes, key=lambda e: e["index"]), "stopped_by": None}
    _totals(summary)
    return summary


def episode_row(index: int, file: str, end: dict[str, Any]) -> dict[str, Any]:
    """The summary's row of a finished episode, from the end metadata of its file."""
    result = end.get("outcome") or {}
    row = {"index": index, "success": bool(end.get("success")), "reason": end.get("reason"),
           "seconds": end.get("duration_s"), "ticks": end.get("ticks"), "file": file,
           "overruns": end.get("overruns", 0), "skipped_ticks": end.get("skipped_ticks", 0),
           "wall_s": end.get("wall_s")}  # fmt: skip
    if "moved_m" in result:  # simulation: what the arm moved, for the report's failure table
        row["target_moved_m"] = result["moved_m"].get(result["target"])
        row["confusers_moved"] = list(result["confusers_moved"])
    return row


def _totals(summary: dict[str, Any]) -> None:
    eps = summary["episodes"]
    summary["successes"] = sum(1 for e in eps if e["success"])
    summary["n"] = len(eps)
    summary["overruns"] = sum(e.get("overruns", 0) for e in eps)  # paced / real arm only
    summary["skipped_ticks"] = sum(e.get("skipped_ticks", 0) for e in eps)


def _one_episode(arm: Robot, policy: Any, scene: Any, folder: Path, index: int,
                 opts: RolloutOptions, summary: dict[str, Any], how: tuple
                 ) -> tuple[EpisodeResult, dict[str, Any]]:  # fmt: skip
    limit, controls, oracle, labels = how
    scene_meta = scene.set()
    extra = {**arm.begin(), **scene_meta}
    policy.reset()
    target, passive = summary["target"], summary["passive"]
    meta = {
        "task": opts.task, "active": target, "passive": passive, "setting": opts.setting,
        "demo_fo": summary["demo_fo"], "policy": opts.policy, "run": summary["run"],
        "masks": summary["masks"], "robot": arm.name, "camera_names": list(arm.cameras),
        "cameras": {n: c.info for n, c in arm.cameras.items()}, "rate_hz": RATE_HZ,
        "command_hz": COMMAND_HZ, "seed": opts.seed, "episode": index,
        "time_limit_s": limit, "hold_ticks": opts.hold_ticks, "paced": arm.clock.paced,
        "fomtool_version": __version__, "started": now_iso(), "kind": "rollout", **extra,
    }  # fmt: skip
    path = folder / f"episode_{index:06d}.mcap"
    folder.mkdir(parents=True, exist_ok=True)
    writer = EpisodeWriter(path, meta, list(arm.cameras), extra=EXTRA_SCHEMAS)
    wall0 = time.monotonic()
    detections = {}
    with bar(f"{opts.task} episode {index}", total=round(limit * RATE_HZ)) as b:
        try:
            res = run_episode(arm, policy, writer, limit, controls, scene,
                              (target, passive) if oracle else None, labels,
                              on_tick=lambda k: b.advance())  # fmt: skip
        except BaseException as e:
            if isinstance(e, KeyboardInterrupt):  # a second Ctrl-C: stop the arm, keep the file
                with contextlib.suppress(Exception):
                    arm.quick_stop()
            reason = "interrupted" if isinstance(e, KeyboardInterrupt) else f"error: {e}"
            with contextlib.suppress(Exception):
                writer.finish({"complete": False, "end_reason": reason, "finished": now_iso()})
            raise
    if policy.hold is not None:
        detections = dict(policy.hold.counts)
    result = res.end["outcome"]
    end = {
        "complete": True, "end_reason": res.end_reason, "ticks": res.ticks,
        "duration_s": round(res.span_ticks * PERIOD_S, 3), "overruns": res.overruns,
        "skipped_ticks": res.skipped,
        "can_frames": res.can_frames, "wall_s": round(time.monotonic() - wall0, 3),
        "finished": now_iso(), "success": result["success"], "reason": result["reason"],
        "outcome": result, "detections": detections,
        **{k: v for k, v in res.end.items() if k != "outcome"},
    }  # fmt: skip
    final = writer.finish(end)
    return res, episode_row(index, final.name, end)
