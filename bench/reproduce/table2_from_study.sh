#!/usr/bin/env bash
# Table II on the `cpu-2h` recipe in one folder: the cells the policy study measured
# (bench/reproduce/policy_study.sh, their summaries kept under results/policy-study/): the
# oracle-mask upper bounds, the scene-level rows, the FOM-SAM3 rows (fomdp300, fomact300: Ours
# on the shipped segmenter's masks) and the S2-style DP (s2dp300), then
# `fomtool rollout report -w OUT` into OUT/table2.txt and table2.json. Every row trained on the same 300 demonstrations of its
# task (the study's ws-clean, world seed 0) and rolled out on the same scenes (seed 0).
#
#   OUT=results/table2/2026-12-25_cpu2h bench/reproduce/table2_from_study.sh
#
# A study row not run yet, or a setting it was not rolled out in, leaves its cell a dash.
set -euo pipefail

OUT=${OUT:?OUT=the Table II folder, e.g. results/table2/2026-12-25_cpu2h}
KEPT=${KEPT:-results/policy-study}
FOMTOOL=${FOMTOOL:-.venv/bin/fomtool}

# task, Table II's policy label, the study row (Collect_Can's rows sit at the top of KEPT)
CELLS="
Collect_Can dp         fomdp300
Collect_Can act        fomact300
Collect_Can dp-s2      s2dp300
Collect_Can dp-oracle  kpimg300ddim
Collect_Can act-oracle actbn300
Collect_Can dp-scene   scenedp300
Collect_Can act-scene  sceneact300
Push_Box    dp         Push_Box/fomdp300
Push_Box    act        Push_Box/fomact300
Push_Box    dp-s2      Push_Box/s2dp300
Push_Box    dp-oracle  Push_Box/dp300
Push_Box    act-oracle Push_Box/actbn300
Push_Box    dp-scene   Push_Box/scenedp300
Push_Box    act-scene  Push_Box/sceneact300
Lid_Cup     dp         Lid_Cup/fomdp300
Lid_Cup     act        Lid_Cup/fomact300
Lid_Cup     dp-s2      Lid_Cup/s2dp300
Lid_Cup     dp-oracle  Lid_Cup/dp300
Lid_Cup     act-oracle Lid_Cup/actbn300
Lid_Cup     dp-scene   Lid_Cup/scenedp300
Lid_Cup     act-scene  Lid_Cup/sceneact300
"

n=0
while read -r task label row; do
  [ -n "$task" ] || continue
  for s in demo distractors similar reuse; do
    src="$KEPT/$row/rollout-$s-summary.json"
    [ -f "$src" ] || continue
    dst="$OUT/rollouts/$task/$label/$s"
    mkdir -p "$dst"
    cp -- "$src" "$dst/summary.json.tmp" && mv -- "$dst/summary.json.tmp" "$dst/summary.json"
    n=$((n + 1))
  done
done <<< "$CELLS"
echo "table2_from_study: $n cells from $KEPT" >&2

export COLUMNS=${COLUMNS:-160}  # into a file rich would wrap the tables at 80 columns
"$FOMTOOL" rollout report -w "$OUT" > "$OUT/table2.txt.tmp" && mv "$OUT/table2.txt.tmp" "$OUT/table2.txt"
"$FOMTOOL" rollout report -w "$OUT" --json > "$OUT/table2.json.tmp" && mv "$OUT/table2.json.tmp" "$OUT/table2.json"
cat "$OUT/table2.txt"
