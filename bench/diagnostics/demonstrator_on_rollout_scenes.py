"""The scripted demonstrator on the rollout settings' own scenes: can the task be done there

The code and its options: fomtool/diagnostics/demonstrator_on_rollout_scenes.py (`--help`)."""

import sys

from fomtool.diagnostics.demonstrator_on_rollout_scenes import main

if __name__ == "__main__":
    sys.exit(main())
