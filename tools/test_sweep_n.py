"""Tests of tools/sweep_n.py."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import ota
from conftest import HERE, files_and_times, resolve, run_tool, slow, write_run
from tools import diagnose

SHIPPED = os.path.join(HERE, 'docs', 'results-cpu', 'sweep_n', 'pointmaze-large-stitch')  # docs/analyses-cpu.md's


def test_the_sweep_table_and_figure_are_rebuilt_from_sweep_n_json_alone(tmp_path, capsys):
    """tools/sweep_n.py --from: the table (n, success, r^c) and the figure from the figures that sweep_n.json holds,
    no run folder needed: how docs/ rebuilds the shipped sweep."""
    from tools import sweep_n

    rows = [
        dict(n=n, run=f'runs/t/ota_n{n}_cpu_seed0', steps=50000, success=s, r_c=r, path_r_c=p, k=25, values=v)
        for n, s, r, p, v in (
            (1, 0.125, 0.6, 0.5, [-90.0, -80.0, -85.0, -70.0]),
            (5, 0.5, 0.9, 1.0, [-30.0, -20.0, -10.0, 0.0]),
            (20, 0.25, 0.8, 0.75, [-9.0, -8.0, -9.5, -1.0]),
        )
    ]
    sweep = dict(task='pointmaze-large-stitch', seed=0, preset='cpu', goal=2, goals=5, steps=50000, k=25, path_steps=3)
    path = os.path.join(tmp_path, 'sweep_n.json')
    json.dump(dict(sweep, runs=rows), open(path, 'w'))
    os.utime(path, ns=(10**9, 10**9))  # an old time, that a rewrite would change
    read_at = os.stat(path).st_mtime_ns
    sweep_n.main(['--from', path])  # a command that reads: the table printed, nothing written
    printed = capsys.readouterr().out
    assert os.listdir(tmp_path) == ['sweep_n.json'] and os.stat(path).st_mtime_ns == read_at
    assert printed.endswith(
        '\nnothing written: --into DIR writes sweep_n.md, sweep_n.png and a copy of sweep_n.json there\n'
    )
    sweep_n.main(['--from', path, '--into', str(tmp_path)])  # asked to write beside the file read: not over it
    table = open(os.path.join(tmp_path, 'sweep_n.md')).read()
    assert (
        table == capsys.readouterr().out.split('sweep_n.md, sweep_n.png in')[0] == printed.split('nothing written')[0]
    )
    assert '| 1 | 12.5 | 0.600 | 0.500 | `ota_n1_cpu_seed0` |' in table
    assert '| 5 | 50.0 | 0.900 | 1.000 | `ota_n5_cpu_seed0` |' in table
    assert '| 20 | 25.0 | 0.800 | 0.750 | `ota_n20_cpu_seed0` |' in table
    assert [line.split(' | ')[0] for line in table.splitlines() if line.startswith('| ') and line[2].isdigit()] == [
        '| 1',
        '| 5',
        '| 20',
    ]  # in the order of the runs
    assert "goal 2's (3 steps)" in table and 'k = 25' in table
    assert os.path.getsize(os.path.join(tmp_path, 'sweep_n.png')) > 1000
    assert os.stat(path).st_mtime_ns == read_at and json.load(open(path))['runs'] == rows  # the file read is left
    into = os.path.join(tmp_path, 'elsewhere')
    sweep_n.main(['--from', path, '--into', into])
    assert json.load(open(os.path.join(into, 'sweep_n.json'))) == json.load(open(path))  # a copy beside the table


def test_the_shipped_sweep_is_rebuilt_from_its_files(tmp_path):
    """docs/analyses-cpu.md's sweep over n: its sweep_n.md is what --from writes from the shipped sweep_n.json, and
    every run's figures there are its shipped files': n its config.json's, success and steps its summary.json's,
    r^c its diagnostics.json's mean over the goals."""
    from tools import sweep_n

    before = files_and_times(SHIPPED)
    sweep_n.main(['--from', os.path.join(SHIPPED, 'sweep_n.json')])  # the command of docs/analyses-cpu.md
    assert files_and_times(SHIPPED) == before  # docs/ read, not written
    shutil.copy(os.path.join(SHIPPED, 'sweep_n.json'), tmp_path)
    sweep_n.main(['--from', os.path.join(tmp_path, 'sweep_n.json'), '--into', str(tmp_path)])
    assert open(os.path.join(tmp_path, 'sweep_n.md')).read() == open(os.path.join(SHIPPED, 'sweep_n.md')).read()
    sweep = json.load(open(os.path.join(SHIPPED, 'sweep_n.json')))
    ns = [row['n'] for row in sweep['runs']]
    assert ns == sorted(ns) and set(ns) <= set(sweep_n.PAPER_N) and len(ns) >= 4
    for row in sweep['runs']:
        folder = os.path.join(SHIPPED, os.path.basename(row['run']))
        config = json.load(open(os.path.join(folder, 'config.json')))
        summary = json.load(open(os.path.join(folder, 'summary.json')))
        diagnostics = json.load(open(os.path.join(folder, 'diagnostics.json')))
        assert (config['agent'], config['n'], config['seed'], config['preset']) == ('ota', row['n'], 0, 'cpu')
        assert (summary['success'], summary['steps']) == (row['success'], row['steps']) == (row['success'], 50000)
        assert diagnostics['mean_r_c'] == row['r_c'] and diagnostics['checkpoint_step'] == row['steps']


