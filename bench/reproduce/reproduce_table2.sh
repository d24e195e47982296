#!/usr/bin/env bash
# The paper's Table II in simulation: SYN-30 (world seed 0), the simulated PiPER, the embedded
# segmenter (docs/rollout.md, "Reproducing Table II").
#
#   per task: a DemoFO and its passive object (chosen below) -> their FO memories (reused from
#   the SYN-30 workspace, registered here if missing) -> DEMOS scripted demonstrations ->
#   METHODS trained with PRESET, Ours-DP/ACT also with --masks oracle -> EPISODES
#   rollouts per setting (demo, distractors, similar) per policy, the reuse rows for Ours-DP
#   and Ours-ACT -> `fomtool rollout report` (Table II and the reuse table).
#
# The choice of objects, deterministic from the world (world/world.json, seed 0):
#   DemoFO = the first FO of the task's active category (world order) with at least two group
#   mates, so that the similar setting stands two look-alikes beside it (else the first with
#   one); Collect_Can black_can_1, Push_Box blue_box_1, Lid_Cup black_lid_1.
#   passive = the first object of the task's passive category: basket, goal_pad, pink_cup_1
#   (Lid_Cup's cup is an FO; its own mates are never placed, docs/rollout.md).
#   reuse target = the DemoFO's first group mate (rollout's default): black_can_2, blue_box_2,
#   black_lid_2.
#   Override per task: DEMOFO_<task>=ID PASSIVE_<task>=ID (e.g. DEMOFO_Collect_Can=red_can_1).
# Memories: DemoFO, reuse target and passive need one (memory/<fo>.safetensors). SYN-30's FOs
# have theirs once bench/reproduce/reproduce_syn30.sh has run in the same WS; basket and goal_pad are
# task props, not SYN-30 FOs: they get an FO card here (phrase and category from the world),
# simulated photos, cutouts and a memory of their own. A missing memory is registered with
# reproduce_syn30.sh's recipe knobs (one-vs-rest against every FO with cutouts in WS); with
# REGISTER=0 a missing memory stops the script with one line instead.
#
# Every step's wall time goes to $WS/reproduce_table2_times.tsv; the tables to
# $WS/reports/rollout/table2.txt and table2.json. Knobs (environment), defaults = the paper's
# where it has one:
#   WS=syn30-ws   TASKS="Collect_Can Push_Box Lid_Cup"   DEMOS=120   DEMO_SEED=0
#   METHODS="dp act dp-scene act-scene dp-s2"   PRESET=cpu (or cpu-2h: the policy study's
#   recipe, with DEMOS=300; paper: a GPU's)   STEPS= (empty: the preset's; cpu: 2000)
#   ORACLE=1 (also train and roll out dp/act with --masks oracle: the upper-bound rows;
#   ORACLE=only: dp/act with oracle masks only, no segmenter in the loop; 0: none)
#   EPISODES=10   SETTINGS="demo distractors similar"   REUSE=1 (the reuse rows of dp/act)
#   SEED=0 (rollout scenes)   TIME_LIMIT= (empty: per task, 40/40/45 s)   HOLD= (empty: 3)
#   THREADS= DEVICE= (empty: each stage's default; THREADS=1 is often fastest on a busy CPU)
#   register recipe, as reproduce_syn30.sh: EPOCHS=30 PRESENT=256 ABSENT=64 VAL_PRESENT=32
#   VAL_ABSENT=16 LR= CAPTURES=60 CUTOUT=auto CHECKPOINT=   REGISTER=1
#   POOL=world (before registering: photograph and cut out every FO of the world, as
#   reproduce_syn30.sh's prep does, so the one-vs-rest pool is SYN-30's; "needed": only the
#   FOs this script needs, for small checks)
#   PHASE=all (or "prep": workspace, memories, demonstrations; "learn": training, rollouts
#   and the report on what "prep" made; "report": the tables and times only)
#   FOMTOOL=.venv/bin/fomtool   PYTHON=python3 (reads world.json and the stages' JSON)
#   KEEP= (a folder, e.g. in a git checkout: every finished cell's summary.json is copied to
#   KEEP/rollouts/<task>/<policy>/<setting>/ as it completes, with the step times, so the
#   results outlive the workspace; `fomtool rollout report -w KEEP` prints Table II from them)
#
# Resumable: a step whose output is complete is skipped; demonstrations are topped up to
# DEMOS (an interrupted recording's .partial file is removed and recorded again), a run with
# a last.pt is continued with train --resume, a rollout with rollout --resume. Runs are named
# t2-<PRESET>-d<DEMOS>[-s<STEPS>][-oracle], so a rerun with the same knobs finds them.
#
#   bench/reproduce/reproduce_table2.sh                      # the paper's recipe (days on a 2-core CPU)
#   WS=t2-ws TASKS=Collect_Can DEMOS=2 STEPS=10 EPISODES=1 METHODS="dp act-scene" \
#     TIME_LIMIT=4 POOL=needed CAPTURES=4 EPOCHS=1 PRESENT=8 ABSENT=2 VAL_PRESENT=2 \
#     VAL_ABSENT=1 THREADS=1 bench/reproduce/reproduce_table2.sh   # a check of the script, not a result
set -euo pipefail

