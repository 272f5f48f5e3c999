"""The abstraction factor n (sec. "Effect of varying abstraction factor n", fig:varying_n): OTA trained over a list
of n on one task, then V^h_OTA along one fixed optimal trajectory toward one goal for every n, and r^c(V^h_OTA)
against n.

    python tools/sweep_n.py runs --task pointmaze-large-stitch --n 1,2,3,5,10,20 --train   # at --preset cpu
    python tools/sweep_n.py runs --task pointmaze-large-stitch --n 1,2,3,5,10,20           # runs already trained
    python tools/sweep_n.py --from docs/results-cpu/sweep_n/pointmaze-large-stitch/sweep_n.json --into sweep  # again

--train trains the runs first with run_all.sh (OTA, one seed, `--n` the list, `--preset` the runs' preset, and the
flags after `--` for ota.py; resumable: a finished run is skipped, a stopped one goes on from its checkpoint). The
task and --goal are checked before any training. Then, from each run's files (summary.json, eval.csv) and its
checkpoint.npz:
  - success: summary.json's, the mean of the last three evaluations (the paper's figure);
  - r^c: tools/diagnose.py's mean over the expert paths of every evaluation goal (diagnostics.json, made where it is
    missing or older than the checkpoint);
  - V^h_OTA(s_t, g) along the expert path toward --goal (PointMaze: the maze oracle's, AntMaze: the ant expert's),
    the same path for every n.
It writes, into --into (default RUNS/TASK/sweep_n): sweep_n.json (every figure, the values included, so that the
table and the figure are rebuilt from it alone with --from), sweep_n.md (the table: n, success, r^c) and, with
matplotlib, sweep_n.png (min-max normalised V^h_OTA along the path for every n, and r^c against n). Every run is
checked before anything is measured or written (a run trained without evaluation, whose summary.json has no
success, is refused in one line that names each such run), the table and the figure are made before any file is
replaced, and each file is written whole (a temporary file, renamed): on any failure an earlier sweep's files stay
as they were.

--from reads a sweep_n.json and writes nothing unless asked: it prints the table, and with --into DIR writes
sweep_n.md, sweep_n.png and a copy of sweep_n.json (unless DIR holds the file read) into DIR, so that rebuilding the
shipped sweep of docs/ in place takes --into that folder.
"""

import argparse
import importlib.util
import json
import math
import os
import signal
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import ota  # noqa: E402
from tools import (  # noqa: E402
    common,  # noqa: E402
    diagnose,
    make_dataset,
    train_expert,
)

PAPER_N = (1, 2, 3, 5, 10, 20)  # fig:varying_n's


SET_BY_THE_SWEEP = ('task', 'agent', 'n', 'seed', 'seeds', 'preset', 'out', 'resume', 'list_tasks')


def ota_flags(flags):
    """The ota.py flags after --, checked as ota.py checks them (before anything trains), as a dict of settings.
    Those that the sweep sets for each run are refused: given after --, they would train runs that it does not
    read."""
    given = ota.parse_args(flags)
    for name in SET_BY_THE_SWEEP:
        if name in given:
            raise ota.UserError(
                f'--{name} after --: the sweep sets it for each run (sweep_n.py RUNS --task --n --seed --preset)'
            )
    return given


def run_folder(runs, task, n, seed, preset, flags=None):
    """The folder that ota.py (and run_all.sh) names OTA's run of this n, seed and preset, with the ota.py flags
    (a registry choice other than the default joins the name)."""
    flags = dict(flags or {}, task=task, n=n, **({'preset': preset} if preset else {}))
    cfg = ota.settings(flags, ota.load_hparams())[0]
    return os.path.join(runs, task, f'{ota.run_name(cfg)}_seed{seed}')


def train(runs, task, ns, seed, jobs, flags):
    """run_all.sh over the list of n: one OTA run per n, each resumed where it stopped."""
    command = [
        os.path.join(ROOT, 'run_all.sh'),
        '--tasks',
        task,
        '--agent',
        'ota',
        '--seeds',
        str(seed),
        '--n',
        ','.join(map(str, ns)),
        '--jobs',
        str(jobs),
        '--out',
        runs,
        '--',
        *flags,
    ]
    print(' '.join(command), flush=True)
    child = subprocess.Popen(command, env=dict(os.environ, PYTHON=sys.executable))
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: child.send_signal(signum))  # it stops its runs
    try:
        code = child.wait()
    finally:
        signal.signal(signal.SIGTERM, previous)
    if code == 128 + signal.SIGTERM:
        raise ota.UserError('stopped by SIGTERM, with its runs (each saved its checkpoint); --train again goes on')
    if code:
        raise ota.UserError(f'run_all.sh stopped with exit code {code}; run the same command again to go on')


