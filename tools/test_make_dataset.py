"""Tests of tools/make_dataset.py."""

import glob
import json
import os
import re
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest

import ota
from conftest import (
    HERE,
    assert_trained_finite,
    damage_npz,
    files_and_times,
    fresh_expert,
    make_cfg,
    make_dataset,
    slow,
    wait_for_lock,
)

pytestmark = pytest.mark.filterwarnings('ignore:.*precision lowered by casting to float32')  # gymnasium's, on pixels


@slow
def test_made_datasets_are_deterministic_in_any_split_and_a_stop_loses_nothing(tmp_path, monkeypatch, capsys):
    from tools import make_dataset as tool

    args = ['cube-double-noisy', '--episodes', '3', '--max_episode_steps', '15']
    sums = {}
    for name, extra in (('one', ['--workers', '1']), ('two', ['--workers', '2']), ('seed1', ['--seed', '1'])):
        tool.main([*args, *extra, '--dataset_dir', str(tmp_path / name)])
        sums[name] = tool.sha256(tmp_path / name / 'cube-double-noisy-v0.npz')
    assert sums['one'] == sums['two'] != sums['seed1']

    args = ['pointmaze-medium-stitch', '--episodes', '5', '--max_episode_steps', '30']
    tool.main([*args, '--dataset_dir', str(tmp_path / 'whole')])
    episode, calls = tool.pointmaze_episode, []

    def stopped_after_two(*a):  # a SIGINT during the third episode
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)
        return episode(*a)

    monkeypatch.setattr(tool, 'pointmaze_episode', stopped_after_two)
    monkeypatch.setattr(tool, 'SAVE_SECONDS', 0)
    stopped = tmp_path / 'stopped'
    with pytest.raises(SystemExit) as stop:
        tool.main([*args, '--dataset_dir', str(stopped)])
    assert stop.value.code == 130 and os.listdir(stopped) == ['pointmaze-medium-stitch-v0.partial']
    assert 'the same command goes on from them' in capsys.readouterr().err
    monkeypatch.setattr(tool, 'pointmaze_episode', episode)
    with pytest.raises(SystemExit) as refused:  # kept episodes of other settings are not mixed in
        tool.main([*args[:-1], '31', '--dataset_dir', str(stopped)])
    assert refused.value.code == 2 and 'holds episodes made with other settings' in capsys.readouterr().err
    tool.main([*args, '--dataset_dir', str(stopped)])
    assert 'going on from the 3 episodes kept' in capsys.readouterr().out
    for name in ('pointmaze-medium-stitch-v0.npz', 'pointmaze-medium-stitch-v0-val.npz'):
        assert tool.sha256(stopped / name) == tool.sha256(tmp_path / 'whole' / name)
    assert sorted(os.listdir(stopped)) == sorted(
        ['pointmaze-medium-stitch-v0-val.npz', 'pointmaze-medium-stitch-v0.npz', 'pointmaze-medium-stitch-v0.made.json']
    )


def test_kept_episodes_split_into_train_and_validation_across_chunks(tmp_path):
    from tools import make_dataset as tool

    store = tool.Episodes(str(tmp_path / 'kept'), dict(task='t'), force=False)
    for episode, length in enumerate([3, 2, 4, 6, 2]):  # chunks: episodes 0-1, 2-3 and 4 (final=True saves)
        rows = np.arange(length) + 10 * episode
        store.add(
            dict(observations=rows[:, None].astype(np.float32), terminals=rows == rows[-1]),
            episode,
            episode + 1,
            final=episode in (1, 3, 4),
        )
    assert len(store.chunks) == 3 and store.done() == (5, None)
    train, val, reached = store.split(3)  # the cut falls inside the second chunk
    assert train['observations'][:, 0].tolist() == [0, 1, 2, 10, 11, 20, 21, 22, 23]
    assert val['observations'][:, 0].tolist() == [30, 31, 32, 33, 34, 35, 40, 41]
    assert val['terminals'].tolist() == [False] * 5 + [True, False, True]
    assert reached == [0, 1, 2, 3, 4]
    again = tool.Episodes(str(tmp_path / 'kept'), dict(task='t'), force=False)  # what a resumed run finds
    assert again.done() == (5, None) and again.split(3)[1]['observations'].tolist() == val['observations'].tolist()


def test_scenes_health_check_on_hand_made_cube_positions():
    from tools import make_dataset as tool

    qpos = np.zeros((3, 20))
    qpos[:, 14:17] = [0.4, 0.0, 0.02]  # the cube's x, y, z (scene's qpos[14:17])
    assert tool.healthy(qpos)
    for y, z, healthy in (
        (0.29, 0.02, False),
        (-0.35, 0.07, True),
        (-0.35, 0.02, False),
        (-0.35, 0.09, False),
        (-0.29, 0.02, True),
    ):
        moved = qpos.copy()
        moved[1, 15:17] = y, z
        assert tool.healthy(moved) == healthy, (y, z)


def bfs(maze, source):
    """Breadth-first distances in cells from source to every free cell, written out here."""
    distance, queue = {source: 0}, [source]
    for i, j in queue:
        for near in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            if maze[near] == 0 and near not in distance:
                distance[near] = distance[(i, j)] + 1
                queue.append(near)
    return distance


