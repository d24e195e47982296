"""Measurements that explain results: where grasps miss, what a segmenter finds on rollout
scenes, how masks agree, what features tell look-alikes apart, and the policy cache's filler.

Each module is a command (`python -m fomtool.diagnostics.<name> --help`; the same through
`bench/diagnostics/<name>.py` or `bench/reproduce/fill_policy_cache.py`) and a library the
tests import. The benchmarks of speed and memory are in bench/benchmarks/.
"""

import json
from typing import Any


def print_rows(rows: list[dict[str, Any]], summary: dict[str, Any], as_json: bool) -> None:
    """A diagnostic's result on stdout: one JSON object (`--json`), or a JSON line per
    episode and one for the summary."""
    if as_json:
        print(json.dumps({"summary": summary, "episodes": rows}))
        return
    for r in rows:
        print(json.dumps(r))
    print(json.dumps(summary))
