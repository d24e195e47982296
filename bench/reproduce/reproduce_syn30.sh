#!/usr/bin/env bash
# The paper's Table I on the simulated lab: SYN-30 (world seed 0), the embedded segmenter.
#
#   30 FOs photographed in simulation -> cutouts -> registered one-vs-rest (fom and the three
#   learned baselines, all on the same scenes, epochs and absent scenes) -> eval-seg on
#   SYN-30-S (600 images) and SYN-30-C (400 images) with all five methods.
#
# Every step's wall time goes to $WS/reproduce_times.tsv; the tables to
# $WS/reports/eval-seg/syn_30_{s,c}/table.md. Knobs (environment), defaults = the paper's
# recipe except where noted; never chosen by looking at the test sets:
#   WS=syn30-ws   EPOCHS=30   PRESENT=256   ABSENT=64   VAL_PRESENT=32   VAL_ABSENT=16   LR= (empty: 1e-4; never applied to m2c)
#   CAPTURES=60   METHODS="fom text-token ptsam m2c"   LIMIT_S= LIMIT_C= (empty: every image)
#   CHECKPOINT= (empty: the workspace default, the builtin; or a local SAM3 checkpoint dir)
#   EXEMPLAR=0 (1: also the exemplar prompt's row, SAM3's own visual prompt from each FO's
#   cutouts, nothing learned; needs a segmenter with the visual-prompt word: the third
#   generation, or a real SAM3)
#   CUTOUT=auto (classic: the fast colour-key method, exact enough on simulated photos)
#   PHASE=all (or "prep": world, captures, cutouts and test sets, none of which depends on
#   the segmenter; "learn": registration and evaluation on a workspace "prep" made)
#   FOMTOOL=.venv/bin/fomtool   TORCHRUN=""  (e.g. "torchrun --nproc-per-node 4" on a GPU box,
#   or "torchrun --nproc-per-node 2" with OMP_NUM_THREADS=1 on a 2-core CPU)
#
#   bench/reproduce/reproduce_syn30.sh                       # the paper's recipe
#   EPOCHS=3 PRESENT=64 ABSENT=16 LR=1e-3 CAPTURES=20 LIMIT_S=200 LIMIT_C=100 \
#     TORCHRUN=".venv/bin/torchrun --nproc-per-node 2" OMP_NUM_THREADS=1 bench/reproduce/reproduce_syn30.sh
#                                                  # a reduced CPU run (see README)
set -euo pipefail

WS=${WS:-syn30-ws}
EPOCHS=${EPOCHS:-30}
PRESENT=${PRESENT:-256}
ABSENT=${ABSENT:-64}
VAL_PRESENT=${VAL_PRESENT:-32}
VAL_ABSENT=${VAL_ABSENT:-16}
CAPTURES=${CAPTURES:-60}
METHODS=${METHODS:-"fom text-token ptsam m2c"}
LR=${LR:-}
CHECKPOINT=${CHECKPOINT:-}
EXEMPLAR=${EXEMPLAR:-0}
LIMIT_S=${LIMIT_S:-}
LIMIT_C=${LIMIT_C:-}
FOMTOOL=${FOMTOOL:-.venv/bin/fomtool}
TORCHRUN=${TORCHRUN:-}
PHASE=${PHASE:-all}
CUTOUT=${CUTOUT:-auto}
export HF_HUB_OFFLINE=1 MUJOCO_GL=${MUJOCO_GL:-egl}

TIMES="$WS/reproduce_times.tsv"
step() {  # step NAME CMD...: run, time, log
  local name=$1; shift
  local t0; t0=$(date +%s.%N)
  echo ">>> $name: $*" >&2
  "$@"
  local t1; t1=$(date +%s.%N)
  printf '%s\t%.1f\t%s\n' "$name" "$(echo "$t1 - $t0" | bc)" "$*" >> "$TIMES"
}

mkdir -p "$WS"
[ -f "$TIMES" ] || printf 'step\tseconds\tcommand\n' > "$TIMES"