@slow
def test_the_sweep_trains_a_list_of_n_with_run_all_and_measures_each_run(pointmaze_dir, tmp_path):
    """tools/sweep_n.py --train: run_all.sh --n 1,3 trains one OTA run per n (a second call skips them), then each
    run's success, r^c (diagnose.py's) and V^h_OTA along goal 1's expert path, as its checkpoint gives them."""
    runs = os.path.join(tmp_path, 'runs')
    flags = ['--dataset_dir', pointmaze_dir, '--steps', '60', '--batch_size', '16', '--hidden', '16']
    flags += ['--eval_every', '60', '--eval_episodes', '1', '--max_episode_steps', '10']
    command = [runs, '--task', 'pointmaze-medium-navigate', '--n', '1,3', '--preset', '', '--train', '--', *flags]
    first = run_tool('sweep_n.py', *command)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    assert '--n 1,3' in first.stdout and first.stdout.count('start ') == 2
    again = run_tool('sweep_n.py', *command)
    assert again.returncode == 0 and again.stdout.count('skip ') == 2 and 'start ' not in again.stdout
    written = json.load(open(os.path.join(runs, 'pointmaze-medium-navigate', 'sweep_n', 'sweep_n.json')))
    assert [row['n'] for row in written['runs']] == [1, 3] and written['steps'] == 60 and written['goal'] == 1
    env = ota.make_env('pointmaze-medium-navigate')
    observations, goal, _ = diagnose.oracle_trajectory(env, 1)
    for row in written['runs']:
        assert row['run'] == os.path.join(runs, 'pointmaze-medium-navigate', f'ota_n{row["n"]}_seed0')
        cfg = ota.read_config(row['run'])
        assert cfg.n == row['n'] and cfg.steps == 60
        assert row['success'] == json.load(open(os.path.join(row['run'], 'summary.json')))['success']
        assert row['r_c'] == json.load(open(os.path.join(row['run'], 'diagnostics.json')))['mean_r_c']
        state = diagnose.last_state(row['run'], cfg, env)
        values = diagnose.values_along(state.params['option_value'], observations, goal)
        np.testing.assert_allclose(row['values'], values, rtol=1e-6)  # V^h_OTA, not V, along the path
        assert row['path_r_c'] == float(np.mean(values[25:] > values[:-25]))
    assert written['runs'][0]['values'] != written['runs'][1]['values']  # the two n trained two values
    refused = run_tool('sweep_n.py', runs, '--task', 'pointmaze-medium-navigate', '--n', '1,2', '--preset', '')
    assert refused.returncode == 2 and 'ota_n2_seed0 does not exist: train it first' in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1