def test_pointmaze_oracle_points_along_a_shortest_path_of_cells():
    from tools import make_dataset as tool

    env = ota.make_env('pointmaze-medium-navigate')
    maze, unit = env.unwrapped.maze_map, env.unwrapped._maze_unit
    cells, vertices = tool.maze_cells(maze)
    goal = cells[-1]
    distance = bfs(maze, goal)
    assert len(distance) == len(cells) and set(vertices) < set(cells)
    assert all(maze[i - 1, j] + maze[i + 1, j] != 0 or maze[i, j - 1] + maze[i, j + 1] != 2 for i, j in vertices)
    for cell in cells:
        if cell == goal:
            continue
        env.reset(seed=0, options=dict(task_info=dict(init_ij=cell, goal_ij=goal)))
        direction = tool.oracle_direction(env)
        assert abs(np.linalg.norm(direction) - 1) < 1e-5
        step = np.array(env.unwrapped.get_xy()) + direction * unit * 0.6  # where it heads, 0.6 cells on
        ahead = env.unwrapped.xy_to_ij(step)
        assert ahead == cell or distance[tuple(ahead)] == distance[cell] - 1, (cell, ahead)
    for start in cells[::5]:  # stitch's goals: the cells 4 steps away
        near = tool.cells_at(maze, start, 4)
        assert len(set(near)) == len(near) and set(near) == {c for c, d in bfs(maze, start).items() if d == 4}


def test_the_dataset_sizes_are_ogbenchs_and_the_missing_dataset_error_times_them_from_the_rows(monkeypatch):
    """ota.py's sizes of OGBench's datasets (episodes x rows, from OGBench's data_gen_scripts/commands.sh, written
    out here) are those that make_dataset.py makes and times (its --list, and its start); the times are rows over
    rows per second, scaled by the CPUs, with a small set where it is over an hour."""
    from tools import make_dataset as tool

    commands_sh = {
        'pointmaze-medium-navigate': (1000, 1001),
        'antmaze-large-navigate': (1000, 1001),
        'pointmaze-giant-navigate': (500, 2001),
        'antmaze-giant-stitch': (5000, 201),
        'pointmaze-large-stitch': (5000, 201),
        'antmaze-medium-explore': (10000, 501),
        'cube-single-play': (1000, 1001),
        'visual-cube-double-noisy': (1000, 1001),
        'cube-triple-noisy': (3000, 1001),
        'cube-quadruple-play': (5000, 1001),
        'scene-play': (1000, 1001),
        'puzzle-4x5-noisy': (3000, 1001),
        'visual-puzzle-4x6-play': (5000, 1001),
    }
    for task, size in commands_sh.items():
        assert ota.ogbench_episodes(task)[1:] == size, task
    for task, recipe in tool.recipes().items():
        family, episodes, rows = ota.ogbench_episodes(task)
        assert (episodes, rows) == (recipe['episodes'], recipe['max_episode_steps']), task
        assert family == ('visual' if task.startswith('visual-') else recipe['family'])
    assert ota.ogbench_episodes('humanoidmaze-medium-navigate') is None
    assert tool.making_time('humanoidmaze-medium-navigate') == ''
    monkeypatch.setattr(os, 'cpu_count', lambda: 4)  # twice the rows per second of two cores
    rate = 2 * tool.MAKING_ROWS_PER_S['pointmaze']
    minutes = round((1000 + 100) * 1001 / rate / 60)
    assert tool.making_time('pointmaze-medium-navigate') == f' (about {minutes} min on 4 CPUs)'
    rate = 2 * tool.MAKING_ROWS_PER_S['manipulation']
    hours = (3000 + 300) * 1001 / rate / 3600
    text = tool.making_time('cube-triple-play')
    assert text.startswith(f' (about {hours:.2g} h on 4 CPUs; a small set of ') and hours > 1
    small = int(text.split('a small set of ')[1].split()[0])
    assert small * 1.1 * 1001 / rate <= 600 < 2.5 * small * 1.1 * 1001 / rate  # about ten minutes, rounded down
    assert f'`python tools/make_dataset.py cube-triple-play --dataset_dir data-small --episodes {small}`' in text
    assert text.endswith(
        '`python ota.py --task cube-triple-play --dataset_dir data-small --out runs/small-cube-triple-play '
        '--preset cpu --steps 2000 --eval_episodes 5`)'
    )  # a folder of its own, not OGBench's, with the run that goes with it
    visual = tool.making_time('visual-cube-double-noisy')
    assert '--max_episode_steps 101`' in visual and ' h on 4 CPUs; ' in visual
    assert '--dataset_dir data-small --out runs/small-visual-cube-double-noisy --steps 20 --batch_size 8' in visual
    commands = re.findall(r'`([^`]+)`', visual)
    assert len(commands) == 2 and '--episodes 2 ' in commands[0]  # the same small pixel run on any machine
    for page in ('README.md', os.path.join('docs', 'running.md')):
        text = open(os.path.join(HERE, page)).read()
        assert all(f'\n{command}\n' in text for command in commands), page  # each on a line of its own, as it is


