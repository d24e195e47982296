"""What every `fomtool` subcommand shares: the app, the common options, the conventions.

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

from fomtool import __version__, progress
from fomtool.errors import Terminated, error_line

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
        return group.command(name, **kwargs)(guarded(fn))

    return decorate


def guarded(fn: Callable) -> Callable:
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


def signal_exit(status: int) -> None:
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
