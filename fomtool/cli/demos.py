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
    beside: Annotated[
        int,
        typer.Option("--beside", min=0, metavar="N",
                     help="Simulation: N objects of other categories 5-40 mm beside the "
                          "active FO, where the similar setting stands its look-alikes "
                          "(clutter the policy must read past). 0: none."),
    ] = 0,
    max_seconds: Annotated[
        float | None,
        typer.Option("--max-seconds", min=0.1, help="Cap per episode [default: sim 30, piper 60]."),
    ] = None,
    noise: Annotated[
        float,
        typer.Option("--noise", metavar="SIGMA",
                     help="Simulation: DART recovery data. Gaussian noise of SIGMA rad per joint "
                          "and 10 Hz keyframe on the executed arm targets (gripper clean); "
                          "/robot/action keeps the clean command (the label), "
                          "/robot/action_executed the executed one. 0: none."),
    ] = 0.0,
    pauses: Annotated[
        float,
        typer.Option("--pauses", metavar="F",
                     help="Simulation: the demonstrator's pauses (after arriving at a grasp, "
                          "after closing, before releasing) F times as long as its style "
                          "draws them. 1: as drawn."),
    ] = 1.0,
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
                                 episodes, seed, distractors, max_seconds, noise=noise,
                                 pauses=pauses, beside=beside)  # fmt: skip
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


# ---------------------------------------------------------------------------------------------
# demos export | show | viewer (fomtool/data/episodes/lerobot.py, show.py, urdf.py)


def _fo_words(ws: Workspace) -> Any:
    """An object id in words for a task string: its id spelled out ("red wontae can"), which
    is what tells look-alikes apart, with its FO card's phrase where the id does not say it."""

    def words(obj: str) -> str:
        text = obj.replace("_", " ")
        if ws.card_path(obj).exists():
            phrase = ws.load_card(obj).phrase
            if not set(phrase.split()) <= set(text.split()):
                text = f"{text} ({phrase})"
        return text

    return words


@command(demos_app, "export")
def demos_export_cmd(
    target: Annotated[str, typer.Argument(help="A task name (demos/<task>) or a folder.")],
    out: Annotated[Path, typer.Option("--out", help="The dataset folder to write.")],
    fmt: Annotated[
        str, typer.Option("--format", help="The dataset format: lerobot (LeRobotDataset v3.0).")
    ] = "lerobot",
    with_masks: Annotated[
        bool,
        typer.Option("--with-masks", help="Add observation.masks.<camera>: the FO masks "
                     "(simulated recordings)."),
    ] = False,
    codec: Annotated[
        str, typer.Option("--codec", help="Video codec: av1 (LeRobot's default) or h264.")
    ] = "av1",
    force: Annotated[
        bool, typer.Option("--force", help="Replace a non-empty --out folder.")
    ] = False,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Export a task's complete demonstrations as a LeRobotDataset v3.0 (meta/, data/,
    videos/): observation.state and action (6 joints rad + gripper m), one video per camera
    (observation.images.<camera>), the task in words from the FO cards, 10 fps.

    Written into a temporary folder beside --out and swapped in when complete; incomplete
    episodes are skipped (listed in the summary)."""
    from fomtool.data.episodes import demo_folders
    from fomtool.data.episodes.lerobot import CODECS, ExportPlan, export_lerobot, task_text

    if fmt != "lerobot":
        raise FomtoolError(f"--format {fmt!r}: the one export format is lerobot")
    if codec not in CODECS:
        raise FomtoolError(f"--codec {codec!r}: give one of {', '.join(CODECS)}")
    ws = Workspace.open(workspace)
    (folder,) = demo_folders(ws.root / "demos", target)
    words = _fo_words(ws)

    def task_of(ep: Any) -> str:
        m = ep.meta
        return task_text(str(m.get("task", folder.name)), str(m.get("active", "object")),
                         str(m.get("passive", "goal")), words)  # fmt: skip

    plan = ExportPlan(folder, out, task_of, with_masks=with_masks, codec=codec)
    finish("demos export", export_lerobot(plan, force=force), json_out, quiet)


def _episode_path(ws: Workspace, episode: str) -> Path:
    """An episode named as a file path, or TASK/N or TASK/episode_NNNNNN.mcap in demos/."""
    direct = Path(episode)
    if direct.is_file():
        return direct
    task, _, name = episode.rpartition("/")
    if task and name.isdigit():
        name = f"episode_{int(name):06d}.mcap"
    candidate = ws.root / "demos" / task / name if task else None
    if candidate is not None and candidate.is_file():
        return candidate
    raise FomtoolError(f"no episode {episode!r}: give an episode file, or TASK/N "
                       f"(demos/TASK/episode_NNNNNN.mcap in {ws.root})")  # fmt: skip


@command(demos_app, "show")
def demos_show_cmd(
    episode: Annotated[
        str, typer.Argument(help="An episode file, or TASK/N (demos/TASK/episode_NNNNNN.mcap).")
    ],
    out: Annotated[Path, typer.Option("--out", help="The PNG to write.")],
    frames: Annotated[
        int, typer.Option("--frames", min=1, max=24, help="Frames per camera row.")
    ] = 6,
    tile: Annotated[int, typer.Option("--tile", min=64, max=1024, help="Frame size (px).")] = 224,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """A recording at a glance as one PNG: evenly spaced frames of each camera with the FO
    annotations drawn (outline, box, FO id and score), the joint traces and the gripper
    (state and action) under them."""
    from fomtool.data.episodes.show import write_show

    ws = Workspace.open(workspace)
    finish("demos show", write_show(_episode_path(ws, episode), out, frames, tile), json_out,
           quiet)  # fmt: skip


@command(demos_app, "viewer")
def demos_viewer_cmd(
    out: Annotated[Path, typer.Option("--out", help="The folder to write them to.")],
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Write the PiPER's URDF and a Foxglove layout for recordings (the two cameras with FO
    annotations, the arm in 3D, plots of joints, gripper and policy chunk); import the
    layout in Foxglove (Layouts > Import from file), then open an episode's .mcap file."""
    from fomtool.data.episodes.urdf import write_viewer

    finish("demos viewer", write_viewer(out), json_out, quiet)