def test_a_made_dataset_is_checked_on_any_cpu_by_its_rows_episodes_and_column_means(tmp_path, monkeypatch, capsys):
    """file_statistics by hand (read a row at a time, so that pieces cross episodes), then --check: a set of other
    bytes whose means agree passes, a column moved by five standard errors or a missing episode does not."""
    from tools import make_dataset as tool

    monkeypatch.setattr(ota, 'PIECE_BYTES', 8)
    monkeypatch.setattr(tool, 'STATISTICS', str(tmp_path / 'statistics.json'))
    observations = np.array([[0, 5], [2, 5], [1, 7], [3, 7], [4, 9], [6, 9]], np.float32)  # 3 episodes of 2 rows
    terminals = np.array([0, 1, 0, 1, 0, 1], bool)
    np.savez(tmp_path / 'hand.npz', observations=observations, terminals=terminals)
    made = tool.file_statistics(tmp_path / 'hand.npz')
    assert made['rows'] == 6 and made['episodes'] == 3
    listed = made['arrays']['observations']
    episode_means = np.array([[1, 5], [2, 7], [5, 9]])  # each episode's mean, by hand
    np.testing.assert_allclose(listed['mean'], [16 / 6, 7])
    np.testing.assert_allclose(listed['std'], [np.sqrt(66 / 6 - (16 / 6) ** 2), np.sqrt(8 / 3)])
    np.testing.assert_allclose(listed['standard_error'], episode_means.std(0) / np.sqrt(3))
    images = np.zeros((4, 2, 2, 3), np.uint8)
    images[..., 1] = 10
    images[2:, 0, 0, 2] = 8  # channel 2: 8 in one pixel of the second episode's two rows
    np.savez(tmp_path / 'images.npz', observations=images, terminals=np.array([0, 1, 0, 1], bool))
    pixels = tool.file_statistics(tmp_path / 'images.npz')['arrays']['observations']
    assert pixels['per'] == 'channel'
    np.testing.assert_allclose(pixels['mean'], [0, 10, 1])
    np.testing.assert_allclose(pixels['standard_error'], [0, 0, 1 / np.sqrt(2)])  # episode means 0 and 2

    def write(folder, seed, shift=0.0, episodes=30):
        rng = np.random.default_rng(seed)
        os.makedirs(folder, exist_ok=True)
        for suffix, count in (('', episodes), ('-val', 3)):
            rows = count * 4
            obs = rng.normal(size=(rows, 2)).astype(np.float32) + np.float32(shift) * np.array([0, 1], np.float32)
            arrays = dict(
                observations=obs,
                actions=rng.uniform(-1, 1, (rows, 2)).astype(np.float32),
                terminals=np.tile([0, 0, 0, 1], count).astype(bool),
            )
            np.savez(folder / f'pointmaze-medium-navigate-v0{suffix}.npz', **arrays)

    size = ['--episodes', '30', '--max_episode_steps', '4']
    write(tmp_path / 'reference', 0)
    tool.record_made('pointmaze-medium-navigate', str(tmp_path / 'reference'), 'the CPU of the doc')
    error = tool.read_statistics()['pointmaze-medium-navigate']['files']['train']['arrays']['observations']
    for seed, (folder, shift, episodes, agrees) in enumerate(
        (
            ('other-cpu', 0.0, 30, True),  # other bytes, the same distribution
            ('moved', 8 * np.hypot(error['standard_error'][1], error['standard_error'][1]), 30, False),
            ('short', 0.0, 29, False),
        ),
        1,
    ):
        write(tmp_path / folder, seed, shift, episodes)
        with pytest.raises(SystemExit) as stop:
            tool.main(['pointmaze-medium-navigate', '--check', *size, '--dataset_dir', str(tmp_path / folder)])
        out = capsys.readouterr().out
        assert stop.value.code == (0 if agrees else 1), (folder, out)
        assert 'other bytes than the doc' in out and 'made on the CPU of the doc' in out
        for split, suffix in (('train', ''), ('val', '-val')):  # the file's own sum first, then the doc's, each named
            path = tmp_path / folder / f'pointmaze-medium-navigate-v0{suffix}.npz'
            doc = tool.read_statistics()['pointmaze-medium-navigate']['files'][split]['sha256']
            assert (
                f"{path}: sha256 {tool.sha256(path)[:16]}..., other bytes than the doc's {doc[:16]}... (bytes differ "
                'across CPUs)\n'
            ) in out, out
        assert out.strip().endswith(
            'checks agree with the recipe and the doc' if agrees else 'DIFFER from the recipe and the doc'
        )
        if folder == 'moved':
            assert 'DIFF observations: 2 column means within' in out and 'DIFF actions' not in out
        if folder == 'short':
            assert 'DIFF rows 116 (the recipe: 120)' in out and 'DIFF episodes 29 (the recipe: 30)' in out


@pytest.mark.parametrize(
    'args, message',
    [
        (['pointmaze-medum-navigate'], 'did you mean pointmaze-medium-navigate'),
        (['humanoidmaze-medium-navigate'], '40M SAC steps'),
        (['antsoccer-arena-navigate'], "download_datasets(['antsoccer-arena-navigate-v0'])"),
        (['cube-double-noisy', '--episodes', '0'], '--episodes must be at least 1'),
        (['pointmaze-medium-navigate', '--max_episode_steps', '1'], '--max_episode_steps must be at least 2'),
        (['pointmaze-medium-navigate', '--dataset_dir', '{file}/data'], 'cannot be written'),
        (['pointmaze-medium-navigate'], 'exists; give --force to make it again'),
        (['pointmaze-medium-navigate', '--check'], 'pointmaze-medium-navigate-v0.npz is not there: make it first'),
        (['pointmaze-medium-navigate', '--check', '--dataset_dir', '{damaged}'], 'is not an OGBench dataset'),
        (['pointmaze-medium-navigate', '--record', 'CPU', '--episodes', '5'], "a reference of OGBench's size"),
    ],
)
def test_make_dataset_refusals_are_one_line(tmp_path, capsys, args, message):
    from tools import make_dataset as tool

    open(tmp_path / 'file', 'w').close()
    open(tmp_path / 'pointmaze-medium-navigate-v0-val.npz', 'w').close()
    damaged = tmp_path / 'file.damaged'  # both files there, neither an archive
    os.makedirs(damaged)
    for suffix in ('', '-val'):
        open(damaged / f'pointmaze-medium-navigate-v0{suffix}.npz', 'w').close()
    args = [a.replace('{file}', str(tmp_path / 'file')).replace('{damaged}', str(damaged)) for a in args]
    with pytest.raises(SystemExit) as stop:
        tool.main(args + ([] if '--dataset_dir' in args else ['--dataset_dir', str(tmp_path)]))
    err = capsys.readouterr().err
    assert stop.value.code == 2 and message in err and err.count('\n') == 1, err
    assert sorted(os.listdir(tmp_path)) == ['file', 'file.damaged', 'pointmaze-medium-navigate-v0-val.npz']