@slow
def test_a_sigterm_to_the_sweep_alone_stops_its_runs_with_their_checkpoints(pointmaze_dir, tmp_path):
    """SIGTERM to sweep_n.py --train alone (a scheduler's, or kill's): run_all.sh and its ota.py stop with it, the
    run saving its checkpoint, and no process is left training; the sweep says so in one line."""
    runs = os.path.join(tmp_path, 'runs')
    flags = ['--dataset_dir', pointmaze_dir, '--steps', '10000000', '--batch_size', '16', '--hidden', '16']
    flags += ['--log_every', '100', '--eval_episodes', '0']
    command = [runs, '--task', 'pointmaze-medium-navigate', '--n', '1,3', '--preset', '', '--train', '--', *flags]
    sweep = subprocess.Popen(
        [sys.executable, os.path.join(HERE, 'tools', 'sweep_n.py'), *command],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    run = os.path.join(runs, 'pointmaze-medium-navigate', 'ota_n1_seed0')
    deadline = time.monotonic() + 300
    while not os.path.exists(os.path.join(run, 'train.csv')) or not os.path.exists(os.path.join(run, '.lock')):
        assert sweep.poll() is None and time.monotonic() < deadline, sweep.communicate()
        time.sleep(0.2)
    time.sleep(1)  # the lock holds ota.py's PID once it has written its first row
    trainer = int(open(os.path.join(run, '.lock')).read())
    sweep.send_signal(signal.SIGTERM)
    _, err = sweep.communicate(timeout=300)
    assert sweep.returncode == 2, err
    assert err.splitlines()[-1] == (
        'sweep_n.py: error: stopped by SIGTERM, with its runs (each saved its checkpoint); --train again goes on'
    ), err
    assert not os.path.exists(f'/proc/{trainer}'), 'ota.py outlived the sweep'
    assert json.load(open(os.path.join(run, 'summary.json')))['status'] == 'stopped'
    assert os.path.exists(os.path.join(run, 'checkpoint.npz'))


@pytest.mark.parametrize(
    'flags, message',
    [
        (['--goal', '9'], '--goal 9: pointmaze-medium-navigate has 5 evaluation goals (1 to 5)'),
        (
            ['--task', 'humanoidmaze-medium-navigate'],
            'the sweep needs a PointMaze or AntMaze task (an expert path); humanoidmaze-medium-navigate',
        ),
        (['--task', 'pointmaze-medium-navigat'], "unknown task 'pointmaze-medium-navigat'; did you mean"),
        (['--preset', 'gpu'], "unknown --preset 'gpu'"),
        (['--task', 'pointmaze-medium-navigate-v0', '--goal', '6'], 'pointmaze-medium-navigate has 5 evaluation goals'),
        (['--', '--preset', 'unified'], '--preset after --: the sweep sets it for each run'),
        (['--', '--pr', 'cpu'], '--preset after --: the sweep sets it for each run'),  # as argparse reads it
        (['--', '--agent', 'hiql'], '--agent after --: the sweep sets it for each run'),
        (['--', '--stepz', '50'], 'unrecognized arguments: --stepz 50; did you mean --steps?'),
    ],
)
def test_the_sweep_refuses_a_bad_task_goal_preset_or_ota_flag_before_it_trains_anything(
    tmp_path, capsys, flags, message
):
    """Each refused in one line before run_all.sh is called: a sweep refused after six runs had trained would cost
    hours. A flag after -- that the sweep sets for each run (--preset, even abbreviated, --agent) would train runs
    that it then does not read; a task with -v0 is the task."""
    from tools import sweep_n

    runs = os.path.join(tmp_path, 'runs')
    split = flags.index('--') if '--' in flags else len(flags)
    argv = [runs, '--task', 'pointmaze-medium-navigate', *flags[:split], '--train', *flags[split:]]
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(sweep_n, 'train', lambda *args: pytest.fail('trained before the refusal'))
        with pytest.raises(SystemExit) as refused:
            sweep_n.main(argv)
    stderr = capsys.readouterr().err
    assert refused.value.code == 2 and len(stderr.strip().splitlines()) == 1 and message in stderr, stderr
    assert not os.path.exists(runs)


@pytest.mark.parametrize(
    'content, message',
    [
        ('{"task": "pointmaze-large-stitch"}', 'is not a sweep_n.json: it lacks task, seed, goal'),
        ('[1, 2]', 'is not a sweep_n.json: it lacks'),
        ('not json', 'is not JSON (Expecting value'),
        (b'\xff\xfe\x00', 'is not JSON ('),
        (
            json.dumps(
                dict(
                    task='t',
                    seed=0,
                    goal=1,
                    goals=5,
                    steps=9,
                    k=25,
                    path_steps=1,
                    runs=[dict(n=1, run='r', steps=9, success='x', r_c=0.5, path_r_c=0.5, k=25, values=[0.0, 1.0])],
                )
            ),
            'is not a sweep_n.json: ',
        ),
    ],
)
def test_from_refuses_a_file_that_is_not_a_sweep_and_writes_nothing(tmp_path, capsys, content, message):
    from tools import sweep_n

    path = os.path.join(tmp_path, 'read', 'other.json')
    os.makedirs(os.path.dirname(path))
    open(path, 'wb').write(content if isinstance(content, bytes) else content.encode())
    into = os.path.join(tmp_path, 'into')
    with pytest.raises(SystemExit) as refused:
        sweep_n.main(['--from', path, '--into', into])
    stderr = capsys.readouterr().err
    lines = stderr.strip().splitlines()
    assert refused.value.code == 2 and len(lines) == 1 and lines[0].startswith(f'sweep_n.py: error: {path} {message}')
    assert not os.path.exists(into) and os.listdir(os.path.dirname(path)) == ['other.json']  # nothing written


def earlier_sweep(folder):
    """The files of an earlier, good sweep in folder, as its bytes by name."""
    os.makedirs(folder)
    for name, content in (
        ('sweep_n.json', b'{"task": "earlier"}'),
        ('sweep_n.md', b'| n |\n'),
        ('sweep_n.png', b'PNG'),
    ):
        open(os.path.join(folder, name), 'wb').write(content)
    return {name: open(os.path.join(folder, name), 'rb').read() for name in sorted(os.listdir(folder))}


def test_runs_without_evaluation_are_refused_in_one_line_before_an_earlier_sweep_is_touched(tmp_path, capsys):
    """Runs of --eval_episodes 0 have no success (summary.json's null): each is named, in one line, before anything
    is measured, and the earlier sweep's files stay as they were."""
    from tools import sweep_n

    runs, task = os.path.join(tmp_path, 'runs'), 'pointmaze-large-stitch'
    folders = {}
    for n in (1, 2, 3):
        cfg = resolve(dict(task=task, n=n, preset='cpu'))
        folders[n] = sweep_n.run_folder(runs, task, n, 0, 'cpu')
        write_run(folders[n], cfg, 0.5)
        if n != 2:  # trained without evaluation: ota.py's summary of such a run
            summary = os.path.join(folders[n], 'summary.json')
            json.dump(dict(json.load(open(summary)), success=None), open(summary, 'w'))
    earlier = earlier_sweep(os.path.join(runs, task, 'sweep_n'))
    with pytest.raises(SystemExit) as refused:
        sweep_n.main([runs, '--task', task, '--n', '1,2,3'])
    stderr = capsys.readouterr().err
    assert refused.value.code == 2 and stderr.count('\n') == 1, stderr
    assert f'{folders[1]}, {folders[3]}: trained without evaluation (--eval_episodes 0)' in stderr, stderr
    assert folders[2] not in stderr
    folder = os.path.join(runs, task, 'sweep_n')
    assert {name: open(os.path.join(folder, name), 'rb').read() for name in sorted(os.listdir(folder))} == earlier


@pytest.mark.parametrize('failure', ['no success', 'full disk'])
def test_a_sweep_that_fails_while_it_writes_leaves_the_earlier_sweep_whole(tmp_path, monkeypatch, failure):
    """The table and the figure are made, each file into a temporary one, before any file is replaced: a figure
    that cannot be formatted, or a full disk at the last file, leaves the earlier sweep's files, and no other."""
    from tools import sweep_n

    folder = os.path.join(tmp_path, 'sweep_n')
    earlier = earlier_sweep(folder)
    row = dict(n=1, run='r', steps=9, success=0.5, r_c=0.5, path_r_c=None, k=25, values=[0.0, 1.0])
    sweep = dict(task='t', seed=0, preset='cpu', goal=1, goals=5, steps=9, k=25, path_steps=1, runs=[row])
    if failure == 'no success':
        row['success'] = None
        with pytest.raises(TypeError):
            sweep_n.write(sweep, folder)
    else:

        def full(sweep, f):
            f.write(b'part of a figure')
            raise OSError(28, 'No space left on device')

        monkeypatch.setattr(sweep_n, 'figure', full)
        with pytest.raises(ota.UserError, match='No space left on device'):
            sweep_n.write(sweep, folder)
    assert {name: open(os.path.join(folder, name), 'rb').read() for name in sorted(os.listdir(folder))} == earlier
    monkeypatch.undo()
    if failure == 'full disk':  # and a path shorter than k: its r^c is '–', not a failure
        sweep_n.write(sweep, folder)
        assert '| 1 | 50.0 | 0.500 | – | `r` |' in open(os.path.join(folder, 'sweep_n.md')).read()
        assert sorted(os.listdir(folder)) == ['sweep_n.json', 'sweep_n.md', 'sweep_n.png']
