#!/usr/bin/env bash
# The study of issue 35: what makes the oracle-mask policies generalise across placements
# (journal/2026-12-23_policies-that-do-the-task.md). Each row is one change against the
# baseline: its own workspace under $STUDY, its demonstrations, one training run, its open-loop
# error on held-out episodes and its rollouts. Every phase resumes: run the script again after
# any interruption and it continues where it stopped (recordings are topped up, training
# continues from last.pt with --resume, rollouts with --resume); a phase already done is
# skipped. Phases run one after another; RECORDERS and FILLERS put both cores of this machine
# on the two phases that come before any training (the demonstrations and the FSAE cache):
#   RECORDERS=2 FILLERS=2 ROWS=actbn300 bench/reproduce/policy_study.sh   # a base from nothing
#
#   bench/reproduce/policy_study.sh                        # every row of $ROWS, every phase
#   ROWS="clean300" PHASES="record train" bench/reproduce/policy_study.sh
#   nohup nice -n 5 bench/reproduce/policy_study.sh > runs/study/driver.log 2>&1 &
#   (two drivers may run side by side on rows of one base, each its own ROWS, once the base's
#   demonstrations and cache are there: they share nothing they write)
#
# Rows (name: workspace, demonstrations, record-demo --noise, train settings):
#   clean300   ws-clean  300 clean                    dp, oracle masks, cpu-2h
#   dart300    ws-dart   300 kept, --noise $SIGMA     dp, oracle masks, cpu-2h
#   wide300    ws-wide   ws-clean's demonstrations     dp, cpu-2h, down_dims=[64,128,256]
#   noaug300   ws-noaug  ws-clean's demonstrations     dp, cpu-2h without augmentation
#   grip300    ws-grip   ws-clean's demonstrations     dp, cpu-2h, --set gripper=binary
#   joints300  ws-joints ws-clean's demonstrations     noaug300 reading the joints too: --set state=pose+joints
#   rel300     ws-rel    ws-clean's demonstrations     joints300 predicting offsets from the joints:
#              --set joint_targets=relative
#   joints300x8 ws-joints-x8 joints300's run, rolled out with --action-steps 8 (a new chunk every
#              0.8 s instead of 1.6 s: the DP's own n_action_steps of 8 of 16)
#   mix400     ws-mix    ws-clean's 300 + 100 more with --noise $SIGMA   the joints300 recipe
#              (DART's recovery data added to the clean demonstrations; only the 100 new
#              episodes are recorded and cached)
#   pause300   ws-pause  300 recorded with --pauses 3   the joints300 recipe (the demonstrator
#              holds 3x as long at the grasp before closing, and at its other pauses)
#   joints60k  ws-joints60k joints300's run trained on to STEPS=60000 (train --resume --steps:
#              its cosine schedule stretched to the new length, so the rate rises again to
#              half at step 30,000 and decays to 0 at 60,000)
#   joints300f ws-joints-f joints300's run rolled out by the runner of 2026-12-24 (its chunks from
#              step 1, the driver's lead cap: docs/rollout.md, the runner's fidelity); every
#              row rolled out before it ran under the runner before
#   boxnorm300 ws-boxnorm ws-clean's demonstrations  the joints300 recipe with box_norm (each
#              FO-view's box min-max normalised to [-1, 1], as the state is)
#   snoise300  ws-snoise ws-clean's demonstrations   the joints300 recipe with state_noise 0.1
#              (noise on the normalised state in training: the cameras the reliable input)
#   start300   ws-start  ws-clean's demonstrations   boxnorm300 with start_repeat 4 (the windows
#              of each episode's first 16 ticks drawn 4 times as often)
#   fourier300 ws-fourier ws-clean's demonstrations  start300 with box_fourier 4 (each box with
#              its Fourier features: sin, cos of pi 2^j B, j < 4)
#   widebn300  ws-widebn ws-clean's demonstrations   boxnorm300 with the U-Net 64/128/256 wide
#   kpimg300   ws-kpimg  ws-clean's demonstrations   boxnorm300 with keypoint_frame image (the
#              DP's keypoints mapped through their box onto the whole frame: every keypoint
#              moves with the FO, as ACT's box embedding is added to every token)
#   scenedp300, sceneact300 ws-scenedp, ws-sceneact  ws-clean's demonstrations   the scene-level
#              DP and ACT (both whole images, no masks) with the recipe: cpu-2h as of 2026-12-24
#              (joints read, images shifted by up to 4 px; no boxes to normalise)
#   act300     ws-act    ws-clean's demonstrations     act, oracle masks, cpu-2h
#   actbn300   ws-actbn  ws-clean's demonstrations     act with the boxnorm300 recipe (joints,
#              box_norm, the FSAE augmentation off)
#   actchunk   ws-actchunk act300's run, rolled out with --action-steps $ACT_EXEC (29: the
#              whole chunk less its action offset, no temporal ensembling, as LeRobot's ACT
#              runs by default)
#   actbnchunk ws-actbnchunk actbn300's run, rolled out as actchunk
#   actbnnow   ws-actbnnow actbn300's run, rolled out with --action-steps 1 (a chunk every
#              tick as when ensembling, its first action executed: the newest plan alone)
#   actbnrecent ws-actbnrecent actbn300's run, rolled out with --ensemble-coeff $RECENT (-0.1: the
#              temporal ensemble leaning on the newer chunks, each tick's 1.1 times the one
#              before, where 0.01 weighs the plans made far from the object as much as the latest)
#   actpause300 ws-actpause 300 recorded with --pauses 3   the preset as it stands (Ours-ACT):
#              the demonstrator holds 3x as long where it has arrived, before it closes, so that
#              a policy that closes by the clock (Lid_Cup's actbn300: 0.2 s early, on the move)
#              closes inside the standstill
#   actbeside450 ws-actbeside ws-clean's 300 + 150 recorded with --beside 2 (two objects of
#              other categories 5-40 mm beside the can, where the similar setting stands its
#              look-alikes)   actbn300's recipe: does seeing neighbours in training keep the
#              success beside look-alikes?
#   actfourier300 ws-actfourier actbn300's demonstrations   actbn300 with box_fourier 4 (each
#              box with its Fourier features): Lid_Cup's actbn300 plans its first closing 14 mm
#              from the lid on its own training episodes, where a cubic polynomial of the lid's
#              static-view box centre gives the demonstrator's grasp joints to 2.5 mm
#   actlr300   ws-actlr  actbn300's demonstrations   actbn300 at lr 5e-4 (the preset's ACT, 64 wide
#              with two encoder layers, trains at ACT's constant 1e-4, made for 512 wide: its
#              loss still falls at 15,000 steps, 8 epochs of the 300 demonstrations)
#   actfnoise300, actx4300 ws-actfnoise, ws-actx4 actbn300's demonstrations   actbn300 with
#              the in-mask features jittered by half their RMS (feature_noise=0.5), or cropped
#              from the segmenter's x4 FPN map (fsae_level=x4): does ACT's plan move less
#              beside look-alikes?
#   fomdp300, fomact300, s2dp300 ws-fom ws-clean's demonstrations   Table II's FOM-SAM3 rows on
#              the recipe (issue 35's fifth deliverable): Ours-DP and Ours-ACT, the preset as it
#              stands, trained and rolled out on the shipped segmenter's masks (each FO's memory,
#              copied from $MEMORIES), and the S2-style DP (the segmenter's text-prompt masks);
#              one workspace, so the FSAE cache is built once for both (run fomdp300's cache
#              before the other two start: ROWS=fomdp300 PHASES="world cache")
#   ROW@N      ws-ROW-sN ROW's run at its checkpoint of step N (rollout --step N, the open loop
#              of checkpoints/step_N.pt): the curve of success against training steps, e.g.
#              ROWS="clean300@6000 clean300@15000" after clean300 (its checkpoints: every 3,000)
#   smoke      ws-smoke  2 kept, --noise $SIGMA       dp, cpu-2h: the driver checked end to end
#              (STEPS=4 VAL=1 EPISODES=1 TIME_LIMIT=1 EVAL_RECORD=1 EVAL_EPISODES=1: minutes)
# A row on another row's demonstrations shares its files and its FSAE cache by hard links
# (nothing is copied; both are written once and never changed in place); its trained runs
# are copied.
#
# Knobs (environment): TASK (Collect_Can; Push_Box, Lid_Cup: each its own STUDY and KEEP, the
# task's DemoFO and passive object as in reproduce_table2.sh, or ACTIVE, PASSIVE), STUDY
# (runs/study; runs/study-TASK for another task), ROWS, PHASES (world record cache train
# openloop rollout), RECORDERS (1: record-demo processes sharing the episodes still to record;
# each claims its next episode number, so they record what one would), FILLERS (1: the cache
# phase's fill_policy_cache.py processes, 2: one from each end of the episode list), SIGMA
# (0.02 rad), RECENT (-0.1: actbnrecent's --ensemble-coeff), SETTINGS (demo), EPISODES (10
# rollouts a cell), SEED (0: the scenes every method sees), EVAL_EPISODES (5 held-out clean
# episodes of ws-eval, seed 1: placements no row trains on; EVAL_RECORD of them recorded, 10),
# THREADS (1), STEPS (the preset's),
# CHECKPOINT_EVERY (a tenth of the steps), TIME_LIMIT (rollout --time-limit: the task's),
# MEMORIES (results/table2/2026-12-18_ws120/memory: the FO memories a row on the segmenter's
# masks copies into its workspace, registered on SYN-30 for Table II on 2026-12-18),
# KEEP (results/policy-study, results/policy-study/TASK for another task: each row's small
# outputs are copied there after every phase, to be committed, with each trained row's
# weights.safetensors (6.6 MB for the DP), which train puts back as the run's last.pt when the
# workspace is gone; the workspaces under $STUDY are not, and a lost machine takes them).
set -euo pipefail

