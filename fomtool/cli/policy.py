"""`fomtool` train, rollout | rollout report: policies."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from fomtool import progress
from fomtool.cli.common import (
    JsonOpt,
    QuietOpt,
    ThreadsOpt,
    WorkspaceOpt,
    app,
    command,
    finish,
    guarded,
    signal_exit,
    stdout,
)
from fomtool.errors import FomtoolError
from fomtool.policies.factory import policy_names
from fomtool.workspace import Workspace

# ---------------------------------------------------------------------------------------------
# train (fomtool/policies/)


@command(app, "train")
def train_cmd(
    policy: Annotated[
        str,
        typer.Option("--policy", help=f"{policy_names(notes=True)}."),
    ],
    task: Annotated[str, typer.Option("--task", help="The task of demos/<task>/.")],
    preset: Annotated[
        str, typer.Option("--preset", help="paper (section IV-B; a GPU job), cpu (small, 2,000 "
                                           "steps) or cpu-2h (the cpu sizes, 30,000 / 15,000 "
                                           "steps for DP / ACT, the joints read, the boxes "
                                           "normalised, the DP's keypoints on the image: the "
                                           "policy study's recipe, about 2 hours a policy on "
                                           "this project's CPU).")
    ] = "cpu",
    run: Annotated[
        str,
        typer.Option("--run", "--run-name",
                     help="Run name: policies/<task>/<policy>/<run>/ (torchrun: --run-name)."),
    ] = "run1",
    masks: Annotated[
        str,
        typer.Option("--masks", help="FSAE masks: segmenter (FOM-SAM3; also spelt fom) or "
                     "oracle (simulator truth), as rollout's --masks."),
    ] = "segmenter",
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue the run exactly from its last.pt.")
    ] = False,
    steps: Annotated[int | None, typer.Option("--steps", min=1, help="Training steps.")] = None,
    batch_size: Annotated[int | None, typer.Option("--batch-size", min=1)] = None,
    lr: Annotated[float | None, typer.Option("--lr", min=0.0, help="Learning rate.")] = None,
    weight_decay: Annotated[float | None, typer.Option("--weight-decay", min=0.0)] = None,
    settings: Annotated[
        list[str] | None,
        typer.Option("--set", help="Any other setting, KEY=VALUE (JSON value), repeatable."),
    ] = None,
    val_episodes: Annotated[
        int | None,
        typer.Option("--val-episodes", min=0, help="Held-out episodes [default: a tenth, >= 1]."),
    ] = None,
    checkpoint_every: Annotated[
        int, typer.Option("--checkpoint-every", min=0, help="Steps [default: a tenth of them].")
    ] = 0,
    log_every: Annotated[int, typer.Option("--log-every", min=1)] = 10,
    seed: Annotated[int, typer.Option("--seed", min=0)] = 0,
    device: Annotated[str, typer.Option("--device", help="auto, cpu, cuda, cuda:N.")] = "auto",
    threads: ThreadsOpt = 0,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Train a policy on the recorded demonstrations of a task.

    The segmenter runs once over every frame of both views (with each episode's FO memories)
    and what the policy needs is cached under cache/policies/<task>/, keyed by the segmenter,
    image size and memory checksums: a second run reuses it. Writes
    policies/<task>/<policy>/<run>/ (last.pt, checkpoints/, train_log.jsonl, loss_curve.png,
    policy.json), as safetensors checkpoints that hold no pickle (an older fomtool's are
    converted once). Never overwrites a run: give --resume or a new --run. A new run leaves
    out the demonstrations cut short (stopped by a signal, or the demonstrator failed), those
    `demos validate` flags and those of another task, each with a warning, and names them
    under left_out. Multi-GPU: torchrun --nproc_per_node N -m fomtool.cli train ...
    """
    from fomtool.policies.factory import get_policy
    from fomtool.policies.train import TrainOptions, parse_settings, train

    get_policy(policy)
    overrides = parse_settings(settings or [])
    for key, value in (("steps", steps), ("batch_size", batch_size), ("lr", lr),
                       ("weight_decay", weight_decay)):  # fmt: skip
        if value is not None:
            overrides[key] = value
    ws = Workspace.open(workspace)
    opts = TrainOptions(policy=policy, task=task, preset=preset, run=run, masks=masks,
                        resume=resume, seed=seed, val_episodes=val_episodes,
                        checkpoint_every=checkpoint_every, log_every=log_every, device=device,
                        threads=threads, overrides=overrides)  # fmt: skip
    summary = train(ws, opts)
    if int(os.environ.get("RANK", "0")) == 0:  # torchrun: one summary, from rank 0
        finish("train", summary, json_out, quiet)


