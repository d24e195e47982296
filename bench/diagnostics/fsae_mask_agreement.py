"""How well FOM-SAM3 sees the FOs on the policy's own views: the FSAE cache of a run trained

The code and its options: fomtool/diagnostics/fsae_mask_agreement.py (`--help`)."""

import sys

from fomtool.diagnostics.fsae_mask_agreement import main

if __name__ == "__main__":
    sys.exit(main())
