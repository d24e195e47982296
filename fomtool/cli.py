"""The `fomtool` command line: parse, call the library, print. No logic of its own.

Conventions every subcommand follows:
- `-w/--workspace` (env FOMTOOL_WORKSPACE, default "."), `--json`, `--quiet`;
- progress bars on stderr, a summary table (or one JSON object with --json) on stdout;
- bad input: one line `fomtool: error: ...` on stderr and exit status 1.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Any

import click
import typer
from rich.console import Console
from rich.table import Table

from fomtool import __version__, distributed, progress
from fomtool.errors import FomtoolError, Terminated, error_line
from fomtool.policies.factory import policy_names
from fomtool.workspace import Workspace

app = typer.Typer(
    name="fomtool",
    help="Teach a robot one specific object among look-alikes: FO memory for SAM3, and policies.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)
stdout = Console()

WorkspaceOpt = Annotated[
    Path,
    typer.Option(
        "-w",
        "--workspace",
        envvar="FOMTOOL_WORKSPACE",
        help="Workspace directory (env FOMTOOL_WORKSPACE).",
        show_default=True,
    ),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars or tables.")]
ThreadsOpt = Annotated[
    int, typer.Option("--threads", min=0, help="CPU threads for torch [default: its own].")
]


def command(group: typer.Typer, name: str, **kwargs: Any) -> Callable:
    """Register a subcommand whose every failure becomes one stderr line and exit status 1.

    Ctrl-C exits 130 and SIGTERM 143, both through the stage's own interrupt handling.
    FOMTOOL_DEBUG=1 lets the traceback through. Under torchrun only rank 0 prints: the
    ranks agree on a failure (fomtool/distributed.py), so rank 0's line covers them all."""

    def decorate(fn: Callable) -> Callable:
        return group.command(name, **kwargs)(_guarded(fn))

    return decorate


def _guarded(fn: Callable) -> Callable:
    """`fn` with the conventions of `command`: one line and exit 1 on failure, 130 / 143."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kw: Any) -> Any:
        progress.set_enabled(not (kw.get("quiet") or kw.get("json_out")))
        try:
            with _sigterm_interrupts():
                return fn(*args, **kw)
        except (typer.Exit, click.exceptions.ClickException, click.exceptions.Abort):
            raise
        except KeyboardInterrupt as e:
            _fail("terminated" if isinstance(e, Terminated) else "interrupted")
            raise typer.Exit(143 if isinstance(e, Terminated) else 130) from None
        except Exception as e:  # every failure is one line, ours or not
            if os.environ.get("FOMTOOL_DEBUG") == "1":
                raise
            _fail(f"error: {error_line(e)}")
            raise typer.Exit(1) from None

    return wrapper


def _signal_exit(status: int) -> None:
    """A stage that a signal stopped after its clean finish (record-demo, rollout: the episode
    is closed, the summary written): the line every stage prints, and 130 / 143."""
    if status:
        _fail("interrupted" if status == 130 else "terminated")
        raise typer.Exit(status)


def _fail(line: str) -> None:
    if int(os.environ.get("RANK", "0") or 0) == 0:
        print(f"fomtool: {line}", file=sys.stderr)


@contextlib.contextmanager
def _sigterm_interrupts() -> Iterator[None]:
    def on_term(signum: int, frame: Any) -> None:
        raise Terminated

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def finish(
    title: str,
    summary: dict[str, Any],
    json_out: bool,
    quiet: bool,
    rows: list[dict[str, Any]] | None = None,
) -> None:
    """End a stage: a JSON object, or a key/value table (plus an optional per-item table)."""
    if json_out:
        payload = dict(summary)
        if rows is not None:
            payload["items"] = rows
        sys.stdout.write(json.dumps(payload, default=str) + "\n")
        return
    if quiet:
        return
    if rows:
        t = Table(title=f"{title}: details", show_lines=False)
        for key in rows[0]:
            t.add_column(str(key))
        for r in rows:
            t.add_row(*(_fmt(v) for v in r.values()))
        stdout.print(t)
    t = Table(title=title, show_header=False)
    t.add_column("", style="bold")
    t.add_column("")
    for k, v in summary.items():
        t.add_row(str(k), _fmt(v))
    stdout.print(t)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list | dict):
        return json.dumps(v, default=str)
    return str(v)


def _version(value: bool) -> None:
    if value:
        print(f"fomtool {__version__}")
        raise typer.Exit()


@app.callback()
def main_options(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
) -> None:
    """Teach a robot one specific object among look-alikes: FO memory for SAM3, and policies."""


# ---------------------------------------------------------------------------------------------
# init


@command(app, "init")
def init_cmd(
    workspace: Annotated[
        str | None, typer.Argument(help="Directory to create (default: -w or '.').")
    ] = None,
    ws_opt: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Create a workspace: the directory and a fomtool.toml holding every default setting."""
    env = os.environ.get("FOMTOOL_WORKSPACE")
    # a string, not a Path: Path("") is Path("."), so `init ''` (an unset shell variable,
    # `init "$WS"`) would quietly set up the current folder
    if workspace is not None and not workspace.strip():
        raise FomtoolError("init '': the folder name is empty; give one, or none for the "
                           "current folder (or -w)")  # fmt: skip
    if workspace is not None and ws_opt not in (Path("."), Path(env or ".")):
        raise FomtoolError(f"give the workspace once: `init {workspace}` or `init -w {ws_opt}`")
    ws = Workspace.create(Path(workspace) if workspace is not None else ws_opt)
    finish(
        "init",
        {"workspace": str(ws.root), "settings": str(ws.root / "fomtool.toml")},
        json_out,
        quiet,
    )


