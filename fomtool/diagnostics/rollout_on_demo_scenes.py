"""A trained run rolled out on the scenes of demonstrations: its own training episodes'
(has it fitted them?) or held-out ones, each scene stood again from the recording's
placements. A policy that fails on the scenes it trained on has not fitted its data; one
that does them and fails on new scenes has not generalised.

    .venv/bin/python bench/diagnostics/rollout_on_demo_scenes.py -w WS --run RUN \\
        --demos DEMO_WS --episodes 0,1,2 [--policy dp] [--task Collect_Can] [--json]

`--demos` is the workspace holding the demonstrations (the run's own by default). The
episodes go to `rollouts/<task>/<policy>-oracle/demo/` of `-w` (oracle masks), as a
rollout's: give it a workspace of its own (a copy of the run) to keep the run's rollouts
apart.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from fomtool.data.episodes import read_episode_meta  # noqa: E402
from fomtool.errors import FomtoolError  # noqa: E402
from fomtool.rollout.runner import RolloutOptions, run_rollouts  # noqa: E402
from fomtool.rollout.scenario import Scenario  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402


def demonstration_scenes(demos: Workspace, task: str, picked: list[int]) -> list[Scenario]:
    """The scenes of the demonstrations `picked` (indices into the task's episodes), as
    episodes 0, 1, ... of the demo setting."""
    paths = sorted(demos.demos_dir(task).glob("episode_*.mcap"))
    if not picked or min(picked) < 0 or max(picked) >= len(paths):
        raise FomtoolError(f"{demos.demos_dir(task)} holds {len(paths)} demonstrations; "
                           f"pick indices 0 to {len(paths) - 1}")  # fmt: skip
    return [Scenario.of_demonstration(read_episode_meta(paths[i]) or {}, j)
            for j, i in enumerate(picked)]  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-w", "--workspace", default=".")
    ap.add_argument("--run", required=True)
    ap.add_argument("--demos", help="the workspace of the demonstrations [-w]")
    ap.add_argument("--episodes", required=True, help="demonstration indices, 0,1,2")
    ap.add_argument("--policy", default="dp")
    ap.add_argument("--task", default="Collect_Can")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    try:
        ws = Workspace.open(args.workspace)
        demos = Workspace.open(args.demos) if args.demos else ws
        picked = [int(i) for i in args.episodes.split(",") if i.strip()]
        scenes = demonstration_scenes(demos, args.task, picked)
        opts = RolloutOptions(policy=args.policy, task=args.task, run=args.run, masks="oracle",
                              episodes=len(scenes), threads=args.threads, resume=True)
        summary, _ = run_rollouts(ws, opts, keys=False, scenes=scenes)
    except (FomtoolError, ValueError) as e:
        print(f"rollout_on_demo_scenes: error: {e}", file=sys.stderr)
        return 1
    out = {**{k: v for k, v in summary.items() if k != "episodes"}, "demonstrations": picked}
    print(json.dumps(out) if args.json else f"{summary['successes']}/{summary['n']} on the "
          f"scenes of demonstrations {args.episodes}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
