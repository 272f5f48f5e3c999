#!/usr/bin/env bash
# Run ota.py over the tasks of hparams.json and seeds: the paper's protocol is every task, 8 seeds.
#
#   ./run_all.sh                                   # all 27 tasks x seeds 0-7, OTA
#   ./run_all.sh --tasks 'antmaze-*' --agent both --seeds 0,1 --jobs 4
#   ./run_all.sh --vmap                            # a task's new seeds in one process (ota.py --seeds)
#   ./run_all.sh --dry-run > commands.txt          # one command per line, for GNU parallel
#   ./run_all.sh --slurm slurm --agent both --sbatch '--partition=gpu --time=2-00:00:00' --submit   # a Slurm job array
#   ./run_all.sh --tasks pointmaze-large-stitch --n 1,2,3,5,10,20 --seeds 0 -- --preset cpu   # OTA over a list of n
#   ./run_all.sh --tasks pointmaze-medium-navigate -- --steps 1000 --eval_episodes 5   # after --: ota.py flags
#
# Every command carries --resume: a run whose summary.json says "finished" is skipped (unless --steps follows --:
# ota.py then trains it on to those steps), a stopped or killed one continues from its last checkpoint, a diverged
# one is left for you to look at. Run folders are named as ota.py names them (python ota.py --list_tasks),
# <out>/<task>/<agent>[_<choice>...]_n<n>[_<preset>]_seed<seed>, a <choice> being an actor loss or value target
# other than the default; each run appends to <folder>.log (with --vmap, each task's seeds to
# <out>/<task>/<agent>[_<choice>...]_n<n>[_<preset>]_seeds.log).
#
# --slurm DIR writes DIR/commands.txt (every run, finished or not, so that line i stays run i) and DIR/array.sbatch,
# a job array of one run per task: ota.py receives Slurm's signals (it is the batch shell, by exec), so a task
# preempted or requeued saves its checkpoint and starts again from it, and one near its time limit (a SIGTERM 120 s
# ahead) saves and stops; submitting the array again goes on with it, and a finished run does nothing.
set -u
cd "$(dirname "$0")"

usage() {
  echo "usage: run_all.sh [--tasks GLOB] [--seeds 0,1,...] [--agent ota|hiql|both] [--n N,N,...] [--jobs N]" \
       "[--out DIR] [--vmap] [--dry-run | --slurm DIR [--sbatch OPTIONS] [--setup LINE] [--submit]]" \
       "[-- ota.py flags]"
}
refuse() {  # refuse WHAT: one line that says what is wrong, then the usage line, exit code 2
  echo "run_all.sh: error: $1" >&2
  usage >&2
  exit 2
}
value() {  # value FLAG COUNT: FLAG needs a value after it
  [ "$2" -ge 2 ] || refuse "$1 needs a value"
}

tasks_glob='*' seeds='0 1 2 3 4 5 6 7' agent=ota jobs=1 out=runs dry_run=0 vmap=0 extra=() ns=''
slurm='' sbatch_options=() setup='' submit=0
while [ $# -gt 0 ]; do
  case "$1" in
    -h|--help) usage; exit 0 ;;
    --tasks) value "$1" $#; tasks_glob=$2; shift 2 ;;
    --seeds) value "$1" $#; seeds=${2//,/ }; shift 2 ;;     # 0,1 or '0 1'
    --agent) value "$1" $#; agent=$2; shift 2 ;;
    --n) value "$1" $#; ns=${2//,/ }; shift 2 ;;            # OTA's runs, one per n: the sweep of fig:varying_n
    --jobs) value "$1" $#; jobs=$2; shift 2 ;;
    --out) value "$1" $#; out=$2; shift 2 ;;
    --dry-run) dry_run=1; shift ;;
    --vmap) vmap=1; shift ;;
    --slurm) value "$1" $#; slurm=$2; shift 2 ;;
    --sbatch) value "$1" $#; read -r -a words <<< "$2"; sbatch_options+=("${words[@]}"); shift 2 ;;  # '-p gpu -t 60'
    --setup) value "$1" $#; setup=$2; shift 2 ;;
    --submit) submit=1; shift ;;
    --) shift; extra=("$@"); break ;;
    *) refuse "unknown option $1" ;;
  esac
