"""The paper's scale on a GPU, measured by one prepared command (a script that prints figures; not a test).

A GPU node may have no internet (a cluster's GPU nodes often have none), so the check travels as a bundle: a
folder, .gpu/ by default, with what the GPU node needs beside the repository.

1. On a machine with internet, once:
       python tools/gpu_check.py prepare --dataset_dir DIR --ogbench ~/ogbench/impls
   writes into .gpu/ (which .git/info/exclude ignores) the wheels that a bare JAX image lacks (one whose python3
   has jax with CUDA, optax, flax and numpy), pointmaze-medium-navigate-v0.npz from DIR, a tiny
   visual-cube-double-play dataset made here by tools/make_dataset.py, and OGBench's impls/; then it prints the
   bundle's size and the two commands for the GPU node.
2. Copy the repository, .gpu/ in it, to the GPU node.
3. There, from the repository root, run the two commands printed. The first installs the bundled wheels into
   /tmp/site (pip install --no-index --target /tmp/site .gpu/whl/*.whl); the second runs the check:
       PYTHONPATH=/tmp/site XLA_PYTHON_CLIENT_PREALLOCATE=false \\
           python3 tools/gpu_check.py check --data .gpu/data --ogbench .gpu/impls --out gpu_check_out

The check runs in about --budget seconds and writes gpu_check.md and gpu_check.json to --out:
    1. training at the paper's size (batch 1024, hidden 512x3) on pointmaze-medium-navigate: ota.py --agent hiql,
       OTA, OTA with 8 vmapped seeds, and OGBench's HIQL; steps/s, compile seconds, peak device memory;
    2. pixels: visual-cube-double-play at batch 256 (Impala encoders, random crop) on a 1M-frame uint8 dataset
       tiled from the tiny rendered one, held on the device; OTA and HIQL, OTA with the frames held on the host
       (--dataset_on host: each chunk's batches gathered there, the next chunk's while the device trains), and
       OGBench's HIQL (host sampling) when the time allows;
    3. evaluation: 50 PointMaze episodes in lockstep, the policy on the device;
    4. a short learning check: python ota.py (OTA, the paper's size) for the minutes left, then one evaluation.
Its progress, and the tail of any part that fails, go to the terminal.
CPU mode:     python tools/gpu_check.py check --tiny --data DIR --out DIR   (tiny sizes; the test suite runs it)

Every measurement runs in a process of its own, so that the peak device memory it reports is its own.
"""

import argparse
import contextlib
import csv
import glob
import json
import os
import shlex
import shutil
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)
STATES, PIXELS = 'pointmaze-medium-navigate', 'visual-cube-double-play'
WHEELS = [
    'ogbench==1.2.2',
    'mujoco==4.0.1',
    'mujoco-core==4.0.1',
    'gymnasium==1.4.0',
    'farama-notifications==0.0.6',
    'glfw==2.11.1',
    'pyopengl==3.1.10',  # ota.py's, beyond jax and optax
    'distrax==0.1.9',
    'tfp-nightly==0.26.0.dev20261128',
    'ml-collections==1.1.0',
    'decorator==5.3.2',
    'gast==0.7.0',
    'dm-tree==0.1.10',
]  # OGBench's HIQL, beyond flax
SIZES = {  # the paper's, and the CPU mode's
    False: dict(
        batch=1024,
        hidden=(512, 512, 512),
        pixel_batch=256,
        pixel_hidden=(512, 512, 512),
        frames=1_000_000,
        seeds=8,
        steps=100,
        rounds=5,
        episodes=50,
        episode_steps=None,
        learn=(5_000, 200_000),
        learn_eval=10,
    ),
    True: dict(
        batch=16,
        hidden=(16, 16),
        pixel_batch=4,
        pixel_hidden=(16,),
        frames=200,
        seeds=2,
        steps=3,
        rounds=2,
        episodes=4,
        episode_steps=20,
        learn=(20, 20),
        learn_eval=1,
    ),
}


# ------------------------------------------------------------------------- prepare (a machine with internet)


def folder_bytes(folder):
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(folder) for f in files)


