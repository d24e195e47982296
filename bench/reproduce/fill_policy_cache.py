"""Fill a policy's training cache (cache/policies/<task>/) from the last demonstration

The code and its options: fomtool/diagnostics/fill_policy_cache.py (`--help`)."""

import sys

from fomtool.diagnostics.fill_policy_cache import main

if __name__ == "__main__":
    sys.exit(main())
