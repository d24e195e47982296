"""`fomtool` sim world | sim testset | sim view: the simulated lab."""

from __future__ import annotations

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
)
from fomtool.workspace import Workspace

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
