"""Checks and summaries of recorded episodes: `fomtool demos validate` (timing, counts,
completeness; orphan partial files pruned on request) and `fomtool demos info`."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from fomtool.data.episodes.format import (
    ACTION_TOPIC,
    CAMERA_TOPIC,
    CAN_TOPIC,
    EPISODE_GLOB,
    PARTIAL,
    RATE_HZ,
    STATE_TOPIC,
)
from fomtool.data.episodes.reader import Episode, episode_paths, read_episode
from fomtool.errors import FomtoolError
from fomtool.workspace import check_links


def episode_end(ep: Episode) -> str | None:
    """How the episode ended: its end reason, or "damaged" / "interrupted"."""
    if ep.damaged:
        return "damaged"
    if not ep.finished:
        return "interrupted"
    return ep.meta.get("end_reason")


def episode_row(ep: Episode) -> dict[str, Any]:
    m = ep.meta
    return {
        "episode": ep.name,
        "complete": ep.complete,
        "ticks": len(ep),
        "duration_s": round(ep.duration_s, 2),
        "success": ep.success,
        "active": m.get("active"),
        "passive": m.get("passive"),
        "setting": m.get("setting"),
        "robot": m.get("robot"),
        "end": episode_end(ep),
        "can_frames": ep.topic_counts.get(CAN_TOPIC, 0),
        "overruns": sum(1 for t in ep.tick_records if t.get("overrun")),
    }


def _unreadable_row(path: Path, error: FomtoolError) -> dict[str, Any]:
    return {"episode": path.name, "complete": False, "ticks": 0, "duration_s": 0.0,
            "success": None, "end": "unreadable", "error": str(error)}  # fmt: skip


def demos_info(folder: str | os.PathLike[str]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(summary, one row per episode file) of a demos folder. The totals count complete
    episodes only; partial (interrupted, damaged, ended by an error) ones are summed apart,
    and files that cannot be read are listed under `unreadable`."""
    rows, topics = [], {}
    for path in episode_paths(folder):
        try:
            ep = read_episode(path)
        except FomtoolError as e:
            rows.append(_unreadable_row(path, e))
            continue
        rows.append(episode_row(ep))
        if ep.complete:
            for t, n in ep.topic_counts.items():
                topics[t] = topics.get(t, 0) + n
    if not rows:
        raise FomtoolError(f"no episodes in {folder} (record some with `fomtool record-demo`)")
    done = [r for r in rows if r["complete"]]
    partial = [r for r in rows if not r["complete"] and r["end"] != "unreadable"]
    successes = [r["success"] for r in done if r["success"] is not None]
    summary = {
        "folder": str(folder),
        "episodes": len(done),
        "complete": len(done),
        "ticks": sum(r["ticks"] for r in done),
        "duration_s": round(sum(r["duration_s"] for r in done), 2),
        "success_rate": round(sum(successes) / len(successes), 3) if successes else None,
        "topics": topics,
        "partial": {"episodes": len(partial), "ticks": sum(r["ticks"] for r in partial),
                    "duration_s": round(sum(r["duration_s"] for r in partial), 2)},
        "unreadable": [r["episode"] for r in rows if r["end"] == "unreadable"],
    }  # fmt: skip
    return summary, rows


PRUNE_HINT = "remove it, or run `fomtool demos validate --prune`"
# A recording that is still running writes its partial file at least every FLUSH_EVERY_S;
# one untouched this long is not being written (what --prune may delete).
ORPHAN_AFTER_S = 60.0


def _stale(path: Path) -> bool:
    return time.time() - path.stat().st_mtime > ORPHAN_AFTER_S


def is_orphan(ep: Episode) -> bool:
    """A partial file that holds no tick and is not being written: the recording died before
    its first chunk."""
    return ep.path.name.endswith(PARTIAL) and not ep.tick_records and _stale(ep.path)