def no_expert_path(task):
    return ota.UserError(f'the sweep needs a PointMaze or AntMaze task (an expert path); {task} has none')


def check_task_and_goal(task, preset, goal):
    """Refuses, before anything is trained, an unknown task or preset (as ota.py refuses them), a task without an
    expert path, or a --goal that the task does not have. Returns the task's name as hparams.json gives it (without
    -v0)."""
    task = ota.chosen(dict(task=task, preset=preset), ota.load_hparams())[0]
    if not task.startswith(('pointmaze', 'antmaze')):
        raise no_expert_path(task)
    goals = len(ota.make_env(task).unwrapped.task_infos)
    if goal > goals:
        raise ota.UserError(f'--goal {goal}: {task} has {goals} evaluation goals (1 to {goals})')
    return task


def expert_path(cfg, env, goal, expert=None):
    """The expert path toward task goal `goal` that tools/diagnose.py measures r^c on: its observations and goal."""
    if cfg.task.startswith('pointmaze'):
        observations, goal_obs, _ = diagnose.oracle_trajectory(env, goal)
    elif cfg.task.startswith('antmaze'):
        actor, _ = make_dataset.expert_actor(expert or train_expert.EXPERT)
        observations, goal_obs, _ = diagnose.ant_trajectory(env, goal, actor)
    else:
        raise no_expert_path(cfg.task)
    return observations, goal_obs


def finished_run(run):
    """A run's Config and summary.json (checked for their types and fields, as every run file read back), refused
    in one line unless it is a finished OTA run."""
    cfg = ota.read_config(run)
    if not cfg.ota:
        raise ota.UserError(f'{run} is a run of {cfg.agent}: the sweep is over OTA runs')
    summary = common.read_summary(run)
    if summary.get('status') != 'finished':
        raise ota.UserError(f'{run} is not finished ({summary.get("status", "no summary.json")}): train it first')
    return cfg, summary


def measure(run, goal, expert=None):
    """One run's figures: its settings, success, r^c (diagnostics.json) and V^h_OTA along the goal's expert path."""
    cfg, summary = finished_run(run)
    env = ota.make_env(cfg.task)
    state = diagnose.last_state(run, cfg, env)
    diagnostics = common.read_diagnostics(run)
    if diagnostics.get('checkpoint_step') != int(state.step) or diagnostics.get('smoothing_window') != 1:
        diagnostics = diagnose.diagnose(run, expert=expert)
    observations, goal_obs = expert_path(cfg, env, goal, expert)
    values = diagnose.values_along(state.params['option_value'], observations, goal_obs)
    return dict(
        n=cfg.n,
        run=run,
        steps=int(state.step),
        success=summary['success'],
        r_c=diagnostics['mean_r_c'],
        path_r_c=diagnose.order_consistency(values, diagnostics['k']),
        k=diagnostics['k'],
        values=[float(v) for v in values],
    )


def figure_text(x):
    """An r^c as the table gives it: '–' where it has none (every path shorter than k)."""
    return '–' if x is None else f'{x:.3f}'


def table(sweep):
    """The markdown table: n, success, r^c (mean over the goals' expert paths), and r^c on the path of the figure."""
    lines = [
        f'{sweep["task"]}, OTA seed {sweep["seed"]}, {sweep["steps"]} steps; r^c with k = {sweep["k"]} on the expert '
        f"paths of the {sweep['goals']} evaluation goals; the path of the figure is goal {sweep['goal']}'s "
        f'({sweep["path_steps"]} steps)',
        '',
        '| n | success (%) | r^c, mean over the goals | r^c on the path of the figure | run |',
        '| --- | --- | --- | --- | --- |',
    ]
    for row in sweep['runs']:
        lines.append(
            f'| {row["n"]} | {100 * row["success"]:.1f} | {figure_text(row["r_c"])} | {figure_text(row["path_r_c"])} | '
            f'`{os.path.basename(row["run"])}` |'
        )
    return '\n'.join(lines) + '\n'


