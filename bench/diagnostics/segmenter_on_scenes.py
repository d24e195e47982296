"""Which object FOM-SAM3 finds for the target in the rollout settings' scenes, against the

The code and its options: fomtool/diagnostics/segmenter_on_scenes.py (`--help`)."""

import sys

from fomtool.diagnostics.segmenter_on_scenes import main

if __name__ == "__main__":
    sys.exit(main())
