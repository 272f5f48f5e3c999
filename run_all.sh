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
#   ./run_all.sh --agent both -- --wandb ota       # every run also logged to the W&B project ota
#
# Every command carries --resume: a run whose summary.json says "finished" is skipped (unless --steps follows --:
# ota.py then trains it on to those steps), a stopped or killed one continues from its last checkpoint, a diverged
# one is left for you to look at. Run folders are named as ota.py names them (python ota.py --list_tasks),
# <out>/<task>/<agent>[_<choice>...]_n<n>[_<preset>]_seed<seed>, a <choice> being an actor loss or value target
# other than the default; each run appends to <folder>.log (with --vmap, each task's seeds to
# <out>/<task>/<agent>[_<choice>...]_n<n>[_<preset>]_seeds.log).
#
# --slurm DIR writes DIR/commands.txt (every run, finished or not, so that line i stays run i) and DIR/array.sbatch,
# a job array of one run per task, and --submit hands it to sbatch. Before it writes anything, it checks that every
# task's dataset is in --dataset_dir (downloading what is missing, once, here) and sizes --cpus-per-task by the
# partition's nodes (sinfo, at most 8). A task preempted or requeued saves its checkpoint (Slurm's SIGTERM reaches
# ota.py) and starts again from it; one near its time limit (SIGUSR1, 120 s ahead) saves, stops and requeues itself,
# up to --requeues times, so that a run longer than the limit finishes in one submission. The files are written
# whole or not at all, and a DIR that holds an array of other commands is kept unless --force is given.
set -u
cd "$(dirname "$0")"

usage() {
  echo "usage: run_all.sh [--tasks GLOB] [--seeds 0,1,...] [--agent ota|hiql|both] [--n N,N,...] [--jobs N]" \
       "[--out DIR] [--vmap] [--dry-run | --slurm DIR [--sbatch OPTIONS] [--setup LINE] [--requeues N] [--force]" \
       "[--submit]] [-- ota.py flags]"
}
refuse() {  # refuse WHAT: one line that says what is wrong, then the usage line, exit code 2
  echo "run_all.sh: error: $1" >&2
  usage >&2
  exit 2
}
fail() {  # fail WHAT...: one line that says what cannot be done, exit code 2 (the flags were right)
  echo "run_all.sh: error: $*" >&2
  exit 2
}
value() {  # value FLAG COUNT VALUE: FLAG needs a value after it, and not an empty one (an unset variable)
  [ "$2" -ge 2 ] || refuse "$1 needs a value"
  [ -n "$3" ] || refuse "$1 '': give a value (is a variable unset?)"
}

VALUELESS='--requeue --no-requeue --exclusive --hold --contiguous --overcommit --oversubscribe --spread-job
  --use-min-nodes --test-only --parsable --quiet --verbose --ignore-pbs --no-kill --nice --get-user-env --wait
  -H -O -Q -k -s -v -W'  # the sbatch options that take no value (`sbatch --help`)