ROOT=${POLICY_STUDY_ROOT:-$(cd "$(dirname "$0")/../.." && pwd)}
cd "$ROOT"
TASK=${TASK:-Collect_Can}
case $TASK in  # reproduce_table2.sh's DemoFO and passive object of each task
  Collect_Can) ACTIVE=${ACTIVE:-black_can_1} PASSIVE=${PASSIVE:-basket} ;;
  Push_Box) ACTIVE=${ACTIVE:-blue_box_1} PASSIVE=${PASSIVE:-goal_pad} ;;
  Lid_Cup) ACTIVE=${ACTIVE:-black_lid_1} PASSIVE=${PASSIVE:-pink_cup_1} ;;
  *) echo "policy_study.sh: TASK must be Collect_Can, Push_Box or Lid_Cup, got $TASK" >&2; exit 2 ;;
esac
# another task's rows live beside Collect_Can's, not among them
STUDY_DEFAULT=runs/study
[ "$TASK" = Collect_Can ] || STUDY_DEFAULT=runs/study-$TASK
STUDY=${STUDY:-$STUDY_DEFAULT}
# run from a copy: bash reads a script as it goes, so editing this file under a running study
# would change what it runs next; one copy per driver, since two may run side by side (one row
# each, one core each)
if [ -z "${POLICY_STUDY_ROOT:-}" ]; then
  mkdir -p "$STUDY"
  copy="$STUDY/.policy_study.$$.sh"
  cp "$0" "$copy"
  POLICY_STUDY_ROOT=$ROOT exec bash "$copy" "$@"