@slow
@pytest.mark.parametrize('kind', ['navigate', 'stitch', 'explore'])
def test_antmaze_datasets_follow_the_recipe_with_a_fresh_expert(tmp_path, monkeypatch, capsys, kind):
    from tools import make_dataset as tool

    expert, seen = fresh_expert(tmp_path / 'expert.npz'), []
    real = tool.expert_actor

    def recorded(path):
        act, digest = real(path)
        return (lambda obs: seen.append((np.asarray(obs), np.asarray(act(obs)))) or seen[-1][1]), digest

    monkeypatch.setattr(tool, 'expert_actor', recorded)
    task = f'antmaze-medium-{kind}'
    make_dataset(
        task, '--episodes', '2', '--max_episode_steps', '30', '--expert', expert, '--dataset_dir', str(tmp_path / 'one')
    )
    files = [np.load(tmp_path / 'one' / f'{task}-v0{suffix}.npz') for suffix in ('', '-val')]
    assert files[0].files == ['observations', 'actions', 'terminals', 'qpos', 'qvel']
    assert [f['observations'].shape for f in files] == [(60, 29), (30, 29)] and files[1]['qpos'].shape == (30, 15)
    assert np.nonzero(files[0]['terminals'])[0].tolist() == [29, 59]
    inputs, outputs = (np.stack(x) for x in zip(*seen))  # (step, LOCKSTEP episodes, ...)
    assert inputs.shape == (30, tool.LOCKSTEP, 29) and not inputs[:, 3:].any()  # three episodes, the rest idle
    for episode, (rows, cut) in enumerate(((0, 0), (0, 30), (1, 0))):
        observations, actions = (files[rows][k][cut : cut + 30] for k in ('observations', 'actions'))
        np.testing.assert_allclose(inputs[:, episode, :27], observations[:, 2:], atol=1e-6)  # the state, no x-y
        np.testing.assert_allclose(np.linalg.norm(inputs[:, episode, 27:], axis=-1), 1, atol=1e-5)
        noise = actions - outputs[:, episode]
        inside = np.abs(actions) < 1
        if kind == 'explore':  # a random direction held for 10 steps
            directions = inputs[:, episode, 27:]
            assert (directions[:10] == directions[0]).all() and (directions[10] != directions[9]).all()
            assert (~inside).mean() > 0.2  # N(0, 1) noise is often clipped
        else:
            assert 0.15 < noise[inside].std() < 0.25 and inside.mean() > 0.9  # N(0, 0.2^2)
    cfg = make_cfg(task=task, dataset_dir=str(tmp_path / 'one'))
    assert ota.load_dataset(cfg)['observations'].shape == (60, 29)
    out = capsys.readouterr().out
    assert f'the expert is {expert} (sha256 {tool.sha256(expert)})' in out and 'goals reached per episode' in out
    if kind == 'navigate':  # the same bytes over two workers; seed 1 differs
        monkeypatch.setattr(tool, 'expert_actor', real)
        for name, extra in (('two', ['--workers', '2']), ('seed1', ['--seed', '1'])):
            make_dataset(
                task,
                '--episodes',
                '2',
                '--max_episode_steps',
                '30',
                '--expert',
                expert,
                '--dataset_dir',
                str(tmp_path / name),
                *extra,
            )
        sums = {name: tool.sha256(tmp_path / name / f'{task}-v0.npz') for name in ('one', 'two', 'seed1')}
        assert sums['one'] == sums['two'] != sums['seed1']


@slow
def test_the_expert_check_drives_from_each_evaluation_start(tmp_path, monkeypatch, capsys):
    from tools import make_dataset as tool

    expert, starts = fresh_expert(tmp_path / 'expert.npz'), []
    real = tool.drive
    monkeypatch.setattr(tool, 'drive', lambda pool, act, part: starts.extend(part) or real(pool, act, part))
    make_dataset('antmaze-medium-stitch', '--check_expert', '2', '--expert', expert)
    assert [s[2:] for s in starts if s] == [(g * 1000 + i, g) for g in range(1, 6) for i in range(2)]
    assert all(s[0]['noise'] == 0 for s in starts if s) and len(starts) == tool.LOCKSTEP
    out = capsys.readouterr().out
    assert 'antmaze-medium-stitch: expert' in out and out.count('success 0%') == 5 and 'mean: 0%' in out
    with pytest.raises(SystemExit) as stop:
        make_dataset('pointmaze-medium-navigate', '--check_expert', '2')
    assert stop.value.code == 2 and '--check_expert takes an AntMaze task' in capsys.readouterr().err


@pytest.mark.parametrize(
    'case, message',
    [
        ('missing', 'does not exist; train one with python tools/train_expert.py'),
        ('foreign', 'is not an ant expert of tools/train_expert.py'),
        ('humanoid', 'was trained on online-humanoid-xy-v0, not online-ant-xy-v0'),
        ('shapes', 'is not of the ant'),
    ],
)
def test_a_missing_or_foreign_expert_is_refused_in_one_line(tmp_path, capsys, case, message):
    from tools import make_dataset as tool
    from tools import train_expert as te

    path = str(tmp_path / 'expert.npz')
    if case == 'foreign':
        np.savez(path, config=np.zeros(3, np.uint8), w=np.zeros((2, 2)))  # e.g. a checkpoint of ota.py
    elif case == 'humanoid':
        fresh_expert(path, env='online-humanoid-xy-v0')
    elif case == 'shapes':
        s = te.Settings()
        te.save(path, te.flat(te.init_params(jax.random.PRNGKey(1), s, 31, 8)['actor'], 'actor'), s)
    with pytest.raises(SystemExit) as stop:
        tool.main(['antmaze-medium-navigate', '--expert', path, '--dataset_dir', str(tmp_path / 'data')])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and message in err and err.count('\n') == 1, err
    assert os.listdir(tmp_path) == (['expert.npz'] if case != 'missing' else [])  # no --dataset_dir made