check_sbatch_options() {  # each word of --sbatch is an option, or the value of the option before it
  local i word
  for ((i = 0; i < ${#sbatch_options[@]}; i++)); do
    word=${sbatch_options[$i]}
    if [[ $word == --*=* || " $VALUELESS " == *[[:space:]]"$word"[[:space:]]* || $word =~ ^-[a-zA-Z].+$ ]]; then
      continue  # --name=value, a flag, -xvalue
    elif [[ $word =~ ^--?[a-zA-Z] ]]; then
      i=$((i + 1))
      [[ ${sbatch_options[$i]:-} =~ ^[^-] ]] || refuse "--sbatch: $word needs a value (e.g. $word=... or $word ...)"
    else
      refuse "--sbatch: '$word' is not an sbatch option (they start with -, e.g. --partition=gpu)"
    fi
  done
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
option_value() {  # option_value NAME...: the value that --sbatch gives one of these options (the last), or nothing
  local i option name found=''
  for ((i = 0; i < ${#sbatch_options[@]}; i++)); do
    option=${sbatch_options[$i]}
    for name in "$@"; do
      if [ "$option" = "$name" ]; then
        found=${sbatch_options[$((i + 1))]:-}
      elif [[ $option == "$name="* ]]; then
        found=${option#*=}
      elif [[ ${#name} = 2 && $option == "$name"?* ]]; then
        found=${option#"$name"}
      fi
    done
  done
  echo "$found"
}

tasks_glob='*' seeds='0 1 2 3 4 5 6 7' agent=ota jobs=1 out=runs dry_run=0 vmap=0 extra=() ns=''
slurm='' sbatch_options=() setup='' submit=0 force=0 requeues=10
while [ $# -gt 0 ]; do
  case "$1" in
    -h|--help) usage; sed -n '2,/^set -u/p' "$0" | grep '^#' | sed 's/^# \{0,1\}//'; exit 0 ;;  # the header above
    --tasks) value "$1" $# "${2-}"; tasks_glob=$2; shift 2 ;;
    --seeds) value "$1" $# "${2-}"; seeds=${2//,/ }; shift 2 ;;     # 0,1 or '0 1'
    --agent) value "$1" $# "${2-}"; agent=$2; shift 2 ;;
    --n) value "$1" $# "${2-}"; ns=${2//,/ }; shift 2 ;;            # OTA's runs, one per n: the sweep of fig:varying_n
    --jobs) value "$1" $# "${2-}"; jobs=$2; shift 2 ;;
    --out) value "$1" $# "${2-}"; out=$2; shift 2 ;;
    --dry-run) dry_run=1; shift ;;
    --vmap) vmap=1; shift ;;
    --slurm) value "$1" $# "${2-}"; slurm=$2; shift 2 ;;
    --sbatch) value "$1" $# "${2-}"; read -r -a words <<< "$2"; sbatch_options+=("${words[@]}"); shift 2 ;;  # '-p gpu'
    --setup) value "$1" $# "${2-}"; setup=$2; shift 2 ;;
    --requeues) value "$1" $# "${2-}"; requeues=$2; shift 2 ;;
    --force) force=1; shift ;;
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
  [[ "$requeues" =~ ^[0-9]+$ ]] || refuse "--requeues $requeues: give a whole number (0: never requeue itself)"
  check_sbatch_options
