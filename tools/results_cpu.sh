#!/usr/bin/env bash
# Remake the AntMaze rows of docs/results-cpu.md, and its PointMaze giant-navigate row on OGBench's 500 x 2,001
# data, from a clone, on CPUs. For each task, in turn:
#   1. its dataset: tools/make_dataset.py, seed 0, OGBench's size (AntMaze: the committed expert, experts/ant.npz);
#   2. OTA and HIQL at --preset cpu, seed 0 (run_all.sh --agent both): 50K steps;
#   3. where both are below 10% at 50K, both trained on to 200K steps (ota.py --out RUN --resume --steps 200000);
#   4. tools/diagnose.py --map on each run's last checkpoint (r^c on the expert paths, value maps);
#   5. the run files copied into docs/results-cpu/runs/ (no checkpoint; the plots of the hardest goal: the least
#      success of both at their last evaluation, then the longest expert path), and tools/report.py --into
#      docs/results-cpu.md over every task that has runs there.
# Each step resumes where it stopped, and a step that is done is skipped: after a stop, run the same command again.
#
#   tools/results_cpu.sh                                   # every task below, in this order
#   tools/results_cpu.sh --tasks antmaze-medium-navigate   # one row (about 2.5 hours on two idle cores)
#   tools/results_cpu.sh --data DATA --runs runs-cpu --jobs 2
#   tools/results_cpu.sh --tasks pointmaze-giant-navigate --checked_at 100 --longer 300 --docs /tmp/docs -- \
#     --steps 200 --eval_every 100        # a rehearsal at a tiny scale: after --, flags for every ota.py run
set -u
cd "$(dirname "$0")/.."

TASKS='antmaze-medium-navigate antmaze-large-navigate antmaze-medium-stitch antmaze-large-stitch
antmaze-giant-navigate antmaze-giant-stitch antmaze-medium-explore antmaze-large-explore pointmaze-giant-navigate'
THRESHOLD=0.1

usage() {
  echo "usage: tools/results_cpu.sh [--tasks 'TASK TASK ...'] [--data DIR] [--runs DIR] [--jobs N]" \
       "[--checked_at STEP] [--longer STEPS] [--docs DIR] [--no_report] [-- ota.py flags]"
}
refuse() {
  echo "results_cpu.sh: error: $1" >&2
  usage >&2
  exit 2
}
tasks=$TASKS data=data-cpu runs=runs-cpu jobs=2 write_report=1 checked_at=50000 longer=200000 docs=docs extra=()
whole() {  # whole FLAG VALUE: a whole number of at least 1
  [[ "$2" =~ ^[1-9][0-9]*$ ]] || refuse "$1 $2: give a whole number of at least 1"
}
while [ $# -gt 0 ]; do
  case "$1" in
    -h|--help) usage; exit 0 ;;
    --tasks) [ $# -ge 2 ] || refuse "--tasks needs a value"; tasks=$2; shift 2 ;;
    --data) [ $# -ge 2 ] || refuse "--data needs a value"; data=$2; shift 2 ;;
    --runs) [ $# -ge 2 ] || refuse "--runs needs a value"; runs=$2; shift 2 ;;
    --jobs) [ $# -ge 2 ] || refuse "--jobs needs a value"; jobs=$2; shift 2 ;;
    --checked_at) [ $# -ge 2 ] || refuse "--checked_at needs a value"; checked_at=$2; shift 2 ;;
    --longer) [ $# -ge 2 ] || refuse "--longer needs a value"; longer=$2; shift 2 ;;
    --docs) [ $# -ge 2 ] || refuse "--docs needs a value"; docs=$2; shift 2 ;;
    --no_report) write_report=0; shift ;;
    --) shift; extra=("$@"); break ;;
    *) refuse "unknown option $1" ;;
  esac
done
for task in $tasks; do
  [[ " ${TASKS//$'\n'/ } " == *" $task "* ]] || refuse "--tasks: $task is not one of: ${TASKS//$'\n'/ }"