def test_a_refused_make_dataset_removes_the_folders_it_made(tmp_path, monkeypatch, capsys):
    """A refusal after --dataset_dir is made (here: no renderer) leaves no folder of its own, nor one above it."""
    from tools import make_dataset as tool

    def no_renderer(task, steps, kwargs):
        raise ota.UserError(f'{task} renders its observations with MuJoCo off screen, which failed here')

    monkeypatch.setattr(tool, 'renderer_check', no_renderer)
    with pytest.raises(SystemExit) as stop:
        tool.main(['visual-cube-double-noisy', '--episodes', '1', '--dataset_dir', str(tmp_path / 'a' / 'data')])
    assert stop.value.code == 2 and 'renders its observations' in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


@slow
def test_a_second_make_dataset_of_the_same_dataset_and_folder_is_refused_and_writes_nothing(tmp_path):
    from tools import make_dataset as tool

    task, folder = 'pointmaze-medium-navigate', tmp_path / 'data'
    command = [
        sys.executable,
        os.path.join(HERE, 'tools', 'make_dataset.py'),
        task,
        '--episodes',
        '1000',
        '--dataset_dir',
        str(folder),
    ]
    first = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_lock(first, folder / f'.{task}-v0.lock')
        before = files_and_times(folder), os.stat(folder).st_mtime_ns
        second = subprocess.run(command, capture_output=True, text=True, timeout=300)
        assert second.returncode == 2 and second.stderr.count('\n') == 1, second.stderr
        assert (
            f'make_dataset.py: error: dataset {task}-v0 in {folder} is in use by process {first.pid}' in second.stderr
        ), second.stderr
        assert (files_and_times(folder), os.stat(folder).st_mtime_ns) == before
    finally:
        first.kill()
        first.communicate()
    lock = tool.hold_dataset(str(folder), task)  # a killed holder leaves no lock behind
    tool.release_dataset(lock)
    assert not os.path.exists(folder / f'.{task}-v0.lock')


