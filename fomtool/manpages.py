"""Man pages generated from the CLI itself, so they cannot drift: `python -m fomtool.manpages man/`.

A test regenerates them and compares with `man/`.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from fomtool import __version__


def _esc(text: str) -> str:
    lines = []
    for line in (text or "").replace("\\", "\\\\").splitlines():
        line = line.rstrip()
        if line.startswith((".", "'")):
            line = "\\&" + line
        lines.append(line)
    return "\n".join(lines)


def _walk(cmd, path: list[str]):
    yield path, cmd
    if hasattr(cmd, "commands"):
        for name in sorted(cmd.commands):
            yield from _walk(cmd.commands[name], [*path, name])


def _page(path: list[str], cmd, ctx) -> str:
    name = "-".join(path)
    short = (cmd.get_short_help_str(limit=80) or "").strip()
    out = [
        f'.TH "{name.upper()}" 1 "" "fomtool {__version__}" "fomtool manual"',
        ".SH NAME",
        f"{_esc(name)} \\- {_esc(short)}",
        ".SH SYNOPSIS",
        f".B {' '.join(path)}",
        _esc(" ".join(cmd.collect_usage_pieces(ctx))),
    ]
    if cmd.help:
        out += [".SH DESCRIPTION", _esc(cmd.help.strip())]
    if hasattr(cmd, "commands"):
        out.append(".SH COMMANDS")
        for sub in sorted(cmd.commands):
            c = cmd.commands[sub]
            out += [
                ".TP",
                f".B {sub}",
                _esc(c.get_short_help_str(limit=100)),
                f"See \\fB{name}-{sub}\\fR(1).",
            ]
    params = [p for p in cmd.get_params(ctx) if not getattr(p, "hidden", False)]
    args = [p for p in params if p.param_type_name == "argument"]
    opts = [p for p in params if p.param_type_name == "option"]
    if args:
        out.append(".SH ARGUMENTS")
        for a in args:
            out += [".TP", f".I {a.name.upper()}", _esc(getattr(a, "help", "") or "")]
    if opts:
        out.append(".SH OPTIONS")
        for o in opts:
            rec = o.get_help_record(ctx)
            if rec:
                out += [".TP", f".B {_esc(rec[0])}", _esc(rec[1])]
    out += [
        ".SH EXIT STATUS",
        "0 on success; 1 with one line on stderr for bad input;",
        "2 for a usage error.",
        ".SH SEE ALSO",
        "\\fBfomtool\\fR(1), README.md",
        "",
    ]
    return "\n".join(out)


def generate() -> dict[str, str]:
    """{file name: roff text} for fomtool and every subcommand."""
    from fomtool.cli import app

    root = typer.main.get_command(app)
    pages = {}
    for path, cmd in _walk(root, ["fomtool"]):
        # typer vendors its own click: take the context class from the command itself
        ctx = type(cmd).context_class(cmd, info_name=" ".join(path))
        pages["-".join(path) + ".1"] = _page(path, cmd, ctx)
    return pages


def write(folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    pages = generate()
    for stale in folder.glob("fomtool*.1"):
        if stale.name not in pages:
            stale.unlink()
    written = []
    for fname, text in pages.items():
        p = folder / fname
        p.write_text(text, "utf-8")
        written.append(p)
    return written


if __name__ == "__main__":
    for p in write(Path(sys.argv[1] if len(sys.argv) > 1 else "man")):
        print(p)
