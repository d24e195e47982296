"""Where the gripper closed in each rollout episode, against the demonstrations: the grasp
that decides a Collect_Can or Lid_Cup episode, from the recordings alone.

Per episode: how often the gripper closed (past `--closing` m: the simulated PiPER opens
to 70 mm, a can stops its fingers at 50-58 mm, a lid at 60-64 mm, so the thresholds are the
task's unless given), and for the first closing the time, the horizontal distance from the
flange to the target's placement then, the flange's speed then (the scripted demonstrator
closes at a standstill: a policy that closes on the move closes before it has arrived), and
how far the fingers closed in the next second: stopped by an object (`grasped`, at least
`--held` m open) or not (`missed`, closed on nothing); `never` when it never closed;
`any_grasped` when any closing held something; the TCP's horizontal distance from the target
at the first closing (`tcp_distance_m`) and its height (`tcp_height_m`, m above the table
top: the demonstrator closes at the object's grasp height), and where a rollout recorded its
chunks, each chunk replanned up to then (`plans`: the tick it planned to close at, and the
TCP's distance from the target there). The demonstrations of the same task give the
reference (the scripted demonstrator closes once and always grasps). A policy that closes at
the demonstrator's time a few centimetres off misses by positioning error; one that misses
and never opens again stalls in a state no demonstration shows (a closed, empty gripper).
`--against FILE` (the `--json` of `demonstrator_on_rollout_scenes.py` on the same settings and
seed) sets each episode's first closing beside the scripted demonstrator's on the same scene
(`demonstrator_t_s`) and summarises the two times (`against_demonstrator`: the median of the
policy's less the demonstrator's, and their correlation: near 0 when the policy closes by
the clock rather than when it has arrived).

    .venv/bin/python bench/diagnostics/rollout_grasps.py -w WS \\
        rollouts/Collect_Can/act-oracle/similar \\
        [more folders] [--demos 20] [--against DEMONSTRATOR.json] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

from fomtool.data.episodes import read_episode  # noqa: E402
from fomtool.data.episodes.reader import read_mcap  # noqa: E402
from fomtool.sim.arm import piper_tcp  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402

# (closing, held) in m per task: closing sits between the open gripper (70 mm) and the
# widest object of the task, held below the narrowest (SYN-30's sizes in sim/world.py)
THRESHOLDS_M = {"Collect_Can": (0.060, 0.045), "Lid_Cup": (0.066, 0.055)}


def thresholds(task: str, closing: float | None, held: float | None) -> tuple[float, float]:
    """The (closing, held) thresholds: those given, the rest the task's."""
    if task not in THRESHOLDS_M and None in (closing, held):
        raise ValueError(f"{task} has no grasp thresholds: give --closing and --held")
    default = THRESHOLDS_M.get(task, (closing, held))
    return (default[0] if closing is None else closing, default[1] if held is None else held)


def grasp_events(gripper: np.ndarray, distance: np.ndarray, rate_hz: float, closing: float,
                 held: float, speed: np.ndarray | None = None) -> dict[str, object]:  # fmt: skip
    """The closings of one gripper trace (m per tick) with the flange's horizontal distance
    to the target (m per tick) and, where given, its speed (m/s per tick)."""
    closed = gripper < closing
    starts = np.flatnonzero(closed & ~np.r_[False, closed[:-1]])  # each time it closes
    row: dict[str, object] = {"closest_m": round(float(distance.min()), 4),
                              "closings": len(starts)}  # fmt: skip
    if not len(starts):
        return {**row, "grasp": "never", "any_grasped": False}
    second = max(1, round(rate_hz))
    widths = [float(gripper[k: k + second].min()) for k in starts]
    k = int(starts[0])
    return {**row, "grasp": "grasped" if widths[0] >= held else "missed",
            "any_grasped": any(w >= held for w in widths), "t_s": round(k / rate_hz, 2),
            "distance_m": round(float(distance[k]), 4), "width_m": round(widths[0], 4),
            **({} if speed is None else {"speed_m_s": round(float(speed[k]), 4)})}  # fmt: skip


