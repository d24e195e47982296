"""Table II (paper IV-C) from rollout summaries, and the reuse table.

A rollout writes `rollouts/<task>/<label>/<setting>/summary.json`: `label` is the policy, with
"-oracle" appended for `--masks oracle`; the file holds task, policy, run, setting, masks,
demo_fo, target, seed, the episodes ([{index, success, reason, seconds, ticks}]), successes
and n. The episodes are the truth: a file whose successes/n disagree with them is skipped.

Rows follow the paper (the registry's order and names, fomtool/policies/factory.py): Ours-DP
(policy dp), Ours-ACT (act), DP (dp-scene), ACT (act-scene), S2-style DP (dp-s2), always
shown; then the oracle-mask rows (the upper bound) and any other label found, only when they
have a summary. Columns: task x setting (demo, distractors, similar), cells "k/n"; a method's
total sums its cells ("out of 90" with 10 episodes in each of the 9). A cell with no summary
is "—" (null in JSON), never a number. Every cell and total carries its 95 % Wilson score
interval (`wilson95`, printed under the count as percentages): at n = 10 a 7/10 spans 40-89 %,
so a difference of one or two episodes between two cells is noise, not a ranking.

A third table says how each cell's episodes ended (the outcome reasons) and, in simulation,
how many touched the target (moved it more than `MOVED_M`) or moved a confuser: a policy that
never reaches its object fails otherwise than one that grasps and drops it.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

from rich import box
from rich.table import Table

from fomtool.errors import FomtoolError
from fomtool.policies.factory import POLICIES
from fomtool.rollout.scenario import MOVED_M
from fomtool.sim.tasks import TASKS

log = logging.getLogger(__name__)

MAIN_SETTINGS = ("demo", "distractors", "similar")
REUSE = "reuse"
# (row label, policy label): the paper's rows, in its order, from the registry; the reuse
# table holds the policies whose FO memory is swapped in
METHODS = tuple((p.row, p.name) for p in POLICIES.values())
REUSE_METHODS = tuple((p.row, p.name) for p in POLICIES.values() if p.vision.memories)
ORACLE = "-oracle"
ORACLE_NOTE = "(oracle masks, upper bound)"
MISSING = "—"
TASK_SHORT = {"Collect_Can": "Can", "Push_Box": "Box", "Lid_Cup": "Lid"}
SETTING_SHORT = {"demo": "demo", "distractors": "distr.", "similar": "sim."}
REASONS = ("success", "wrong_object", "timeout", "target_held", "target_not_in_goal")
Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile: a two-sided 95 % interval


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of k successes in n trials (two-sided, 95 % by default).
    Unlike the normal approximation it stays inside [0, 1] and is not empty at 0/n or n/n,
    which is where small rollout cells live."""
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"wilson: need 0 <= k <= n and n > 0, got {k}/{n}")
    p, z2 = k / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    # at 0/n and n/n the bound is exact in theory; clamp the float round-off
    return max(0.0, centre - half) if k else 0.0, min(1.0, centre + half) if k < n else 1.0


def _interval(k: int, n: int) -> list[float] | None:
    return None if n == 0 else [round(v, 3) for v in wilson(k, n)]


def label(summary: dict[str, Any]) -> str:
    """The policy label a summary is filed under: "-oracle" appended for oracle masks."""
    policy = str(summary["policy"])
    if summary.get("masks") == "oracle" and not policy.endswith(ORACLE):
        policy += ORACLE
    return policy


def check_summary(d: Any) -> str | None:
    """What is wrong with a summary (one line), or None."""
    if not isinstance(d, dict):
        return "not a JSON object"
    missing = [k for k in ("task", "policy", "setting", "episodes", "successes", "n") if k not in d]
    if missing:
        return f"no {', '.join(missing)}"
    eps = d["episodes"]
    if not isinstance(eps, list) or not all(isinstance(e, dict) and "success" in e for e in eps):
        return "episodes is not a list of {index, success, ...}"
    k = sum(bool(e["success"]) for e in eps)
    if (d["successes"], d["n"]) != (k, len(eps)):
        return f"says {d['successes']}/{d['n']} but its episodes are {k}/{len(eps)}"
    return None


def load_summaries(ws_root: Path, problems: list[str] | None = None) -> list[dict[str, Any]]:
    """Every readable `rollouts/*/*/*/summary.json` under the workspace, with "_file" (its path
    relative to the workspace) added. An unreadable or inconsistent file is skipped with one
    line appended to `problems` (logged as a warning when no list is given)."""
    ws_root = Path(ws_root)
    out = []
    for path in sorted(ws_root.glob("rollouts/*/*/*/summary.json")):
        rel = path.relative_to(ws_root)
        try:
            d = json.loads(path.read_text("utf-8"))
            problem = check_summary(d)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            problem = f"unreadable ({type(e).__name__}: {e})"
        if problem is None:
            task, folder, setting = rel.parts[1:4]
            if (task, folder, setting) != (d["task"], label(d), d["setting"]):
                problem = (f"holds {d['task']}/{label(d)}/{d['setting']}, not what its folder "
                           "says")  # fmt: skip
        if problem is not None:
            line = f"{rel}: {problem}: skipped"
            if problems is None:
                log.warning(line)
            else:
                problems.append(line)
            continue
        out.append({**d, "_file": str(rel)})
    return out