fi
# the copy goes at once: bash keeps it open and reads on
case $0 in "$STUDY"/.policy_study.*.sh) rm -f "$0" ;; esac
ROWS=${ROWS:-"clean300 dart300"}
PHASES=${PHASES:-"world record cache train openloop rollout"}
RECORDERS=${RECORDERS:-1}
FILLERS=${FILLERS:-1}
SIGMA=${SIGMA:-0.02}
SETTINGS=${SETTINGS:-demo}
EPISODES=${EPISODES:-10}
SEED=${SEED:-0}
EVAL_EPISODES=${EVAL_EPISODES:-5}
EVAL_RECORD=${EVAL_RECORD:-10}
ACT_EXEC=${ACT_EXEC:-29}
RECENT=${RECENT:--0.1}
VAL=${VAL:-30}  # train --val-episodes: a tenth of 300 held out for the validation loss
THREADS=${THREADS:-1}
MEMORIES=${MEMORIES:-results/table2/2026-12-18_ws120/memory}
KEEP_DEFAULT=results/policy-study
[ "$TASK" = Collect_Can ] || KEEP_DEFAULT=results/policy-study/$TASK
KEEP=${KEEP:-$KEEP_DEFAULT}
export HF_HUB_OFFLINE=1 MUJOCO_GL=${MUJOCO_GL:-egl} FOMTOOL_THREADS=$THREADS
export OMP_NUM_THREADS=$THREADS
PY=.venv/bin/python
F=.venv/bin/fomtool

