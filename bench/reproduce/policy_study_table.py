"""The table of the issue-35 study (bench/reproduce/policy_study.sh): per row, the change, its
demonstrations, its training, its open-loop error (its own training and held-out episodes and
the clean held-out set of ws-eval, against holding still) and its rollout successes with their
95 % Wilson interval. Reads only what the driver wrote; a phase not run yet is a dash.

    .venv/bin/python bench/reproduce/policy_study_table.py [--task Collect_Can] [--json] \
        [--study runs/study] [--kept results/policy-study]

`--kept`: where the driver copies each row's small outputs (its KEEP); a row whose workspace is
gone is read from there.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

from fomtool.policies.factory import get_policy
from fomtool.rollout.report import wilson

ROOT = Path(__file__).resolve().parents[2]
DRIVER = ROOT / "bench" / "reproduce" / "policy_study.sh"


def driver(function: str, row: str) -> list[str]:
    """One of the driver's row functions (row_spec: workspace demos noise pauses beside base
    policy preset run action-steps --set...; row_masks: oracle or segmenter) asked of the script,
    so the two never disagree."""
    script = (f"source <(sed -n '/^{function}()/,/^}}/p' {shlex.quote(str(DRIVER))}); "
              f"ACT_EXEC=${{ACT_EXEC:-29}} SIGMA=${{SIGMA:-0.02}} RECENT=${{RECENT:--0.1}} "
              f"{function} {shlex.quote(row)}")
    out = subprocess.run(["bash", "-c", script], capture_output=True, text=True, check=True)
    return out.stdout.split()


def read(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def last_json(text: str | None) -> Any:
    """The last JSON object of a command's output (its summary)."""
    for line in reversed((text or "").strip().splitlines()):
        try:
            return json.loads(line)
        except json.JSONDecodeError:
            continue
    return None


def row_of(study: Path, row: str, kept: Path | None = None, task: str = "Collect_Can"
           ) -> dict[str, Any]:  # fmt: skip
    name, _, step = row.partition("@")  # ROW@N: ROW's run at its checkpoint of step N
    ws, demos, noise, pauses, beside, base, policy, _preset, run, exec_, *items = driver(
        "row_spec", name)
    masks = driver("row_masks", name)[0]
    rollout_args = driver("row_rollout_args", name)
    # what the run was set to: the row's own settings over the study's baseline (a later --set
    # of a key wins, as in train)
    sets = [f"{k}={v}" for k, v in dict(i.partition("=")[::2] for i in items).items()]
    run = name if run == "-" else run
    if step:
        ws = f"ws-{name}-s{step}"
    out: dict[str, Any] = {"row": row, "policy": policy, "noise_rad": float(noise),
                           "pauses": float(pauses), "beside": int(beside),
                           "demos": int(demos), "masks": masks, "sets": sets,
                           "rollout_args": rollout_args,
                           "action_steps": exec_, "run": run,
                           "base": base, "step": int(step) if step else None}  # fmt: skip
    folder = study / ws
    mine = kept / row if kept is not None else None  # the row's outputs, kept by the driver
    pj = read(folder / "policies" / task / policy / run / "policy.json")
    if pj is None and mine is not None and not step:
        pj = read(mine / "policy.json")
    if step:
        out["train"] = {"step": int(step), "steps": int(step), "val_loss": None}
    elif pj:
        s = pj.get("summary") or {}
        out["train"] = {k: s.get(k) for k in ("step", "steps", "complete", "val_loss",
                                              "steps_per_s", "train_episodes", "val_episodes",
                                              "left_out")}  # fmt: skip
        out["train"]["left_out"] = len(s.get("left_out") or {})
    for name in ("own", "eval"):
        ol = read(study / row / f"open_loop_{name}.json")
        if ol is None and mine is not None:
            ol = read(mine / f"open_loop_{name}.json")
        if ol:
            out[f"open_loop_{name}"] = ol["mean"]
    cells = {}
    oracle = get_policy(policy).vision.fsae and masks == "oracle"
    label = f"{policy}-oracle" if oracle else policy  # as the driver's rollout_label
    summaries = sorted((folder / "rollouts" / task).glob(f"{label}/*/summary.json"))
    if not summaries and mine is not None:
        summaries = sorted(mine.glob("rollout-*-summary.json"))
    for summary in summaries:
        s = read(summary)
        if s and s.get("n"):
            lo, hi = wilson(s["successes"], s["n"])
            cells[s["setting"]] = {"k": s["successes"], "n": s["n"], "complete": s.get("complete"),
                                   "wilson95": [round(lo, 3), round(hi, 3)]}  # fmt: skip
    out["rollouts"] = cells
    return out


