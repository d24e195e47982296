"""Where the gripper closed in each rollout episode, against the demonstrations: the grasp

The code and its options: fomtool/diagnostics/rollout_grasps.py (`--help`)."""

import sys

from fomtool.diagnostics.rollout_grasps import main

if __name__ == "__main__":
    sys.exit(main())