# row -> "workspace demos noise pauses beside base policy preset run action-steps --set..."
# (noise, pauses and beside: record-demo's --noise, --pauses and --beside of the demonstrations
# the row records; run "-": the row's name; action-steps "-": the run's own)
row_spec() {
  # the `cpu-2h` preset as the study began with it (until 2026-12-24, when the preset took the
  # study's recipe: boxnorm300's and actbn300's settings), set under every row's own settings
  # so that each row trains what it trained then
  local BASELINE="state=pose box_norm=false fsae_shift=1 box_noise=0.01 feature_noise=0.05"
  # and the DP's keypoints in the paper's box frame (the preset's until 2026-12-24 23:00)
  local DP_BASELINE="$BASELINE keypoint_frame=box"
  case $1 in
    clean300) echo "ws-clean 300 0 1 0 - dp cpu-2h - - $DP_BASELINE" ;;
    dart300) echo "ws-dart 300 $SIGMA 1 0 - dp cpu-2h - - $DP_BASELINE" ;;
    wide300) echo "ws-wide 300 0 1 0 ws-clean dp cpu-2h - - $DP_BASELINE down_dims=[64,128,256]" ;;
    noaug300) echo "ws-noaug 300 0 1 0 ws-clean dp cpu-2h - - $DP_BASELINE fsae_shift=0 box_noise=0 feature_noise=0" ;;
    grip300) echo "ws-grip 300 0 1 0 ws-clean dp cpu-2h - - $DP_BASELINE gripper=binary" ;;
    joints300) echo "ws-joints 300 0 1 0 ws-clean dp cpu-2h - - $DP_BASELINE state=pose+joints fsae_shift=0 box_noise=0 feature_noise=0" ;;
    rel300) echo "ws-rel 300 0 1 0 ws-clean dp cpu-2h - - $DP_BASELINE state=pose+joints joint_targets=relative fsae_shift=0 box_noise=0 feature_noise=0" ;;
    joints300x8) echo "ws-joints-x8 300 0 1 0 ws-joints dp cpu-2h joints300 8" ;;
    mix400) echo "ws-mix 400 $SIGMA 1 0 ws-clean dp cpu-2h - - $DP_BASELINE state=pose+joints fsae_shift=0 box_noise=0 feature_noise=0" ;;
    pause300) echo "ws-pause 300 0 3 0 - dp cpu-2h - - $DP_BASELINE state=pose+joints fsae_shift=0 box_noise=0 feature_noise=0" ;;
    joints60k) echo "ws-joints60k 300 0 1 0 ws-joints dp cpu-2h joints300 -" ;;
    joints300f) echo "ws-joints-f 300 0 1 0 ws-joints dp cpu-2h joints300 -" ;;
    snoise300) echo "ws-snoise 300 0 1 0 ws-clean dp cpu-2h - - $DP_BASELINE state=pose+joints fsae_shift=0 box_noise=0 feature_noise=0 state_noise=0.1" ;;
    boxnorm300) echo "ws-boxnorm 300 0 1 0 ws-clean dp cpu-2h - - $DP_BASELINE state=pose+joints fsae_shift=0 box_noise=0 feature_noise=0 box_norm=true" ;;
    start300) echo "ws-start 300 0 1 0 ws-clean dp cpu-2h - - $DP_BASELINE state=pose+joints fsae_shift=0 box_noise=0 feature_noise=0 box_norm=true start_repeat=4" ;;
    fourier300) echo "ws-fourier 300 0 1 0 ws-clean dp cpu-2h - - $DP_BASELINE state=pose+joints fsae_shift=0 box_noise=0 feature_noise=0 box_norm=true start_repeat=4 box_fourier=4" ;;
    widebn300) echo "ws-widebn 300 0 1 0 ws-clean dp cpu-2h - - $DP_BASELINE state=pose+joints fsae_shift=0 box_noise=0 feature_noise=0 box_norm=true down_dims=[64,128,256]" ;;
    scenedp300) echo "ws-scenedp 300 0 1 0 ws-clean dp-scene cpu-2h - - $DP_BASELINE state=pose+joints" ;;
    sceneact300) echo "ws-sceneact 300 0 1 0 ws-clean act-scene cpu-2h - - $BASELINE state=pose+joints" ;;
    kpimg300) echo "ws-kpimg 300 0 1 0 ws-clean dp cpu-2h - - $DP_BASELINE state=pose+joints fsae_shift=0 box_noise=0 feature_noise=0 box_norm=true keypoint_frame=image" ;;
    # the DP rows' runs rolled out again with the mended DDIM sampler (2026-12-24 22:20: the
    # 35 steps over the whole schedule, not diffusers' t = 68 to 0; docs/policies.md)
    boxnorm300ddim) echo "ws-boxnormddim 300 0 1 0 ws-boxnorm dp cpu-2h boxnorm300 -" ;;
    kpimg300ddim) echo "ws-kpimgddim 300 0 1 0 ws-kpimg dp cpu-2h kpimg300 -" ;;
    actbn300) echo "ws-actbn 300 0 1 0 ws-clean act cpu-2h - - $BASELINE state=pose+joints fsae_shift=0 box_noise=0 feature_noise=0 box_norm=true" ;;
    # the preset as it stands (since 2026-12-24 23:00 kpimg300's settings for the DP, actbn300's
    # for ACT), on actbn300's demonstrations and cache: the recipe on another TASK
    dp300) echo "ws-dp 300 0 1 0 ws-actbn dp cpu-2h - -" ;;
    # actbn300 trained with the features inside the mask jittered by half their RMS: the
    # look-alikes move the can's static-view features by 0.36-1.19 of their RMS (mean 0.71;
    # the wrist's 0.09; lookalike_context.py): does ACT's plan move less beside them?
    actfnoise300) echo "ws-actfnoise 300 0 1 0 ws-actbn act cpu-2h - - feature_noise=0.5" ;;
    # actbn300 with H_inFO cropped from the segmenter's x4 map (48x48 for the builtin) instead
    # of the paper's x1 (12x12), where the can's box is under one cell: the look-alikes move its
    # static-view features by 0.39 of their RMS there, 0.71 at x1 (lookalike_context.py)
    actfourier300) echo "ws-actfourier 300 0 1 0 ws-actbn act cpu-2h - - box_fourier=4" ;;
    actlr300) echo "ws-actlr 300 0 1 0 ws-actbn act cpu-2h - - lr=0.0005" ;;
    actx4300) echo "ws-actx4 300 0 1 0 ws-actbn act cpu-2h - - fsae_level=x4" ;;
    act300) echo "ws-act 300 0 1 0 ws-clean act cpu-2h - - $BASELINE" ;;
    actchunk) echo "ws-actchunk 300 0 1 0 ws-act act cpu-2h act300 $ACT_EXEC" ;;
    actbnchunk) echo "ws-actbnchunk 300 0 1 0 ws-actbn act cpu-2h actbn300 $ACT_EXEC" ;;
    # the ensemble of every chunk so far closes the gripper 1-3 ticks before the newest plans
    # do (Lid_Cup, 2026-12-25): the newest plan alone
    actbnnow) echo "ws-actbnnow 300 0 1 0 ws-actbn act cpu-2h actbn300 1" ;;
    actbnrecent) echo "ws-actbnrecent 300 0 1 0 ws-actbn act cpu-2h actbn300 -" ;;
    actpause300) echo "ws-actpause 300 0 3 0 - act cpu-2h - -" ;;
    actbeside450) echo "ws-actbeside 450 0 1 2 ws-clean act cpu-2h - - $BASELINE state=pose+joints fsae_shift=0 box_noise=0 feature_noise=0 box_norm=true" ;;
    # Table II's FOM-SAM3 rows on the recipe (row_masks: the segmenter's)
    fomdp300) echo "ws-fom 300 0 1 0 ws-clean dp cpu-2h - -" ;;
    fomact300) echo "ws-fom 300 0 1 0 ws-clean act cpu-2h - -" ;;
    s2dp300) echo "ws-fom 300 0 1 0 ws-clean dp-s2 cpu-2h - -" ;;
    smoke) echo "ws-smoke 2 $SIGMA 1 0 - dp cpu-2h - - $DP_BASELINE" ;;
    *) echo "policy_study: unknown row $1" >&2; return 2 ;;
  esac
}

