"""How far from the can's centre a grasp may close and still succeed (the demonstrator's grasp
moved by each distance).

The code and its options: fomtool/diagnostics/grasp_tolerance.py (`--help`)."""

import sys

from fomtool.diagnostics.grasp_tolerance import main

if __name__ == "__main__":
    sys.exit(main())
