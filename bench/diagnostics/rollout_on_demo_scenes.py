"""A trained run rolled out on the scenes of demonstrations: its own training episodes'

The code and its options: fomtool/diagnostics/rollout_on_demo_scenes.py (`--help`)."""

import sys

from fomtool.diagnostics.rollout_on_demo_scenes import main

if __name__ == "__main__":
    sys.exit(main())