WS=${WS:-syn30-ws}
TASKS=${TASKS:-"Collect_Can Push_Box Lid_Cup"}
DEMOS=${DEMOS:-120}
DEMO_SEED=${DEMO_SEED:-0}
METHODS=${METHODS:-"dp act dp-scene act-scene dp-s2"}
STEPS=${STEPS:-}
PRESET=${PRESET:-cpu}
ORACLE=${ORACLE:-1}
EPISODES=${EPISODES:-10}
SETTINGS=${SETTINGS:-"demo distractors similar"}
REUSE=${REUSE:-1}
SEED=${SEED:-0}
TIME_LIMIT=${TIME_LIMIT:-}
HOLD=${HOLD:-}
THREADS=${THREADS:-}
DEVICE=${DEVICE:-}
EPOCHS=${EPOCHS:-30}
PRESENT=${PRESENT:-256}
ABSENT=${ABSENT:-64}
VAL_PRESENT=${VAL_PRESENT:-32}
VAL_ABSENT=${VAL_ABSENT:-16}
LR=${LR:-}
CAPTURES=${CAPTURES:-60}
CUTOUT=${CUTOUT:-auto}
CHECKPOINT=${CHECKPOINT:-}
REGISTER=${REGISTER:-1}
POOL=${POOL:-world}
PHASE=${PHASE:-all}
FOMTOOL=${FOMTOOL:-.venv/bin/fomtool}
PYTHON=${PYTHON:-python3}
KEEP=${KEEP:-}
export HF_HUB_OFFLINE=1 MUJOCO_GL=${MUJOCO_GL:-egl}

case "$PHASE" in all|prep|learn|report) ;; *) echo "PHASE=$PHASE: use all, prep, learn or report" >&2; exit 2;; esac
case "$ORACLE" in 0|1|only) ;; *) echo "ORACLE=$ORACLE: use 0, 1 or only" >&2; exit 2;; esac
case "$POOL" in world|needed) ;; *) echo "POOL=$POOL: use world or needed" >&2; exit 2;; esac

