"""`fomtool` record-demo, demos info | validate: demonstrations."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from fomtool.cli.common import (
    JsonOpt,
    QuietOpt,
    WorkspaceOpt,
    app,
    command,
    finish,
    signal_exit,
    stdout,
)
from fomtool.errors import FomtoolError
from fomtool.workspace import Workspace

# ---------------------------------------------------------------------------------------------
# record-demo | demos info | demos validate (fomtool/robots/record.py, fomtool/data/episodes/)


@command(app, "record-demo")
def record_demo_cmd(
    task: Annotated[str, typer.Option("--task", help="Collect_Can, Push_Box or Lid_Cup.")],
    active: Annotated[str, typer.Option("--active", help="The FO the task acts on.")],
    passive: Annotated[
        str, typer.Option("--passive", help="Where it goes (basket, goal_pad, a cup).")
    ],
    robot: Annotated[
        str | None,
        typer.Option("--robot", help="piper (CAN + cameras) or sim [default: robot.kind]."),
    ] = None,
    episodes: Annotated[
        int, typer.Option("--episodes", min=1, help="Episodes to add to demos/<task>/.")
    ] = 1,
    seed: Annotated[
        int, typer.Option("--seed", min=0, help="Simulation: placements and demonstrator style.")
    ] = 0,
    distractors: Annotated[
        int,
        typer.Option("--distractors", min=0, help="Simulation: objects of other categories."),
    ] = 0,
    max_seconds: Annotated[
        float | None,
        typer.Option("--max-seconds", min=0.1, help="Cap per episode [default: sim 30, piper 60]."),
    ] = None,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Record teleoperated demonstrations at 10 Hz into demos/<task>/episode_NNNNNN.mcap.

    Both cameras (JPEG), follower state, the leader's action, raw CAN frames and a tick topic,
    with episode metadata. --robot sim runs headless in simulated time with a scripted
    leader arm and randomised placements (needs `fomtool sim world`). In a terminal: n or
    Enter ends an episode, r re-records it, q stops; Ctrl-C (SIGINT) or SIGTERM ends the
    episode cleanly and stops with exit status 130 or 143.
    """
    from fomtool.robots.controls import exit_status
    from fomtool.robots.record import record_demos

    ws = Workspace.open(workspace)
    summary, rows = record_demos(ws, task, active, passive, robot or ws.settings["robot"]["kind"],
                                 episodes, seed, distractors, max_seconds)  # fmt: skip
    finish("record-demo", summary, json_out, quiet, rows=rows)
    signal_exit(exit_status(summary))


demos_app = typer.Typer(
    help="Recorded demonstrations: summaries and checks of demos/<task>/ folders.",
    no_args_is_help=True,
    rich_markup_mode=None,
)
app.add_typer(demos_app, name="demos")
DemosTarget = Annotated[
    str | None,
    typer.Argument(help="A task name (demos/<task>) or a folder [default: every task]."),
]


@command(demos_app, "info")
def demos_info_cmd(
    target: DemosTarget = None,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Episodes, ticks, durations, success flags and topic counts of recorded demonstrations."""
    from fomtool.data.episodes import demo_folders, demos_report

    ws = Workspace.open(workspace)
    summary, rows = demos_report(demo_folders(ws.root / "demos", target))
    table = [{k: r.get(k) for k in ("task", "episode", "complete", "ticks", "duration_s",
                                    "success", "active", "end", "overruns")}
             for r in rows]  # fmt: skip
    finish("demos info", summary, json_out, quiet, rows=rows if json_out else table)


@command(demos_app, "validate")
def demos_validate_cmd(
    target: DemosTarget = None,
    prune: Annotated[
        bool,
        typer.Option("--prune", help="Delete orphan partial files (no tick recorded)."),
    ] = False,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Check every episode: complete, undamaged, 10 Hz tick timing, one message per tick per
    topic. The problems are listed under the table, one per line.

    Exit status 1 when an episode has a problem (an interrupted recording is incomplete)."""
    from fomtool.data.episodes import demo_folders, demos_report

    ws = Workspace.open(workspace)
    summary, rows = demos_report(demo_folders(ws.root / "demos", target), validate=True,
                                 prune=prune)  # fmt: skip
    several = len({r["task"] for r in rows}) > 1
    table = [{"episode": f"{r['task']}/{r['episode']}" if several else r["episode"],
              "ok": not r["problems"], "ticks": r.get("ticks"), "rate_hz": r.get("rate_hz"),
              "lag_max_ms": r.get("lag_max_ms"), "problems": len(r["problems"])}
             for r in rows]  # fmt: skip
    finish("demos validate", summary, json_out, quiet, rows=rows if json_out else table)
    if not (json_out or quiet):
        print_problems(rows)
    bad = [r for r in rows if r["problems"]]
    if bad:
        raise FomtoolError(f"{len(bad)} of {len(rows)} episodes failed validation")


def print_problems(rows: list[dict[str, Any]]) -> None:
    """Each row's problems as wrapped lines ('task/episode: problem'), readable at 80 columns
    where a table cell would cut them into slivers."""
    import textwrap

    width = max(40, min(stdout.width, 100) - 1)
    for r in rows:
        for problem in r["problems"]:
            head = f"{r.get('task', '')}/{r['episode']}: ".lstrip("/")
            stdout.print(textwrap.fill(head + problem, width, subsequent_indent="    "),
                         markup=False, highlight=False, soft_wrap=True)  # fmt: skip
