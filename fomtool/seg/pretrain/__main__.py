"""`python -m fomtool.seg.pretrain`: render, train, export."""

from fomtool.seg.pretrain.cli import main

main()
