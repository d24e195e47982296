"""The torchrun gather-and-exit stage of tests/test_distributed.py, repeated beside a busy core:
how many runs end cleanly, how long each took, and the stack dump of any that hung.

Two CI runs of this loop (then a test) hung: one silently for 240 s, one for 300 s with the
rank's stack in `import torch` itself. Runs on a loaded 2-core machine here end in 7-9 s.

    .venv/bin/python bench/diagnostics/torchrun_shutdown_under_load.py [--runs 30] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
from test_distributed import ENV, STAGE, TWO_RANKS  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--hang-s", type=int, default=200, help="a run longer than this is a hang")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    runs = []
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # so the busy loop is killed too
    with tempfile.TemporaryDirectory() as tmp:
        stage = Path(tmp) / "stage.py"
        stage.write_text(STAGE)
        cmd = [*TWO_RANKS, str(stage)]
        load = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            for i in range(args.runs):
                t0 = time.perf_counter()
                try:
                    r = subprocess.run(cmd, env=ENV, capture_output=True, text=True,
                                       timeout=args.hang_s)  # fmt: skip
                    rc, err = r.returncode, r.stderr
                except subprocess.TimeoutExpired as e:
                    rc, err = None, (e.stderr or b"").decode(errors="replace")
                clean = rc == 0 and "terminate called" not in err and "Traceback" not in err
                runs.append({"run": i, "rc": rc, "clean": clean,
                             "seconds": round(time.perf_counter() - t0, 1),
                             **({} if clean else {"stderr": err[-8000:]})})  # fmt: skip
                if not args.json:
                    tail = "" if clean else ", NOT clean"
                    print(f"run {i}: rc {rc}, {runs[-1]['seconds']} s{tail}")
        finally:
            load.kill()
            load.wait()
    report = {"runs": len(runs), "clean": sum(r["clean"] for r in runs),
              "max_seconds": max(r["seconds"] for r in runs), "cores": os.cpu_count(),
              "failures": [r for r in runs if not r["clean"]]}  # fmt: skip
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(f"{report['clean']}/{report['runs']} clean, longest {report['max_seconds']} s")
        for f in report["failures"]:
            print(f"--- run {f['run']} (rc {f['rc']}):\n{f['stderr']}")


if __name__ == "__main__":
    main()