# the FSAE policies read the simulator's masks (the upper bound) but in Table II's FOM-SAM3 rows,
# which read the segmenter's (each FO's memory); the scene-level ones no masks; rollout files
# their cells under `<policy>-oracle` and `<policy>`
fsae_policy() { [ "$1" = dp ] || [ "$1" = act ]; }
row_masks() {  # the FSAE policies' masks
  case $1 in fomdp300 | fomact300) echo segmenter ;; *) echo oracle ;; esac
}
rollout_label() {
  if fsae_policy "$1" && [ "$(row_masks "${ROW%@*}")" = oracle ]; then echo "$1-oracle"
  else echo "$1"; fi
}
# a row's own rollout options beyond row_spec's
row_rollout_args() {
  case $1 in actbnrecent) echo "--ensemble-coeff $RECENT" ;; esac
}
# the FSAE policies' --masks
masks_args() { if fsae_policy "$1"; then echo "--masks $(row_masks "${ROW%@*}")"; fi; }

stamp() { date -u +"%F %T"; }
say() { echo "$(stamp) [$ROW] $*"; }
# one line per phase to $STUDY/times.tsv: row, phase, start, end, wall seconds
timed() {
  local phase=$1; shift
  local t0; t0=$(date +%s)
  local s0; s0=$(stamp)
  "$@"
  printf '%s\t%s\t%s\t%s\t%s\n' "$ROW" "$phase" "$s0" "$(stamp)" "$(( $(date +%s) - t0 ))" \
    >> "$STUDY/times.tsv"
}
has_phase() { [[ " $PHASES " == *" $1 "* ]]; }
# the row's small outputs into $KEEP/ROW: its commands' JSON, the run's policy.json, each
# setting's rollout summary (policy_study_table.py --kept reads them when the workspace is gone)
keep() {
  local ws=$1 policy=$2 dest="$KEEP/$ROW" s
  mkdir -p "$dest"
  cp "$STUDY/$ROW"/*.json "$dest/" 2> /dev/null || true
  local run_dir="$ws/policies/$TASK/$policy/$RUN"
  [ -z "$STEP" ] && [ -f "$run_dir/policy.json" ] && cp "$run_dir/policy.json" "$dest/policy.json"
  # a finished run's weights (a third of its last.pt: no optimizer), so that its rollouts can
  # be run again after the workspace is lost (train puts them back)
  if [ -z "$STEP" ] && [ "$RUN" = "$ROW" ] && [ ! -s "$dest/weights.safetensors" ] \
      && train_done "$run_dir"; then
    $PY -c 'import sys; from pathlib import Path
from fomtool.policies.checkpoints import save_weights
save_weights(Path(sys.argv[1]), Path(sys.argv[2]))' "$run_dir/last.pt" "$dest/weights.safetensors"
  fi
  for s in "$ws/rollouts/$TASK/$(rollout_label "$policy")"/*/summary.json; do
    [ -f "$s" ] && cp "$s" "$dest/rollout-$(basename "$(dirname "$s")")-summary.json"
  done
  keep_times
}