def _row_labels(policies: set[str], always: tuple) -> list[tuple[str, str]]:
    """(row label, policy label): the rows `always` shown, then the paper's other rows, the
    oracle rows and any other label, each only when it is in `policies`."""
    rows = list(always)
    rows += [(n, p) for n, p in METHODS if p in policies and (n, p) not in rows]
    rows += [(f"{n} {ORACLE_NOTE}", p + ORACLE) for n, p in METHODS if p + ORACLE in policies]
    known = {p for _, p in rows}
    return rows + [(p, p) for p in sorted(policies - known)]


def _cell(s: dict[str, Any] | None) -> dict[str, Any] | None:
    if s is None:
        return None
    return {"successes": s["successes"], "n": s["n"], "text": f"{s['successes']}/{s['n']}",
            "wilson95": _interval(s["successes"], s["n"]), "run": s.get("run"),
            "seed": s.get("seed"), "demo_fo": s.get("demo_fo"), "target": s.get("target"),
            "file": s.get("_file")}  # fmt: skip


def _total(cells: list[dict[str, Any] | None]) -> dict[str, Any] | None:
    have = [c for c in cells if c is not None]
    if not have:
        return None
    k, n = sum(c["successes"] for c in have), sum(c["n"] for c in have)
    return {"successes": k, "n": n, "cells": len(have), "of_cells": len(cells),
            "text": f"{k}/{n}" + ("" if len(have) == len(cells) else "*"),
            "wilson95": _interval(k, n)}  # fmt: skip


def table2(summaries: list[dict[str, Any]]) -> dict[str, Any]:
    """Table II and the reuse table from summaries (as `load_summaries` returns them).
    Returns {"columns", "rows", "reuse": {"columns", "rows"}, "problems"}; a row is
    {"method", "policy", "cells": {"<task>/<setting>": cell or None}, "total"}, a cell
    {"successes", "n", "text": "k/n", "wilson95": [low, high] (None when n = 0), "run",
    "seed", "demo_fo", "target", "file"}."""
    problems: list[str] = []
    by_key: dict[tuple[str, str, str], dict[str, Any]] = {}
    for s in summaries:
        where = s.get("_file", "a summary")
        problem = check_summary(s)
        if problem is None and s["task"] not in TASKS:
            problem = f"unknown task {s['task']!r}"
        if problem is None and s["setting"] not in (*MAIN_SETTINGS, REUSE):
            problem = f"unknown setting {s['setting']!r}"
        if problem is not None:
            raise FomtoolError(f"{where}: {problem}")
        key = (label(s), s["task"], s["setting"])
        if key in by_key:
            problems.append(f"{where}: a second summary for {'/'.join(key)} "
                            f"(kept {by_key[key].get('_file', 'the first')})")  # fmt: skip
            continue
        by_key[key] = s
    columns = [{"task": t, "setting": st, "key": f"{t}/{st}"}
               for t in TASKS for st in MAIN_SETTINGS]  # fmt: skip
    rows = []
    for name, policy in _row_labels({p for p, _, st in by_key if st != REUSE}, METHODS):
        cells = {c["key"]: _cell(by_key.get((policy, c["task"], c["setting"]))) for c in columns}
        rows.append({"method": name, "policy": policy, "cells": cells,
                     "total": _total(list(cells.values()))})  # fmt: skip
    reuse_rows = []
    for name, policy in _row_labels({p for p, _, st in by_key if st == REUSE}, REUSE_METHODS):
        cells = {t: _cell(by_key.get((policy, t, REUSE))) for t in TASKS}
        reuse_rows.append({"method": name, "policy": policy, "cells": cells,
                           "total": _total(list(cells.values()))})  # fmt: skip
    reuse = {"columns": list(TASKS), "rows": reuse_rows}
    names = dict((p, n) for n, p in _row_labels({p for p, _, _ in by_key}, ()))
    order = {p: i for i, p in enumerate(names)}
    ended = [
        {"method": names[p], "task": t, "setting": st, **how_episodes_ended(s["episodes"])}
        for (p, t, st), s in sorted(by_key.items(), key=lambda kv: (
            order[kv[0][0]], list(TASKS).index(kv[0][1]), (*MAIN_SETTINGS, REUSE).index(kv[0][2])))
    ]  # fmt: skip
    return {"columns": columns, "rows": rows, "reuse": reuse, "ended": ended,
            "problems": problems}  # fmt: skip


