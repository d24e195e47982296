"""`python -m fomtool.cli` (torchrun -m fomtool.cli ...): the command line."""

from fomtool.cli import main

main()