done
case "$agent" in
  ota) agents=ota ;; hiql) agents=hiql ;; both) agents='ota hiql' ;;
  *) refuse "--agent $agent: choose ota, hiql or both" ;;
esac
[[ "$jobs" =~ ^[1-9][0-9]*$ ]] || refuse "--jobs $jobs: give a whole number of at least 1"
[ -n "${seeds// /}" ] || refuse "--seeds: give at least one seed, e.g. 0,1"
for seed in $seeds; do
  [[ "$seed" =~ ^[0-9]+$ ]] || refuse "--seeds: $seed is not a seed (whole numbers, e.g. 0,1)"
done
for n in $ns; do
  [[ "$n" =~ ^[1-9][0-9]*$ ]] || refuse "--n: $n is not an abstraction factor (whole numbers of at least 1, e.g. 1,2,5)"
done
[ -z "$ns" ] || [[ " $agents " == *" ota "* ]] || refuse "--n: a list of n is for OTA's runs; give --agent ota or both"
if [ -n "$slurm" ]; then
  [ "$dry_run" = 0 ] || refuse "--slurm writes the commands into DIR/commands.txt; leave out --dry-run"
  [ "$jobs" = 1 ] || refuse "--jobs is for runs on this machine; with --slurm, Slurm runs one run per array task"
  [ ! -e "$slurm" ] || [ -d "$slurm" ] || refuse "--slurm $slurm is a file; give a folder (it is made if missing)"
  [ "$submit" = 0 ] || command -v sbatch > /dev/null || refuse "--submit: sbatch is not on PATH (is Slurm here?)"