def planned_closings(path: Path, target_xy: np.ndarray, until_tick: int, closing: float,
                     offset: int) -> list[dict[str, object]]:  # fmt: skip
    """A rollout's chunks replanned up to `until_tick` (/policy/chunk; a recording without
    them has none): the tick each planned to close at (its first action under `closing`
    m; None when it does not) and the TCP's horizontal distance from the target there (at its
    last action when it does not close). `offset`: the run's action offset (the chunk's
    first recorded action is for tick + offset)."""
    rec = read_mcap(path)
    plans = []
    for msg in rec.messages.get("/policy/chunk", []):
        chunk = json.loads(msg.data)
        if not chunk.get("replanned") or not chunk["actions"] or chunk["tick"] > until_tick:
            continue
        actions = np.asarray(chunk["actions"])
        shut = np.flatnonzero(actions[:, 6] < closing)
        i = int(shut[0]) if len(shut) else len(actions) - 1
        gap = np.linalg.norm(piper_tcp(actions[i, :6])[:2] - target_xy)
        plans.append({"tick": chunk["tick"],
                      "closes_at_tick": chunk["tick"] + offset + i if len(shut) else None,
                      "tcp_distance_m": round(float(gap), 4)})  # fmt: skip
    return plans


def grasp(path: Path, closing: float, held: float, offset: int = 0) -> dict[str, object]:
    """The grasp of one recording (a demonstration or a rollout episode: both name the
    object they handle `active` and record where everything was placed): `grasp_events` of
    the flange, the TCP's horizontal distance from the target at the first closing
    (`tcp_distance_m`: the demonstrator's is a few mm), and a rollout's chunks planned up to
    then (`planned_closings`)."""
    ep = read_episode(path)
    target = np.asarray(ep.meta["placements"][ep.meta["active"]][:2])
    g = np.array([s.gripper_m for s in ep])
    xyz = np.array([s.end_pose[:3] for s in ep])
    dist = np.hypot(xyz[:, 0] - target[0], xyz[:, 1] - target[1])
    rate = float(ep.meta.get("rate_hz", 10.0))
    # the speed over the tick that ends at each sample (0 at the first)
    speed = np.r_[0.0, np.linalg.norm(np.diff(xyz, axis=0), axis=1) * rate]
    row = {"episode": path.name, **grasp_events(g, dist, rate, closing, held, speed)}
    if row["grasp"] != "never":
        k = round(float(row["t_s"]) * rate)
        tcp = piper_tcp(ep.joints[k])
        row["tcp_distance_m"] = round(float(np.linalg.norm(tcp[:2] - target)), 4)
        # sim/world.py's table top is z = 0
        row["tcp_height_m"] = round(float(tcp[2]), 4)
        plans = planned_closings(path, target, k, closing, offset)
        if plans:
            row["plans"] = plans
    return row


def summarise(rows: list[dict[str, object]]) -> dict[str, object]:
    kinds = [r["grasp"] for r in rows]
    closed = [r for r in rows if r["grasp"] != "never"]
    out: dict[str, object] = {k: kinds.count(k) for k in ("grasped", "missed", "never")}
    out["n"] = len(rows)
    out["any_grasped"] = sum(bool(r.get("any_grasped")) for r in rows)
    out["closings"] = sum(int(r["closings"]) for r in rows)
    if closed:
        d = [float(r["distance_m"]) for r in closed]
        out["distance_m"] = [round(float(np.min(d)), 3), round(float(np.median(d)), 3),
                             round(float(np.max(d)), 3)]  # fmt: skip
        out["t_s_median"] = round(float(np.median([float(r["t_s"]) for r in closed])), 1)
        for key in ("tcp_distance_m", "tcp_height_m"):
            values = [float(r[key]) for r in closed if key in r]
            if values:
                out[f"{key}_median"] = round(float(np.median(values)), 4)
        speeds = [float(r["speed_m_s"]) for r in closed if "speed_m_s" in r]
        if speeds:
            out["speed_m_s_median"] = round(float(np.median(speeds)), 3)
    return out


