"""How precisely could a policy place its grasp from the target's box alone (a polynomial of
the box fitted to the demonstrator's closing joints, held-out TCP error)?

The code and its options: fomtool/diagnostics/grasp_from_box.py (`--help`)."""

import sys

from fomtool.diagnostics.grasp_from_box import main

if __name__ == "__main__":
    sys.exit(main())