else
  [ "$submit" = 0 ] || refuse "--submit goes with --slurm DIR"
  [ -z "$setup" ] || refuse "--setup goes with --slurm DIR"
  [ ${#sbatch_options[@]} = 0 ] || refuse "--sbatch goes with --slurm DIR"
fi
variants=()   # "agent" or "agent n": one run folder name per task each
for a in $agents; do
  if [ "$a" = ota ] && [ -n "$ns" ]; then
    for n in $ns; do variants+=("ota $n"); done
  else
    variants+=("$a")
  fi
done

python=${PYTHON:-python}
wanted=''   # --steps among ota.py's flags (the last one): a finished run of fewer steps is trained on
for i in "${!extra[@]}"; do
  case "${extra[$i]}" in
    --steps) wanted=${extra[$((i + 1))]:-} ;;
    --steps=*) wanted=${extra[$i]#--steps=} ;;
  esac
done
declare -A run_names   # "variant task" -> ota.py's run folder name before _seed<seed>, under the flags after --
tasks=()
for variant in "${variants[@]}"; do
  read -r a n <<< "$variant"
  listing=$("$python" ota.py --list_tasks --agent "$a" "${extra[@]}" ${n:+--n "$n"}) || exit 2
  while read -r task name; do
    # shellcheck disable=SC2053  # a glob on purpose
    [[ $task == $tasks_glob ]] || continue
    run_names["$variant $task"]=$name
    [[ " ${tasks[*]} " == *" $task "* ]] || tasks+=("$task")
  done <<< "$listing"
done
[ ${#tasks[@]} -gt 0 ] || { echo "run_all.sh: no task matches '$tasks_glob' (python ota.py --list_tasks)" >&2; exit 2; }

IFS=, read -r -a gpus <<< "${CUDA_VISIBLE_DEVICES:-}"
running=0 started=0 failed=0 lines=()
one_run() {  # one_run RUN LOG COMMAND...: the command, appending to LOG; a run that another process trains is skipped
  local run=$1 log=$2 start rc
  shift 2
  start=$(($(wc -c 2> /dev/null < "$log" || echo 0) + 1))  # 2> first: a fresh run has no log yet
  "$@" >> "$log" 2>&1 && return 0
  rc=$?
  if [ "$rc" = 2 ] && tail -c "+$start" "$log" | grep -q ' is in use by process '; then
    echo "skip $run (in use by $(tail -c "+$start" "$log" | grep -o 'process [0-9]*' | head -1))"
    return 0
  fi
  echo "failed: $run (exit $rc); its log: $log" >&2
  return "$rc"
}
launch() {  # launch RUN LOG COMMAND...: add it to the array (--slurm), print it (--dry-run) or start it, --jobs at a time
  local run=$1 log=$2
  shift 2
  if [ -n "$slurm" ]; then
    lines+=("$(printf '%q ' "$@")")
    return
  fi
  if [ "$dry_run" = 1 ]; then
    printf '%q ' "$@"; echo
    return
  fi
  mkdir -p "$(dirname "$log")"
  local gpu=()
  [ ${#gpus[@]} -gt 0 ] && gpu=(env CUDA_VISIBLE_DEVICES="${gpus[$((started % ${#gpus[@]}))]}")
  echo "start $run${gpu:+ on GPU ${gpu[1]#*=}} (follow it: tail -f $log)"
  one_run "$run" "$log" "${gpu[@]}" "$@" &
  started=$((started + 1)) running=$((running + 1))
  if [ "$running" -ge "$jobs" ]; then
    wait -n || failed=$((failed + 1))
    running=$((running - 1))
  fi
}
has_option() {  # has_option NAME...: whether --sbatch gave one of these options (--name=value, --name value, -xvalue)
  local option name
  for option in "${sbatch_options[@]}"; do
    for name in "$@"; do
      [ "${option%%=*}" = "$name" ] && return 0
      [[ ${#name} = 2 && $option == "$name"* ]] && return 0
    done
  done
  return 1
}
write_array() {  # DIR/commands.txt and DIR/array.sbatch, one array task per line; --submit hands it to sbatch
  mkdir -p "$slurm/slurm" || refuse "--slurm $slurm: cannot make the folder"
  local dir here defaults=() cpus=8 gpus_said
  dir=$(cd "$slurm" && pwd) here=$(pwd)
  printf '%s\n' "${lines[@]}" > "$dir/commands.txt"
  for i in "${!extra[@]}"; do  # the evaluation's workers are the task's CPUs (ota.py's default: the CPUs it is given)
    [ "${extra[$i]}" = --eval_workers ] && cpus=${extra[$((i + 1))]:-$cpus}
  done
  has_option --job-name -J || defaults+=(--job-name=ota)
  has_option --cpus-per-task -c || defaults+=("--cpus-per-task=$cpus")
  if has_option --gres --gpus -G --gpus-per-task; then
    gpus_said='GPUs as --sbatch asks'
  elif sinfo -h -o %G 2> /dev/null | grep -q gpu; then
    defaults+=(--gres=gpu:1) gpus_said='--gres=gpu:1: the cluster has GPUs (sinfo -o %G)'
  else
    gpus_said='no GPU asked: the cluster lists none (sinfo -o %G); --sbatch --gres=gpu:1 asks for one'
  fi
  has_option --signal || defaults+=(--signal=B:TERM@120)  # B: the batch shell, which is ota.py
  has_option --requeue --no-requeue || defaults+=(--requeue)
  has_option --output -o || defaults+=("--output=$dir/slurm/%A_%a.out" --open-mode=append)
  {
    echo '#!/usr/bin/env bash'
    echo "# Written by run_all.sh --slurm: array task i runs line i of commands.txt. Submit: sbatch $dir/array.sbatch"
    echo "#SBATCH --array=1-${#lines[@]}"
    printf '#SBATCH %s\n' "${defaults[@]}" "${sbatch_options[@]}"
    echo 'set -u'
    echo "cd $(printf '%q' "$here")"
    [ -z "$setup" ] || echo "$setup"  # --setup: a virtual environment, modules
    cat << EOF
line=\$(sed -n "\${SLURM_ARRAY_TASK_ID}p" $(printf '%q' "$dir/commands.txt"))
eval "command=(\$line)"
out=''
for ((i = 0; i < \${#command[@]}; i++)); do
  [ "\${command[\$i]}" = --out ] && out=\${command[\$((i + 1))]}
done
log=\${out/%_seed\{seed\}/_seeds}.log  # the run's log, as run_all.sh names it (--vmap: the seeds' log)
mkdir -p "\$(dirname "\$log")"
echo "slurm: job \${SLURM_ARRAY_JOB_ID}_\${SLURM_ARRAY_TASK_ID} on \$(hostname), start \$((\${SLURM_RESTART_COUNT:-0} + 1))" >> "\$log"
exec "\${command[@]}" >> "\$log" 2>&1  # ota.py is the batch shell: Slurm's SIGTERM reaches it, and it saves
EOF
  } > "$dir/array.sbatch"
  echo "wrote $dir/commands.txt (${#lines[@]} runs) and $dir/array.sbatch ($gpus_said)"
  if [ "$submit" = 1 ]; then
    sbatch "$dir/array.sbatch"
    return
  fi
  echo "submit it: sbatch $dir/array.sbatch"
}
for task in "${tasks[@]}"; do
  for variant in "${variants[@]}"; do
    read -r a n <<< "$variant"
    n_flag=(${n:+--n "$n"})
    name=${run_names["$variant $task"]:-}
    [ -n "$name" ] || continue
    todo=()
    for seed in $seeds; do
      run="$out/$task/${name}_seed$seed"
      if [ -n "$slurm" ]; then  # every run: ota.py --resume itself skips a finished one, so line i stays run i
        if [ "$vmap" = 1 ]; then todo+=("$seed"); else launch "$run" "$run.log" "$python" ota.py --task "$task" \
          --agent "$a" "${n_flag[@]}" --seed "$seed" --out "$run" --resume "${extra[@]}"; fi
        continue
      fi
      status=$(grep -o '"status": "[a-z]*"' "$run/summary.json" 2>/dev/null | cut -d'"' -f4)
      steps=$(grep -o '"steps": [0-9]*' "$run/summary.json" 2>/dev/null | grep -o '[0-9]*$')
      if { [ "$status" = finished ] && [ "${steps:-0}" -ge "${wanted:-0}" ] 2>/dev/null; } || [ "$status" = diverged ]
      then
        [ "$dry_run" = 1 ] || echo "skip $run ($status)"
        continue
      fi
      if [ -e "$run/config.json" ]; then
        [ "$dry_run" = 1 ] || echo "resume $run (${status:-killed})"
      elif [ "$vmap" = 1 ]; then    # fresh seeds share a process; a begun run may stand at its own step
        todo+=("$seed")
        continue
      fi
      launch "$run" "$run.log" "$python" ota.py --task "$task" --agent "$a" "${n_flag[@]}" --seed "$seed" --out "$run" \
        --resume "${extra[@]}"
    done
    if [ "$vmap" = 1 ] && [ ${#todo[@]} -gt 0 ]; then
      seed_list=$(IFS=,; echo "${todo[*]}")
      launch "$out/$task/${name}_seed{$seed_list}" "$out/$task/${name}_seeds.log" "$python" ota.py --task "$task" \
        --agent "$a" "${n_flag[@]}" --seeds "$seed_list" --out "$out/$task/${name}_seed{seed}" --resume "${extra[@]}"
    fi
  done
done
if [ -n "$slurm" ]; then
  write_array
  exit $?
fi
while [ "$running" -gt 0 ]; do
  wait -n || failed=$((failed + 1))
  running=$((running - 1))
done
[ "$dry_run" = 1 ] || echo "done: $started started, $failed failed (python tools/report.py $out)"
[ "$failed" = 0 ]