def how_episodes_ended(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """{"n", "reasons": {reason: count}, "touched_target", "moved_confuser"}; the last two
    count the episodes that recorded what moved (simulation), None where none did."""
    reasons: dict[str, int] = {}
    for e in episodes:
        reasons[e["reason"]] = reasons.get(e["reason"], 0) + 1
    judged = [e for e in episodes if e.get("target_moved_m") is not None]
    touched = sum(e["target_moved_m"] > MOVED_M for e in judged) if judged else None
    moved = sum(bool(e.get("confusers_moved")) for e in judged) if judged else None
    return {"n": len(episodes), "reasons": reasons, "touched_target": touched,
            "moved_confuser": moved, "judged": len(judged)}  # fmt: skip


def to_json(table: dict[str, Any]) -> str:
    """The tables as `fomtool rollout report --json` prints them (a missing cell is null)."""
    return json.dumps(table, indent=2, ensure_ascii=False)


def _text(c: dict[str, Any] | None) -> str:
    """A cell as printed: k/n over its 95 % Wilson interval in percent ("8/10" / "49-94")."""
    if c is None:
        return MISSING
    ci = c.get("wilson95")
    return c["text"] if ci is None else f"{c['text']}\n{ci[0] * 100:.0f}-{ci[1] * 100:.0f}"


def _of_judged(k: int | None, judged: int) -> str:
    return MISSING if k is None else f"{k}/{judged}"


def render(table: dict[str, Any]) -> list[Table]:
    """Table II, the reuse table and how the episodes ended, as rich Tables that fit 100
    columns."""
    main = Table(title="Table II: successes per task and setting", box=box.SIMPLE_HEAD,
                 padding=(0, 1), show_edge=False, caption_justify="left")  # fmt: skip
    main.add_column("Method", min_width=14, max_width=22, overflow="fold")
    for c in table["columns"]:
        main.add_column(f"{TASK_SHORT.get(c['task'], c['task'])}\n{SETTING_SHORT[c['setting']]}",
                        justify="right")  # fmt: skip
    main.add_column("Total", justify="right")
    for r in table["rows"]:
        main.add_row(r["method"], *(_text(r["cells"][c["key"]]) for c in table["columns"]),
                     _text(r["total"]))  # fmt: skip
    notes = ["Can = Collect_Can, Box = Push_Box, Lid = Lid_Cup; distr. = + 2 distractors,",
             f"sim. = + SimilarFOs beside it; k/n successes; {MISSING} not run;",
             "* total over the cells run only; under each count its 95 % Wilson interval",
             "in %: at n = 10 a difference of 2 successes is within the noise"]  # fmt: skip
    main.caption = "\n".join(notes)
    reuse = Table(title="Reuse: a SimilarFO's memory swapped in, nothing retrained",
                  box=box.SIMPLE_HEAD, padding=(0, 1), show_edge=False,
                  caption_justify="left")  # fmt: skip
    reuse.add_column("Method", max_width=22, overflow="fold")
    for t in table["reuse"]["columns"]:
        reuse.add_column(t, justify="right")
    reuse.add_column("Total", justify="right")
    targets: dict[str, set[str]] = {}
    for r in table["reuse"]["rows"]:
        cells = [r["cells"][t] for t in table["reuse"]["columns"]]
        reuse.add_row(r["method"], *(_text(c) for c in cells), _text(r["total"]))
        for t, c in zip(table["reuse"]["columns"], cells, strict=True):
            if c is not None:
                targets.setdefault(t, set()).add(f"{c['demo_fo']} -> {c['target']}")
    if targets:
        reuse.caption = "\n".join(f"{t}: {', '.join(sorted(v))}" for t, v in targets.items())
    if not table.get("ended"):
        return [main, reuse]
    ended = Table(title="How the episodes ended", box=box.SIMPLE_HEAD, padding=(0, 1),
                  show_edge=False, caption_justify="left")  # fmt: skip
    for name in ("Method", "Cell", "n", "success", "wrong\nFO", "timeout", "held",
                 "not in\ngoal", "touched\ntarget", "moved a\nconfuser"):  # fmt: skip
        ended.add_column(name, justify="left" if name in ("Method", "Cell") else "right",
                         min_width=16 if name == "Method" else None, overflow="fold")  # fmt: skip
    for r in table["ended"]:
        ended.add_row(r["method"].replace(" " + ORACLE_NOTE, " oracle"),
                      f"{TASK_SHORT.get(r['task'], r['task'])} "
                      f"{SETTING_SHORT.get(r['setting'], r['setting'])}", str(r["n"]),
                      *(str(r["reasons"].get(k, 0)) for k in REASONS),
                      _of_judged(r["touched_target"], r["judged"]),
                      _of_judged(r["moved_confuser"], r["judged"]))  # fmt: skip
    other = sorted({k for r in table["ended"] for k in r["reasons"]} - set(REASONS))
    ended.caption = (f"touched: moved more than {MOVED_M * 100:.0f} cm from where it was placed "
                     "(simulation; k/episodes that recorded it)"
                     + (f"; other endings not shown: {', '.join(other)}" if other else ""))
    return [main, reuse, ended]