else
  [ "$submit" = 0 ] || refuse "--submit goes with --slurm DIR"
  [ "$force" = 0 ] || refuse "--force goes with --slurm DIR"
  [ -z "$setup" ] || refuse "--setup goes with --slurm DIR"
  [ ${#sbatch_options[@]} = 0 ] || refuse "--sbatch goes with --slurm DIR"
  [ "$requeues" = 10 ] || refuse "--requeues goes with --slurm DIR"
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
declare -A datasets    # task -> its dataset file under the flags after -- (--dataset_dir)
tasks=()
for variant in "${variants[@]}"; do
  read -r a n <<< "$variant"
  listing=$("$python" ota.py --list_tasks --agent "$a" "${extra[@]}" ${n:+--n "$n"}) || exit 2
  while read -r task name dataset; do
    # shellcheck disable=SC2053  # a glob on purpose
    [[ $task == $tasks_glob ]] || continue
    run_names["$variant $task"]=$name datasets[$task]=$dataset
    [[ " ${tasks[*]} " == *" $task "* ]] || tasks+=("$task")
  done <<< "$listing"
done
[ ${#tasks[@]} -gt 0 ] || { echo "run_all.sh: no task matches '$tasks_glob' (python ota.py --list_tasks)" >&2; exit 2; }

stop_runs() {  # a SIGTERM to run_all.sh reaches its runs: each ota.py saves its checkpoint and stops
  local job
  for job in $(jobs -p); do
    pkill -TERM -P "$job" 2> /dev/null
  done
  wait
  echo "run_all.sh: stopped by SIGTERM with its runs; the same command goes on from their checkpoints" >&2
  exit 143
}
trap stop_runs TERM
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
fetch_datasets() {  # every task's two dataset files in --dataset_dir, downloaded here where missing, or fail
  local task other file missing=() said dir
  for task in "${tasks[@]}"; do
    file=${datasets[$task]}
    [ -e "$file" ] && [ -e "${file%.npz}-val.npz" ] && continue
    echo "downloading the dataset of $task into $(dirname "$file") (once, here: the array's tasks will find it)"
    said=$("$python" ota.py --task "$task" --download "${extra[@]}" 2>&1 > /dev/null) && continue
    dir=$(dirname "$file")
    for other in "${tasks[@]}"; do
      file=${datasets[$other]}
      [ -e "$file" ] || missing+=("$(basename "$file")")
      [ -e "${file%.npz}-val.npz" ] || missing+=("$(basename "${file%.npz}-val.npz")")
    done
    said=$(grep -o 'could not be downloaded ([^)]*)' <<< "$said" || tail -n 1 <<< "$said")
    fail "${#missing[@]} dataset files are not in $dir and $said: $(IFS=,; echo "${missing[*]}" | sed 's/,/, /g');" \
      "download them where there is internet (python ota.py --task $task --download --dataset_dir $dir, and the" \
      "same for each task) or make them (python tools/make_dataset.py $task --dataset_dir $dir), then write the" \
      "array again; no array was written"
  done
}
offered_cpus() {  # the most CPUs of a node in the partitions that --sbatch asks for (else the default one), by sinfo
  sinfo -h -N -o '%P %c' 2> /dev/null | awk -v asked=",$(option_value --partition -p)," '
    { name = $1; default = sub(/\*$/, "", name) }
    (asked == ",," && default) || index(asked, "," name ",") { if ($2 + 0 > most) most = $2 + 0 }
    END { if (most) print most }'
}
write_whole() {  # write_whole PATH TEXT: TEXT into PATH.tmp (renamed once both files are written), or fail
  { printf '%s\n' "$2" > "$1.tmp"; } 2> /dev/null && return 0
  rm -f "$1.tmp" "$dir/commands.txt.tmp" 2> /dev/null
  fail "--slurm $slurm: cannot write $1 (read-only, or the disk is full?); the files there are as they were"
}
write_array() {  # DIR/commands.txt and DIR/array.sbatch, one array task per line, each whole; --submit hands it to sbatch
  local dir here defaults=() cpus='' offered sized gpus_said commands script replaced='' said partition
  here=$(pwd)
  commands=$(printf '%s\n' "${lines[@]}")
  if [ -s "$slurm/commands.txt" ] && [ "$(cat "$slurm/commands.txt")" != "$commands" ]; then
    [ "$force" = 1 ] || fail "--slurm $slurm holds an array of other commands ($slurm/commands.txt): its tasks read" \
      "their line when they start or restart, so those already submitted would run the new ones; write into" \
      "another folder, or give --force to replace it"
    replaced="replaced $slurm/commands.txt: tasks already submitted from it will read the new lines (scancel them"
    replaced+=" if they should not)"
  fi
  fetch_datasets
  for i in "${!extra[@]}"; do  # the evaluation's workers are the task's CPUs (ota.py's default: the CPUs it is given)
    [ "${extra[$i]}" = --eval_workers ] && cpus=${extra[$((i + 1))]:-}
  done
  has_option --cpus-per-task -c && cpus=$(option_value --cpus-per-task -c)
  offered=$(offered_cpus)
  if [ -n "$offered" ] && [ -n "$cpus" ] && [ "$cpus" -gt "$offered" ] 2> /dev/null; then
    partition=$(option_value --partition -p)
    fail "$cpus CPUs per task asked, but the nodes of ${partition:+partition }${partition:-the default partition}" \
      "offer at most $offered (sinfo -N -o '%P %c'): ask for at most $offered (--sbatch '-c $offered', or" \
      "--eval_workers $offered after --)"
  fi
  sized=${cpus:-$((offered && offered < 8 ? offered : 8))}
  { mkdir -p "$slurm/slurm"; } 2> /dev/null || fail "--slurm $slurm: cannot make the folder $slurm/slurm"
  dir=$(cd "$slurm" && pwd)
  has_option --job-name -J || defaults+=(--job-name=ota)
  has_option --cpus-per-task -c || defaults+=("--cpus-per-task=$sized")
  if has_option --gres --gpus -G --gpus-per-task; then
    gpus_said='GPUs as --sbatch asks'
  elif sinfo -h -o %G 2> /dev/null | grep -q gpu; then
    defaults+=(--gres=gpu:1) gpus_said='--gres=gpu:1: the cluster has GPUs (sinfo -o %G)'
  elif ! command -v sinfo > /dev/null; then
    gpus_said='no GPU asked: no sinfo here to list the nodes; --sbatch --gres=gpu:1 asks for one'
  else
    gpus_said='no GPU asked: the cluster lists none (sinfo -o %G); --sbatch --gres=gpu:1 asks for one'
  fi
  has_option --signal || defaults+=(--signal=B:USR1@120)  # B: the batch shell, which stops ota.py and requeues
  has_option --requeue --no-requeue || defaults+=(--requeue)
  has_option --output -o || defaults+=("--output=\"$dir/slurm/%A_%a.out\"" --open-mode=append)
  script=$(
    echo '#!/usr/bin/env bash'
    echo "# Written by run_all.sh --slurm: array task i runs line i of commands.txt. Submit: sbatch" \
      "$(printf '%q' "$dir/array.sbatch")"
    echo "#SBATCH --array=1-${#lines[@]}"
    printf '#SBATCH %s\n' "${defaults[@]}" "${sbatch_options[@]}"
    echo 'set -u'
    echo "cd $(printf '%q' "$here")"
    [ -z "$setup" ] || echo "$setup"  # --setup: a virtual environment, modules
    cat << EOF
commands=$(printf '%q' "$dir/commands.txt") requeues=$requeues
line=\$(sed -n "\${SLURM_ARRAY_TASK_ID}p" "\$commands")
if [ -z "\$line" ]; then
  echo "slurm: \$commands has no line \$SLURM_ARRAY_TASK_ID: it was written again for another array" >&2
  exit 2
fi
eval "command=(\$line)"
out=''
for ((i = 0; i < \${#command[@]}; i++)); do
  [ "\${command[\$i]}" = --out ] && out=\${command[\$((i + 1))]}
done
log=\${out/%_seed\{seed\}/_seeds}.log  # the run's log, as run_all.sh names it (--vmap: the seeds' log)
mkdir -p "\$(dirname "\$log")"
start=\$((\${SLURM_RESTART_COUNT:-0} + 1))
echo "slurm: job \${SLURM_ARRAY_JOB_ID}_\${SLURM_ARRAY_TASK_ID} on \$(hostname), start \$start:" \\
  "\${SLURM_CPUS_PER_TASK:-?} CPUs (\$(nproc) usable), GPUs \${CUDA_VISIBLE_DEVICES:-none}" >> "\$log"
limit=0
near='slurm: the time limit is near (SIGUSR1): the run saves its checkpoint and stops'
trap 'limit=1; echo "\$near" >> "\$log"; kill -TERM "\$pid" 2> /dev/null' USR1  # --signal: ota.py saves, stops
trap ':' TERM  # preempted, requeued or cancelled: Slurm signals ota.py itself, and requeues the task where it should
"\${command[@]}" >> "\$log" 2>&1 &
pid=\$!
while wait "\$pid"; rc=\$?; kill -0 "\$pid" 2> /dev/null; do :; done  # a trapped signal ends a wait early
if [ "\$limit" = 1 ] && [ "\$rc" = 143 ]; then  # stopped for the time limit before its end: go on in a new start
  if [ "\$start" -le "\$requeues" ]; then
    echo "slurm: stopped for the time limit; requeued, to go on from the checkpoint (start \$((start + 1)) of at" \\
      "most \$((requeues + 1)))" >> "\$log"
    scontrol requeue "\$SLURM_JOB_ID" >> "\$log" 2>&1 || echo "slurm: scontrol requeue failed: submit again" >> "\$log"
  else
    echo "slurm: stopped for the time limit after \$start starts (run_all.sh --requeues): submit again" >> "\$log"
  fi
fi
exit "\$rc"
EOF
  )
  write_whole "$dir/commands.txt" "$commands"
  write_whole "$dir/array.sbatch" "$script"
  if command -v sbatch > /dev/null && scontrol ping > /dev/null 2>&1; then  # a cluster answers: it checks the options
    said=$(sbatch --test-only "$dir/array.sbatch.tmp" 2>&1) || {
      rm -f "$dir/commands.txt.tmp" "$dir/array.sbatch.tmp"
      fail "sbatch --test-only refuses the array: $(grep -v '^allocation failure' <<< "$said" | head -n 1)"
    }
  fi
  { mv -f "$dir/commands.txt.tmp" "$dir/commands.txt" && mv -f "$dir/array.sbatch.tmp" "$dir/array.sbatch"; } \
    2> /dev/null || fail "--slurm $slurm: cannot replace its files"
  [ -z "$replaced" ] || echo "$replaced"
  local runs="${#lines[@]} runs"
  [ "${#lines[@]}" != 1 ] || runs='1 run'
  echo "wrote $dir/commands.txt ($runs) and $dir/array.sbatch (--cpus-per-task=$sized, $gpus_said)"
  if [ "$submit" = 1 ]; then
    sbatch "$dir/array.sbatch"
    return
  fi
  echo "submit it: sbatch $(printf '%q' "$dir/array.sbatch")"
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
