"""`fomtool` register, memory, eval-seg, locate: FO memories and segmentation."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from fomtool import progress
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
            help="fom, text, exemplar, text-token, ptsam, m2c; repeat for several [default: "
            "fom, text].",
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
