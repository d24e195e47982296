"""Does a trained FSAE policy read where its target is? Its first chunk, planned at tick 0 of

The code and its options: fomtool/diagnostics/policy_box_gain.py (`--help`)."""

import sys

from fomtool.diagnostics.policy_box_gain import main

if __name__ == "__main__":
    sys.exit(main())