def prepare(args):
    """Write the bundle (the wheels, the data, OGBench's impls/ when given), then print its size and the two
    commands to run on the GPU node."""
    into = os.path.abspath(os.path.join(ROOT, os.path.expanduser(args.bundle)))  # relative: to the repository root
    inside = not os.path.relpath(into, ROOT).startswith(os.pardir)
    shown = os.path.relpath(into, ROOT) if inside else into  # as the commands name it, from the root
    if shown == os.curdir:
        sys.exit('gpu_check.py: error: --bundle is the repository root; name a folder in it, such as .gpu')
    wheels, data = os.path.join(into, 'whl'), os.path.join(into, 'data')
    os.makedirs(wheels, exist_ok=True), os.makedirs(data, exist_ok=True)
    exclude = os.path.join(ROOT, '.git', 'info', 'exclude')
    if inside and os.path.isdir(os.path.dirname(exclude)):  # git ignores the bundle
        with open(exclude, 'a+') as f:
            f.seek(0)
            if f'/{shown}/' not in f.read().split():
                f.write(f'\n/{shown}/\n')
    platforms = [
        f'--platform={p}'
        for p in (
            'manylinux_2_28_x86_64',
            'manylinux_2_27_x86_64',
            'manylinux_2_24_x86_64',
            'manylinux_2_17_x86_64',
            'manylinux2014_x86_64',
            'manylinux1_x86_64',
        )
    ]
    for wheel in WHEELS:  # a wheel already in the bundle is not downloaded again
        name = wheel.split('==')[0].replace('-', '_').lower()
        if not glob.glob(os.path.join(wheels, f'{name}-*.whl')):
            subprocess.run(
                [
                    sys.executable,
                    '-m',
                    'pip',
                    'download',
                    '-q',
                    '--no-deps',
                    '--only-binary=:all:',
                    f'--python-version={args.python_version}',
                    '--implementation=cp',
                    *platforms,
                    '-d',
                    wheels,
                    wheel,
                ],
                check=True,
            )
    source = os.path.join(os.path.expanduser(args.dataset_dir), f'{STATES}-v0.npz')
    if not os.path.exists(source):
        sys.exit(
            f'gpu_check.py: error: {source} does not exist (pass --dataset_dir, or make it: '
            f'python tools/make_dataset.py {STATES} --dataset_dir DIR)'
        )
    target = os.path.join(data, os.path.basename(source))
    if os.path.exists(target):
        os.remove(target)
    shutil.copyfile(source, target)
    visual = os.path.join(data, f'{PIXELS}-v0.npz')
    if not os.path.exists(visual):
        from tools import make_dataset  # OGBench's play oracle, rendered here by the real environment

        make_dataset.main(
            [
                PIXELS,
                '--episodes',
                str(args.visual_episodes),
                '--max_episode_steps',
                str(args.visual_steps),
                '--dataset_dir',
                data,
            ]
        )
    impls = os.path.join(into, 'impls')
    if args.ogbench:
        for part in ('agents', 'utils'):
            shutil.copytree(
                os.path.join(os.path.expanduser(args.ogbench), part),
                os.path.join(impls, part),
                dirs_exist_ok=True,
                ignore=shutil.ignore_patterns('__pycache__'),
            )

    def mib(folder):
        return f'{folder_bytes(folder) / 2**20:.1f} MiB'

    print(
        f'{shown}/: {mib(into)} ({mib(wheels)} of wheels, {mib(data)} of data'
        + (f", {mib(impls)} of OGBench's impls/)" if args.ogbench else ')')
    )
    where = f'the repository, {shown}/ in it,' if inside else f'the repository, and {shown}/ to the same path,'
    print(f'Copy {where} to the GPU node; there, from the repository root, run:')
    print('\n'.join(node_commands(shown, args.ogbench is not None)))


def node_commands(bundle='.gpu', with_ogbench=False, out='gpu_check_out'):
    """The two shell commands for the GPU node, run from the repository root: install the bundled wheels into
    /tmp/site, then the check on the bundled data, its report in `out`."""
    bundle, out = shlex.quote(bundle), shlex.quote(out)
    install = (
        'python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade '
        f'--target /tmp/site {bundle}/whl/*.whl'
    )
    check = (
        f'PYTHONPATH=/tmp/site XLA_PYTHON_CLIENT_PREALLOCATE=false python3 tools/gpu_check.py check '
        f'--data {bundle}/data' + (f' --ogbench {bundle}/impls' if with_ogbench else '') + f' --out {out}'
    )
    return [install, check]


# -------------------------------------------------------------------------------------- check (the GPU node)


