from pathlib import Path

import typer

from fomtool import manpages
from fomtool.cli import app

MAN = Path(__file__).resolve().parents[1] / "man"


def _commands(cmd, path):
    yield path
    for name, sub in sorted(getattr(cmd, "commands", {}).items()):
        yield from _commands(sub, [*path, name])


def test_every_subcommand_has_help(cli):
    root = typer.main.get_command(app)
    paths = list(_commands(root, []))
    assert ["init"] in paths
    for path in paths:
        r = cli(*path, "--help")
        assert r.exit_code == 0, path
        assert "Usage:" in r.stdout


def test_man_pages_in_sync_with_cli():
    pages = manpages.generate()
    on_disk = {p.name: p.read_text() for p in MAN.glob("fomtool*.1")}
    assert set(pages) == set(on_disk), "run `make man`"
    for name, text in pages.items():
        assert on_disk[name] == text, f"{name} is stale: run `make man`"


def test_init_and_missing_workspace(cli, tmp_path):
    r = cli("init", tmp_path / "ws", "--json")
    assert r.exit_code == 0 and (tmp_path / "ws/fomtool.toml").exists()
    assert '"workspace"' in r.stdout