def figure(sweep, path):
    """fig:varying_n's two panels: min-max normalised V^h_OTA along the path for every n, and r^c against n."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    for row in sweep['runs']:
        v = np.asarray(row['values'])
        left.plot((v - v.min()) / max(v.max() - v.min(), 1e-12), label=f'n = {row["n"]}')
    left.set_xlabel('step t along the expert path'), left.set_ylabel('normalised V^h_OTA(s_t, g)')
    left.set_title(f'goal {sweep["goal"]}'), left.legend(fontsize=8)
    ns = [row['n'] for row in sweep['runs']]
    right.plot(ns, [math.nan if row['r_c'] is None else row['r_c'] for row in sweep['runs']], 'o-')
    right.set_xscale('log'), right.minorticks_off(), right.set_xticks(ns), right.set_xticklabels(ns)
    right.set_ylim(0, 1.02)
    right.set_xlabel('n'), right.set_ylabel('r^c(V^h_OTA), mean over the goals')
    fig.suptitle(f'{sweep["task"]}: OTA over n, seed {sweep["seed"]}, {sweep["steps"]} steps')
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=100, format='png')
    finally:
        plt.close(fig)


SWEEP_FIELDS = ('task', 'seed', 'goal', 'goals', 'steps', 'k', 'path_steps', 'runs')
ROW_FIELDS = ('n', 'run', 'steps', 'success', 'r_c', 'path_r_c', 'k', 'values')


def read_sweep(path):
    """A sweep_n.json for --from, refused in one line where it is not one (before anything is written)."""
    try:
        with open(path) as f:
            sweep = json.load(f)
    except ValueError as e:  # JSONDecodeError, or UnicodeDecodeError for a file that is not text
        raise ota.UserError(f'{path} is not JSON ({e})') from None
    if not isinstance(sweep, dict) or any(name not in sweep for name in SWEEP_FIELDS):
        raise ota.UserError(f'{path} is not a sweep_n.json: it lacks {", ".join(SWEEP_FIELDS)}')
    rows = sweep['runs']
    if not isinstance(rows, list) or not rows or any(not isinstance(row, dict) for row in rows):
        raise ota.UserError(f'{path} is not a sweep_n.json: its runs are not a list of runs')
    for row in rows:
        if any(name not in row for name in ROW_FIELDS):
            raise ota.UserError(f'{path} is not a sweep_n.json: a run lacks one of {", ".join(ROW_FIELDS)}')
    try:  # the figures that the table and the figure are made of, as numbers
        table(sweep)
        for row in rows:
            np.asarray(row['values'], dtype=float)
    except (TypeError, ValueError) as e:
        raise ota.UserError(f'{path} is not a sweep_n.json: {e}') from None
    return sweep


def write(sweep, into, source=None):
    """sweep_n.json (unless it is `source`, the file read), sweep_n.md and, with matplotlib, sweep_n.png into
    `into`. All of them are made first, each into a temporary file beside its place, and only then renamed there:
    a failure on the way (the table, the figure, a full disk) leaves the files of an earlier sweep as they were."""
    text = table(sweep)
    plots = importlib.util.find_spec('matplotlib') is not None
    json_path = os.path.join(into, 'sweep_n.json')
    made = {os.path.join(into, 'sweep_n.md'): lambda f: f.write(text.encode())}
    if source is None or os.path.realpath(source) != os.path.realpath(json_path):
        made[json_path] = lambda f: f.write(json.dumps(sweep, indent=2).encode())
    if plots:
        made[os.path.join(into, 'sweep_n.png')] = lambda f: figure(sweep, f)
    try:
        os.makedirs(into, exist_ok=True)
        for path, make in made.items():
            with open(path + '.tmp', 'wb') as f:
                make(f)
        for path in made:
            os.replace(path + '.tmp', path)
    except OSError as e:
        raise ota.UserError(f'cannot write into {into} ({e.strerror}); the files there are as they were') from None
    finally:
        for path in made:
            ota.remove_if_there(path + '.tmp')
    print(text, end='')
    print(f'{", ".join(sorted(os.path.basename(path) for path in made))} in {into}')


def sweep(runs, task, ns, seed, preset, goal, expert=None, flags=None):
    """Every n's figures, in the order of ns, as sweep_n.json holds them."""
    folders = [run_folder(runs, task, n, seed, preset, flags) for n in ns]
    for run in folders:
        if not os.path.isdir(run):
            raise ota.UserError(f'{run} does not exist: train it first (--train)')
    unevaluated = [run for run in folders if finished_run(run)[1].get('success') is None]
    if unevaluated:
        raise ota.UserError(
            f'{", ".join(unevaluated)}: trained without evaluation (--eval_episodes 0), so without a success; train '
            'the sweep with evaluations'
        )
    rows = []
    for n, run in zip(ns, folders):
        print(f'n = {n}: {run}', flush=True)
        rows.append(measure(run, goal, expert))
    steps = {row['steps'] for row in rows}
    if len(steps) > 1:
        raise ota.UserError(f'the runs stand at different steps ({sorted(steps)}): train them to the same --steps')
    env = ota.make_env(task)
    return dict(
        task=task,
        seed=seed,
        preset=preset,
        goal=goal,
        goals=len(env.unwrapped.task_infos),
        steps=steps.pop(),
        k=rows[0]['k'],
        path_steps=len(rows[0]['values']) - 1,
        runs=rows,
    )