def against_demonstrator(rows: list[dict[str, object]], setting: str, seed: int,
                         demonstrator: dict[str, object]) -> dict[str, object]:  # fmt: skip
    """Each row's first closing beside the demonstrator's on its scene (rows in episode
    order, `index` their episode), from `demonstrator_on_rollout_scenes.py --json`; the
    summary of the pairs: how many, the median of policy less demonstrator (s), their
    correlation (None under three pairs or with either time constant)."""
    if int(demonstrator["seed"]) != seed:
        raise ValueError(f"--against ran seed {demonstrator['seed']}, the rollout seed {seed}")
    times = {int(e["episode"]): float(e["closing"]["t_s"]) for e in demonstrator["episodes"]
             if e["setting"] == setting and e.get("closing")}  # fmt: skip
    pairs = []
    for r in rows:
        if int(r["index"]) not in times:
            raise ValueError(f"--against has no closing for {setting} episode {r['index']}")
        r["demonstrator_t_s"] = times[int(r["index"])]
        if r["grasp"] != "never":
            pairs.append((float(r["t_s"]), r["demonstrator_t_s"]))
    out: dict[str, object] = {"n": len(pairs)}
    if pairs:
        policy, demo = np.array(pairs).T
        out["median_dt_s"] = round(float(np.median(policy - demo)), 2)
        spread = len(pairs) >= 3 and np.ptp(policy) > 0 and np.ptp(demo) > 0
        out["correlation"] = round(float(np.corrcoef(policy, demo)[0, 1]), 2) if spread else None
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", help="rollout folders (relative to the workspace)")
    ap.add_argument("-w", "--workspace", default=".")
    ap.add_argument("--demos", type=int, default=20, help="demonstrations for the reference")
    ap.add_argument("--closing", type=float, help="m: the gripper is closing [the task's]")
    ap.add_argument("--held", type=float, help="m: closed on an object [the task's]")
    ap.add_argument("--against", type=Path,
                    help="demonstrator_on_rollout_scenes.py --json of the same scenes")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    ws = Workspace.open(args.workspace)
    try:
        demonstrator = json.loads(args.against.read_text()) if args.against else None
    except (OSError, ValueError) as e:
        print(f"rollout_grasps: error: --against {args.against}: {e}", file=sys.stderr)
        return 1
    results = {}
    task = None
    for name in args.folders:
        folder = ws.root / name
        summary = json.loads((folder / "summary.json").read_text())
        if task not in (None, summary["task"]):
            print(f"rollout_grasps: error: {name} is {summary['task']}, not {task}",
                  file=sys.stderr)  # fmt: skip
            return 1
        task = summary["task"]
        try:
            closing, held = thresholds(task, args.closing, args.held)
        except ValueError as e:
            print(f"rollout_grasps: error: {e}", file=sys.stderr)
            return 1
        rows = []
        offset = int(summary.get("action_offset", 0))  # 0: rolled out before it existed
        for r in summary["episodes"]:
            rows.append({**grasp(folder / r["file"], closing, held, offset),
                         "index": r["index"], "success": r["success"]})  # fmt: skip
        results[name] = {"summary": summarise(rows), "episodes": rows}
        if demonstrator is not None:
            try:
                results[name]["summary"]["against_demonstrator"] = against_demonstrator(
                    rows, summary["setting"], int(summary["seed"]), demonstrator)
            except (ValueError, KeyError) as e:
                print(f"rollout_grasps: error: {name}: {e}", file=sys.stderr)
                return 1
    demo_rows = []
    for path in sorted(ws.demos_dir(task).glob("episode_*.mcap"))[: args.demos]:
        demo_rows.append(grasp(path, closing, held))
    results["demonstrations"] = {"summary": summarise(demo_rows), "episodes": demo_rows}
    if args.json:
        print(json.dumps(results))
    else:
        for name, r in results.items():
            print(f"{name}: {json.dumps(r['summary'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