@slow
def test_make_dataset_finishes_from_a_stop_at_any_moment_without_force(tmp_path, monkeypatch, capsys):
    """A stop while the first file or the second is written, a chunk cut short by a kill, and a finished chunk left
    damaged by a machine that went down: each time the same command, without --force, ends in the bytes of a run
    that never stopped."""
    from tools import make_dataset as tool

    task = 'pointmaze-medium-stitch'
    args, names = [task, '--episodes', '5', '--max_episode_steps', '30'], [f'{task}-v0.npz', f'{task}-v0-val.npz']
    tool.main([*args, '--dataset_dir', str(tmp_path / 'whole')])
    sums = [tool.sha256(tmp_path / 'whole' / name) for name in names]
    savez_compressed = np.savez_compressed
    for files in (1, 2):  # a SIGINT while file 1, or file 2, is written
        calls = []

        def stopped_while_writing(*a, calls=calls, files=files, **kw):
            calls.append(1)
            savez_compressed(*a, **kw)
            if len(calls) == files:
                os.kill(os.getpid(), signal.SIGINT)

        monkeypatch.setattr(np, 'savez_compressed', stopped_while_writing)
        folder = tmp_path / f'stopped{files}'
        with pytest.raises(SystemExit) as stop:
            tool.main([*args, '--dataset_dir', str(folder)])
        assert stop.value.code == 130 and sorted(os.listdir(folder)) == sorted([*names[:files], f'{task}-v0.partial'])
        assert 'the same command goes on from them' in capsys.readouterr().err
        monkeypatch.undo()
        if files == 1:  # and a kill while the second was written
            open(folder / f'{names[1]}.writing', 'wb').write(b'PK\x03\x04 cut short')
        tool.main([*args, '--dataset_dir', str(folder)])
        out = capsys.readouterr().out
        assert 'going on from the 6 episodes kept' in out and (f'writing {folder / names[1]}' in out) == (files == 1)
        assert [tool.sha256(folder / name) for name in names] == sums
        assert sorted(os.listdir(folder)) == sorted([*names, f'{task}-v0.made.json'])

    episode, calls = tool.pointmaze_episode, []

    def stopped_in_the_fourth(*a):
        calls.append(1)
        if len(calls) == 4:
            os.kill(os.getpid(), signal.SIGINT)
        return episode(*a)

    monkeypatch.setattr(tool, 'pointmaze_episode', stopped_in_the_fourth)
    monkeypatch.setattr(tool, 'SAVE_SECONDS', 0)  # a chunk per episode
    folder = tmp_path / 'damaged'
    with pytest.raises(SystemExit):
        tool.main([*args, '--dataset_dir', str(folder)])
    monkeypatch.undo()
    kept = folder / f'{task}-v0.partial'
    assert sorted(n for n in os.listdir(kept) if n.endswith('.npz')) == [f'000000{i}.npz' for i in (1, 2, 3, 4)]
    content = open(kept / '0000004.npz', 'rb').read()
    open(kept / '.0000005.npz', 'wb').write(content[: len(content) // 3])  # a second Ctrl-C while it was written
    open(kept / '0000004.npz', 'wb').write(content[: len(content) // 2])  # renamed, but never on the disk whole
    capsys.readouterr()
    tool.main([*args, '--dataset_dir', str(folder)])
    captured = capsys.readouterr()
    warnings = [line for line in captured.err.splitlines() if line.startswith('make_dataset.py: warning: ')]
    assert len(warnings) == 2 and '.0000005.npz, a chunk whose writing was cut short' in warnings[0], warnings
    assert 'dropped' in warnings[1] and '0000004.npz (BadZipFile' in warnings[1], warnings
    assert 'going on from the 3 episodes kept' in captured.out
    assert [tool.sha256(folder / name) for name in names] == sums
    assert sorted(os.listdir(folder)) == sorted([*names, f'{task}-v0.made.json'])


@pytest.mark.parametrize('removed', [0, 1, 2, 'all'])
def test_make_dataset_stopped_in_its_last_clean_up_finishes_with_the_same_command(
    tmp_path, monkeypatch, capsys, removed
):
    """A kill after both files are whole, while the kept episodes are removed (none yet, settings.json, settings.json
    and a chunk, all but the empty folder): the same command, without --force, sees the made record, finishes the
    clean-up and changes no byte of the files. Other settings are still refused."""
    from tools import make_dataset as tool

    task = 'pointmaze-medium-stitch'
    args, names = [task, '--episodes', '3', '--max_episode_steps', '20'], [f'{task}-v0.npz', f'{task}-v0-val.npz']
    monkeypatch.setattr(tool, 'SAVE_SECONDS', 0)  # a chunk per episode
    remove_kept = tool.remove_kept

    def killed_while_removing(folder, force=False):
        if not os.path.exists(folder.replace('.partial', '.made.json')):  # not yet the last clean-up
            return remove_kept(folder, force)
        names = ['settings.json'] + sorted(n for n in os.listdir(folder) if n != 'settings.json')
        for name in names[: len(names) if removed == 'all' else removed]:
            os.remove(os.path.join(folder, name))
        raise SystemExit(137)

    monkeypatch.setattr(tool, 'remove_kept', killed_while_removing)
    folder = tmp_path / 'data'
    with pytest.raises(SystemExit):
        tool.main([*args, '--dataset_dir', str(folder)])
    monkeypatch.setattr(tool, 'remove_kept', remove_kept)
    kept = folder / f'{task}-v0.partial'
    assert os.path.isdir(kept) and (os.listdir(kept) == []) == (removed == 'all')
    sums = [tool.sha256(folder / name) for name in names]
    open(folder / f'{names[0]}.writing', 'wb').write(b'PK\x03\x04 a kill in an earlier write')  # stale, removed
    capsys.readouterr()
    tool.main([*args, '--dataset_dir', str(folder)])
    assert 'are made with these settings' in capsys.readouterr().out
    assert [tool.sha256(folder / name) for name in names] == sums
    assert sorted(os.listdir(folder)) == sorted([*names, f'{task}-v0.made.json'])
    with pytest.raises(SystemExit) as refused:
        tool.main([*args, '--seed', '1', '--dataset_dir', str(folder)])
    assert refused.value.code == 2 and f'{task}-v0.npz exists; give --force' in capsys.readouterr().err


def test_a_full_disk_while_episodes_are_kept_is_one_line_and_leaves_no_partial_chunk(tmp_path, monkeypatch, capsys):
    from tools import make_dataset as tool

    task = 'pointmaze-medium-stitch'
    args = [task, '--episodes', '3', '--max_episode_steps', '20', '--dataset_dir', str(tmp_path)]
    monkeypatch.setattr(tool, 'SAVE_SECONDS', 0)  # a chunk per episode
    savez, calls = np.savez, []

    def full_at_the_third(f, **arrays):
        calls.append(1)
        if len(calls) == 3:
            f.write(b'PK part of a chunk')
            raise OSError(28, 'No space left on device')
        savez(f, **arrays)

    monkeypatch.setattr(np, 'savez', full_at_the_third)
    with pytest.raises(SystemExit) as refused:
        tool.main(args)
    err = capsys.readouterr().err
    kept = tmp_path / f'{task}-v0.partial'
    assert refused.value.code == 2 and err.count('\n') == 1, err
    assert f'cannot keep episodes 2 to 2 in {kept} (No space left on device); the episodes kept before stay' in err
    assert sorted(os.listdir(kept)) == ['0000001.npz', '0000002.npz', 'settings.json']
    monkeypatch.setattr(np, 'savez', savez)
    tool.main(args)
    assert 'going on from the 2 episodes kept' in capsys.readouterr().out


@pytest.mark.parametrize('name', ['settings.json', 'written.json', 'pointmaze-medium-stitch-v0.made.json'])
def test_a_full_disk_while_a_json_file_is_written_is_one_line_and_the_same_command_finishes(
    tmp_path, monkeypatch, capsys, name
):
    """Each small JSON file (the kept episodes' settings.json and written.json, the made record) is written whole:
    a full disk there is one line, leaves no partial file, and the same command then finishes to the same bytes."""
    from tools import make_dataset as tool

    args = ['pointmaze-medium-stitch', '--episodes', '2', '--max_episode_steps', '10']
    tool.main([*args, '--dataset_dir', str(tmp_path / 'whole')])
    capsys.readouterr()
    dump = json.dump

    def full(content, f, **kwargs):
        if f.name.endswith(f'{os.sep}{name}.tmp'):
            f.write('{"part')
            raise OSError(28, 'No space left on device')
        dump(content, f, **kwargs)

    monkeypatch.setattr(json, 'dump', full)
    folder = tmp_path / 'full'
    with pytest.raises(SystemExit) as refused:
        tool.main([*args, '--dataset_dir', str(folder)])
    err = capsys.readouterr().err
    assert refused.value.code == 2 and err.count('\n') == 1, err
    assert f'{name} (No space left on device); the files written before stay whole' in err, err
    assert not [path for path in glob.glob(str(folder / '**'), recursive=True) if path.endswith('.tmp')]
    monkeypatch.setattr(json, 'dump', dump)
    tool.main([*args, '--dataset_dir', str(folder)])
    for suffix in ('', '-val'):
        made = f'pointmaze-medium-stitch-v0{suffix}.npz'
        assert open(folder / made, 'rb').read() == open(tmp_path / 'whole' / made, 'rb').read()


@pytest.mark.parametrize('foreign', ['notes.txt', 'bad settings'])
def test_make_dataset_deletes_nothing_in_a_resume_folder_that_is_not_its_own(tmp_path, capsys, foreign):
    from tools import make_dataset as tool

    task = 'pointmaze-medium-stitch'
    kept = tmp_path / f'{task}-v0.partial'
    os.makedirs(kept)
    if foreign == 'notes.txt':
        open(kept / 'notes.txt', 'w').write('mine')
        message = f'{kept} holds files that this tool does not write (notes.txt); move them away, or give --force'
    else:
        open(kept / 'settings.json', 'w').write('{"task": ')
        message = f'{kept}/settings.json cannot be read (JSONDecodeError), and this tool writes it whole'
    before = {name: open(kept / name).read() for name in os.listdir(kept)}
    args = [task, '--episodes', '2', '--max_episode_steps', '20', '--dataset_dir', str(tmp_path)]
    with pytest.raises(SystemExit) as refused:
        tool.main(args)
    err = capsys.readouterr().err
    assert refused.value.code == 2 and message in err and err.count('\n') == 1, err
    assert {name: open(kept / name).read() for name in os.listdir(kept)} == before
    assert sorted(os.listdir(tmp_path)) == [f'{task}-v0.partial']
    tool.main([*args, '--force'])
    assert sorted(os.listdir(tmp_path)) == sorted([f'{task}-v0.npz', f'{task}-v0-val.npz', f'{task}-v0.made.json'])


@pytest.mark.parametrize('damage', ['unrenamed', 'truncated', 'crc'])
def test_a_resumed_run_reads_only_the_finished_whole_chunks(tmp_path, capsys, damage):
    """A whole chunk never renamed (a kill before the rename) is no chunk; a truncated or damaged finished one is
    dropped with those after it, in one line of warning, and its episodes are made again."""
    from tools import make_dataset as tool

    kept, lengths = tmp_path / 'kept', [3, 2, 4, 6, 2]
    store = tool.Episodes(str(kept), dict(task='t'), force=False)
    for episode, length in enumerate(lengths):  # chunks 0000002, 0000004 and 0000005
        rows = np.arange(length) + 10 * episode
        store.add(
            dict(observations=rows[:, None].astype(np.float32), terminals=rows == rows[-1]),
            episode,
            episode + 1,
            final=episode in (1, 3, 4),
        )
    content = open(kept / '0000004.npz', 'rb').read()
    if damage == 'unrenamed':
        open(kept / '.0000006.npz', 'wb').write(content)
        left = ['0000002.npz', '0000004.npz', '0000005.npz']
    elif damage == 'truncated':
        open(kept / '0000004.npz', 'wb').write(content[: len(content) // 2])
        left = ['0000002.npz']
    else:
        at = content.index(np.float32(31).tobytes())  # a byte of episode 3's observations
        open(kept / '0000004.npz', 'wb').write(content[:at] + bytes([content[at] ^ 1]) + content[at + 1 :])
        left = ['0000002.npz']
    again = tool.Episodes(str(kept), dict(task='t'), force=False)
    err = capsys.readouterr().err
    assert err.startswith('make_dataset.py: warning: ') and err.count('\n') == 1 and 'made again' in err, err
    assert again.chunks == left and sorted(os.listdir(kept)) == sorted([*left, 'settings.json'])
    end = int(left[-1][:7])
    assert again.done() == (end, None)
    train, val, reached = again.split(3)
    assert reached == list(range(end)) and len(train['terminals']) + len(val['terminals']) == sum(lengths[:end])


@slow
def test_a_stopped_antmaze_batch_keeps_every_episode_it_finished(tmp_path, monkeypatch, capsys):
    from tools import make_dataset as tool

    monkeypatch.setattr(tool, 'LOCKSTEP', 4)  # one batch: the 3 episodes of --episodes 2, and one idle
    task = 'antmaze-medium-navigate'
    args = [task, '--episodes', '2', '--max_episode_steps', '10', '--expert', fresh_expert(tmp_path / 'expert.npz')]
    make_dataset(*args, '--dataset_dir', str(tmp_path / 'whole'))
    drive = tool.drive

    def stopped_while_driving(*a):
        results = drive(*a)
        os.kill(os.getpid(), signal.SIGINT)
        return results

    monkeypatch.setattr(tool, 'drive', stopped_while_driving)
    with pytest.raises(SystemExit) as stop:
        make_dataset(*args, '--dataset_dir', str(tmp_path / 'stopped'))
    assert stop.value.code == 130
    monkeypatch.setattr(tool, 'drive', drive)
    capsys.readouterr()
    make_dataset(*args, '--dataset_dir', str(tmp_path / 'stopped'))
    assert 'going on from the 3 episodes kept' in capsys.readouterr().out
    for name in (f'{task}-v0.npz', f'{task}-v0-val.npz'):
        assert tool.sha256(tmp_path / 'stopped' / name) == tool.sha256(tmp_path / 'whole' / name)


@pytest.mark.parametrize(
    'case, message',
    [
        ('truncated expert', 'is damaged or is not an ant expert of tools/train_expert.py (BadZipFile: '),
        ('crc expert', "(BadZipFile: Bad CRC-32 for file 'settings.npy')"),
        ('file in the way', '-v0.partial is a file, where this tool keeps the episodes of a run in progress'),
    ],
)
def test_make_dataset_refuses_a_damaged_expert_or_a_file_in_its_way_in_one_line(tmp_path, capsys, case, message):
    from tools import make_dataset as tool

    data, expert = tmp_path / 'data', fresh_expert(tmp_path / 'expert.npz')
    os.makedirs(data)
    task = 'pointmaze-medium-navigate' if case == 'file in the way' else 'antmaze-medium-navigate'
    if case == 'file in the way':
        open(data / f'{task}-v0.partial', 'w').write('notes')
    else:
        damage_npz(expert, case.split()[0])
    before = files_and_times(data)
    with pytest.raises(SystemExit) as stop:
        tool.main([task, '--expert', expert, '--episodes', '1', '--max_episode_steps', '5', '--dataset_dir', str(data)])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and message in err and err.count('\n') == 1, err
    assert files_and_times(data) == before


def test_make_datasets_stop_messages_speak_of_its_episodes(monkeypatch, capsys):
    from tools import make_dataset as tool

    exits = []
    monkeypatch.setattr(tool.os, '_exit', exits.append)
    stop = tool.StopSignals()
    stop.handle(signal.SIGTERM, None)
    first = capsys.readouterr().err
    stop.handle(signal.SIGTERM, None)
    again = capsys.readouterr().err
    assert stop.received == 'SIGTERM' and exits == [143]
    assert 'stopping once the episodes in progress are kept' in first
    assert 'the episodes saved so far are kept' in again and 'checkpoint' not in first + again


@slow
@pytest.mark.parametrize(
    'task',
    [
        'pointmaze-teleport-navigate',
        'pointmaze-medium-stitch',
        'cube-single-play',
        'cube-double-noisy',
        'scene-play',
        'scene-noisy',
        'puzzle-3x3-noisy',
        'puzzle-4x4-play',
    ],
)
def test_each_recipe_writes_ogbench_files_that_ota_reads(tmp_path, capsys, task):
    make_dataset(task, '--episodes', '2', '--max_episode_steps', '20', '--dataset_dir', str(tmp_path))
    env = ota.make_env(task)
    qpos_dim = env.unwrapped.model.nq if task.startswith('point') else env.unwrapped._model.nq
    buttons = task.startswith(('scene', 'puzzle'))
    for suffix, episodes in (('', 2), ('-val', 1)):  # validation: episodes // 10, at least one
        raw = np.load(os.path.join(tmp_path, f'{task}-v0{suffix}.npz'))
        assert raw.files == ['observations', 'actions', 'terminals', 'qpos', 'qvel'] + ['button_states'] * buttons
        rows = 20 * episodes
        assert raw['observations'].shape == (rows, *env.observation_space.shape)
        assert raw['actions'].shape == (rows, env.action_space.shape[0]) and np.abs(raw['actions']).max() <= 1
        assert raw['qpos'].shape == (rows, qpos_dim) and raw['qvel'].shape[0] == rows
        assert {raw[k].dtype for k in ('observations', 'actions', 'qpos', 'qvel')} == {np.dtype(np.float32)}
        assert raw['terminals'].dtype == bool and np.nonzero(raw['terminals'])[0].tolist() == list(range(19, rows, 20))
        assert not buttons or raw['button_states'].dtype == np.int64
        assert len(np.unique(raw['actions'][:, 0])) > rows // 2  # noisy actions, not a constant
    cfg = make_cfg(task=task, dataset_dir=str(tmp_path))
    data = ota.load_dataset(cfg)  # ogbench's loader, as ota.py reads it
    assert data['observations'].shape[0] == 40 and data['valids'].sum() == 38
    out = capsys.readouterr().out
    assert f'{task}: 40 training rows (2 episodes of 20) and 20 validation rows' in out
    assert out.count('  ' + str(tmp_path)) == 2  # the sums of both files


@slow
def test_a_tool_made_noisy_cube_dataset_trains(tmp_path):
    """A few updates on cube-double-noisy's states (ota.py's command line trains hparams.json's tasks, which take
    the cubes as images: test_end_to_end_on_pixels trains on a tool-made visual-cube-double-noisy set)."""
    make_dataset('cube-double-noisy', '--episodes', '2', '--max_episode_steps', '30', '--dataset_dir', str(tmp_path))
    cfg = make_cfg(task='cube-double-noisy', dataset_dir=str(tmp_path), hidden=(16,), batch_size=16)
    data = ota.device_dataset(ota.load_dataset(cfg))
    obs_dim = ota.make_env('cube-double-noisy').observation_space.shape[0]
    assert data['observations'].shape == (60, obs_dim) and data['actions'].shape == (60, 5)
    carry = ota.train_chunk(ota.init_carry([cfg], (obs_dim,), 5, data), data, 3, cfg)
    assert_trained_finite(carry)
    assert int(carry.state.step[0]) == 3


@slow
def test_a_visual_task_without_a_renderer_is_refused(tmp_path):
    env = dict(os.environ, MUJOCO_GL='egl', __EGL_VENDOR_LIBRARY_FILENAMES=os.path.join(tmp_path, 'none.json'))
    result = subprocess.run(
        [
            sys.executable,
            os.path.join(HERE, 'tools', 'make_dataset.py'),
            'visual-cube-single-play',
            '--dataset_dir',
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert result.returncode == 2 and result.stderr.count('\n') == 1, result.stderr[-2000:]
    assert 'renders its observations with MuJoCo off screen (MUJOCO_GL=egl), which failed here' in result.stderr
    assert os.listdir(tmp_path) == []