# $STUDY/times.tsv's lines into $KEEP/times.tsv, those not there yet appended: a lost $STUDY
# starts its times.tsv afresh, and a copy would drop the kept history of every earlier sitting
keep_times() {
  [ -f "$STUDY/times.tsv" ] || return 0
  touch "$KEEP/times.tsv"
  awk 'NR == FNR { seen[$0] = 1; print; next } !($0 in seen)' "$KEEP/times.tsv" \
    "$STUDY/times.tsv" > "$KEEP/times.tsv.tmp"
  mv "$KEEP/times.tsv.tmp" "$KEEP/times.tsv"
}

# how many demonstrations of the task train will keep: train's own screen (dataset.screen_demos:
# complete, valid, not cut short, the task not failed where the simulator checked it), over
# the folder's finished episodes
kept_demos() {
  local ws=$1
  [ -d "$ws/demos/$TASK" ] || { echo 0; return; }
  $PY -c '
import sys
from pathlib import Path
from fomtool.data.episodes import episode_paths
from fomtool.policies.dataset import screen_demos
paths = [p for p in episode_paths(Path(sys.argv[1])) if not p.name.endswith(".partial")]
print(len(screen_demos(paths, sys.argv[2])[1]))' "$ws/demos/$TASK" "$TASK" 2> /dev/null
}

# a workspace of its own with the simulated lab's world (seed 0: every row's and ws-eval's)
new_world() { $F init "$1" -q; $F sim world -w "$1" -q; }

world() {
  local ws=$1 base=$2 keep_runs=$3
  if [ -f "$ws/world/world.json" ]; then return; fi
  if [ "$base" != "-" ]; then  # another row's workspace: world, demos and cache by hard link
    # linked before its base has recorded (both in one ROWS: each phase runs across the rows),
    # the row would record its own demonstrations and cache again
    if ! compgen -G "$STUDY/$base/demos/$TASK/episode_*.mcap" > /dev/null; then
      if [ -s "$KEEP/$ROW/weights.safetensors" ]; then  # rolled out again from its weights
        say "world: its base $base has no demonstrations: a world of its own for the kept weights"
        new_world "$ws"
        return
      fi
      say "world: its base $base has no demonstrations yet: run the base's row first"
      return 1
    fi
    mkdir -p "$ws"
    cp -al "$STUDY/$base/." "$ws/"
    rm -rf "$ws/rollouts" "$ws/policies"
    # the runs copied, not linked: a run trained on appends to its train_log.jsonl, which
    # through a link would append to the base row's too
    if [ "$keep_runs" = 1 ]; then cp -a "$STUDY/$base/policies" "$ws/"; fi
  else
    new_world "$ws"
  fi
}

