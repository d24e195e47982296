#!/usr/bin/env bash
# The third generation's bars, measured where nothing was developed or selected:
#
#   1. the look-alike probe (features_read, pooled) on world 8's test sets with seeds 41 / 42
#      (development used world 7, seeds 31 / 32);
#   2. every held-out measure (concept bar, artwork and exemplar presence AUCs) on worlds
#      6000-6099 (`python -m fomtool.seg.pretrain --test`; training renders 1000-1399,
#      checkpoint selection 5000-5099).
#
# Knobs (environment): CHECKPOINT=results/pretrain/gen3/best-exported or any exported dir
#   (required), WS=runs/bars-w8, RUN=runs/pretrain-gen3 (its cache holds the test worlds),
#   OUT=runs/bars (JSON results), PY=.venv/bin/python. Each step is skipped when its output
#   exists (resumable); wall times go to $OUT/times.tsv.
#
#   CHECKPOINT=runs/pretrain-gen3/best bench/reproduce/segmenter_bars.sh
set -euo pipefail

: "${CHECKPOINT:?set CHECKPOINT to an exported segmenter directory}"
WS=${WS:-runs/bars-w8}
RUN=${RUN:-runs/pretrain-gen3}
OUT=${OUT:-runs/bars}
PY=${PY:-.venv/bin/python}
FOMTOOL=${FOMTOOL:-.venv/bin/fomtool}
export HF_HUB_OFFLINE=1 MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$OUT"
tag=$(basename "$CHECKPOINT")

step() {  # step NAME OUTPUT COMMAND...: run unless OUTPUT exists, timed
  local name=$1 out=$2
  shift 2
  if [ -s "$out" ]; then echo "skip $name ($out exists)"; return; fi
  local t0
  t0=$(date +%s)
  "$@" > "$out.tmp"
  mv "$out.tmp" "$out"
  printf '%s\t%s\t%s s\n' "$name" "$tag" "$(( $(date +%s) - t0 ))" >> "$OUT/times.tsv"
}

if [ ! -f "$WS/world/world.json" ]; then
  $FOMTOOL init "$WS" -q
  $FOMTOOL sim world -w "$WS" --seed 8 -q
fi
[ -d "$WS/testsets/probe_8" ] || $FOMTOOL sim testset PROBE-8 -w "$WS" --kind standard \
  --images 150 --seed 41 -q
[ -d "$WS/testsets/probe_8_c" ] || $FOMTOOL sim testset PROBE-8-C -w "$WS" --kind challenge \
  --images 100 --seed 42 -q
step probe "$OUT/probe_$tag.json" $PY bench/diagnostics/probe_lookalikes.py -w "$WS" \
  PROBE-8 PROBE-8-C --checkpoint "$CHECKPOINT" --json
step test "$OUT/test_$tag.json" $PY -m fomtool.seg.pretrain --generation 3 --run "$RUN" \
  --test "$CHECKPOINT"
$PY - "$OUT/probe_$tag.json" "$OUT/test_$tag.json" <<'PY'
import json, sys
probe, test = (json.load(open(p)) for p in sys.argv[1:])
rows = [("look-alike probe, level the heads read", probe["features_read"]["accuracy"], 0.80),
        ("look-alike probe, pooled x4 + x2 + x1", probe["features"]["accuracy"], 0.85),
        ("artwork presence AUC", test["artwork_auc"], 0.80),
        ("exemplar presence AUC", test["exemplar_auc"], None),
        ("best-query recall", test["best_query_recall"], 0.8), ("recall@0.5", test["recall"], 0.6),
        ("precision", test["precision"], 0.6), ("presence AUC", test["presence_auc"], 0.9)]
print(f"| {probe['checkpoint']} ({probe['sha256']}) | measured | bar |\n|---|---|---|")
for name, v, bar in rows:
    verdict = "reported" if bar is None else ("met" if v >= bar else "below")
    print(f"| {name} | {v:.3f} | {'' if bar is None else f'>= {bar} ({verdict})'} |")
PY