if [ "$PHASE" != learn ]; then
# Resumable: a step whose output is there is skipped, a partly captured FO is topped up.
if [ ! -f "$WS/fomtool.toml" ]; then
  step init "$FOMTOOL" init "$WS" -q
  # The segmenter's own input size (the builtin: 168 px) for registration and evaluation.
  sed -i 's/^image_size = .*/image_size = 0/' "$WS/fomtool.toml"
  if [ -n "$CHECKPOINT" ]; then
    sed -i "s|^checkpoint = .*|checkpoint = \"$CHECKPOINT\"|" "$WS/fomtool.toml"
  fi
fi
[ -f "$WS/world/world.json" ] || step world "$FOMTOOL" sim world -w "$WS" --seed 0 -q

fos=$(cd "$WS/fos" && ls -d */ | tr -d /)
todo=""
for fo in $fos; do
  have=$( (ls "$WS/fos/$fo/captures/"*.jpg 2>/dev/null || true) | wc -l)
  [ "$have" -lt "$CAPTURES" ] && todo="$todo $fo:$((CAPTURES - have))"
done
[ -n "$todo" ] && step capture bash -c "for t in $todo; do \"$FOMTOOL\" capture -w \"$WS\" --fo \${t%%:*} --camera sim --count \${t##*:} -q || exit 1; done"
ls "$WS/backgrounds/"*.jpg >/dev/null 2>&1 ||
  step backgrounds "$FOMTOOL" capture -w "$WS" --backgrounds --camera sim --count 20 -q
step cutout "$FOMTOOL" cutout -w "$WS" --all --method "$CUTOUT" -q

[ -f "$WS/testsets/syn_30_s/annotations.json" ] ||
  step testset-S "$FOMTOOL" sim testset SYN-30-S -w "$WS" --kind standard -q
[ -f "$WS/testsets/syn_30_c/annotations.json" ] ||
  step testset-C "$FOMTOOL" sim testset SYN-30-C -w "$WS" --kind challenge -q

fi
[ "$PHASE" = prep ] && exit 0

for m in $METHODS; do
  lr_flag=()  # LR for fom, text-token, ptsam; m2c keeps its own optimiser (5e-4 cosine)
  if [ -n "$LR" ] && [ "$m" != m2c ]; then lr_flag=(--lr "$LR"); fi
  if [ -n "$TORCHRUN" ]; then
    step "register-$m" $TORCHRUN -m fomtool.cli register -w "$WS" --all --method "$m" \
      --epochs "$EPOCHS" --present "$PRESENT" --absent "$ABSENT" \
      --val-present "$VAL_PRESENT" --val-absent "$VAL_ABSENT" "${lr_flag[@]}" --resume -q
  else
    step "register-$m" "$FOMTOOL" register -w "$WS" --all --method "$m" \
      --epochs "$EPOCHS" --present "$PRESENT" --absent "$ABSENT" \
      --val-present "$VAL_PRESENT" --val-absent "$VAL_ABSENT" "${lr_flag[@]}" --resume -q
  fi
done

eval_methods=(--method text)
for m in $METHODS; do eval_methods+=(--method "$m"); done
[ "$EXEMPLAR" = 1 ] && eval_methods+=(--method exemplar)
limit_s=(); limit_c=()
[ -n "$LIMIT_S" ] && limit_s=(--limit "$LIMIT_S")
[ -n "$LIMIT_C" ] && limit_c=(--limit "$LIMIT_C")
evalcmd=("$FOMTOOL")
[ -n "$TORCHRUN" ] && evalcmd=($TORCHRUN -m fomtool.cli)  # images split across the ranks
step eval-S "${evalcmd[@]}" eval-seg SYN-30-S -w "$WS" "${eval_methods[@]}" "${limit_s[@]}" -q
step eval-C "${evalcmd[@]}" eval-seg SYN-30-C -w "$WS" "${eval_methods[@]}" "${limit_c[@]}" -q

cat "$WS/reports/eval-seg/syn_30_s/table.md" "$WS/reports/eval-seg/syn_30_c/table.md"
echo
column -t -s $'\t' "$TIMES"
