"""Share of ticks whose FO detection was fresh, held over or lost, per FO and view, over
rollout folders (the `/fo/detections/*` topics of the recordings). The recipe of the
"detections in the loop" figures in docs/rollout.md.

    .venv/bin/python docs/table2/2026-12-18_ws120/detection_states.py ROLLOUT_FOLDER...
"""

import collections
import json
import sys
from pathlib import Path

from mcap.reader import make_reader

STATES = ("fresh", "held", "lost")

for folder in sys.argv[1:]:
    counts: collections.Counter = collections.Counter()
    for path in sorted(Path(folder).glob("episode_*.mcap")):
        with open(path, "rb") as f:
            topics = ["/fo/detections/static", "/fo/detections/wrist"]
            for _, channel, message in make_reader(f).iter_messages(topics=topics):
                view = channel.topic.rsplit("/", 1)[1]
                for det in json.loads(message.data)["fos"]:
                    counts[(det["role"], view, det["state"])] += 1
    print(folder)
    for role, view in sorted({k[:2] for k in counts}):
        total = sum(counts[(role, view, s)] for s in (*STATES, "oracle", "text"))
        shares = ", ".join(f"{s} {100 * counts[(role, view, s)] / total:.1f} %" for s in STATES)
        print(f"  {role}@{view}: {shares} ({total} ticks)")
