"""A simulated demonstration's recorded actions run back through the rollout's runner: how

The code and its options: fomtool/diagnostics/replay_demo.py (`--help`)."""

import sys

from fomtool.diagnostics.replay_demo import main

if __name__ == "__main__":
    sys.exit(main())