done
whole --jobs "$jobs"
whole --checked_at "$checked_at"
whole --longer "$longer"
[ -f "$docs/results-cpu.md" ] || refuse "--docs $docs: it has no results-cpu.md"
python=${PYTHON:-python}
stopped() {   # a step that did not finish (a stop, an error): say so and leave with its code
  echo "results_cpu.sh: $1 did not finish (exit $2); run the same command again to go on" >&2
  exit "$2"
}
success_at() {   # success_at RUN STEP: eval.csv's success at STEP, or nothing
  awk -F, -v step="$2" 'NR > 1 && $1 == step { print $2 }' "$1/eval.csv" 2>/dev/null
}

for task in $tasks; do
  echo "== $task"
  if [ -e "$data/$task-v0.npz" ] && [ -e "$data/$task-v0-val.npz" ]; then
    echo "dataset: $data/$task-v0.npz is made"
  else
    "$python" tools/make_dataset.py "$task" --dataset_dir "$data" || stopped "tools/make_dataset.py $task" $?
  fi
  pair=("$runs/$task"/ota_*_cpu_seed0 "$runs/$task"/hiql_*_cpu_seed0)
  if [ "$(cat "${pair[@]/%//summary.json}" 2>/dev/null | grep -c '"status": "finished"')" = 2 ]; then
    echo "runs: ${pair[*]} are finished"
  else
    PYTHON=$python ./run_all.sh --tasks "$task" --agent both --seeds 0 --jobs "$jobs" --out "$runs" -- --preset cpu \
      --dataset_dir "$data" "${extra[@]}" || stopped "run_all.sh --tasks $task" $?
    pair=("$runs/$task"/ota_*_cpu_seed0 "$runs/$task"/hiql_*_cpu_seed0)
  fi
  low=1
  for run in "${pair[@]}"; do
    figure=$(success_at "$run" "$checked_at")
    [ -n "$figure" ] && awk -v s="$figure" -v t="$THRESHOLD" 'BEGIN { exit !(s < t) }' || low=0
  done
  if [ "$low" = 1 ]; then
    echo "both below $THRESHOLD at $checked_at steps: on to $longer"
    pids=()
    for run in "${pair[@]}"; do
      if [ "$jobs" -ge 2 ]; then
        "$python" ota.py --out "$run" --resume --steps "$longer" >> "$run.log" 2>&1 &
        pids+=($!)
      else
        "$python" ota.py --out "$run" --resume --steps "$longer" >> "$run.log" 2>&1 ||
          stopped "ota.py --out $run --resume --steps $longer" $?
      fi
    done
    for pid in "${pids[@]}"; do
      wait "$pid" || stopped "ota.py --resume --steps $longer ($task)" $?
    done
  fi
  for run in "${pair[@]}"; do
    step=$("$python" -c "import json, sys; print(json.load(open(sys.argv[1])).get('checkpoint_step', ''))" \
      "$run/diagnostics.json" 2>/dev/null)
    summary=$("$python" -c "import json, sys; print(json.load(open(sys.argv[1]))['steps'])" "$run/summary.json")
    [ "$step" = "$summary" ] || "$python" tools/diagnose.py "$run" --map || stopped "tools/diagnose.py $run" $?
  done
  ship=$docs/results-cpu/runs/$task
  goal=$("$python" - "${pair[@]}" <<'EOF'
import csv, json, os, sys   # the hardest goal: least success of both agents at their last evaluation, then longest path
last = [list(csv.DictReader(open(os.path.join(run, 'eval.csv'))))[-1] for run in sys.argv[1:]]
paths = {r['trajectory']: r['length'] for r in json.load(open(os.path.join(sys.argv[1], 'diagnostics.json')))[
    'trajectories']}
print(min(paths, key=lambda goal: (sum(float(row[goal]) for row in last), -paths[goal])))
EOF
)
  for run in "${pair[@]}"; do
    mkdir -p "$ship/$(basename "$run")"
    cp "$run"/{config.json,train.csv,eval.csv,summary.json,diagnostics.json} "$ship/$(basename "$run")/"
    cp "$run/diagnose_$goal.png" "$run/value_map_$goal.png" "$ship/$(basename "$run")/"
  done
done

if [ "$write_report" = 1 ]; then
  shipped=$(ls "$docs/results-cpu/runs" | tr '\n' ',' | sed 's/,$//')
  "$python" tools/report.py "$docs/results-cpu/runs" --at "$((checked_at / 2)),$checked_at,$longer" \
    --tasks "$shipped" --plots "$docs/results-cpu" --into "$docs/results-cpu.md" || exit $?
fi
