"""The scripted demonstrator on every task over several seeds: success, duration, peak speeds.

The code and its options: fomtool/diagnostics/check_demonstrator.py (`--help`)."""

import sys

from fomtool.diagnostics.check_demonstrator import main

if __name__ == "__main__":
    sys.exit(main())