# the FO memories of $MEMORIES into the workspace's memory/ (those it has are kept), once its
# world is made: the segmenter's masks of a row's demonstrations and rollouts come from them
memories() {
  local ws=$1
  compgen -G "$MEMORIES/*.safetensors" > /dev/null \
    || { say "world: no FO memories in $MEMORIES"; return 1; }
  mkdir -p "$ws/memory"
  local m
  for m in "$MEMORIES"/*.safetensors; do
    [ -f "$ws/memory/$(basename "$m")" ] || cp "$m" "$ws/memory/"
  done
}

record() {
  local ws=$1 want=$2 noise=$3 pauses=$4 beside=$5
  local tries=0 have
  have=$(kept_demos "$ws")
  while [ "$have" -lt "$want" ]; do
    tries=$((tries + 1))
    # with noise a failed episode is not kept, so the shortfall is recorded again (a rate of
    # 70 % leaves 1 % after four rounds); eight rounds short means the noise is too large
    [ "$tries" -le 8 ] || { say "record: still $have of $want after 8 tries"; return 1; }
    # an episode cut off by a kill is left as .partial: train refuses a folder holding one,
    # and its number is recorded again (the same scene) once it is moved aside
    if compgen -G "$ws/demos/$TASK/*.partial" > /dev/null; then
      mkdir -p "$ws/interrupted"
      mv "$ws"/demos/"$TASK"/*.partial "$ws/interrupted/"
    fi
    local todo=$((want - have)) procs=$RECORDERS i n pids=() stamp_s
    [ "$procs" -le "$todo" ] || procs=$todo
    say "record: $have of $want, recording $todo (noise $noise, beside $beside, $procs recorders)"
    stamp_s=$(date +%s)
    for ((i = 0; i < procs; i++)); do  # the shares differ by one at most
      n=$(( todo / procs + (i < todo % procs ? 1 : 0) ))
      $F record-demo -w "$ws" --task "$TASK" --active "$ACTIVE" --passive "$PASSIVE" \
        --robot sim --episodes "$n" --seed 0 --noise "$noise" --pauses "$pauses" \
        --beside "$beside" --json -q > "$STUDY/$ROW/record-$stamp_s-$i.json" &
      pids+=($!)
    done
    for i in "${pids[@]}"; do wait "$i"; done
    have=$(kept_demos "$ws")
  done
  say "record: $have demonstrations"
}

# the FSAE (or scene) cache of the row's demonstrations before its training, by FILLERS
# processes (fill_policy_cache.py: the same key and files as train's, so train reads hits);
# nothing for a run already started (it has read its cache) or done
cache() {
  local ws=$1 policy=$2 preset=$3; shift 3
  local run_dir="$ws/policies/$TASK/$policy/$RUN" args s pids=()
  if train_done "$run_dir" || [ -f "$run_dir/last.pt" ]; then return; fi
  args=(-w "$ws" --task "$TASK" --policy "$policy" --preset "$preset" --threads 1)
  # shellcheck disable=SC2207 # two words or none
  args+=($(masks_args "$policy"))
  for s in "$@"; do args+=(--set "$s"); done
  say "cache: $FILLERS filler(s)"
  $PY bench/reproduce/fill_policy_cache.py "${args[@]}" --forward \
    > "$STUDY/$ROW/cache-forward.json" &
  pids+=($!)
  if [ "$FILLERS" -gt 1 ]; then
    $PY bench/reproduce/fill_policy_cache.py "${args[@]}" > "$STUDY/$ROW/cache-backward.json" &
    pids+=($!)
  fi
  for s in "${pids[@]}"; do wait "$s"; done
}

train_done() {  # complete, and as long as STEPS asks (a run trained on past its end is not)
  local run_dir=$1
  [ -f "$run_dir/policy.json" ] && $PY -c '
import json, sys
s = json.load(open(sys.argv[1])).get("summary") or {}
want = int(sys.argv[2] or 0)
sys.exit(0 if s.get("complete") and s.get("step", 0) >= want else 1)' "$run_dir/policy.json" "${STEPS:-}"
}

train() {
  local ws=$1 policy=$2 preset=$3; shift 3
  local run_dir="$ws/policies/$TASK/$policy/$RUN" kept="$KEEP/$ROW"
  if [ ! -f "$run_dir/last.pt" ] && [ -s "$kept/weights.safetensors" ] \
      && [ -f "$kept/policy.json" ]; then  # trained before, its workspace lost: kept weights
    mkdir -p "$run_dir"
    cp "$kept/weights.safetensors" "$run_dir/last.pt"
    cp "$kept/policy.json" "$run_dir/policy.json"
    say "train: restored from $kept (weights only: rollouts and the open loop, no --resume)"
  fi
  if train_done "$run_dir"; then say "train: done"; return; fi
  local args=(train -w "$ws" --policy "$policy" --task "$TASK" --preset "$preset"
              --run "$RUN" --threads "$THREADS" --val-episodes "$VAL" --json -q)
  # shellcheck disable=SC2207 # two words or none
  args+=($(masks_args "$policy"))
  [ -n "${STEPS:-}" ] && args+=(--steps "$STEPS")
  [ -n "${CHECKPOINT_EVERY:-}" ] && args+=(--checkpoint-every "$CHECKPOINT_EVERY")
  if [ -f "$run_dir/last.pt" ] || compgen -G "$run_dir/checkpoints/*.pt" > /dev/null; then
    args+=(--resume)
  else
    for s in "$@"; do args+=(--set "$s"); done
  fi
  say "train: ${args[*]}"
  $F "${args[@]}" > "$STUDY/$ROW/train.json"
}

openloop() {
  local ws=$1 policy=$2
  local run="policies/$TASK/$policy/$RUN" out="$STUDY/$ROW"
  [ -z "$STEP" ] || run="$run/checkpoints/$(printf 'step_%07d.pt' "$STEP")"
  if [ ! -s "$out/open_loop_own.json" ]; then
    say "openloop: 3 training and 3 held-out episodes of its own split"
    $PY bench/diagnostics/policy_open_loop.py -w "$ws" "$run" --train 3 --val 3 \
      --threads "$THREADS" --json > "$out/open_loop_own.json.tmp"
    mv "$out/open_loop_own.json.tmp" "$out/open_loop_own.json"
  fi
  if [ ! -s "$out/open_loop_eval.json" ]; then
    local eval_ws="$STUDY/ws-eval"
    if [ ! -d "$eval_ws/demos/$TASK" ]; then
      say "openloop: recording the held-out clean set (seed 1)"
      [ -f "$eval_ws/world/world.json" ] || new_world "$eval_ws"
      $F record-demo -w "$eval_ws" --task "$TASK" --active "$ACTIVE" --passive "$PASSIVE" \
        --robot sim --episodes "$EVAL_RECORD" --seed 1 --json -q > "$STUDY/record-eval.json"
    fi
    local names
    # absolute paths: the bench joins them to the row's own demos folder, which they replace
    names=$(ls "$(cd "$eval_ws" && pwd)/demos/$TASK"/episode_*.mcap | head -n "$EVAL_EPISODES" \
      | paste -sd,)
    say "openloop: $EVAL_EPISODES clean held-out episodes of ws-eval (seed 1)"
    $PY bench/diagnostics/policy_open_loop.py -w "$ws" "$run" --episodes "$names" \
      --threads "$THREADS" --json > "$out/open_loop_eval.json.tmp"
    mv "$out/open_loop_eval.json.tmp" "$out/open_loop_eval.json"
  fi
}

rollout() {
  local ws=$1 policy=$2 exec=$3 setting
  for setting in $SETTINGS; do
    local folder="$ws/rollouts/$TASK/$(rollout_label "$policy")/$setting" args=()
    # shellcheck disable=SC2207 # two words or none
    args+=($(masks_args "$policy"))
    [ -n "${TIME_LIMIT:-}" ] && args+=(--time-limit "$TIME_LIMIT")
    [ "$exec" != "-" ] && args+=(--action-steps "$exec")
    [ -z "$STEP" ] || args+=(--step "$STEP")
    # shellcheck disable=SC2207 # two words or none
    args+=($(row_rollout_args "${ROW%@*}"))
    if [ -f "$folder/summary.json" ]; then
      if $PY -c 'import json,sys; sys.exit(0 if json.load(open(sys.argv[1])).get("complete") else 1)' \
          "$folder/summary.json"; then
        say "rollout $setting: done"; continue
      fi
      args+=(--resume)
    fi
    say "rollout $setting: $EPISODES episodes, seed $SEED"
    $F rollout -w "$ws" --policy "$policy" --task "$TASK" --run "$RUN" \
      --setting "$setting" --episodes "$EPISODES" --seed "$SEED" --threads "$THREADS" \
      --json -q "${args[@]}" > "$STUDY/$ROW/rollout-$setting.json"
  done
}

mkdir -p "$STUDY"
# phase by phase across the rows: every row's demonstrations first (the cheap part, and what
# the noise does to the demonstrator is measured early), then each row's cache and training
# (the FSAE cache, the segmenter on every frame, is most of a row's time), its evaluations
for PHASE in world record cache train openloop rollout; do
  has_phase "$PHASE" || continue
  for ROW in $ROWS; do
    STEP=""
    read -r wsname demos noise pauses beside base policy preset run exec sets \
      <<< "$(row_spec "${ROW%@*}")"
    RUN=${ROW%@*} keep_runs=0
    if [ "$run" != "-" ]; then RUN=$run keep_runs=1; fi
    if [[ $ROW == *@* ]]; then  # a checkpoint of a trained row: its own workspace, by links
      STEP=${ROW#*@} base=$wsname wsname="ws-${ROW%@*}-s$STEP" keep_runs=1
    fi
    ws="$STUDY/$wsname"
    mkdir -p "$STUDY/$ROW"
    [ "$PHASE" = world ] && say "row: $ws, $demos demonstrations, noise $noise, pauses $pauses, beside $beside, $policy $preset ${sets:-}"
    case $PHASE in
      world) timed world world "$ws" "$base" "$keep_runs"
             if [ "$(row_masks "${ROW%@*}")" = segmenter ]; then memories "$ws"; fi ;;
      # tops up to the row's count: nothing for a row on another's demonstrations unless it
      # asks for more (mix400: its noisy ones)
      record) timed record record "$ws" "$demos" "$noise" "$pauses" "$beside" ;;
      # shellcheck disable=SC2086 # the --set items are words
      cache) if [ -z "$STEP" ] && [ "$keep_runs" = 0 ]; then
               timed cache cache "$ws" "$policy" "$preset" ${sets:-}; fi ;;
      # shellcheck disable=SC2086 # the --set items are words
      train) if [ -z "$STEP" ]; then timed train train "$ws" "$policy" "$preset" ${sets:-}; fi ;;
      openloop) timed openloop openloop "$ws" "$policy" ;;
      rollout) timed rollout rollout "$ws" "$policy" "$exec" ;;
    esac
    keep "$ws" "$policy"
  done
done
ROW=all
say "done: $ROWS ($PHASES)"
