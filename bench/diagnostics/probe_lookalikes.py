"""Can a segmenter's frozen vision features tell an FO from its look-alikes at all?

The code and its options: fomtool/diagnostics/probe_lookalikes.py (`--help`)."""

from fomtool.diagnostics.probe_lookalikes import main

if __name__ == "__main__":
    main()
