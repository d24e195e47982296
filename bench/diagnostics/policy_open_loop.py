"""A trained policy stepped through its own recorded demonstrations (open loop): how far its

The code and its options: fomtool/diagnostics/policy_open_loop.py (`--help`)."""

import sys

from fomtool.diagnostics.policy_open_loop import main

if __name__ == "__main__":
    sys.exit(main())