def parse_ns(text):
    try:
        ns = [int(x) for x in text.split(',')]
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r}: give whole numbers, e.g. 1,2,3,5,10,20') from None
    if not ns or min(ns) < 1 or len(set(ns)) < len(ns):
        raise argparse.ArgumentTypeError(f'{text!r}: give distinct whole numbers of at least 1')
    return ns


def main(argv=None):
    parser = ota.Parser(description='OTA over a list of n on one task: V^h_OTA along one expert path, r^c against n.')
    parser.add_argument('runs', nargs='?', help='the runs folder (as run_all.sh --out): RUNS/TASK/ota_n<n>_..._seed<s>')
    parser.add_argument(
        '--task', default='pointmaze-large-stitch', help='a PointMaze or AntMaze task (default: %(default)s)'
    )
    parser.add_argument(
        '--n', type=parse_ns, default=list(PAPER_N), help="the list of n (default: the paper's, 1,2,3,5,10,20)"
    )
    parser.add_argument('--seed', type=common.seed_number, default=0, help='the seed of every run (default: 0)')
    parser.add_argument(
        '--preset',
        default='cpu',
        help="the runs' --preset, which trains them (--train) and names their folders (default: cpu; '' for the "
        "paper's scale)",
    )
    parser.add_argument(
        '--goal',
        type=common.at_least(1),
        default=1,
        help='the evaluation goal whose expert path the figure follows (default: 1)',
    )
    parser.add_argument('--expert', help='AntMaze: the ant expert (default: experts/ant.npz)')
    parser.add_argument('--train', action='store_true', help='train the runs first (run_all.sh, resumable)')
    parser.add_argument('--jobs', type=common.at_least(1), default=1, help='--train: runs at a time (default: 1)')
    parser.add_argument('--into', help='where the table, figure and sweep_n.json go (default: RUNS/TASK/sweep_n)')
    parser.add_argument(
        '--from',
        dest='source',
        help='rebuild the table (printed) and, with --into, its files and the figure from a sweep_n.json alone',
    )
    argv = sys.argv[1:] if argv is None else argv
    flags = argv[argv.index('--') + 1 :] if '--' in argv else []
    argv = argv[: argv.index('--')] if '--' in argv else argv
    try:
        args = parser.parse_args(argv)
        if args.source:
            sweep_read = read_sweep(args.source)
            if args.into is None:  # a command that reads writes nothing unless asked
                print(table(sweep_read), end='')
                print('nothing written: --into DIR writes sweep_n.md, sweep_n.png and a copy of sweep_n.json there')
            else:
                write(sweep_read, args.into, args.source)
            return
        if not args.runs:
            raise ota.UserError('give the runs folder (or --from sweep_n.json)')
        given = ota_flags(flags)
        task = check_task_and_goal(args.task, args.preset or None, args.goal)
        if args.train:
            train(
                args.runs,
                task,
                args.n,
                args.seed,
                args.jobs,
                ['--preset', args.preset, *flags] if args.preset else flags,
            )
        result = sweep(args.runs, task, args.n, args.seed, args.preset or None, args.goal, args.expert, given)
        write(result, args.into or os.path.join(args.runs, task, 'sweep_n'))
    except (ota.UserError, OSError, json.JSONDecodeError) as e:
        print(f'sweep_n.py: error: {e}', file=sys.stderr)
        sys.exit(2)


if __name__ == '__main__':
    main()
