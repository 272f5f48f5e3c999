"""Benchmarks of ota.py (scripts that print figures; nothing here is a test).

    python tools/bench.py train --dataset_dir DIR       # training: one seed, 8 seeds in one process (and OGBench's)
    python tools/bench.py train --dataset_dir DIR --ogbench ~/ogbench/impls --ogbench_python ~/ogvenv/bin/python
    python tools/bench.py train --dataset_dir DIR --batch_size 1024 --hidden 512,512,512     # the paper's preset
    python tools/bench.py eval                          # evaluation: one episode at a time versus all in lockstep
    python tools/bench.py eval --run runs/pointmaze-medium-navigate/ota_n5_seed0 --tasks pointmaze-medium-navigate
    python tools/bench.py load --task pointmaze-large-stitch --dataset_dir DIR   # the cost of the data checks
    python tools/bench.py memory --dir /big/disk                # peak memory for the data: states and pixels
    python tools/bench.py memory --dir /big/disk --evaluation   # a pixel run's evaluation: environments, process tree
    python tools/bench.py host --task pointmaze-large-stitch --dataset_dir DIR   # --dataset_on host against device

Without --run the policy has freshly initialised parameters (hidden 512x3), so every episode runs to the
environment's time limit: the timing is that of the full protocol's worst case.
"""

import argparse
import dataclasses
import importlib.metadata
import json
import math
import os
import subprocess
import sys
import threading
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import ota  # noqa: E402


def policy_params(task, run_dir):
    """Parameters of a finished run, or freshly initialised ones with the task's OTA settings."""
    if run_dir:
        cfg = ota.read_config(run_dir)
    else:
        cfg = ota.settings(dict(task=task), ota.load_hparams())[0]
    env = ota.make_env(cfg.task)
    template = ota.init_state(cfg, env.observation_space.shape, env.action_space.shape[-1])
    if run_dir:
        template = ota.load_checkpoint(os.path.join(run_dir, 'checkpoint.npz'), (template,), cfg)[0]
    return cfg, ota.stack([template.params])  # one parameter set on the seed axis


def bench_eval(args):
    print(f'{jax.devices()[0].platform}, {os.cpu_count()} CPUs, {args.episodes} episodes of task goal 1 per task')
    for task, run_dir in zip(args.tasks, args.run or [None] * len(args.tasks)):
        cfg, params = policy_params(task, run_dir)
        cfg = ota.dataclasses.replace(cfg, eval_episodes=args.episodes)
        seeds = ota.episode_seeds(cfg, 0, 1)
        single, batched = (
            ota.EnvPool(task, args.max_episode_steps, 1, 1),
            ota.EnvPool(task, args.max_episode_steps, len(seeds), args.eval_workers),
        )
        policy = ota.policy_of(params)
        ota.run_episodes(single, policy, 1, seeds[:1]), ota.run_episodes(batched, policy, 1, seeds)  # compile
        start = time.perf_counter()
        plain = [ota.run_episodes(single, policy, 1, [seed]) for seed in seeds]
        plain_time = time.perf_counter() - start
        start = time.perf_counter()
        success, length = ota.run_episodes(batched, policy, 1, seeds)
        batched_time = time.perf_counter() - start
        batched.close()
        plain_success, plain_length = (np.concatenate(x) for x in zip(*plain))
        same = np.array_equal(plain_success, success) and np.array_equal(plain_length, length)
        steps = int(length.sum())
        print(
            f'{task}: {steps} env steps, success {success.mean():.2f}; one at a time {steps / plain_time:.0f} '
            f'steps/s, lockstep ({args.eval_workers} worker(s)) {steps / batched_time:.0f} steps/s, '
            f'ratio {plain_time / batched_time:.1f}x; identical episodes: {same}'
        )


# ------------------------------------------------------------------------------------------------ training