TIMES="$WS/reproduce_table2_times.tsv"
step() {  # step NAME CMD...: run, time, log
  local name=$1; shift
  local t0; t0=$(date +%s.%N)
  echo ">>> $name: $*" >&2
  "$@"
  local t1; t1=$(date +%s.%N)
  printf '%s\t%.1f\t%s\n' "$name" "$(echo "$t1 - $t0" | bc)" "$*" >> "$TIMES"
}
die() { echo "reproduce_table2: $*" >&2; exit 1; }
json() {  # json FILE EXPR: EXPR of the JSON object d in FILE (empty when FILE is missing)
  [ -f "$1" ] || return 0
  "$PYTHON" -c 'import json, sys; d = json.load(open(sys.argv[1])); print(eval(sys.argv[2]))' "$1" "$2"
}
has() { [[ " $1 " == *" $2 "* ]]; }  # has LIST WORD
keep() {  # keep FILE: a copy under KEEP, at the same path relative to WS (no KEEP: nothing)
  [ -n "$KEEP" ] && [ -f "$1" ] || return 0
  local rel=${1#"$WS"/}
  mkdir -p "$KEEP/$(dirname "$rel")" && cp -- "$1" "$KEEP/$rel.tmp" && mv -- "$KEEP/$rel.tmp" "$KEEP/$rel"
}

# The task's categories (fomtool/sim/tasks.py): active, passive, the passive's kind
categories() {
  case "$1" in
    Collect_Can) echo "can basket passive";;
    Push_Box) echo "box pad passive";;
    Lid_Cup) echo "lid cup fo";;
    *) die "unknown task $1: use Collect_Can, Push_Box or Lid_Cup";;
  esac
}
# choose TASK -> "demo_fo passive reuse_target" (the rule in the header)
choose() {
  local cats demo_var passive_var
  cats=$(categories "$1")
  demo_var="DEMOFO_$1"; passive_var="PASSIVE_$1"
  # shellcheck disable=SC2086
  "$PYTHON" - "$WS/world/world.json" "${!demo_var:-}" "${!passive_var:-}" $cats <<'EOF'
import json, sys
path, demo, passive, active_cat, passive_cat, passive_kind = sys.argv[1:]
objs = json.load(open(path))["objects"]
fos = [o for o in objs if o["kind"] == "fo"]
def mates(i):
    g = next(o for o in objs if o["id"] == i).get("similar_group")
    return [o["id"] for o in fos if o["similar_group"] == g and o["id"] != i
            and o["category"] == active_cat]
byid = {o["id"]: o for o in objs}
for name, i, cat, kinds in (("DemoFO", demo, active_cat, ("fo",)),
                            ("passive", passive, passive_cat, (passive_kind,))):
    if i and (i not in byid or byid[i]["category"] != cat or byid[i]["kind"] not in kinds):
        sys.exit(f"the {name} override {i!r} is not a {cat} ({'/'.join(kinds)}) of {path}")
if not demo:
    cands = [o["id"] for o in fos if o["category"] == active_cat]
    demo = next((i for i in cands if len(mates(i)) >= 2), None) or \
        next((i for i in cands if mates(i)), None)
if not passive:
    passive = next((o["id"] for o in objs if o["category"] == passive_cat
                    and o["kind"] == passive_kind and o["id"] != demo), None)
if not demo or not passive:
    sys.exit(f"no {active_cat} FO with group mates or no {passive_cat} in {path}")
m = [i for i in mates(demo) if i != passive]
print(demo, passive, m[0] if m else "-")
EOF
}

for t in $TASKS; do categories "$t" > /dev/null; done  # an unknown task: one line, now
mkdir -p "$WS"
[ -f "$TIMES" ] || printf 'step\tseconds\tcommand\n' > "$TIMES"

threads=(); device=()
[ -n "$THREADS" ] && threads=(--threads "$THREADS")
[ -n "$DEVICE" ] && device=(--device "$DEVICE")

# ------------------------------------------------------------------------------------------
# prep: the workspace, the world, the memories, the demonstrations
if [ "$PHASE" = all ] || [ "$PHASE" = prep ]; then
if [ ! -f "$WS/fomtool.toml" ]; then  # as reproduce_syn30.sh makes it
  step init "$FOMTOOL" init "$WS" -q
  sed -i 's/^image_size = .*/image_size = 0/' "$WS/fomtool.toml"
  if [ -n "$CHECKPOINT" ]; then
    sed -i "s|^checkpoint = .*|checkpoint = \"$CHECKPOINT\"|" "$WS/fomtool.toml"
  fi
fi
[ -f "$WS/world/world.json" ] || step world "$FOMTOOL" sim world -w "$WS" --seed 0 -q

# the FOs each task needs, and those without a memory
needed=""
for t in $TASKS; do
  read -r demo passive mate < <(choose "$t") || die "$t: no objects to choose"
  [ -n "$demo" ] || die "$t: no objects to choose"
  echo "$t: DemoFO $demo, passive $passive, reuse target $mate" >&2
  for fo in $demo $passive $mate; do
    [ "$fo" = - ] || has "$needed" "$fo" || needed="$needed $fo"
  done
done
missing=""
for fo in $needed; do
  if [ ! -f "$WS/memory/$fo.safetensors" ] || [ -f "$WS/memory/.train/fom/$fo/state.pt" ]; then
    missing="$missing $fo"
  fi
