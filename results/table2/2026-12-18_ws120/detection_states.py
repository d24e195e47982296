"""Share of ticks whose FO detection was fresh, held over or lost, per FO and view, over
rollout folders (the `/fo/detections/*` topics of the recordings). The recipe of the
"detections in the loop" figures in docs/rollout.md.

    .venv/bin/python results/table2/2026-12-18_ws120/detection_states.py ROLLOUT_FOLDER...
    .venv/bin/python results/table2/2026-12-18_ws120/detection_states.py --split GRASPS.json FOLDER...

With `--split`, a `bench/rollout_grasps.py --json` result for the same folders, each
episode's ticks are counted apart before and after its first gripper closing (ticks timed
from the episode's first detection message).
"""

import collections
import json
import sys
from pathlib import Path

from mcap.reader import make_reader

STATES = ("fresh", "held", "lost")

args = sys.argv[1:]
first_closing: dict[str, float] = {}
if args[:1] == ["--split"]:
    for folder, result in json.loads(Path(args[1]).read_text()).items():
        for ep in result["episodes"]:
            if ep.get("t_s") is not None:
                first_closing[f"{Path(folder).name}/{ep['episode']}"] = ep["t_s"]
    args = args[2:]

for folder in args:
    counts: collections.Counter = collections.Counter()
    for path in sorted(Path(folder).glob("episode_*.mcap")):
        split_s = first_closing.get(f"{path.parent.name}/{path.name}")
        t0 = None
        with open(path, "rb") as f:
            topics = ["/fo/detections/static", "/fo/detections/wrist"]
            for _, channel, message in make_reader(f).iter_messages(topics=topics):
                t0 = message.log_time if t0 is None else t0
                view = channel.topic.rsplit("/", 1)[1]
                if first_closing:
                    before = split_s is not None and (message.log_time - t0) / 1e9 < split_s
                    view += " before first closing" if before else " after"
                for det in json.loads(message.data)["fos"]:
                    counts[(det["role"], view, det["state"])] += 1
    print(folder)
    for role, view in sorted({k[:2] for k in counts}):
        total = sum(counts[(role, view, s)] for s in (*STATES, "oracle", "text"))
        shares = ", ".join(f"{s} {100 * counts[(role, view, s)] / total:.1f} %" for s in STATES)
        print(f"  {role}@{view}: {shares} ({total} ticks)")