# ---------------------------------------------------------------------------------------------
# rollout | rollout report (fomtool/rollout/)


rollout_app = typer.Typer(
    rich_markup_mode=None,
    invoke_without_command=True,
)
app.add_typer(rollout_app, name="rollout")


def _rollout(
    ctx: typer.Context,
    policy: Annotated[
        str | None,
        typer.Option("--policy", help=f"{policy_names(last=' or ')} (as trained)."),
    ] = None,
    task: Annotated[str | None, typer.Option("--task", help="The task of the policy.")] = None,
    run: Annotated[
        str | None,
        typer.Option("--run", help="Run name: policies/<task>/<policy>/<run> [default: latest]."),
    ] = None,
    robot: Annotated[
        str | None, typer.Option("--robot", help="sim or piper [default: robot.kind].")
    ] = None,
    setting: Annotated[
        str, typer.Option("--setting", help="demo, distractors, similar or reuse.")
    ] = "demo",
    active: Annotated[
        str | None,
        typer.Option("--active", help="The FO to handle [default: the demonstrations'; reuse: "
                     "the SimilarFO, default its first group mate]."),
    ] = None,
    passive: Annotated[
        str | None, typer.Option("--passive", help="Where it goes [default: the demonstrations'].")
    ] = None,
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Episodes to run.")] = 10,
    seed: Annotated[
        int, typer.Option("--seed", min=0, help="Simulation: the scenes (placements per episode).")
    ] = 0,
    masks: Annotated[
        str,
        typer.Option("--masks", help="FSAE masks: segmenter (FOM-SAM3) or oracle (sim truth)."),
    ] = "segmenter",
    time_limit: Annotated[
        float | None,
        typer.Option("--time-limit", help="Seconds per episode [default: per task, 40-45]."),
    ] = None,
    hold: Annotated[
        int, typer.Option("--hold", min=0, help="Ticks a lost FO keeps its last detection.")
    ] = 3,
    action_steps: Annotated[
        int | None,
        typer.Option("--action-steps", metavar="K",
                     help="Actions executed per predicted chunk [default: the run's: DP 16, "
                          "ACT 0]. ACT: 0 predicts a chunk every tick and temporally "
                          "ensembles, K >= 1 executes K of each chunk; DP: 1 to its horizon. "
                          "Both execute from the chunk's step 1 (the run's action_offset), so "
                          "K is at most the chunk less one."),
    ] = None,
    ensemble_coeff: Annotated[
        float | None,
        typer.Option("--ensemble-coeff", metavar="M",
                     help="ACT's temporal ensemble: the chunk i ticks younger than the oldest "
                          "still overlapping weighs exp(-M i) [default: the run's, 0.01: nearly "
                          "alike]; M < 0 leans on the newer chunks. -1 to 1."),
    ] = None,
    step: Annotated[
        int | None,
        typer.Option("--step", metavar="N", min=1,
                     help="Roll out the run's checkpoint of step N (checkpoints/step_N.pt; a "
                          "point of the training curve) [default: last.pt]."),
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue an earlier rollout of the same settings.")
    ] = False,
    paced: Annotated[
        bool, typer.Option("--paced", help="Simulation: hold the loop to the wall clock.")
    ] = False,
    device: Annotated[str, typer.Option("--device", help="cpu, cuda, cuda:N.")] = "cpu",
    threads: ThreadsOpt = 0,
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Run a trained policy on the simulated or real arm; `rollout report` prints Table II.

    fomtool rollout --policy P --task T [options] runs --episodes episodes; fomtool rollout
    report [--json] tabulates every summary of the workspace. Every 10 Hz tick the segmenter
    finds the FOs (their memories) in both views, FSAE and the policy give an action, and
    five linearly interpolated 50 Hz commands go through the driver and its safety caps.
    --robot sim steps the simulation in simulated time with the setting's scene for each
    episode (fixed by --seed and the episode number); an episode ends when the task's check
    holds, or fails at its time limit; the arm then returns to its initial pose. Ctrl-C
    (SIGINT) or SIGTERM stops the arm, finishes the episode's recording and exits 130 or
    143. Writes rollouts/<task>/<policy>/<setting>/ (<policy>-oracle with --masks oracle):
    episode_NNNNNN.mcap (the demonstration schema plus /policy/chunk,
    /fo/detections/<camera>, /robot/commands; `fomtool demos info` reads them),
    episode_NNNNNN.png (eight frames of the static view, to look at) and summary.json,
    rewritten after every episode (--resume continues it, never dropping a finished episode:
    fewer --episodes than the folder holds is refused).
    """
    if ctx.invoked_subcommand is not None:
        if policy or task:
            raise FomtoolError(f"`rollout {ctx.invoked_subcommand}` takes no --policy/--task")
        return
    if not policy or not task:
        raise FomtoolError("give --policy and --task (or `fomtool rollout report`)")
    from fomtool.robots.controls import exit_status
    from fomtool.rollout.runner import RolloutOptions, run_rollouts

    ws = Workspace.open(workspace)
    opts = RolloutOptions(policy=policy, task=task, run=run,
                          robot=robot or ws.settings["robot"]["kind"], setting=setting,
                          active=active, passive=passive, episodes=episodes, seed=seed,
                          masks=masks, time_limit_s=time_limit, hold_ticks=hold, resume=resume,
                          paced=paced, device=device, threads=threads,
                          action_steps=action_steps, ensemble_coeff=ensemble_coeff,
                          step=step)  # fmt: skip
    summary, rows = run_rollouts(ws, opts)
    table = {k: summary.get(k) for k in ("task", "policy", "run", "setting", "masks", "demo_fo",
                                         "target", "action_steps", "ensemble_coeff", "step",
                                         "successes", "n",
                                         "stopped_by", "wall_s",
                                         "overruns", "skipped_ticks", "timing_ms",
                                         "command_lag_ms") if k in summary}  # fmt: skip
    finish("rollout", summary if json_out else table, json_out, quiet,
           rows=None if json_out else rows)  # fmt: skip
    signal_exit(exit_status(summary))


rollout_app.callback()(guarded(_rollout))


@command(rollout_app, "report")
def rollout_report_cmd(
    workspace: WorkspaceOpt = Path("."),
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Table II (task x setting, successes out of n, totals), the reuse table and how the
    episodes ended (reasons; touched the target, moved a confuser) from every
    rollouts/<task>/<policy>/<setting>/summary.json; a cell not run shows as a dash."""
    from fomtool.rollout.report import load_summaries, render, table2, to_json

    ws = Workspace.open(workspace)
    problems: list[str] = []
    table = table2(load_summaries(ws.root, problems))
    table["problems"] = problems + table["problems"]
    if json_out:
        sys.stdout.write(to_json(table) + "\n")
        return
    for line in table["problems"]:
        progress.stderr.print(f"warning: {line}", markup=False, highlight=False)
    if not quiet:
        # the tables are laid out for 100 columns: narrower (a pipe, a log) would fold them
        wide = Console(width=max(stdout.width, 100))
        for t in render(table):
            wide.print(t)