done
if [ -n "$missing" ]; then
  [ "$REGISTER" = 1 ] || die "no FO memory of$missing in $WS: run bench/reproduce/reproduce_syn30.sh with WS=$WS first, or REGISTER=1"
  echo "no FO memory of$missing: registering (EPOCHS=$EPOCHS PRESENT=$PRESENT ABSENT=$ABSENT)" >&2
  pool=$needed
  if [ "$POOL" = world ]; then  # the world's 30 FOs, then the task props
    pool="$("$PYTHON" -c 'import json, sys
print(" ".join(o["id"] for o in json.load(open(sys.argv[1]))["objects"] if o["kind"] == "fo"))' \
      "$WS/world/world.json") $needed"
  fi
  todo=""
  for fo in $pool; do
    has "$todo" "$fo:" && continue
    have=$( (ls "$WS/fos/$fo/captures/"*.jpg 2>/dev/null || true) | wc -l)
    [ "$have" -lt "$CAPTURES" ] && todo="$todo $fo:$((CAPTURES - have))"
  done
  for t in $todo; do  # a task prop (basket, goal_pad) gets its card from the world
    fo=${t%%:*}; card=()
    if [ ! -f "$WS/fos/$fo/fo.json" ]; then
      IFS=$'\t' read -r phrase category < <("$PYTHON" -c 'import json, sys
o = next(o for o in json.load(open(sys.argv[1]))["objects"] if o["id"] == sys.argv[2])
print(o["phrase"], o["category"], sep="\t")' "$WS/world/world.json" "$fo")
      card=(--phrase "$phrase" --category "$category")
    fi
    step "capture-$fo" "$FOMTOOL" capture -w "$WS" --fo "$fo" --camera sim --count "${t##*:}" "${card[@]}" -q
  done
  ls "$WS/backgrounds/"*.jpg >/dev/null 2>&1 ||
    step backgrounds "$FOMTOOL" capture -w "$WS" --backgrounds --camera sim --count 20 -q
  for fo in $pool; do  # cut out what has no cutouts, or photos newer than them
    idx="$WS/fos/$fo/cutouts/index.json"
    if [ ! -f "$idx" ] || [ -n "$(find "$WS/fos/$fo/captures" -newer "$idx" -name '*.jpg' | head -1)" ]; then
      step "cutout-$fo" "$FOMTOOL" cutout -w "$WS" --fo "$fo" --method "$CUTOUT" -q
    fi
  done
  fo_flags=(); for fo in $missing; do fo_flags+=(--fo "$fo"); done
  lr_flag=(); [ -n "$LR" ] && lr_flag=(--lr "$LR")
  step register "$FOMTOOL" register -w "$WS" "${fo_flags[@]}" --method fom \
    --epochs "$EPOCHS" --present "$PRESENT" --absent "$ABSENT" \
    --val-present "$VAL_PRESENT" --val-absent "$VAL_ABSENT" "${lr_flag[@]}" --resume -q
fi

# the demonstrations: topped up to DEMOS
for t in $TASKS; do
  read -r demo passive _ < <(choose "$t")
  dir="$WS/demos/$t"
  for p in "$dir"/*.partial; do  # an interrupted recording of an earlier run: recorded again
    [ -e "$p" ] && { echo "removing the unfinished $p" >&2; rm -f -- "$p"; }
  done
  have=$( (ls "$dir"/episode_*.mcap 2>/dev/null || true) | wc -l)
  if [ "$have" -lt "$DEMOS" ]; then
    step "record-$t" "$FOMTOOL" record-demo -w "$WS" --task "$t" --active "$demo" \
      --passive "$passive" --robot sim --episodes "$((DEMOS - have))" --seed "$DEMO_SEED" -q
  fi
done
fi

# ------------------------------------------------------------------------------------------
# learn: training, rollouts
run_name() {  # run_name MASKS
  local r="t2-$PRESET-d$DEMOS"
  [ -n "$STEPS" ] && r="$r-s$STEPS"
  [ "$1" = oracle ] && r="$r-oracle"
  echo "$r"
}
train_one() {  # train_one TASK POLICY MASKS(fom|oracle)
  local run dir resume=() steps=()
  run=$(run_name "$3"); dir="$WS/policies/$1/$2/$run"
  if [ "$(json "$dir/policy.json" 'd["summary"]["complete"]')" = True ]; then return 0; fi
  if [ -f "$dir/last.pt" ]; then
    resume=(--resume)
  elif [ -d "$dir" ]; then  # started, killed before its first checkpoint: start again
    echo "removing the unfinished run $dir (no last.pt)" >&2; rm -rf -- "$dir"
  fi
  [ -n "$STEPS" ] && steps=(--steps "$STEPS")
  local masks=() suffix=""
  [ "$3" = oracle ] && { masks=(--masks oracle); suffix=-oracle; }
  step "train-$1-$2$suffix" "$FOMTOOL" train -w "$WS" --policy "$2" --task "$1" \
    --preset "$PRESET" --run-name "$run" "${masks[@]}" "${steps[@]}" "${threads[@]}" "${device[@]}" \
    "${resume[@]}" -q
}
rollout_one() {  # rollout_one TASK POLICY MASKS(segmenter|oracle) SETTING
  local run label=$2 masks=() limit=() hold=()
  run=$(run_name "${3/segmenter/fom}")
  [ "$3" = oracle ] && { label="$2-oracle"; masks=(--masks oracle); }
  local summary="$WS/rollouts/$1/$label/$4/summary.json"
  local earlier; earlier=$(json "$summary" 'd.get("run")')
  if [ -n "$earlier" ] && [ "$earlier" != "$run" ]; then  # rollout --resume would refuse it
    die "$(dirname "$summary") holds rollouts of run $earlier, not $run (other DEMOS, STEPS or PRESET):" \
      "move that folder away to roll out $run"
  fi
  if [ "$(json "$summary" 'd.get("complete") and d["n"] >= '"$EPISODES")" = True ]; then
    keep "$summary"
    return 0
  fi
  [ -n "$TIME_LIMIT" ] && limit=(--time-limit "$TIME_LIMIT")
  [ -n "$HOLD" ] && hold=(--hold "$HOLD")
  step "rollout-$1-$label-$4" "$FOMTOOL" rollout -w "$WS" --policy "$2" --task "$1" \
    --run "$run" --robot sim --setting "$4" "${masks[@]}" --episodes "$EPISODES" \
    --seed "$SEED" "${limit[@]}" "${hold[@]}" "${threads[@]}" "${device[@]}" --resume -q
  keep "$summary"
  keep "$TIMES"
}

if [ "$PHASE" = all ] || [ "$PHASE" = learn ]; then
for t in $TASKS; do
  for m in $METHODS; do
    fsae=0; { [ "$m" = dp ] || [ "$m" = act ]; } && fsae=1
    [ "$ORACLE" = only ] && [ $fsae = 1 ] || train_one "$t" "$m" fom
    if [ "$ORACLE" != 0 ] && [ $fsae = 1 ]; then train_one "$t" "$m" oracle; fi
  done
done
for t in $TASKS; do
  for m in $METHODS; do
    mask_sets=(segmenter)
    if [ "$ORACLE" != 0 ] && { [ "$m" = dp ] || [ "$m" = act ]; }; then
      mask_sets+=(oracle)
      [ "$ORACLE" = only ] && mask_sets=(oracle)
    fi
    for k in "${mask_sets[@]}"; do
      for s in $SETTINGS; do rollout_one "$t" "$m" "$k" "$s"; done
      if [ "$REUSE" = 1 ] && { [ "$m" = dp ] || [ "$m" = act ]; }; then
        rollout_one "$t" "$m" "$k" reuse
      fi
    done
  done
done
fi

# ------------------------------------------------------------------------------------------
# the tables and the times
mkdir -p "$WS/reports/rollout"
export COLUMNS=${COLUMNS:-160}  # into a file rich would wrap the tables at 80 columns
step report "$FOMTOOL" rollout report -w "$WS" > "$WS/reports/rollout/table2.txt"
"$FOMTOOL" rollout report -w "$WS" --json > "$WS/reports/rollout/table2.json"
keep "$WS/reports/rollout/table2.txt"
keep "$WS/reports/rollout/table2.json"
keep "$TIMES"
cat "$WS/reports/rollout/table2.txt"
echo
column -t -s $'\t' "$TIMES"