# ---------------------------------------------------------------------------------------------
# capture, cutout (fomtool/data/capture.py, fomtool/data/cutout.py, fomtool/cameras/)


@command(app, "capture")
def capture_cmd(
    fo: Annotated[
        str | None, typer.Option("--fo", help="FO id (a slug): photograph this FO.")
    ] = None,
    phrase: Annotated[
        str | None, typer.Option("--phrase", help='Its concept phrase, e.g. "red can".')
    ] = None,
    category: Annotated[
        str | None, typer.Option("--category", help="Coarse category: can, cup, lid, box, ...")
    ] = None,
    similar_group: Annotated[
        str | None, typer.Option("--similar-group", help="Group of look-alikes it belongs to.")
    ] = None,
    backgrounds: Annotated[
        bool, typer.Option("--backgrounds", help="Photograph the empty scene instead.")
    ] = False,
    camera: Annotated[
        str | None,
        typer.Option(
            "--camera",
            help="Camera index, /dev/video path, video file, image folder, or 'sim'"
            " [default: capture.camera].",
        ),
    ] = None,
    count: Annotated[
        int | None, typer.Option("--count", min=1, help="Frames to keep [default: capture.count].")
    ] = None,
    interval: Annotated[
        float | None,
        typer.Option(
            "--interval",
            min=0.0,
            help="Seconds between kept frames of a camera or video [default: capture.interval].",
        ),
    ] = None,
    width: Annotated[int | None, typer.Option("--width", min=1, help="Camera width.")] = None,
    height: Annotated[int | None, typer.Option("--height", min=1, help="Camera height.")] = None,
    fps: Annotated[float | None, typer.Option("--fps", min=0.0, help="Camera frame rate.")] = None,
    fourcc: Annotated[
        str | None, typer.Option("--fourcc", help="Camera pixel format: MJPG, YUYV, ...")
    ] = None,
    blur_threshold: Annotated[
        float | None,
        typer.Option(
            "--blur-threshold", min=0.0, help="Variance of the Laplacian below = blurred."
        ),
    ] = None,
    duplicate_threshold: Annotated[
        float | None,
        typer.Option(
            "--duplicate-threshold", min=0.0, help="Mean abs. difference below = near-duplicate."
        ),
    ] = None,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the simulated camera.")] = 0,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Photograph an FO on a plain background (or, with --backgrounds, the empty scene).

    Keeps --count sharp, distinct frames: blurred ones (variance of the Laplacian) and
    near-duplicates of the last kept frame are skipped. Writes fos/<fo>/captures/NNNN.jpg
    (or backgrounds/NNNN.jpg), numbered after the existing ones, and appends the run to
    meta.json there. Creates or updates the FO card (fos/<fo>/fo.json) from --phrase,
    --category and --similar-group. No window is needed. Nothing is written if no frame is kept.
    """
    from fomtool.data.capture import run_capture

    ws = Workspace.open(workspace)
    result, info = run_capture(
        ws,
        camera=camera,
        fo_id=fo,
        backgrounds=backgrounds,
        phrase=phrase,
        category=category,
        similar_group=similar_group,
        width=width,
        height=height,
        fps=fps,
        fourcc=fourcc,
        seed=seed,
        count=count,
        interval=interval,
        blur_threshold=blur_threshold,
        duplicate_threshold=duplicate_threshold,
    )
    summary = {
        "fo": fo,
        "out": str(result.out_dir),
        "source": info.get("spec"),
        "source_kind": info.get("kind"),
        "resolution": f"{info.get('width')}x{info.get('height')}",
        "kept": result.kept,
        "skipped_blur": result.skipped_blur,
        "skipped_duplicate": result.skipped_duplicate,
        "frames_read": result.frames_read,
        "stopped": result.stopped,
        "first": result.files[0],
        "last": result.files[-1],
    }
    if backgrounds:
        summary.pop("fo")
    finish("capture", summary, json_out, quiet)


@command(app, "cutout")
def cutout_cmd(
    fo: Annotated[str | None, typer.Option("--fo", help="FO id: cut out its captures.")] = None,
    all_fos: Annotated[bool, typer.Option("--all", help="Every FO that has captures.")] = False,
    method: Annotated[
        str,
        typer.Option(
            "--method",
            help="auto (classic, and u2netp if installed; the better by the quality checks),"
            " classic, or u2netp.",
        ),
    ] = "auto",
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Automatic masks for an FO's plain-background captures.

    Writes fos/<fo>/cutouts/NNNN.png (RGBA, alpha = mask, same number as the capture),
    cutouts/index.json (per-mask quality: box size, area share, touching the border,
    compactness, agreement of the two methods, flags; an object under 8 px a side is
    degenerate) and cutouts/contact_sheet.png (overlays; flagged ones in red). Flagged cutouts
    are left out of compose unless --include-flagged. A failed run keeps the previous cutouts.
    """
    from fomtool.data.cutout import cutout_fo, cutout_targets

    ws = Workspace.open(workspace)
    rows = []
    for fo_id in cutout_targets(ws, fo, all_fos):
        r = cutout_fo(ws, fo_id, method)
        used = [it["method"] for it in r.items]
        agreements = [it["agreement"] for it in r.items if it["agreement"] is not None]
        rows.append(
            {
                "fo": fo_id,
                "cutouts": len(r.items),
                "ok": r.ok,
                "flagged": r.flagged,
                "classic": used.count("classic"),
                "u2netp": used.count("u2netp"),
                "agreement": round(sum(agreements) / len(agreements), 3) if agreements else None,
                "contact_sheet": str(r.out_dir / "contact_sheet.png"),
            }
        )
    summary = {
        "method": method,
        "fos": len(rows),
        "cutouts": sum(r["cutouts"] for r in rows),
        "ok": sum(r["ok"] for r in rows),
        "flagged": sum(r["flagged"] for r in rows),
    }
    if json_out:
        finish("cutout", summary, json_out, quiet, rows=rows)
    else:
        finish(
            "cutout",
            summary,
            json_out,
            quiet,
            rows=[{k: v for k, v in r.items() if k != "contact_sheet"} for r in rows],
        )
        if not quiet:
            for r in rows:
                stdout.print(f"look: {r['contact_sheet']}")


# ---------------------------------------------------------------------------------------------
# compose (fomtool/data/compose.py)


@command(app, "compose")
def compose_cmd(
    fo: Annotated[
        str | None, typer.Option("--fo", help="FO id: compose its one-vs-rest scenes.")
    ] = None,
    all_fos: Annotated[
        bool, typer.Option("--all", help="Compose for every FO that has cutouts.")
    ] = False,
    present: Annotated[
        int, typer.Option("--present", min=0, help="Scenes holding the target.")
    ] = 256,
    absent: Annotated[
        int, typer.Option("--absent", min=0, help="Scenes without it (hard negatives).")
    ] = 64,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Same seed, same scenes.")] = 0,
    size: Annotated[
        int | None,
        typer.Option(
            "--size", min=32, max=4096, help="Scene side in px [default: segmenter.image_size]."
        ),
    ] = None,
    include_flagged: Annotated[
        bool, typer.Option("--include-flagged", help="Also use cutouts flagged by `cutout`.")
    ] = False,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Copy-paste training scenes of an FO among the others, with COCO masks.

    Present scenes hold the target and 0-3 other FOs; absent scenes hold no target and mostly
    a member of its similar group. Writes scenes/<fo>/images/NNNNNN.jpg, annotations.json
    (COCO, RLE masks of every visible FO; each image has "present" and "target") and
    contact_sheet.png. Deterministic per --seed.
    """
    from fomtool.data.compose import compose_all, compose_fo

    if bool(fo) == all_fos:
        raise FomtoolError("give --fo ID or --all (one of them)")
    ws = Workspace.open(workspace)
    if all_fos:
        totals, rows = compose_all(ws, present, absent, seed, size, include_flagged)
        finish("compose", totals, json_out, quiet, rows=rows)
    else:
        summary = compose_fo(ws, fo, present, absent, seed, size, include_flagged)
        finish("compose", summary, json_out, quiet)


# ---------------------------------------------------------------------------------------------
# cameras (fomtool/cameras/devices.py)


@command(app, "cameras")
def cameras_cmd(
    devices: Annotated[
        list[str] | None,
        typer.Argument(help="Probe only these: a camera index, a /dev path or a video file."),
    ] = None,
    probe: Annotated[
        bool, typer.Option("--probe", help="Open every device and report the mode it delivers.")
    ] = False,
    width: Annotated[
        int | None,
        typer.Option("--width", min=1, help="Width to request [default: cameras.width]."),
    ] = None,
    height: Annotated[
        int | None,
        typer.Option("--height", min=1, help="Height to request [default: cameras.height]."),
    ] = None,
    fps: Annotated[
        float | None, typer.Option("--fps", min=1, help="Rate to request [default: cameras.fps].")
    ] = None,
    fourcc: Annotated[
        str | None, typer.Option("--fourcc", help="Pixel format [default: cameras.fourcc].")
    ] = None,
    sheet: Annotated[
        Path | None,
        typer.Option("--sheet", help="Write a contact sheet of the probed frames (.jpg/.png)."),
    ] = None,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """List video devices (names, by-id links, RealSense colour nodes); --probe opens them."""
    from fomtool.cameras.devices import survey

    cams = Workspace.open(workspace).settings["cameras"]
    mode = {
        "width": width or cams["width"],
        "height": height or cams["height"],
        "fps": fps or cams["fps"],
        "fourcc": fourcc or cams["fourcc"],
    }
    rows, frames = survey(devices, probe or bool(devices), mode)
    if sheet is not None and frames:
        from fomtool.data.images import contact_sheet, write_image

        labels, images = zip(*frames, strict=True)
        write_image(sheet, contact_sheet(list(images), list(labels), tile=240, cols=4))
    summary = {
        "devices": len(rows),
        "realsense_colour": [r["device"] for r in rows if r.get("role") == "colour"],
        "probed": len(frames),
        "sheet": str(sheet) if sheet is not None and frames else None,
    }
    if not rows and not json_out:
        if not quiet:
            stdout.print("no video devices found")
        return
    keys = [k for k in ("device", "name", "role", "formats", "by_id", "probe", "first_frame_s")
            if any(k in r for r in rows)]  # fmt: skip
    table = [{k: r.get(k, "") for k in keys} for r in rows]
    finish("cameras", summary, json_out, quiet, rows=rows if json_out else table)


# ---------------------------------------------------------------------------------------------
# sim world | sim testset | sim view (fomtool/sim/world.py, testset.py, view.py)

sim_app = typer.Typer(
    help="The simulated lab: its world of FOs, robot-camera test sets, a picture of it.",
    no_args_is_help=True,
    rich_markup_mode=None,
)
app.add_typer(sim_app, name="sim")


@command(sim_app, "world")
def sim_world_cmd(
    seed: Annotated[
        int, typer.Option("--seed", min=0, help="World seed; 0 is the documented SYN-30 world.")
    ] = 0,
    arm: Annotated[
        bool, typer.Option("--arm/--no-arm", help="Put the simulated PiPER arm in the scene.")
    ] = True,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Generate the simulated world (world/) and its 30 FO cards (fos/); creates the workspace."""
    from fomtool.sim.world import describe, generate_world, write_world

    ws = Workspace.create(workspace)
    spec = generate_world(seed)
    summary = write_world(ws, spec, with_arm=arm)
    finish("sim world", summary, json_out, quiet, rows=describe(spec))


@command(sim_app, "testset")
def sim_testset_cmd(
    name: Annotated[
        str | None,
        typer.Argument(help="Test-set name [default: SYN-30-S or SYN-30-C by --kind]."),
    ] = None,
    kind: Annotated[
        str, typer.Option("--kind", help="standard (~2 FOs/image) or challenge (~3, cluttered).")
    ] = "standard",
    images: Annotated[
        int | None,
        typer.Option("--images", min=1, help="Images [default: 600 standard, 400 challenge]."),
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option("--seed", min=0, help="Placement seed, < 1000 [default: 1 / 2 by kind]."),
    ] = None,
    overwrite: Annotated[
        bool,
        typer.Option("--overwrite", help="Replace a same-named test set this stage did not make."),
    ] = False,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Render a robot-camera test set of the world with exact masks (testsets/<name>/)."""
    from fomtool.sim.testset import make_testset

    ws = Workspace.open(workspace)
    finish("sim testset", make_testset(ws, name, kind, images, seed, overwrite), json_out, quiet)


@command(sim_app, "view")
def sim_view_cmd(
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Also write a compact copy here (e.g. docs/sim_view.png)."),
    ] = None,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the sample scenes.")] = 0,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Write world/view.png: every FO by similar group, sample scenes from both cameras."""
    from fomtool.sim.view import make_view

    finish("sim view", make_view(Workspace.open(workspace), out, seed), json_out, quiet)


# ---------------------------------------------------------------------------------------------
# register, memory, eval-seg (fomtool/memory/, fomtool/evaluation/)

MethodOpt = Annotated[
    str,
    typer.Option(
        "--method", help="fom (the FO memory) or a learned baseline: text-token, ptsam, m2c."
    ),
]


@command(app, "register")
def register_cmd(
    fo: Annotated[
        list[str] | None,
        typer.Option(
            "--fo", metavar="ID", help="FO id to register; repeat for several (one shared pool)."
        ),
    ] = None,
    all_fos: Annotated[
        bool, typer.Option("--all", help="Every FO; scenes' vision passes are shared.")
    ] = False,
    method: MethodOpt = "fom",
    epochs: Annotated[
        int | None,
        typer.Option("--epochs", min=1, help="Epochs over the scene pool [default: 30]."),
    ] = None,
    present: Annotated[
        int | None, typer.Option("--present", min=1, help="Target-present scenes [default: 256].")
    ] = None,
    absent: Annotated[
        int | None, typer.Option("--absent", min=0, help="Target-absent scenes [default: 64].")
    ] = None,
    lr: Annotated[
        float | None, typer.Option("--lr", help="AdamW lr [default: 1e-4; m2c 5e-4 cosine].")
    ] = None,
    weight_decay: Annotated[
        float | None,
        typer.Option("--weight-decay", help="AdamW weight decay [default: 0.1; m2c 0]."),
    ] = None,
    batch: Annotated[
        int | None, typer.Option("--batch", min=1, help="Scenes per step [default: 8].")
    ] = None,
    clip: Annotated[
        float | None, typer.Option("--clip", help="Gradient-norm clip [default: 1.0].")
    ] = None,
    absent_weight: Annotated[
        float | None,
        typer.Option("--absent-weight", help="lambda of L_absent (presence only) [default: 0.1]."),
    ] = None,
    affine: Annotated[
        bool, typer.Option("--affine", help="fom: W(C + delta) + b (the release) instead of WC.")
    ] = False,
    seed: Annotated[
        int | None, typer.Option("--seed", min=0, help="Scenes, order, init [default: 0].")
    ] = None,
    val_present: Annotated[
        int | None,
        typer.Option("--val-present", min=1, help="Held-out present scenes [default: 32]."),
    ] = None,
    val_absent: Annotated[
        int | None,
        typer.Option("--val-absent", min=0, help="Held-out absent scenes [default: 16]."),
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue interrupted runs; skip finished FOs.")
    ] = False,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Learn FO memories one-vs-rest on composed scenes (memory/<fo>.safetensors)."""
    from fomtool.memory.register import RegisterConfig, register

    if bool(fo) == all_fos:
        raise FomtoolError("give --fo ID or --all (one of them; --fo may repeat)")
    cfg = RegisterConfig.for_method(
        method, epochs=epochs, present=present, absent=absent, lr=lr,
        weight_decay=weight_decay, batch=batch, clip=clip, absent_weight=absent_weight,
        affine=affine or None, seed=seed, val_present=val_present, val_absent=val_absent,
    )  # fmt: skip
    ws = Workspace.open(workspace)
    totals, rows = register(ws, None if all_fos else fo, cfg, resume=resume)

    if int(os.environ.get("RANK", "0") or 0) == 0:
        collapsed = totals["accept_every_absent"]
        if not json_out:  # counts in the table; the ids are in --json
            totals["without_cutouts"] = len(totals["without_cutouts"])
            totals["accept_every_absent"] = len(collapsed)
        finish("register", totals, json_out, quiet, rows=rows)
        if collapsed and not quiet:
            progress.stderr.print(
                f"warning: {len(collapsed)} memor{'y' if len(collapsed) == 1 else 'ies'} accepted "
                f"every held-out absent scene ({', '.join(collapsed)}): presence says "
                "'present' whatever it sees, so such a memory does not reject "
                "look-alikes; see docs/reproduction-syn30.md",
                markup=False, highlight=False, soft_wrap=True,
            )  # fmt: skip


memory_app = typer.Typer(
    help="Look after the FO memory bank (memory/).", no_args_is_help=True, rich_markup_mode=None
)
app.add_typer(memory_app, name="memory")
MethodFilter = Annotated[
    str | None,
    typer.Option("--method", help="Only this method's bank: fom, text-token, ptsam, m2c."),
]


@command(memory_app, "list")
def memory_list_cmd(
    method: MethodFilter = None,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Every memory in the bank: FO, method, phrase, backbone, best epoch, held-out score.

    An unreadable file is listed with its problem, and the exit status is then 1."""
    from fomtool.memory import bank

    ws = Workspace.open(workspace)
    memories, unreadable = bank.scan_bank(ws, method)
    rows = [{**bank.summary_row(m), "problem": ""} for m in memories]
    rows += [bank.unreadable_row(p, why) for p, why in unreadable]
    summary = {"memories": len(memories), "unreadable": len(unreadable),
               "path": str(ws.memory_dir)}  # fmt: skip
    if not rows and not json_out and not quiet:
        stdout.print(f"the memory bank {ws.memory_dir} is empty")
        return
    finish("memory list", summary, json_out, quiet, rows=rows)
    if unreadable:
        raise FomtoolError(f"{len(unreadable)} of {len(rows)} memory files unreadable, e.g. "
                           f"{unreadable[0][1]}")  # fmt: skip


@command(memory_app, "show")
def memory_show_cmd(
    fo: Annotated[str, typer.Argument(help="FO id.")],
    method: MethodOpt = "fom",
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """One memory's metadata: identity, backbone, training config and final metrics."""
    from fomtool.memory import bank

    ws = Workspace.open(workspace)
    path = bank.memory_path(ws, fo, method)
    if not path.is_file():
        raise FomtoolError(f"FO {fo!r} has no {method} memory ({path})")
    m = bank.read(path)
    metrics = {k: v for k, v in m.metrics.items() if k != "history"}
    info = {
        "fo_id": m.fo_id, "method": m.method, "phrase": m.phrase, "category": m.category,
        "similar_group": m.similar_group, "backbone_sha256": m.backbone_sha256,
        "image_size": m.image_size, "hidden_size": m.hidden_size, "options": m.options,
        "created": m.created, "fomtool_version": m.fomtool_version, "path": str(path),
        "config": m.config, "metrics": metrics,
    }  # fmt: skip
    if json_out:
        info["history"] = m.metrics.get("history", [])
    finish(f"memory {fo}", info, json_out, quiet)


@command(memory_app, "rm")
def memory_rm_cmd(
    fo: Annotated[str, typer.Argument(help="FO id.")],
    method: MethodFilter = None,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Delete an FO's memory (every method, or --method's) and unfinished training state."""
    from fomtool.memory import bank

    ws = Workspace.open(workspace)
    removed = bank.remove(ws, fo, method)
    finish("memory rm", {"fo_id": fo, "removed": [str(p) for p in removed]}, json_out, quiet)


@command(app, "eval-seg")
def eval_seg_cmd(
    testset: Annotated[str, typer.Argument(help="Test set name (testsets/<name>/).")],
    method: Annotated[
        list[str] | None,
        typer.Option(
            "--method",
            metavar="METHOD",
            help="fom, text, text-token, ptsam, m2c; repeat for several [default: fom, text].",
        ),
    ] = None,
    limit: Annotated[
        int | None, typer.Option("--limit", min=1, help="Only the first N images.")
    ] = None,
    overlays: Annotated[
        int, typer.Option("--overlays", min=0, help="Pictured queries of each kind.")
    ] = 4,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Query every test image with every registered FO; Table I metrics per method."""
    from fomtool.evaluation.eval_seg import evaluate, table_rows

    ws = Workspace.open(workspace)
    report = evaluate(ws, testset, method, limit, overlays)
    if "rank" in report:  # torchrun: rank 0 reports
        return
    t = report["timing"]
    lat = t.get("latency") or {}
    o = next(iter(report["overall"].values()))
    summary = {
        "testset": report["testset"],
        "images": report["images"],
        "fos": len(report["fos"]),
        "queries": o["queries"],
        "present / absent / similar": f"{o['present_queries']} / {o['absent_queries']} / "
        f"{o['similar_queries']}",
        "queries_per_s": t["queries_per_s"],
        "text_ms_per_query": lat.get("text_ms", {}).get("mean"),
        "memory_ms_per_query": lat.get("memory_ms", {}).get("mean"),
        "report": report["report_dir"],
    }
    if json_out:
        summary = {**summary, "overall": report["overall"], "timing": t}
    finish("eval-seg (%)", summary, json_out, quiet, rows=table_rows(report))


# ---------------------------------------------------------------------------------------------
# locate (fomtool/seg/locate.py)


@command(app, "locate")
def locate_cmd(
    image: Annotated[Path, typer.Argument(help="An image file (jpg, png, ...).")],
    phrase: Annotated[
        str | None, typer.Option("--phrase", help='A concept phrase, e.g. "red can".')
    ] = None,
    fo: Annotated[
        str | None,
        typer.Option("--fo", help="An FO id: prompt with its memory if registered, else its card."),
    ] = None,
    threshold: Annotated[
        float, typer.Option("--threshold", help="Accept score = object x presence >= this.")
    ] = 0.5,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Overlay PNG [default: reports/locate/<image stem>.png]."),
    ] = None,
    no_memory: Annotated[
        bool, typer.Option("--no-memory", help="With --fo: use the card's phrase, not the memory.")
    ] = False,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Segment one image for a phrase or an FO: boxes, scores and an overlay picture."""
    from fomtool.memory.locate import check_request, has_memory, locate_memory
    from fomtool.seg.locate import locate

    ws = Workspace.open(workspace)
    check_request(ws, image, fo, no_memory, out)
    if fo and not phrase and not no_memory and has_memory(ws, fo):
        summary, rows = locate_memory(ws, image, fo, threshold, out)  # memory engineer
    else:
        summary, rows = locate(ws, image, phrase, fo, threshold, out)
    finish("locate", summary, json_out, quiet, rows=rows)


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
    _signal_exit(exit_status(summary))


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
        _print_problems(rows)
    bad = [r for r in rows if r["problems"]]
    if bad:
        raise FomtoolError(f"{len(bad)} of {len(rows)} episodes failed validation")


def _print_problems(rows: list[dict[str, Any]]) -> None:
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
# train (fomtool/policies/)


@command(app, "train")
def train_cmd(
    policy: Annotated[
        str,
        typer.Option("--policy", help=f"{policy_names(notes=True)}."),
    ],
    task: Annotated[str, typer.Option("--task", help="The task of demos/<task>/.")],
    preset: Annotated[
        str, typer.Option("--preset", help="paper (section IV-B; a GPU job) or cpu.")
    ] = "cpu",
    run: Annotated[
        str,
        typer.Option("--run", "--run-name",
                     help="Run name: policies/<task>/<policy>/<run>/ (torchrun: --run-name)."),
    ] = "run1",
    masks: Annotated[
        str,
        typer.Option("--masks", help="FSAE masks: segmenter (FOM-SAM3; also spelt fom) or "
                     "oracle (simulator truth), as rollout's --masks."),
    ] = "segmenter",
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue the run exactly from its last.pt.")
    ] = False,
    steps: Annotated[int | None, typer.Option("--steps", min=1, help="Training steps.")] = None,
    batch_size: Annotated[int | None, typer.Option("--batch-size", min=1)] = None,
    lr: Annotated[float | None, typer.Option("--lr", min=0.0, help="Learning rate.")] = None,
    weight_decay: Annotated[float | None, typer.Option("--weight-decay", min=0.0)] = None,
    settings: Annotated[
        list[str] | None,
        typer.Option("--set", help="Any other setting, KEY=VALUE (JSON value), repeatable."),
    ] = None,
    val_episodes: Annotated[
        int | None,
        typer.Option("--val-episodes", min=0, help="Held-out episodes [default: a tenth, >= 1]."),
    ] = None,
    checkpoint_every: Annotated[
        int, typer.Option("--checkpoint-every", min=0, help="Steps [default: a tenth of them].")
    ] = 0,
    log_every: Annotated[int, typer.Option("--log-every", min=1)] = 10,
    seed: Annotated[int, typer.Option("--seed", min=0)] = 0,
    device: Annotated[str, typer.Option("--device", help="auto, cpu, cuda, cuda:N.")] = "auto",
    threads: ThreadsOpt = 0,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Train a policy on the recorded demonstrations of a task.

    The segmenter runs once over every frame of both views (with each episode's FO memories)
    and what the policy needs is cached under cache/policies/<task>/, keyed by the segmenter,
    image size and memory checksums: a second run reuses it. Writes
    policies/<task>/<policy>/<run>/ (last.pt, checkpoints/, train_log.jsonl, loss_curve.png,
    policy.json), as safetensors checkpoints that hold no pickle (an older fomtool's are
    converted once). Never overwrites a run: give --resume or a new --run. A new run leaves
    out the demonstrations cut short (stopped by a signal, or the demonstrator failed), those
    `demos validate` flags and those of another task, each with a warning, and names them
    under left_out. Multi-GPU: torchrun --nproc_per_node N -m fomtool.cli train ...
    """
    from fomtool.policies.factory import get_policy
    from fomtool.policies.train import TrainOptions, parse_settings, train

    get_policy(policy)
    overrides = parse_settings(settings or [])
    for key, value in (("steps", steps), ("batch_size", batch_size), ("lr", lr),
                       ("weight_decay", weight_decay)):  # fmt: skip
        if value is not None:
            overrides[key] = value
    ws = Workspace.open(workspace)
    opts = TrainOptions(policy=policy, task=task, preset=preset, run=run, masks=masks,
                        resume=resume, seed=seed, val_episodes=val_episodes,
                        checkpoint_every=checkpoint_every, log_every=log_every, device=device,
                        threads=threads, overrides=overrides)  # fmt: skip
    summary = train(ws, opts)
    if int(os.environ.get("RANK", "0")) == 0:  # torchrun: one summary, from rank 0
        finish("train", summary, json_out, quiet)


# ---------------------------------------------------------------------------------------------
# rollout | rollout report (fomtool/rollout/)


rollout_app = typer.Typer(
    rich_markup_mode=None,
    invoke_without_command=True,
)
app.add_typer(rollout_app, name="rollout")


def _rollout(
    ctx: typer.Context,
    policy: Annotated[
        str | None,
        typer.Option("--policy", help=f"{policy_names(last=' or ')} (as trained)."),
    ] = None,
    task: Annotated[str | None, typer.Option("--task", help="The task of the policy.")] = None,
    run: Annotated[
        str | None,
        typer.Option("--run", help="Run name: policies/<task>/<policy>/<run> [default: latest]."),
    ] = None,
    robot: Annotated[
        str | None, typer.Option("--robot", help="sim or piper [default: robot.kind].")
    ] = None,
    setting: Annotated[
        str, typer.Option("--setting", help="demo, distractors, similar or reuse.")
    ] = "demo",
    active: Annotated[
        str | None,
        typer.Option("--active", help="The FO to handle [default: the demonstrations'; reuse: "
                     "the SimilarFO, default its first group mate]."),
    ] = None,
    passive: Annotated[
        str | None, typer.Option("--passive", help="Where it goes [default: the demonstrations'].")
    ] = None,
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Episodes to run.")] = 10,
    seed: Annotated[
        int, typer.Option("--seed", min=0, help="Simulation: the scenes (placements per episode).")
    ] = 0,
    masks: Annotated[
        str,
        typer.Option("--masks", help="FSAE masks: segmenter (FOM-SAM3) or oracle (sim truth)."),
    ] = "segmenter",
    time_limit: Annotated[
        float | None,
        typer.Option("--time-limit", help="Seconds per episode [default: per task, 40-45]."),
    ] = None,
    hold: Annotated[
        int, typer.Option("--hold", min=0, help="Ticks a lost FO keeps its last detection.")
    ] = 3,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue an earlier rollout of the same settings.")
    ] = False,
    paced: Annotated[
        bool, typer.Option("--paced", help="Simulation: hold the loop to the wall clock.")
    ] = False,
    device: Annotated[str, typer.Option("--device", help="cpu, cuda, cuda:N.")] = "cpu",
    threads: ThreadsOpt = 0,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Run a trained policy on the simulated or real arm; `rollout report` prints Table II.

    fomtool rollout --policy P --task T [options] runs --episodes episodes; fomtool rollout
    report [--json] tabulates every summary of the workspace. Every 10 Hz tick the segmenter
    finds the FOs (their memories) in both views, FSAE and the policy give an action, and
    five linearly interpolated 50 Hz commands go through the driver and its safety caps.
    --robot sim steps the simulation in simulated time with the setting's scene for each
    episode (fixed by --seed and the episode number); an episode ends when the task's check
    holds, or fails at its time limit; the arm then returns to its initial pose. Ctrl-C
    (SIGINT) or SIGTERM stops the arm, finishes the episode's recording and exits 130 or
    143. Writes rollouts/<task>/<policy>/<setting>/ (<policy>-oracle with --masks oracle):
    episode_NNNNNN.mcap (the demonstration schema plus /policy/chunk,
    /fo/detections/<camera>, /robot/commands; `fomtool demos info` reads them),
    episode_NNNNNN.png (eight frames of the static view, to look at) and summary.json,
    rewritten after every episode (--resume continues it, never dropping a finished episode:
    fewer --episodes than the folder holds is refused).
    """
    if ctx.invoked_subcommand is not None:
        if policy or task:
            raise FomtoolError(f"`rollout {ctx.invoked_subcommand}` takes no --policy/--task")
        return
    if not policy or not task:
        raise FomtoolError("give --policy and --task (or `fomtool rollout report`)")
    from fomtool.robots.controls import exit_status
    from fomtool.rollout.runner import RolloutOptions, run_rollouts

    ws = Workspace.open(workspace)
    opts = RolloutOptions(policy=policy, task=task, run=run,
                          robot=robot or ws.settings["robot"]["kind"], setting=setting,
                          active=active, passive=passive, episodes=episodes, seed=seed,
                          masks=masks, time_limit_s=time_limit, hold_ticks=hold, resume=resume,
                          paced=paced, device=device, threads=threads)  # fmt: skip
    summary, rows = run_rollouts(ws, opts)
    table = {k: summary.get(k) for k in ("task", "policy", "run", "setting", "masks", "demo_fo",
                                         "target", "successes", "n", "stopped_by", "wall_s",
                                         "overruns", "skipped_ticks", "timing_ms",
                                         "command_lag_ms") if k in summary}  # fmt: skip
    finish("rollout", summary if json_out else table, json_out, quiet,
           rows=None if json_out else rows)  # fmt: skip
    _signal_exit(exit_status(summary))


rollout_app.callback()(_guarded(_rollout))


@command(rollout_app, "report")
def rollout_report_cmd(
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Table II (task x setting, successes out of n, totals), the reuse table and how the
    episodes ended (reasons; touched the target, moved a confuser) from every
    rollouts/<task>/<policy>/<setting>/summary.json; a cell not run shows as a dash."""
    from fomtool.rollout.report import load_summaries, render, table2, to_json

    ws = Workspace.open(workspace)
    problems: list[str] = []
    table = table2(load_summaries(ws.root, problems))
    table["problems"] = problems + table["problems"]
    if json_out:
        sys.stdout.write(to_json(table) + "\n")
        return
    for line in table["problems"]:
        progress.stderr.print(f"warning: {line}", markup=False, highlight=False)
    if not quiet:
        # the tables are laid out for 100 columns: narrower (a pipe, a log) would fold them
        wide = Console(width=max(stdout.width, 100))
        for t in render(table):
            wide.print(t)


def main() -> None:
    if distributed.rank_world()[1] <= 1:
        app(prog_name="fomtool")
        return
    try:  # a torchrun rank: no interpreter teardown (see fomtool/distributed.py)
        app(prog_name="fomtool")
    except SystemExit as e:
        distributed.exit_rank(e.code)
    distributed.exit_rank(0)


if __name__ == "__main__":
    main()