def ota_program(cfg, data, obs_shape, action_dim, num_seeds, steps, flops=True):
    """Compile ota.py's training call for num_seeds stacked seeds; returns a function that runs `steps` updates of
    every seed, the compile time, XLA's memory figure and the FLOPs of one step by XLA's cost analysis (flops=False:
    None, and no second compilation)."""
    carry = ota.init_carry(
        [dataclasses.replace(cfg, seed=seed) for seed in range(num_seeds)], obs_shape, action_dim, data
    )
    start = time.perf_counter()
    compiled = ota.train_chunk.lower(carry, data, steps, cfg).compile()

    def run():  # `steps` updates in calls as ota.train makes them (one update each for pixels on a CPU)
        trained = carry
        done = 0
        while done < steps:
            num = ota.updates_per_call(cfg, steps - done)
            trained = compiled(trained, data, num)
            done += num
        return jax.block_until_ready(trained)

    compile_s = time.perf_counter() - start
    try:
        memory = compiled.memory_analysis()
        memory = (
            memory.argument_size_in_bytes
            + memory.output_size_in_bytes
            + memory.temp_size_in_bytes
            - memory.alias_size_in_bytes
        )
    except (AttributeError, NotImplementedError):  # a back end without the figure
        memory = None
    if not flops:
        return run, compile_s, memory, None
    cost = jax.jit(ota.update, static_argnames='cfg').lower(ota.unstack(carry.state, 0), data, cfg=cfg).compile()
    cost = cost.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return run, compile_s, memory, cost.get('flops', float('nan'))


OGBENCH = "OGBench's HIQL"
OGBENCH_WORKER = r"""
import json, sys, time
import jax, numpy as np
impls, path, settings = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
frames = settings.pop('frames', None)   # repeat the dataset's trajectories up to about this many rows
sys.path.insert(0, impls)
import ogbench
from agents.hiql import HIQLAgent, get_config
from utils.datasets import Dataset, HGCDataset
config = get_config()
config.update(settings)
ob_dtype = np.uint8 if config.get('encoder') else np.float32
arrays = ogbench.utils.load_dataset(path, ob_dtype=ob_dtype, compact_dataset=True)
if frames:
    repeats = max(1, frames // len(arrays['terminals']))
    arrays = {k: np.tile(v, (repeats,) + (1,) * (v.ndim - 1)) for k, v in arrays.items()}
dataset = HGCDataset(Dataset.create(**arrays), config)
example = dataset.sample(1)
agent = HIQLAgent.create(0, example['observations'], example['actions'], config)
start = time.perf_counter()
agent, _ = agent.update(dataset.sample(config['batch_size']))
jax.block_until_ready(agent)
compile_s = time.perf_counter() - start
try:
    memory = type(agent).update.lower(agent, dataset.sample(config['batch_size'])).compile().memory_analysis()
    memory = (memory.argument_size_in_bytes + memory.output_size_in_bytes + memory.temp_size_in_bytes
              - memory.alias_size_in_bytes)
except Exception:
    memory = None
print(json.dumps(dict(compile_s=compile_s, memory=memory)), flush=True)
for line in sys.stdin:
    start = time.perf_counter()
    for _ in range(int(line)):
        agent, _ = agent.update(dataset.sample(config['batch_size']))   # OGBench's own loop: host-side sampling
    jax.block_until_ready(agent)
    stats = jax.devices()[0].memory_stats() or {}
    print(json.dumps(dict(seconds=time.perf_counter() - start, peak=stats.get('peak_bytes_in_use'))), flush=True)
"""


