"""The `fomtool` command line, by command group: parse, call the library, print; no logic of
its own. `common.py` holds the conventions every subcommand follows; `data.py` (init, capture,
cutout, compose, cameras), `sim.py`, `memory.py` (register, memory, eval-seg, locate),
`demos.py` (record-demo, demos) and `policy.py` (train, rollout) the commands, registered on
`app` in this order.
"""

from __future__ import annotations

from fomtool import distributed
from fomtool.cli.common import app

# isort: off
# importing a group registers its commands on `app`: `fomtool --help` lists them in this order
from fomtool.cli import data, sim, memory, demos, policy  # noqa: F401, E402
# isort: on

__all__ = ["app", "main"]


def main() -> None:
    if distributed.rank_world()[1] <= 1:
        app(prog_name="fomtool")
        return
    try:  # a torchrun rank: no interpreter teardown (see fomtool/distributed.py)
        app(prog_name="fomtool")
    except SystemExit as e:
        distributed.exit_rank(e.code)
    distributed.exit_rank(0)