def tiled(dataset, frames, on_host=False):
    """The dataset's trajectories repeated whole, up to about `frames` rows (at least once); the observations are
    repeated on the device, so the host holds the small dataset only, or with on_host (--dataset_on host) in the
    host's memory, where that path keeps them."""
    import jax.numpy as jnp

    repeats = max(1, frames // len(dataset['terminals']))

    def tile(x, to):
        return to.tile(to.asarray(x), (repeats,) + (1,) * (x.ndim - 1))

    return {k: tile(v, jnp if k == 'observations' and not on_host else np) for k, v in dataset.items()}


def peak_mib():
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    return stats['peak_bytes_in_use'] / 2**20 if 'peak_bytes_in_use' in stats else None


def measure(spec):
    """One measurement in this process, as a dict of figures: 'train' (ota.py's update) or 'eval'."""
    import bench
    import jax

    import ota

    hparams = ota.load_hparams()
    cfg = ota.settings(
        dict(
            task=spec['task'],
            agent=spec['agent'],
            batch_size=spec['batch'],
            hidden=tuple(spec['hidden']),
            dataset_dir=spec['data'],
        ),
        hparams,
    )[0]
    device = jax.devices()[0]
    figures = dict(device=f'{device.platform} ({device.device_kind})', jax=jax.__version__)
    if spec['what'] == 'eval':
        return dict(figures, **measure_eval(cfg, spec))
    dataset = ota.load_dataset(cfg, check_spaces=False)  # a visual environment would take seconds of the budget
    on_host = spec.get('dataset_on') == 'host'
    dataset = tiled(dataset, spec['frames'], on_host) if spec['frames'] else dataset
    data = ota.device_dataset(dataset, observations_on_host=on_host)  # on the device, they stay where they are
    obs_shape, action_dim = dataset['observations'].shape[1:], dataset['actions'].shape[-1]
    if on_host:
        run, compile_s, batches = bench.host_program(cfg, dataset['observations'], data, spec['seeds'], spec['steps'])
        memory = None
    else:
        run, compile_s, memory, _ = bench.ota_program(
            cfg, data, obs_shape, action_dim, spec['seeds'], spec['steps'], flops=False
        )
    run()
    times = []
    for _ in range(spec['rounds']):
        start = time.perf_counter()
        run()
        times.append((time.perf_counter() - start) / spec['steps'])
    if on_host:
        figures['host_chunk_updates'] = batches.capacity
        batches.close()
    rate = 1 / float(np.median(times))
    return dict(
        figures,
        steps_per_s=rate,
        seed_steps_per_s=rate * spec['seeds'],
        compile_s=compile_s,
        xla_memory_mib=memory and memory / 2**20,
        peak_mib=peak_mib(),
        rows=int(dataset['observations'].shape[0]),
        dataset_mib=sum(x.nbytes for x in dataset.values()) / 2**20,
    )


def measure_eval(cfg, spec):
    """Lockstep episodes of task goal 1 with freshly initialised parameters (every episode runs to the time limit),
    against the same policy one episode at a time on two of them."""
    import ota

    env = ota.make_env(cfg.task)
    params = ota.stack([ota.init_state(cfg, env.observation_space.shape, env.action_space.shape[-1]).params])
    seeds = ota.episode_seeds(ota.dataclasses.replace(cfg, eval_episodes=spec['episodes']), 0, 1)
    workers = min(os.cpu_count() or 1, len(seeds))
    pool, one = (
        ota.EnvPool(cfg.task, spec['episode_steps'], len(seeds), workers),
        ota.EnvPool(cfg.task, spec['episode_steps'], 1, 1),
    )
    ota.run_episodes(one, ota.policy_of(params), 1, seeds[:1])  # compile both shapes
    obs, goals = (np.stack(x) for x in zip(*pool.run('reset', [(1, seed) for seed in seeds])))
    ota.jitted_act_seeds(params, obs[None], goals[None])
    start = time.perf_counter()
    _, length = ota.run_episodes(pool, ota.policy_of(params), 1, seeds)
    lockstep = time.perf_counter() - start
    start = time.perf_counter()
    plain = sum(int(ota.run_episodes(one, ota.policy_of(params), 1, [seed])[1].sum()) for seed in seeds[:2])
    alone = time.perf_counter() - start
    pool.close()
    return dict(
        episodes=len(seeds),
        workers=workers,
        env_steps=int(length.sum()),
        lockstep_env_steps_per_s=int(length.sum()) / lockstep,
        lockstep_s=lockstep,
        one_at_a_time_env_steps_per_s=plain / alone,
        peak_mib=peak_mib(),
    )


def measure_ogbench(spec, ogbench, seconds):
    """OGBench's HIQL in its own interpreter (bench.py's worker), killed after `seconds`: steps/s, compile seconds,
    peak device memory. Rounds after the first stop once half the time is gone."""
    import threading

    import bench

    import ota

    cfg = ota.settings(
        dict(
            task=spec['task'],
            agent='hiql',
            batch_size=spec['batch'],
            hidden=tuple(spec['hidden']),
            dataset_dir=spec['data'],
        ),
        ota.load_hparams(),
    )[0]
    path = os.path.join(spec['data'], f'{spec["task"]}-v0.npz')
    start, times, peak, worker = time.time(), [], None, None
    try:
        run, compile_s, memory, worker = bench.ogbench_program(
            argparse.Namespace(ogbench=ogbench, ogbench_python=sys.executable),
            cfg,
            path,
            spec['steps'],
            spec['frames'],
            timeout=seconds,
        )
        timer = threading.Timer(max(seconds - (time.time() - start), 1), worker.kill)
        timer.start()
        run()
        while len(times) < spec['rounds'] and (not times or time.time() - start < seconds / 2):
            reply = run()
            times.append(reply['seconds'] / spec['steps'])
            peak = reply['peak']
        timer.cancel()
    except (ValueError, OSError, KeyError) as e:  # a worker that failed, or was killed, answers nothing
        return dict(
            error=f"OGBench's worker gave no answer after {time.time() - start:.0f} s ({type(e).__name__}); "
            f'its traceback, if any, is in the log above',
            rounds=len(times),
        )
    finally:
        if worker and worker.poll() is None and not times:
            worker.kill()
        if worker:
            with contextlib.suppress(OSError):
                worker.stdin.close()  # the worker's loop ends, and so does the worker
            worker.wait()
    rate = 1 / float(np.median(times)) if times else None
    return dict(
        steps_per_s=rate,
        seed_steps_per_s=rate,
        compile_s=compile_s,
        peak_mib=peak and peak / 2**20,
        xla_memory_mib=memory and memory / 2**20,
        rounds=len(times),
    )


def echo(err, failed):
    """A child's stderr into this one's (the log): the whole tail when it failed, the last lines when it did not."""
    text = err.decode(errors='replace') if isinstance(err, bytes) else err or ''
    lines = text.strip().splitlines()
    if lines:
        print('\n'.join(lines[-80:] if failed else lines[-5:]), file=sys.stderr, flush=True)
    return (lines or ['no output'])[-1][:300]


def in_child(spec, timeout):
    """measure(spec) in a fresh interpreter, for at most `timeout` seconds; its figures, or {'error': ...}."""
    try:
        result = subprocess.run(
            [sys.executable, os.path.abspath(__file__), 'measure', json.dumps(spec)],
            capture_output=True,
            text=True,
            timeout=max(timeout, 1),
        )
    except subprocess.TimeoutExpired as e:
        echo(e.stderr, True)
        return dict(error=f'timed out after {timeout:.0f} s')
    lines = [line for line in result.stdout.splitlines() if line.startswith('{')]
    last = echo(result.stderr, result.returncode or not lines)
    if result.returncode or not lines:
        return dict(error=last)
    return json.loads(lines[-1])


def learning_check(args, steps, timeout, sizes):
    """python ota.py --agent ota at the paper's size for `steps` steps, one evaluation at the end."""
    out = os.path.join(args.work, 'learn')
    shutil.rmtree(out, ignore_errors=True)
    command = [
        sys.executable,
        os.path.join(ROOT, 'ota.py'),
        '--task',
        STATES,
        '--dataset_dir',
        args.data,
        '--out',
        out,
        '--steps',
        str(steps),
        '--eval_every',
        str(steps),
        '--eval_episodes',
        str(sizes['learn_eval']),
        '--log_every',
        str(max(1, steps // 5)),
        '--batch_size',
        str(sizes['batch']),
        '--hidden',
        ','.join(map(str, sizes['hidden'])),
    ]
    if sizes['episode_steps']:
        command += ['--max_episode_steps', str(sizes['episode_steps'])]
    start = time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _, err = process.communicate(timeout=max(timeout - 20, 1))
    except subprocess.TimeoutExpired:  # SIGTERM: ota.py stops after this chunk, with its summary.json
        process.terminate()
        _, err = process.communicate()
    code = process.returncode
    figures = dict(command=' '.join(command[1:]), exit_code=code, wall_s=time.perf_counter() - start, steps=steps)
    if os.path.exists(os.path.join(out, 'train.csv')):
        rows = list(csv.DictReader(open(os.path.join(out, 'train.csv'))))
        names = ('step', 'total_loss', 'value_loss', 'option_value_loss', 'high_adv')
        figures['train'] = [{k: float(row[k]) for k in names} for row in rows if all(row.get(k) for k in names)]
    if os.path.exists(os.path.join(out, 'summary.json')):
        summary = json.load(open(os.path.join(out, 'summary.json')))
        figures.update(
            success=summary.get('success'),
            steps_per_s=summary.get('steps_per_s'),
            success_per_task=summary.get('success_per_task'),
        )
    last = echo(err, code != 0)
    if code != 0:
        figures['error'] = last
    return figures


def check(args):
    """The parts in order, each given a share of the time left; the report is rewritten after each one, so that a
    check cut short still leaves what it measured."""
    sizes, start = SIZES[args.tiny], time.time()
    deadline = start + args.budget
    args.data, args.work = os.path.abspath(args.data), os.path.abspath(args.work or os.path.join(args.out, 'work'))
    os.makedirs(args.out, exist_ok=True), os.makedirs(args.work, exist_ok=True)

    def left():
        return deadline - time.time()

    states = dict(
        what='train',
        task=STATES,
        data=args.data,
        batch=sizes['batch'],
        hidden=sizes['hidden'],
        frames=0,
        steps=sizes['steps'],
        rounds=sizes['rounds'],
        seeds=1,
    )
    pixels = dict(
        states,
        task=PIXELS,
        batch=sizes['pixel_batch'],
        hidden=sizes['pixel_hidden'],
        frames=sizes['frames'],
        rounds=max(2, sizes['rounds'] - 2),
    )
    results = dict(budget_s=args.budget, tiny=args.tiny, states={}, pixels={}, evaluation={}, learning={})
    seeds = f'ota.py --agent ota --seeds 0,...,{sizes["seeds"] - 1}'
    evaluation = dict(
        states, what='eval', agent='ota', episodes=sizes['episodes'], episode_steps=sizes['episode_steps']
    )
    plan = [  # (part, label, its share of the time, the measurement given its seconds)
        ('states', 'ota.py --agent hiql', 40, lambda t: in_child(dict(states, agent='hiql'), t)),
        ('states', "OGBench's HIQL", 50, lambda t: guarded(measure_ogbench, states, args.ogbench, t)),
        ('states', 'ota.py --agent ota', 40, lambda t: in_child(dict(states, agent='ota'), t)),
        ('states', seeds, 45, lambda t: in_child(dict(states, agent='ota', seeds=sizes['seeds']), t)),
        ('pixels', 'ota.py --agent ota', 55, lambda t: in_child(dict(pixels, agent='ota'), t)),
        ('pixels', HOST, 55, lambda t: in_child(dict(pixels, agent='ota', dataset_on='host'), t)),
        ('pixels', 'ota.py --agent hiql', 45, lambda t: in_child(dict(pixels, agent='hiql'), t)),
        ('pixels', "OGBench's HIQL", 70, lambda t: guarded(measure_ogbench, pixels, args.ogbench, t)),
        ('evaluation', None, 35, lambda t: in_child(evaluation, t)),
        ('learning', None, 60, None),
    ]
    plan = [entry for entry in plan if args.ogbench or 'OGBench' not in (entry[1] or '')]
    for i, (part, label, share, measurement) in enumerate(plan[:-1]):
        seconds = left() * share / sum(entry[2] for entry in plan[i:])  # the parts still to come share what is left
        print(f'[{time.time() - start:4.0f} s] {part}: {label or ""} (at most {seconds:.0f} s)', flush=True)
        result = measurement(seconds) if seconds >= 10 else dict(error=f'skipped: {seconds:.0f} s were left for it')
        print('   ', json.dumps(result), flush=True)
        results[part] = result if label is None else dict(results[part], **{label: result})
        write_report(args.out, dict(results, wall_s=time.time() - start))
    rate = results['states'].get('ota.py --agent ota', {}).get('steps_per_s') or 0
    steps = sizes['learn'][0] if args.tiny else int(np.clip(rate * (left() - 60) * 0.7 // 1000 * 1000, *sizes['learn']))
    print(f'[{time.time() - start:4.0f} s] learning check: {steps} steps (at most {left():.0f} s)', flush=True)
    results['learning'] = guarded(learning_check, args, steps, left(), sizes)
    write_report(args.out, dict(results, wall_s=time.time() - start))


def guarded(function, *args):
    try:
        return function(*args)
    except Exception as e:  # a comparison that fails must not cost the rest of the check
        return dict(error=f'{type(e).__name__}: {e}'[:300])


# ------------------------------------------------------------------------------------------------ the report

HOST = 'ota.py --agent ota --dataset_on host'
GOALS = [
    ('states', 'ota.py --agent hiql', "OGBench's HIQL", 3, "ours (--agent hiql) / OGBench's HIQL, states"),
    ('states', 'ota.py --agent ota', "OGBench's HIQL", 3, "ours (OTA) / OGBench's HIQL, states"),
    ('pixels', 'ota.py --agent hiql', "OGBench's HIQL", 5, "ours (--agent hiql) / OGBench's HIQL, visual-cube"),
    ('pixels', 'ota.py --agent ota', "OGBench's HIQL", 5, "ours (OTA) / OGBench's HIQL, visual-cube"),
]


def fmt(x, digits=1):
    return 'n/a' if x is None else f'{x:.{digits}f}' if isinstance(x, float) else str(x)


def write_report(out, results):
    """gpu_check.json (every figure) and gpu_check.md (the tables, the ratios against the issue's goals)."""
    ratios = []
    for part, ours, theirs, goal, label in GOALS:
        a, b = (results[part].get(name, {}).get('seed_steps_per_s') for name in (ours, theirs))
        ratios.append(dict(ratio=label, value=a / b if a and b else None, goal=goal))
    seeds = [k for k in results['states'] if '--seeds' in k]  # the vmapped seeds' label
    one, many = results['states'].get('ota.py --agent ota', {}), results['states'].get(seeds[0], {}) if seeds else {}
    if one.get('seed_steps_per_s') and many.get('seed_steps_per_s'):
        ratios.append(
            dict(
                ratio=f'{seeds[0]} aggregate / one seed',
                goal=4,
                value=many['seed_steps_per_s'] / one['seed_steps_per_s'],
            )
        )
    on_device, on_host = (results['pixels'].get(name, {}).get('steps_per_s') for name in ('ota.py --agent ota', HOST))
    if on_device and on_host:
        ratios.append(dict(ratio='pixels, OTA: --dataset_on host / device', goal=None, value=on_host / on_device))
    results['ratios'] = ratios
    with open(os.path.join(out, 'gpu_check.json'), 'w') as f:
        json.dump(results, f, indent=2)
    device = next(
        (r['device'] for part in ('states', 'pixels') for r in results[part].values() if 'device' in r), 'unknown'
    )
    lines = [
        f'# GPU check{" (CPU mode, tiny sizes)" if results["tiny"] else ""}',
        '',
        f'Device: {device}; {os.cpu_count()} CPUs; wall time {results["wall_s"]:.0f} s of a '
        f'{results["budget_s"]:.0f} s budget.',
        '',
    ]
    for part, title in (('states', f'Training, {STATES}'), ('pixels', f'Training, {PIXELS} (pixels)')):
        lines += [
            f'## {title}',
            '',
            '| program | steps/s | seed-steps/s | compile s | peak device MiB | XLA memory MiB | dataset rows | note |',
            '| --- | --- | --- | --- | --- | --- | --- | --- |',
        ]
        for label, r in results[part].items():
            lines.append(
                f'| {label} | {fmt(r.get("steps_per_s"))} | {fmt(r.get("seed_steps_per_s"))} | '
                f'{fmt(r.get("compile_s"))} | {fmt(r.get("peak_mib"), 0)} | {fmt(r.get("xla_memory_mib"), 0)}'
                f' | {r.get("rows", "")} | {r.get("error", "")} |'
            )
        lines += [
            '',
            "Peak device memory is the comparable column. XLA's figure counts, for ota.py, the dataset on "
            "the device and the step's outputs; OGBench's dataset stays on the host. Compile seconds: ota.py's "
            "lowering and compilation; OGBench's first update, one step included.",
            '',
        ]
    e = results['evaluation'] or {}
    lines += [
        '## Evaluation',
        '',
        f'{e.get("episodes")} episodes of {STATES} in lockstep over {e.get("workers")} '
        f'worker(s): {fmt(e.get("lockstep_env_steps_per_s"), 0)} env steps/s ({e.get("env_steps")} steps in '
        f'{fmt(e.get("lockstep_s"))} s); one episode at a time: {fmt(e.get("one_at_a_time_env_steps_per_s"), 0)}'
        f' env steps/s. {e.get("error", "")}',
        '',
        '## Ratios',
        '',
        '| ratio | value | goal |',
        '| --- | --- | --- |',
    ]
    lines += [
        f'| {r["ratio"]} | {fmt(r["value"], 2)} | {"at least %dx" % r["goal"] if r["goal"] else "a cost, measured"} |'
        for r in ratios
    ]
    learn = dict(dict(command='not run', exit_code=None, wall_s=0.0), **results['learning'])
    rows = learn.get('train', [])
    lines += [
        '',
        '## Learning check',
        '',
        f'`{learn["command"]}`: exit {learn["exit_code"]} after '
        f'{learn["wall_s"]:.0f} s, {fmt(learn.get("steps_per_s"))} steps/s, '
        f'success {fmt(learn.get("success"), 3)} {learn.get("success_per_task") or ""} {learn.get("error", "")}',
        '',
        '| step | total loss | value loss | option value loss | high adv |',
        '| --- | --- | --- | --- | --- |',
    ]
    lines += [
        f'| {r["step"]:.0f} | {r["total_loss"]:.4f} | {r["value_loss"]:.4f} | {r["option_value_loss"]:.4f} | '
        f'{r["high_adv"]:.4f} |'
        for r in rows
    ]
    with open(os.path.join(out, 'gpu_check.md'), 'w') as f:
        f.write('\n'.join(lines) + '\n')
    return '\n'.join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest='command', required=True)
    ready = commands.add_parser(
        'prepare',
        help='on a machine with internet: write the bundle, print the two commands for the GPU node',
        description='Write the bundle (the wheels that a bare '
        "JAX image lacks, the data, OGBench's impls/ when given), then print its size and "
        'the two commands to run on the GPU node.',
    )
    ready.add_argument('--dataset_dir', required=True, help=f'a folder with {STATES}-v0.npz')
    ready.add_argument('--ogbench', help="OGBench's impls/ folder, to time its HIQL beside ours (default: none)")
    ready.add_argument(
        '--bundle',
        default='.gpu',
        help='the bundle folder; a relative path is taken from the '
        'repository root (default: %(default)s, which .git/info/exclude ignores)',
    )
    ready.add_argument(
        '--python_version',
        default='3.12',
        help="the GPU node's python3 version, for the wheels (x86_64 Linux builds; default: %(default)s)",
    )
    ready.add_argument(
        '--visual_episodes',
        type=int,
        default=4,
        help=f'episodes of the tiny {PIXELS} dataset rendered here (default: %(default)s)',
    )
    ready.add_argument('--visual_steps', type=int, default=100, help='steps per episode (default: %(default)s)')
    run = commands.add_parser(
        'check',
        help='on the GPU node: the measurements and the report',
        description='The measurements and the report (gpu_check.md, gpu_check.json).',
    )
    run.add_argument('--data', required=True, help=f'a folder with {STATES}-v0.npz and {PIXELS}-v0.npz')
    run.add_argument('--out', required=True, help='where gpu_check.md and gpu_check.json go')
    run.add_argument('--work', help='scratch folder of the learning check (default: OUT/work)')
    run.add_argument('--ogbench', help="OGBench's impls/ folder: time its HIQL too (default: none)")
    run.add_argument('--budget', type=float, default=440, help='seconds for the whole check (default: %(default)s)')
    run.add_argument('--tiny', action='store_true', help='tiny sizes, for a CPU (the tests)')
    one = commands.add_parser('measure', help='one measurement, in this process (check calls it)')
    one.add_argument('spec')
    args = parser.parse_args()
    if args.command == 'measure':
        print(json.dumps(measure(json.loads(args.spec))))
    elif args.command == 'prepare':
        prepare(args)
    else:
        check(args)
        print(open(os.path.join(args.out, 'gpu_check.md')).read())


if __name__ == '__main__':
    main()
