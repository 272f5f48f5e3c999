#!/usr/bin/env bash
# Remake the rows of docs/results-cpu.md from a clone, on CPUs. For each task, in turn:
#   1. its dataset: tools/make_dataset.py, seed 0, OGBench's size (AntMaze: the committed expert, experts/ant.npz);
#   2. OTA and HIQL at --preset cpu for each of --seeds (run_all.sh --agent both): 50K steps;
#   3. with --longer STEPS only: where both agents are below 10% at --checked_at, every run trained on to STEPS
#      (ota.py --out RUN --resume --steps STEPS);
#   4. tools/diagnose.py --map on each run's last checkpoint (r^c on the expert paths, value maps), its old plots
#      removed first;
#   5. the run files copied into docs/results-cpu/runs/ (no checkpoint), with the plots of one goal for the first
#      seed: the goal on which the two agents differ most at their last evaluation (mean over the seeds), then the
#      longest expert path; and tools/report.py --into docs/results-cpu.md over every task that has runs there.
# Each step resumes where it stopped, and a step that is done is skipped: after a stop, run the same command again.
#
#   tools/results_cpu.sh                                         # every task below, in this order, seed 0
#   tools/results_cpu.sh --tasks pointmaze-large-stitch --seeds 0,1,2     # one row, three seeds
#   tools/results_cpu.sh --data DATA --runs runs-cpu --jobs 2
#   tools/results_cpu.sh --tasks pointmaze-giant-navigate --checked_at 100 --longer 300 --docs /tmp/docs -- \
#     --steps 200 --eval_every 100        # a rehearsal at a tiny scale: after --, flags for every ota.py run
set -u
cd "$(dirname "$0")/.."

TASKS='pointmaze-large-stitch pointmaze-large-navigate antmaze-medium-explore pointmaze-medium-stitch
pointmaze-giant-navigate pointmaze-giant-stitch pointmaze-medium-navigate antmaze-medium-navigate
antmaze-large-navigate antmaze-medium-stitch antmaze-large-stitch antmaze-giant-navigate antmaze-giant-stitch
antmaze-large-explore'
THRESHOLD=0.1

