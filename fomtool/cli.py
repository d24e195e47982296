"""The `fomtool` command line: parse, call the library, print. No logic of its own.

Conventions every subcommand follows:
- `-w/--workspace` (env FOMTOOL_WORKSPACE, default "."), `--json`, `--quiet`;
- progress bars on stderr, a summary table (or one JSON object with --json) on stdout;
- bad input: one line `fomtool: error: ...` on stderr and exit status 1.
"""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from fomtool import __version__, progress
from fomtool.errors import FomtoolError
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


def command(group: typer.Typer, name: str, **kwargs: Any) -> Callable:
    """Register a subcommand whose FomtoolError becomes one stderr line and exit status 1."""

    def decorate(fn: Callable) -> Callable:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kw: Any) -> Any:
            progress.set_enabled(not (kw.get("quiet") or kw.get("json_out")))
            try:
                return fn(*args, **kw)
            except FomtoolError as e:
                print(f"fomtool: error: {e}", file=sys.stderr)
                raise typer.Exit(1) from None
            except KeyboardInterrupt:
                print("fomtool: interrupted", file=sys.stderr)
                raise typer.Exit(130) from None

        return group.command(name, **kwargs)(wrapper)

    return decorate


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
        Path, typer.Argument(help="Directory to create (default: -w or '.').")
    ] = None,  # type: ignore[assignment]
    ws_opt: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Create a workspace: the directory and a fomtool.toml holding every default setting."""
    ws = Workspace.create(workspace or ws_opt)
    finish(
        "init",
        {"workspace": str(ws.root), "settings": str(ws.root / "fomtool.toml")},
        json_out,
        quiet,
    )


def main() -> None:
    app(prog_name="fomtool")


if __name__ == "__main__":
    main()