def ogbench_program(args, cfg, path, steps, frames=None, timeout=None):
    """OGBench's HIQL (impls/ at args.ogbench) in its own interpreter, at cfg's preset on the same file (its
    trajectories repeated up to about `frames` rows, if given), killed if it has not compiled within `timeout`
    seconds. run() times `steps` updates."""
    settings = dict(
        batch_size=cfg.batch_size,
        value_hidden_dims=cfg.hidden,
        actor_hidden_dims=cfg.hidden,
        discount=cfg.discount,
        subgoal_steps=cfg.k,
        low_alpha=cfg.beta_l,
        high_alpha=cfg.beta_h,
        **{
            f'{kind}_p_{goal}goal': p
            for kind, ratio in (('value', cfg.value_goal_ratio), ('actor', cfg.actor_goal_ratio))
            for goal, p in zip(('cur', 'traj', 'random'), ratio)
        },
    )
    if cfg.encoder:
        settings.update(encoder=cfg.encoder, p_aug=cfg.p_aug, low_actor_rep_grad=cfg.low_actor_rep_grad)
    if frames:
        settings.update(frames=frames)
    worker = subprocess.Popen(
        [args.ogbench_python, '-c', OGBENCH_WORKER, os.path.expanduser(args.ogbench), path, json.dumps(settings)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    timer = threading.Timer(timeout, worker.kill) if timeout else None
    if timer:
        timer.start()
    first = json.loads(worker.stdout.readline())  # a worker that failed or was killed: '' and a ValueError
    if timer:
        timer.cancel()

    def run():
        worker.stdin.write(f'{steps}\n')
        worker.stdin.flush()
        return json.loads(worker.stdout.readline())  # {'seconds': ..., 'peak': peak device bytes or None}

    return run, first['compile_s'], first['memory'], worker


def program_label(agent, seeds):
    """The table's name of the ota.py program that trains `seeds` seeds of `agent` in one process."""
    return f'ota.py --agent {agent}' + (f' --seeds ({seeds})' if seeds > 1 else '')


def bench_train(args):
    hparams = ota.load_hparams()
    flags = dict(
        task=args.task, batch_size=args.batch_size, hidden=ota.parse_hidden(args.hidden), dataset_dir=args.dataset_dir
    )
    name = f'{args.task}-v0.npz'
    path = os.path.join(os.path.expanduser(args.dataset_dir), name)
    cfgs = {agent: ota.settings(dict(flags, agent=agent), hparams)[0] for agent in args.agents}
    dataset = ota.load_dataset(next(iter(cfgs.values())))
    data = ota.device_dataset(dataset)
    obs_shape, action_dim = dataset['observations'].shape[1:], dataset['actions'].shape[-1]
    steps = args.steps_per_call
    programs = {}  # label -> (run, seeds, compile_s, memory, FLOPs of one update by XLA's cost analysis)
    for agent, cfg in cfgs.items():
        for seeds in sorted({1, args.seeds}):
            run, compile_s, memory, flops = ota_program(cfg, data, obs_shape, action_dim, seeds, steps)
            programs[program_label(agent, seeds)] = (
                run,
                seeds,
                compile_s,
                memory,
                flops,
            )
    worker = None
    if args.ogbench:
        cfg = cfgs.get('hiql') or ota.settings(dict(flags, agent='hiql'), hparams)[0]
        run, compile_s, memory, worker = ogbench_program(args, cfg, path, steps)
        programs[OGBENCH] = (run, 1, compile_s, memory, None)  # the same update as ota.py's HIQL; not counted here
    for program in programs.values():
        program[0]()  # warm up
    times = {label: [] for label in programs}
    for _ in range(args.rounds):  # alternate the programs, round after round
        for label, program in programs.items():
            start = time.perf_counter()
            seconds = program[0]()
            times[label].append(
                (seconds['seconds'] if isinstance(seconds, dict) else time.perf_counter() - start) / steps
            )
    if worker:
        worker.stdin.close()
        worker.wait()

    device = jax.devices()[0]
    print(
        f'{args.task}, batch {args.batch_size}, hidden {args.hidden}; {device.platform} ({device.device_kind}), '
        f'{os.cpu_count()} CPUs; median of {args.rounds} alternating rounds of {steps} steps after compilation; '
        f'ogbench {importlib.metadata.version("ogbench")}, jax {jax.__version__}'
    )
    print(
        '| program | seeds | ms / step | steps/s | seed-steps/s | compile s | XLA memory MiB '
        '| GFLOP / seed-step (XLA) |'
    )
    print('| --- | --- | --- | --- | --- | --- | --- | --- |')
    rates = {}
    for label, (_, seeds, compile_s, memory, flops) in programs.items():
        ms = 1000 * float(np.median(times[label]))
        rates[label] = seeds * 1000 / ms
        print(
            f'| {label} | {seeds} | {ms:.1f} | {1000 / ms:.1f} | {rates[label]:.1f} | {compile_s:.1f} | '
            + (f'{memory / 2**20:.0f}' if memory else 'n/a')
            + ' | '
            + (f'{flops / 1e9:.3f}' if flops else 'n/a')
            + ' |'
        )
    if args.seeds > 1:
        for agent in cfgs:
            one, many = program_label(agent, 1), program_label(agent, args.seeds)
            print(
                f'{agent}: {args.seeds} seeds in one process give {rates[many] / rates[one]:.2f}x the seed-steps/s '
                'of one seed'
            )
    if args.ogbench and 'hiql' in cfgs:
        print(
            f'ota.py --agent hiql runs {rates[program_label("hiql", 1)] / rates[OGBENCH]:.2f}x the steps/s of {OGBENCH}'
        )


def bench_load(args):
    """ota.load_dataset (ogbench's loader and the checks of the data) against ogbench's loader alone, in turns. The
    environment whose spaces the checks read is made once, as ota.py's run makes it once for the checks and the
    names of the task goals."""
    cfg = ota.settings(dict(task=args.task, dataset_dir=args.dataset_dir), ota.load_hparams())[0]
    path = os.path.join(os.path.expanduser(args.dataset_dir), f'{cfg.task}-v0.npz')
    ob_dtype = ota.observation_dtype(cfg)
    times = dict(loader=[], checked=[], checks=[])
    env = ota.make_env(cfg.task)
    for _ in range(args.rounds):
        start = time.perf_counter()
        ota.import_ogbench().utils.load_dataset(path, ob_dtype=ob_dtype, compact_dataset=True)
        times['loader'].append(time.perf_counter() - start)
        start = time.perf_counter()
        dataset = ota.load_dataset(cfg, env=env)
        times['checked'].append(time.perf_counter() - start)
        start = time.perf_counter()  # the checks alone, with the environment that the run makes anyway
        ota.check_dataset_layout(path, ota.array_headers(path), env, cfg)
        ota.check_finite(path, dataset)
        times['checks'].append(time.perf_counter() - start)
    obs = dataset['observations']
    print(
        f'{cfg.task}: {len(obs)} rows of {obs.dtype} {obs.shape[1:]} ({obs.nbytes / 2**20:.0f} MiB), '
        f'median of {args.rounds} rounds'
    )
    for label, values in times.items():
        print(f'{label}: {np.median(values):.3f} s')
    print(f"the checks add {np.median(times['checks']) / np.median(times['loader']):.1%} to the loader's time")


# ------------------------------------------------------------------------------------------------ memory

MEMORY_CHILD = r"""
import json, resource, sys
sys.path.insert(0, sys.argv[1])
what, argv = sys.argv[2], json.loads(sys.argv[3])
import jax, numpy as np
if what == 'ogbench':
    import ogbench
    ogbench.utils.load_dataset(argv[0], ob_dtype=np.dtype(argv[1]), compact_dataset=True)
else:
    import ota
    try:
        ota.main(argv)
    except SystemExit as e:
        if e.code:
            raise
stats = jax.devices()[0].memory_stats() or {}
print(json.dumps(dict(peak_kib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                      device_peak=stats.get('peak_bytes_in_use'))))
"""


def write_npz_in_pieces(path, arrays, rows_per_piece=10_000):
    """An OGBench-format .npz (stored, not compressed) of `arrays`: {name: (shape, dtype, piece(start, count))},
    written a piece at a time, so that a file far bigger than this machine's memory can be made."""
    import zipfile

    with zipfile.ZipFile(path + '.part', 'w', zipfile.ZIP_STORED, allowZip64=True) as archive:
        for name, (shape, dtype, piece) in arrays.items():
            with archive.open(f'{name}.npy', 'w', force_zip64=True) as f:
                header = dict(descr=np.lib.format.dtype_to_descr(np.dtype(dtype)), fortran_order=False, shape=shape)
                np.lib.format.write_array_header_2_0(f, header)
                for start in range(0, shape[0], rows_per_piece):
                    f.write(np.ascontiguousarray(piece(start, min(rows_per_piece, shape[0] - start)), dtype).data)
    os.replace(path + '.part', path)


def random_dataset(folder, task, rows, obs_shape, obs_dtype, action_dim, episode=1001, seed=0):
    """`task`'s training file in `folder` with `rows` rows of random observations and actions, in episodes of
    `episode` rows (the layout that ota.py's checks read: only the values are random). Kept if already there."""
    path = os.path.join(folder, f'{task}-v0.npz')
    if os.path.exists(path):
        return path
    os.makedirs(folder, exist_ok=True)
    rng = np.random.default_rng(seed)

    def observations(start, count):
        if np.dtype(obs_dtype) == np.uint8:
            return rng.integers(0, 256, (count, *obs_shape), np.uint8)
        return rng.normal(size=(count, *obs_shape)).astype(obs_dtype)

    def terminals(start, count):
        return (np.arange(start, start + count) % episode) == episode - 1

    write_npz_in_pieces(
        path,
        dict(
            observations=((rows, *obs_shape), obs_dtype, observations),
            actions=((rows, action_dim), np.float32, lambda s, c: rng.uniform(-1, 1, (c, action_dim))),
            terminals=((rows,), bool, terminals),
        ),
    )
    return path


def peak_of(what, argv):
    """(peak resident MiB, peak device MiB or None) of one child process: ota.py's run (what='ota', argv its
    flags) or ogbench's loader alone (what='ogbench', argv [path, dtype])."""
    result = subprocess.run(
        [
            sys.executable,
            '-c',
            MEMORY_CHILD,
            os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
            what,
            json.dumps(argv),
        ],
        capture_output=True,
        text=True,
    )
    if result.returncode:
        raise SystemExit(f'bench.py memory: {what} {" ".join(argv)} failed:\n{result.stderr[-3000:]}')
    figures = json.loads(result.stdout.strip().splitlines()[-1])
    device = figures['device_peak']
    return figures['peak_kib'] / 1024, device and device / 2**20


ENV_CHILD = r"""
import sys
sys.path.insert(0, sys.argv[1])
task, count = sys.argv[2], int(sys.argv[3])
if task == 'ogbench':
    import ogbench
else:
    import ota
    ota.import_ogbench()
    envs = [ota.make_env(task) for _ in range(count)]
    for env in envs:
        ota.reset_env(env, 1, 0)
print(open('/proc/self/statm').read().split()[1])
"""


def child_rss(task, count):
    """The resident MiB of a fresh process that imports ota.py, as an evaluation worker does, and makes and resets
    `count` environments of task (task 'ogbench': a process that imports ogbench alone)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    result = subprocess.run([sys.executable, '-c', ENV_CHILD, root, task, str(count)], capture_output=True, text=True)
    if result.returncode:
        raise SystemExit(f'bench.py memory: {task} x {count} failed:\n{result.stderr[-3000:]}')
    return int(result.stdout.split()[-1]) * os.sysconf('SC_PAGE_SIZE') / 2**20


def tree_rss(pid):
    """The summed resident bytes of process pid and every process below it (read from /proc)."""
    parents = {}
    for entry in os.listdir('/proc'):
        try:
            parents[int(entry)] = int(open(f'/proc/{entry}/stat').read().rsplit(')', 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
    tree, frontier = {pid}, [pid]
    while frontier:
        current = frontier.pop()
        children = [child for child, parent in parents.items() if parent == current]
        tree.update(children)
        frontier += children
    total = 0
    for member in tree:
        try:
            total += int(open(f'/proc/{member}/statm').read().split()[1]) * os.sysconf('SC_PAGE_SIZE')
        except (OSError, ValueError, IndexError):
            continue
    return total


def tree_peak(argv, every=0.2):
    """Run ota.py with argv: (peak MiB of its process tree's summed resident memory, sampled every `every` s, and
    the run's seconds); SystemExit with its output where it fails."""
    import tempfile

    with tempfile.TemporaryFile('w+') as log:
        start = time.perf_counter()
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        process = subprocess.Popen([sys.executable, os.path.join(root, 'ota.py'), *argv], stdout=log, stderr=log)
        peak = 0
        try:
            while process.poll() is None:
                peak = max(peak, tree_rss(process.pid))
                time.sleep(every)
        finally:  # a stopped bench stops its run
            if process.poll() is None:
                process.kill()
                process.wait()
        if process.returncode:
            log.seek(0)
            raise SystemExit(f'bench.py memory: ota.py {" ".join(argv)} failed:\n{log.read()[-3000:]}')
    return peak / 2**20, time.perf_counter() - start


def bench_evaluation_memory(args):
    """--evaluation: what a pixel run's evaluation takes. Each visual environment's resident memory in a fresh
    process (with 0, 1 and 3 environments: the first brings the renderer's own), and the peak of the whole process
    tree of a pixel run (main and workers) of --steps 2 with one evaluation of 3-step episodes, on random frames in
    OGBench's format, for --eval_episodes 20 and 50, one seed and four, at the default --eval_envs and with every
    episode's environment alive at once (--eval_envs all of them), where that fits."""
    import shutil

    print(f'{os.cpu_count()} CPUs, {os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30:.0f} GiB')
    ogbench_only = child_rss('ogbench', 0)
    print('| task | process without an environment MiB | the first environment MiB | each further one MiB |')
    print('| --- | --- | --- | --- |')
    for task in ('visual-cube-double-noisy', 'visual-scene-noisy', 'visual-puzzle-4x4-noisy'):
        none, one, three = (child_rss(task, count) for count in (0, 1, 3))
        print(f'| {task} | {none:,.0f} | {one - none:,.0f} | {(three - one) / 2:,.0f} |', flush=True)
    print(f'(a process that imports ogbench alone: {ogbench_only:,.0f} MiB; what a worker imports beside: ota.py)')
    for rows in args.evaluation_frames:
        folder = os.path.join(args.dir, f'visual-cube-double-noisy-{rows}')
        path = random_dataset(folder, 'visual-cube-double-noisy', rows, (64, 64, 3), 'uint8', 5)
        print(f'\nvisual-cube-double-noisy, {rows:,} random frames ({os.path.getsize(path) / 2**30:.2f} GiB on disk)')
        print('| seeds | --eval_episodes | --eval_envs | peak of the process tree MiB | seconds |')
        print('| --- | --- | --- | --- | --- |')
        for seeds, episodes in ((1, 20), (1, 50), (4, 20), (4, 50)):
            for at_once in (None, seeds * episodes):
                needed = seeds * episodes * 350 * 2**20 + os.path.getsize(path)
                if at_once and needed > 0.8 * os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES'):
                    print(
                        f'| {seeds} | {episodes} | {at_once} (all) | does not fit: about {needed / 2**30:.0f} GiB | |'
                    )
                    continue
                out = os.path.join(args.dir, 'evaluation-run')
                shutil.rmtree(out, ignore_errors=True)
                flags = ['--task', 'visual-cube-double-noisy', '--dataset_dir', folder, '--steps', '2']
                flags += ['--eval_every', '2', '--max_episode_steps', '3', '--eval_episodes', str(episodes)]
                flags += ['--seeds', ','.join(map(str, range(seeds))), '--out', os.path.join(out, '{seed}')]
                flags += ['--eval_envs', str(at_once)] if at_once else []
                peak, seconds = tree_peak(flags)
                shutil.rmtree(out, ignore_errors=True)
                said = f'{at_once} (all)' if at_once else 'default'
                print(f'| {seeds} | {episodes} | {said} | {peak:,.0f} | {seconds:.0f} |', flush=True)
        if not args.keep:
            os.remove(path)


def bench_memory(args):
    """Peak resident memory of ota.py (a run of --steps updates at batch 8, no evaluation) and of ogbench's loader
    alone, on random data of each size, and the memory for the data: the peak less that of the same program on the
    smallest file, against the observations' bytes (and, for states, all the arrays that the update reads).
    --evaluation: what a pixel run's evaluation takes instead (bench_evaluation_memory)."""
    import shutil

    if args.evaluation:
        return bench_evaluation_memory(args)

    kinds = [
        ('pixels', 'visual-cube-double-noisy', (64, 64, 3), 'uint8', 5, [3003, *args.frames]),
        ('states', 'antmaze-medium-explore', (29,), 'float32', 8, [5010, args.states_rows]),
    ]
    device = jax.devices()[0]
    print(
        f'{device.platform} ({device.device_kind}), {os.cpu_count()} CPUs, '
        f'{os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30:.0f} GiB; ota.py --steps {args.steps} '
        f'--batch_size 8 --eval_episodes 0 --dataset_on {args.dataset_on}; random data, stored in {args.dir}'
    )
    print(
        '| data | rows | observations MiB | ogbench loader peak MiB | ota.py peak MiB | ota.py device peak MiB '
        '| for the data, ogbench | for the data, ota.py | x the observations | x the arrays read |'
    )
    print('| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |')
    for kind, task, obs_shape, obs_dtype, action_dim, sizes in kinds:
        base = None
        for rows in sizes:
            folder = os.path.join(args.dir, f'{task}-{rows}')
            path = random_dataset(folder, task, rows, obs_shape, obs_dtype, action_dim)
            loader, _ = peak_of('ogbench', [path, obs_dtype])
            out = os.path.join(args.dir, 'run')
            shutil.rmtree(out, ignore_errors=True)
            flags = ['--task', task, '--dataset_dir', folder, '--out', out, '--steps', str(args.steps)]
            flags += ['--batch_size', '8', '--eval_episodes', '0', '--dataset_on', args.dataset_on]
            flags += ['--n', '4'] if kind == 'pixels' else []
            peak, device_peak = peak_of('ota', flags)
            shutil.rmtree(out, ignore_errors=True)
            obs_mib = rows * math.prod(obs_shape) * np.dtype(obs_dtype).itemsize / 2**20
            read_mib = obs_mib + rows * (action_dim * 4 + 8) / 2**20  # actions, end(t) and the valid rows
            if base is None:
                base = (loader, peak)
            data_loader, data_ota = loader - base[0], peak - base[1]
            ratios = (
                f'{data_ota / obs_mib:.2f} | {data_ota / read_mib:.2f}' if rows != sizes[0] else 'the base | the base'
            )
            print(
                f'| {kind} | {rows:,} | {obs_mib:,.0f} | {loader:,.0f} | {peak:,.0f} | '
                f'{"n/a" if device_peak is None else f"{device_peak:,.0f}"} | {data_loader:,.0f} | {data_ota:,.0f} '
                f'| {ratios} |',
                flush=True,
            )
            if not args.keep and rows != sizes[0]:
                os.remove(path)


# ------------------------------------------------------------------------------------------------ host against device


def host_program(cfg, observations, data, num_seeds, steps):
    """ota.py's run loop under --dataset_on host, `steps` updates a round: HostBatches gathers each chunk's
    observations on the host (the next chunk's while the device trains on this one) and train_chunk trains on
    them. Returns the round and the compile seconds."""
    cfgs = [dataclasses.replace(cfg, seed=seed) for seed in range(num_seeds)]
    loop = dataclasses.replace(cfg, steps=10**9, log_every=steps, eval_every=steps, save_every=steps)
    shapes = dict(data, observations=jax.ShapeDtypeStruct(observations.shape, observations.dtype))
    carry = ota.init_carry(cfgs, observations.shape[1:], data['actions'].shape[-1], shapes)
    batches = ota.HostBatches(observations, data, carry.state.rng, loop)
    start = time.perf_counter()
    ota.compile_update(carry, data, cfg, batches.shapes)
    compile_s = time.perf_counter() - start
    state = dict(carry=carry, step=0, chunks=[(batches.capacity, ota.CHUNK_SECONDS)])

    def run():
        end = state['step'] + steps
        while state['step'] < end:
            num, gathered = batches.next(state['step'], state['chunks'])
            state['carry'] = jax.block_until_ready(ota.train_chunk(state['carry'], data, num, cfg, None, gathered))
            state['step'] += num

    return run, compile_s, batches


def bench_host(args):
    """--dataset_on host against device on one dataset, in alternating rounds of the same number of updates."""
    cfg = ota.settings(
        dict(
            task=args.task,
            agent=args.agent,
            batch_size=args.batch_size,
            hidden=ota.parse_hidden(args.hidden),
            dataset_dir=args.dataset_dir,
        ),
        ota.load_hparams(),
    )[0]
    dataset = ota.load_dataset(cfg, check_spaces=False)
    observations = dataset['observations']
    on_device = ota.device_dataset(dataset)
    on_host = ota.device_dataset(dataset, observations_on_host=True)
    steps = args.steps_per_call
    device_run, device_compile, _, _ = ota_program(
        cfg, on_device, observations.shape[1:], dataset['actions'].shape[-1], 1, steps, flops=False
    )
    host_run, host_compile, batches = host_program(cfg, observations, on_host, 1, steps)
    programs = {'--dataset_on device': device_run, '--dataset_on host': host_run}
    for run in programs.values():
        run()  # warm up
    times = {label: [] for label in programs}
    for _ in range(args.rounds):
        for label, run in programs.items():
            start = time.perf_counter()
            run()
            times[label].append((time.perf_counter() - start) / steps)
    batches.close()
    device = jax.devices()[0]
    print(
        f'{args.task} ({observations.shape[0]} rows of {observations.dtype} {observations.shape[1:]}), {args.agent}, '
        f'batch {args.batch_size}, hidden {args.hidden}; {device.platform} ({device.device_kind}), '
        f'{os.cpu_count()} CPUs; median of {args.rounds} alternating rounds of {steps} steps; host chunks of up to '
        f'{batches.capacity} updates'
    )
    print('| program | ms / step | steps/s | compile s |')
    print('| --- | --- | --- | --- |')
    for label, compile_s in zip(programs, (device_compile, host_compile)):
        ms = 1000 * float(np.median(times[label]))
        print(f'| {label} | {ms:.1f} | {1000 / ms:.1f} | {compile_s:.1f} |')
    ratio = np.median(times['--dataset_on device']) / np.median(times['--dataset_on host'])
    print(f'--dataset_on host runs at {ratio:.2f}x the steps/s of --dataset_on device')


def main():
    class Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
        pass

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=Formatter)
    commands = parser.add_subparsers(dest='command', required=True)
    evaluation = commands.add_parser('eval', help='evaluation speed, plain versus lockstep', formatter_class=Formatter)
    evaluation.add_argument(
        '--tasks', nargs='+', default=['pointmaze-medium-navigate', 'antmaze-large-navigate'], help='the tasks to time'
    )
    evaluation.add_argument('--run', nargs='+', help='run folders with a checkpoint, one per task (optional)')
    evaluation.add_argument('--episodes', type=int, default=50, help='episodes (of task goal 1) per task')
    evaluation.add_argument('--eval_workers', type=int, default=1, help='worker processes of the lockstep pool')
    evaluation.add_argument('--max_episode_steps', type=int, default=None, help="default: the environment's own")
    training = commands.add_parser(
        'train', help='training speed: one seed, seeds in one process, OGBench HIQL', formatter_class=Formatter
    )
    training.add_argument('--task', default='pointmaze-medium-navigate', help='the dataset to train on')
    training.add_argument('--dataset_dir', default='~/.ogbench/data', help='where its .npz files are')
    training.add_argument(
        '--agents', nargs='+', default=['hiql', 'ota'], choices=['hiql', 'ota'], help='the agents to time'
    )
    training.add_argument('--batch_size', type=int, default=256, help='256 with hidden 256x3: the CPU preset')
    training.add_argument('--hidden', default='256,256,256', help="512,512,512 with batch 1024: the paper's")
    training.add_argument('--seeds', type=int, default=8, help='seeds of the vmapped program')
    training.add_argument('--steps_per_call', type=int, default=100, help='updates timed per round')
    training.add_argument('--rounds', type=int, default=3, help='timed rounds of each program (the median is given)')
    training.add_argument('--ogbench', metavar='PATH', help="OGBench's impls/ folder: time its HIQL too")
    training.add_argument(
        '--ogbench_python',
        default=sys.executable,
        help='interpreter with flax, distrax and ml_collections for --ogbench',
    )
    loading = commands.add_parser(
        'load', help="the checks of the data against ogbench's loader alone", formatter_class=Formatter
    )
    loading.add_argument('--task', default='pointmaze-medium-navigate', help='the dataset to load')
    loading.add_argument('--dataset_dir', default='~/.ogbench/data', help='where its .npz files are')
    loading.add_argument('--rounds', type=int, default=3, help='loads of each kind, in turns')
    memory = commands.add_parser(
        'memory', help="peak memory for the data, ota.py's and ogbench's loader's", formatter_class=Formatter
    )
    memory.add_argument('--dir', required=True, help='where the random datasets are written (pixels: 12 GiB a 1M)')
    memory.add_argument(
        '--frames',
        type=lambda text: [int(x) for x in text.split(',')],
        default=[100_100, 300_300, 1_001_000],
        help='pixel sizes (rows), beside a base of 3,003',
    )
    memory.add_argument('--states_rows', type=int, default=5_010_000, help="states: antmaze-medium-explore's size")
    memory.add_argument('--steps', type=int, default=2, help='updates of each ota.py run')
    memory.add_argument('--dataset_on', default='auto', choices=['auto', 'device', 'host'], help="ota.py's flag")
    memory.add_argument('--keep', action='store_true', help='keep the random files for the next time')
    memory.add_argument(
        '--evaluation',
        action='store_true',
        help="instead: each visual environment's memory, and the process tree's peak of pixel runs with an evaluation",
    )
    memory.add_argument(
        '--evaluation_frames',
        type=lambda text: [int(x) for x in text.split(',')],
        default=[3003],
        help='--evaluation: the random datasets of the runs (rows)',
    )
    host = commands.add_parser('host', help='--dataset_on host against device, steps/s', formatter_class=Formatter)
    host.add_argument('--task', default='pointmaze-medium-navigate', help='the dataset to train on')
    host.add_argument('--dataset_dir', default='~/.ogbench/data', help='where its .npz files are')
    host.add_argument('--agent', default='ota', choices=['hiql', 'ota'], help='the agent to time')
    host.add_argument('--batch_size', type=int, default=256, help='256 with hidden 256x3: the CPU preset')
    host.add_argument('--hidden', default='256,256,256', help="512,512,512 with batch 1024: the paper's")
    host.add_argument('--steps_per_call', type=int, default=200, help='updates timed per round')
    host.add_argument('--rounds', type=int, default=5, help='timed rounds of each program (the median is given)')
    args = parser.parse_args()
    benches = dict(train=bench_train, eval=bench_eval, load=bench_load, memory=bench_memory, host=bench_host)
    benches[args.command](args)


if __name__ == '__main__':
    main()