usage() {
  cat <<'USAGE'
usage: tools/results_cpu.sh [--tasks 'TASK TASK ...'] [--seeds S,S,...] [--data DIR] [--runs DIR] [--jobs N]
                            [--checked_at STEP] [--longer STEPS] [--docs DIR] [--no_report] [-- ota.py flags]
  --tasks       the rows to make, in order (default: all of them)
  --seeds       the seeds of both agents (default: 0)
  --data        where the datasets are made (default: data-cpu)
  --runs        where the runs train (default: runs-cpu)
  --jobs        runs at a time (default: 2)
  --checked_at  the step at which --longer looks at both agents (default: 50000)
  --longer      train every run of a row on to these steps where both agents are below 10% at --checked_at
                (default: no such runs)
  --docs        the folder of results-cpu.md and results-cpu/ (default: docs); a rehearsal gives another
  --no_report   leave results-cpu.md as it is
  after --       flags for every ota.py run: a rehearsal at a tiny scale gives e.g. --steps 200 --eval_every 100
USAGE
}
refuse() {
  echo "results_cpu.sh: error: $1" >&2
  usage >&2
  exit 2
}
tasks=$TASKS seeds=0 data=data-cpu runs=runs-cpu jobs=2 write_report=1 checked_at=50000 longer=0 docs=docs extra=()
whole() {  # whole FLAG VALUE: a whole number of at least 1
  [[ "$2" =~ ^[1-9][0-9]*$ ]] || refuse "$1 $2: give a whole number of at least 1"
}
while [ $# -gt 0 ]; do
  case "$1" in
    -h|--help) usage; exit 0 ;;
    --tasks) [ $# -ge 2 ] || refuse "--tasks needs a value"; tasks=$2; shift 2 ;;
    --seeds) [ $# -ge 2 ] || refuse "--seeds needs a value"; seeds=$2; shift 2 ;;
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
[[ "$seeds" =~ ^[0-9]+(,[0-9]+)*$ ]] || refuse "--seeds $seeds: give seeds as whole numbers, e.g. 0,1,2"
whole --jobs "$jobs"
whole --checked_at "$checked_at"
[ "$longer" = 0 ] || whole --longer "$longer"
[ -f "$docs/results-cpu.md" ] || refuse "--docs $docs: it has no results-cpu.md"
python=${PYTHON:-python}
stopped() {   # a step that did not finish (a stop, an error): say so and leave with its code
  echo "results_cpu.sh: $1 did not finish (exit $2); run the same command again to go on" >&2
  exit "$2"
}
success_at() {   # success_at RUN STEP: eval.csv's success at STEP, or nothing
  awk -F, -v step="$2" 'NR > 1 && $1 == step { print $2 }' "$1/eval.csv" 2>/dev/null
}
first_seed=${seeds%%,*}

for task in $tasks; do
  echo "== $task"
  if [ -e "$data/$task-v0.npz" ] && [ -e "$data/$task-v0-val.npz" ]; then
    echo "dataset: $data/$task-v0.npz is made"
  else
    "$python" tools/make_dataset.py "$task" --dataset_dir "$data" || stopped "tools/make_dataset.py $task" $?
  fi
  runs_of() {   # the run folders of this row: OTA's seeds, then HIQL's
    local agent seed
    for agent in ota hiql; do
      for seed in ${seeds//,/ }; do
        ls -d "$runs/$task"/${agent}_*_cpu_seed"$seed" 2>/dev/null
      done
    done
  }
  mapfile -t pair < <(runs_of)
  count=$(( $(tr ',' '\n' <<< "$seeds" | wc -l) * 2 ))
  finished=$(cat "${pair[@]/%//summary.json}" 2>/dev/null | grep -c '"status": "finished"')
  if [ "${#pair[@]}" = "$count" ] && [ "$finished" = "$count" ]; then
    echo "runs: ${pair[*]} are finished"
  else
    PYTHON=$python ./run_all.sh --tasks "$task" --agent both --seeds "$seeds" --jobs "$jobs" --out "$runs" -- \
      --preset cpu --dataset_dir "$data" "${extra[@]}" || stopped "run_all.sh --tasks $task" $?
    mapfile -t pair < <(runs_of)
  fi
  low=1
  for run in "${pair[@]}"; do
    figure=$(success_at "$run" "$checked_at")
    [ -n "$figure" ] && awk -v s="$figure" -v t="$THRESHOLD" 'BEGIN { exit !(s < t) }' || low=0
  done
  if [ "$longer" != 0 ] && [ "$low" = 1 ]; then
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
  elif [ "$low" = 1 ]; then
    echo "both below $THRESHOLD at $checked_at steps: a row for a GPU (--longer STEPS trains them on here)"
  fi
  for run in "${pair[@]}"; do
    step=$("$python" -c "import json, sys; print(json.load(open(sys.argv[1])).get('checkpoint_step', ''))" \
      "$run/diagnostics.json" 2>/dev/null)
    summary=$("$python" -c "import json, sys; print(json.load(open(sys.argv[1]))['steps'])" "$run/summary.json")
    if [ "$step" != "$summary" ]; then
      rm -f "$run"/diagnose_*.png "$run"/value_map_*.png
      "$python" tools/diagnose.py "$run" --map || stopped "tools/diagnose.py $run" $?
    fi
  done
  ship=$docs/results-cpu/runs/$task
  goal=$("$python" - "${pair[@]}" <<'EOF'
import csv, json, os, sys   # the goal where the agents differ most at their last evaluation, then the longest path
last = {run: list(csv.DictReader(open(os.path.join(run, 'eval.csv'))))[-1] for run in sys.argv[1:]}
paths = {r['trajectory']: r['length'] for r in json.load(open(os.path.join(sys.argv[1], 'diagnostics.json')))[
    'trajectories']}
def mean(agent, goal):
    rows = [row for run, row in last.items() if os.path.basename(run).startswith(agent + '_')]
    return sum(float(row[goal]) for row in rows) / len(rows)
print(max(paths, key=lambda goal: (abs(mean('ota', goal) - mean('hiql', goal)), paths[goal])))
EOF
)
  for run in "${pair[@]}"; do
    rm -rf "${ship:?}/$(basename "$run")"
    mkdir -p "$ship/$(basename "$run")"
    cp "$run"/{config.json,train.csv,eval.csv,summary.json,diagnostics.json} "$ship/$(basename "$run")/"
    if [[ "$run" == *_seed"$first_seed" ]]; then
      cp "$run/diagnose_$goal.png" "$run/value_map_$goal.png" "$ship/$(basename "$run")/"
    fi
  done
done

if [ "$write_report" = 1 ]; then
  shipped=$(ls "$docs/results-cpu/runs" | tr '\n' ',' | sed 's/,$//')
  at="$((checked_at / 2)),$checked_at"
  [ "$longer" = 0 ] || at="$at,$longer"
  "$python" tools/report.py "$docs/results-cpu/runs" --at "$at" \
    --tasks "$shipped" --plots "$docs/results-cpu" --into "$docs/results-cpu.md" || exit $?
fi
