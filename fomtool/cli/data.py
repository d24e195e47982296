"""`fomtool` init, capture, cutout, compose, cameras: the workspace and the photos of its FOs."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from fomtool.cli.common import (
    JsonOpt,
    QuietOpt,
    WorkspaceOpt,
    app,
    command,
    finish,
    stdout,
)
from fomtool.errors import FomtoolError
from fomtool.workspace import Workspace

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