def validate_episode(ep: Episode, rate_hz: float = RATE_HZ) -> dict[str, Any]:
    """Timing, counts and completeness of one episode: a row with `problems` (empty = valid)."""
    problems: list[str] = [f"damaged: {d}" for d in ep.damaged]
    if ep.damaged:
        pass  # damage says more than "incomplete"
    elif not ep.finished:
        problems.append(f"incomplete: interrupted; read up to its last complete chunk"
                        f" ({ep.read_error or 'no summary'})")  # fmt: skip
    elif not ep.complete:
        problems.append(f"incomplete: ended by {ep.meta.get('end_reason', 'an error')}")
    period = 1.0 / float(ep.meta.get("rate_hz", rate_hz))
    idx = np.array([t["index"] for t in ep.tick_records], dtype=np.int64)
    sched = np.array([t["scheduled_s"] for t in ep.tick_records], dtype=np.float64)
    actual = np.array([t["actual_s"] for t in ep.tick_records], dtype=np.float64)
    if len(idx) == 0:
        orphan = f": an orphan partial file; {PRUNE_HINT}" if is_orphan(ep) else ""
        problems.append(f"no ticks recorded{orphan}")
    else:
        if np.any(np.diff(idx) <= 0):
            problems.append("tick indices do not increase")
        gaps = int((idx.max() - idx.min() + 1) - len(idx))
        if gaps:
            why = "in the damaged part" if ep.damaged else "the loop fell more than a period behind"
            problems.append(f"{gaps} ticks missing ({why})")
        off_grid = np.abs(sched - idx * period).max()
        if off_grid > 1e-6:
            problems.append(f"scheduled tick times off the {1 / period:g} Hz grid by "
                            f"{off_grid * 1000:.3f} ms")  # fmt: skip
    per_tick = [STATE_TOPIC, ACTION_TOPIC, *[CAMERA_TOPIC.format(c) for c in ep.cameras]]
    for topic in per_tick:
        n = ep.topic_counts.get(topic, 0)
        if n != len(idx):
            problems.append(f"{topic}: {n} messages for {len(idx)} ticks")
    if len(ep) and not (np.isfinite(ep.joints).all() and np.isfinite(ep.action_joints).all()):
        problems.append("state or action holds missing values")
    if ep.topic_counts.get(CAN_TOPIC, 0) == 0 and len(idx):
        problems.append("no raw CAN frames")
    lag = actual - sched if len(idx) else np.zeros(0)
    row = episode_row(ep)
    row.update(
        {
            "rate_hz": round(float((len(idx) - 1) / (sched[-1] - sched[0])), 3)
            if len(idx) > 1
            else None,
            "lag_max_ms": round(float(lag.max()) * 1000, 3) if len(lag) else None,
            "lag_mean_ms": round(float(lag.mean()) * 1000, 3) if len(lag) else None,
            "problems": problems,
        }
    )
    return row


def validate_demos(
    folder: str | os.PathLike[str], prune: bool = False
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Validate every episode file of a folder; prune=True deletes orphan partial files (no
    tick recorded, untouched for ORPHAN_AFTER_S) instead of reporting them."""
    rows, pruned = [], []
    if prune:  # it deletes: not through a link out of the workspace
        check_links(Path(folder))
    for p in episode_paths(folder):
        if p.name.endswith(PARTIAL) and p.stat().st_size == 0 and _stale(p):  # never written
            if prune:
                p.unlink(missing_ok=True)
                pruned.append(p.name)
            else:
                rows.append({"episode": p.name, "complete": False, "ticks": 0,
                             "problems": [f"empty: an orphan partial file; {PRUNE_HINT}"]})
            continue
        try:
            ep = read_episode(p)
        except FomtoolError as e:
            rows.append({"episode": p.name, "complete": False, "problems": [str(e)]})
            continue
        if prune and is_orphan(ep):
            p.unlink(missing_ok=True)
            pruned.append(p.name)
            continue
        rows.append(validate_episode(ep))
    if not rows and not pruned:
        raise FomtoolError(f"no episodes in {folder} (record some with `fomtool record-demo`)")
    bad = [r["episode"] for r in rows if r["problems"]]
    summary = {"folder": str(folder), "episodes": len(rows), "valid": len(rows) - len(bad),
               "invalid": bad}  # fmt: skip
    if prune:
        summary["pruned"] = pruned
    return summary, rows


def demo_folders(demos_root: Path, target: str | None) -> list[Path]:
    """The demos folders `target` names: a task (demos/<task>), a folder path, or None for
    every task folder under demos_root that holds episodes."""
    if target is None:
        found = sorted(p for p in Path(demos_root).glob("*") if p.is_dir()
                       and any(p.glob(EPISODE_GLOB)))  # fmt: skip
        if not found:
            raise FomtoolError(
                f"no demonstrations in {demos_root} (record some with `fomtool record-demo`)"
            )
        return found
    for candidate in (Path(demos_root) / target, Path(target)):
        if candidate.is_dir():
            return [candidate]
    raise FomtoolError(
        f"no demonstrations {target!r}: give a task name with episodes in {demos_root} or a "
        "folder of episode files"
    )


def demos_report(
    folders: list[Path], validate: bool = False, prune: bool = False
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """`demos info` (validate False) or `demos validate` (prune: delete orphan partial files)
    over several folders: a summary and one row per episode (with its task folder)."""
    rows: list[dict[str, Any]] = []
    summaries = []
    for folder in folders:
        summary, items = validate_demos(folder, prune) if validate else demos_info(folder)
        summaries.append(summary)
        rows += [{"task": folder.name, **r} for r in items]
    if len(summaries) == 1:
        return summaries[0], rows
    total: dict[str, Any] = {"folders": [str(f) for f in folders]}
    if validate:
        bad = [f"{r['task']}/{r['episode']}" for r in rows if r["problems"]]
        total.update({"episodes": len(rows), "valid": len(rows) - len(bad), "invalid": bad})
        if prune:
            total["pruned"] = [f"{f.name}/{n}" for f, s in zip(folders, summaries, strict=True)
                               for n in s["pruned"]]  # fmt: skip
        return total, rows
    for key in ("episodes", "complete", "ticks", "duration_s"):
        total[key] = round(sum(s[key] for s in summaries), 2)
    total["partial"] = {k: round(sum(s["partial"][k] for s in summaries), 2)
                        for k in ("episodes", "ticks", "duration_s")}  # fmt: skip
    total["unreadable"] = [f"{f.name}/{n}" for f, s in zip(folders, summaries, strict=True)
                           for n in s["unreadable"]]  # fmt: skip
    return total, rows
