"""How much look-alikes standing beside the target change a trained policy's first plan, with
the target's mask held fixed.

The code and its options: fomtool/diagnostics/lookalike_context.py (`--help`)."""

import sys

from fomtool.diagnostics.lookalike_context import main

if __name__ == "__main__":
    sys.exit(main())
