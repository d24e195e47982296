"""The segmenter's recall on the views a policy made for itself: every recorded rollout

The code and its options: fomtool/diagnostics/segmenter_in_rollouts.py (`--help`)."""

import sys

from fomtool.diagnostics.segmenter_in_rollouts import main

if __name__ == "__main__":
    sys.exit(main())