def fmt_ol(m: dict[str, Any] | None, split: str) -> str:
    if not m or split not in m:
        return "—"
    v = m[split]
    return (f"{v['policy_joints_rad']:.4f} ({v['policy_joints_rad'] / v['hold_joints_rad']:.1f}x), "
            f"{v['policy_gripper_m'] * 1000:.1f} mm")  # fmt: skip


def cell(c: dict[str, Any] | None) -> str:
    """A rollout cell as k/n with its 95 % Wilson interval."""
    if not c:
        return "—"
    return (f"{c['k']}/{c['n']} ({c['wilson95'][0] * 100:.0f}-{c['wilson95'][1] * 100:.0f} %)"
            + ("" if c["complete"] else ", running"))  # fmt: skip


def markdown(rows: list[dict[str, Any]]) -> str:
    head = ("| row | policy, change | demonstrations | training | open loop, own training "
            "episodes | own held-out | clean held-out (ws-eval) | rollouts, demo setting | "
            "similar setting (of the demo rate) |\n"
            "|---|---|---|---|---|---|---|---|---|")  # fmt: skip
    lines = [head]
    for r in rows:
        segmenter = r["masks"] == "segmenter" and get_policy(r["policy"]).vision.fsae
        change = ", ".join(filter(None, [f"{r['run']}'s run" if r["run"] != r["row"] else "",
                                         "FOM-SAM3 masks" if segmenter else "",
                                         f"--noise {r['noise_rad']}" if r["noise_rad"] else "",
                                         f"--pauses {r['pauses']:g}" if r["pauses"] != 1 else "",
                                         f"--beside {r['beside']}" if r["beside"] else "",
                                         " ".join(r["sets"]),
                                         "" if r["action_steps"] == "-" else
                                         f"--action-steps {r['action_steps']}",
                                         " ".join(r["rollout_args"])]))  # fmt: skip
        t = r.get("train")
        train = "—" if not t else (f"{t['step']}/{t['steps']} steps, {t['steps_per_s']} steps/s, "
                                   f"val loss {t['val_loss']:.4f}" if t.get("val_loss") is not None
                                   else f"{t['step']}/{t['steps']} steps")  # fmt: skip
        demo, similar = r["rollouts"].get("demo"), r["rollouts"].get("similar")
        roll, beside = cell(demo), cell(similar)
        if demo and similar and demo["k"] and similar["complete"]:
            beside += f", {similar['k'] / similar['n'] / (demo['k'] / demo['n']) * 100:.0f} %"
        own, ev = r.get("open_loop_own"), r.get("open_loop_eval")
        lines.append(f"| {r['row']} | {r['policy']}, {change or 'baseline'} | {r['demos']} | "
                     f"{train} | {fmt_ol(own, 'train')} | {fmt_ol(own, 'val')} | "
                     f"{fmt_ol(ev, 'given')} | {roll} | {beside} |")  # fmt: skip
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="Collect_Can", help="the driver's TASK")
    ap.add_argument("--study", help="the driver's STUDY [runs/study, runs/study-TASK]")
    ap.add_argument("--rows", default="clean300 dart300 wide300 noaug300 grip300 joints300 rel300 "
                    "act300 actchunk")
    ap.add_argument("--kept", help="the driver's KEEP [results/policy-study(/TASK)]")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    own = args.task == "Collect_Can"  # another task's rows: their own folders, as the driver's
    study = Path(args.study or ROOT / "runs" / ("study" if own else f"study-{args.task}"))
    kept = Path(args.kept or ROOT / "results" / "policy-study" / ("" if own else args.task))
    rows = [row_of(study, r, kept, args.task) for r in args.rows.split()]
    print(json.dumps(rows, indent=2) if args.json else markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
