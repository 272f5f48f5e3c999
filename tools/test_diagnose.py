"""Tests of tools/diagnose.py."""

import csv
import glob
import json
import os

import numpy as np
import pytest

import ota
from conftest import HERE, close, linear, make_cfg, np_mlp, np_phi, run_tool, slow, write_run
from tools import diagnose


def test_order_consistency_on_hand_made_values():
    rising = np.linspace(-50, 0, 40)
    assert diagnose.order_consistency(rising, 5) == 1.0 and diagnose.order_consistency(rising[::-1], 5) == 0.0
    zigzag = [0.0, 1.0, 0.0, 1.0, 0.0]
    assert diagnose.order_consistency(zigzag, 1) == 0.5  # pairs (t, t+1): up, down, up, down
    assert diagnose.order_consistency(zigzag, 2) == 0.0  # equal values are not consistent: the test is strict
    assert diagnose.order_consistency([0.0, 2.0, 1.0, 3.0], 2) == 1.0
    assert diagnose.order_consistency(rising[:5], 5) is None  # T - k + 1 = 0 pairs


def test_temporal_distance_inverts_the_optimal_value():
    for gamma in (0.99, 0.995):
        d = np.arange(0, 1000, dtype=np.float64)
        optimal = -(1 - gamma**d) / (1 - gamma)
        np.testing.assert_allclose(diagnose.temporal_distance(optimal, gamma), d, rtol=1e-6, atol=1e-9)
    assert np.isfinite(diagnose.temporal_distance(np.array([-150.0]), 0.99)).all()  # below -1/(1-gamma): floored


def test_moving_average():
    x = np.array([0.0, 3.0, 6.0, 9.0])
    np.testing.assert_array_equal(diagnose.moving_average(x, 1), x)
    np.testing.assert_allclose(diagnose.moving_average(x, 3), [1.5, 3.0, 6.0, 7.5])
    np.testing.assert_allclose(diagnose.moving_average(np.full(10, 2.0), 4), np.full(10, 2.0))


@slow
def test_oracle_trajectories_reach_their_goals():
    env = ota.make_env('pointmaze-medium-navigate')
    for task_id in range(1, 6):
        observations, goal, reached = diagnose.oracle_trajectory(env, task_id)
        limit = env.spec.max_episode_steps
        assert reached and len(observations) < limit, (task_id, len(observations))
        assert np.linalg.norm(observations[-1] - goal) < 0.2 * np.linalg.norm(observations[0] - goal)
        maze = env.unwrapped  # a shortest path: no longer than the BFS path of cells
        cells = maze.get_oracle_subgoal(observations[0], goal)[1][maze.xy_to_ij(observations[0])]
        path = np.linalg.norm(np.diff(observations, axis=0), axis=1).sum()
        assert cells >= 5 and path <= cells * maze._maze_unit, (task_id, path, cells)


def test_the_oracle_subgoal_is_the_next_cell_center_on_the_shortest_path_and_its_input_is_phi_of_that_state():
    """pointmaze-medium (cells of 4 x 4, cell (i, j) centred at (4j - 4, 4i - 4)), toward task 1's goal in cell (6, 6).
    At cell (3, 3) the only way on is east: the walls close (2, 3) and (4, 3), and (3, 2) leads back, so the
    subgoal is cell (3, 4)'s center, (12, 8). In the goal's cell the subgoal state is the goal itself. On AntMaze,
    the state keeps all but its x-y. The low level's input is phi([s; w]) of the subgoal state w, as in eq. 5."""
    env = ota.make_env('pointmaze-medium-navigate')
    _, goal = ota.reset_env(env, 1, 0)
    maze = env.unwrapped
    assert maze.xy_to_ij(maze.cur_goal_xy) == (6, 6) and maze.maze_map[2, 3] == maze.maze_map[4, 3] == 1
    maze.set_xy(np.array([8.3, 7.6]))  # in cell (3, 3), off its center
    [(subgoal_xy, in_goal_cell)] = diagnose.oracle_commands([env], 'subgoal', [None])
    np.testing.assert_allclose(subgoal_xy, [12.0, 8.0])
    assert not in_goal_cell
    maze.set_xy(np.asarray(maze.cur_goal_xy) + 0.9)
    assert diagnose.oracle_commands([env], 'subgoal', [None])[0][1]  # the goal's cell
    obs = np.array([[8.3, 7.6], [21.1, 20.9]], np.float32)
    states = diagnose.oracle_subgoal_states(obs, np.stack([goal, goal]), [[12.0, 8.0], [20.0, 20.0]], [False, True])
    np.testing.assert_allclose(states, [[12.0, 8.0], goal])
    ant = np.arange(10, dtype=np.float32).reshape(2, 5)  # x, y, then the rest of the body
    moved = diagnose.oracle_subgoal_states(ant, -ant, [[12.0, 8.0], [0.0, 4.0]], [False, False])
    np.testing.assert_array_equal(moved, [[12, 8, 2, 3, 4], [0, 4, 7, 8, 9]])
    rng = np.random.default_rng(3)
    params = dict(value={'phi': {'mlp': linear(rng, 4, 3)}}, low_actor={'mlp': linear(rng, 5, 2)})
    s, w = rng.normal(0, 1, (2, 40, 2)).astype(np.float32)
    expected = np.clip(
        np_mlp(params['low_actor']['mlp'], np.concatenate([s, np_phi(params['value']['phi'], s, w)], -1)), -1, 1
    )
    assert 0.1 < (np.abs(expected) == 1).mean() < 0.9  # some actions are clipped
    close(diagnose.jitted_low_action(params, s, w), expected, atol=1e-6)


@slow
def test_antmaze_expert_paths_reach_their_goals_and_the_value_map_moves_a_standing_ant():
    """diagnose.py on AntMaze: the committed expert walks from goal 3's evaluation start to its goal, as
    --check_expert's first episode of that goal; the map's value at each open point is V(the goal's observation with
    its x-y moved there), and walls are NaN."""
    from tools import make_dataset as tool

    env = ota.make_env('antmaze-medium-navigate')
    actor, _ = tool.expert_actor(os.path.join(HERE, 'experts', 'ant.npz'))
    observations, goal, reached = diagnose.ant_trajectory(env, 3, actor)
    start = tool.ant_episode(env, dict(kind='evaluate', noise=0.0), 0, 3000, 3)
    np.testing.assert_array_equal(observations[0], start.ob)
    np.testing.assert_array_equal(goal, start.goal)
    assert reached and 20 < len(observations) < env.spec.max_episode_steps and observations.shape[1] == 29
    assert np.linalg.norm(observations[-1, :2] - goal[:2]) <= 1.0 < np.linalg.norm(observations[0, :2] - goal[:2])
    cfg = make_cfg(task='antmaze-medium-navigate', hidden=(16, 16))
    net = ota.init_state(cfg, (29,), 8).params['option_value']
    xs, ys, values = diagnose.value_map(net, env, goal, goal, per_cell=2)
    maze = env.unwrapped.maze_map
    assert (np.isnan(values).reshape(maze.shape[0], 2, maze.shape[1], 2).all((1, 3)) == (maze == 1)).all()
    at_y, at_x = np.argwhere(np.isfinite(values))[::7].T
    moved = np.array([np.concatenate([[xs[x], ys[y]], goal[2:]]) for y, x in zip(at_y, at_x)], np.float32)
    np.testing.assert_allclose(
        values[at_y, at_x], diagnose.mean_value(net, moved, np.broadcast_to(goal, moved.shape)), rtol=1e-5, atol=1e-5
    )


def test_diagnose_refuses_a_run_of_a_task_without_hparams_in_one_line(tmp_path, capsys):
    os.makedirs(tmp_path / 'run')
    ota.write_json(str(tmp_path / 'run' / 'config.json'), ota.dataclasses.asdict(make_cfg(task='cube-double-noisy')))
    with pytest.raises(SystemExit) as stop:
        diagnose.main([str(tmp_path / 'run')])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and 'a run of cube-double-noisy, which hparams.json has no entry for' in err, err
    assert err.count('\n') == 1


@slow
def test_diagnose_writes_diagnostics_json_whole_or_keeps_the_one_before(tmp_path, monkeypatch):
    import dataclasses

    monkeypatch.setattr(
        diagnose,
        'oracle_trajectory',
        lambda env, task_id: (  # short paths: the file is the point
            np.linspace([0, 0], [task_id, 1], 30).astype(np.float32),
            np.float32([task_id, 1]),
            True,
        ),
    )
    monkeypatch.setattr(diagnose, 'plot_trajectory', lambda *args: None)
    run = tmp_path / 'run'
    cfg = make_cfg(out=str(run))
    os.makedirs(run)
    ota.write_json(str(run / 'config.json'), dataclasses.asdict(cfg))
    env = ota.make_env(cfg.task)
    state = ota.init_state(cfg, env.observation_space.shape, env.action_space.shape[0])
    ota.save_checkpoint(str(run / 'checkpoint.npz'), (state,), cfg)
    diagnose.diagnose(str(run))
    first = json.load(open(run / 'diagnostics.json'))
    assert first['task'] == cfg.task and len(first['trajectories']) == 5
    dump = json.dump

    def full_disk(content, f, **kwargs):
        f.write(json.dumps(content, **kwargs)[:100])
        raise OSError(28, 'No space left on device')

    monkeypatch.setattr(json, 'dump', full_disk)
    with pytest.raises(ota.UserError, match=r'diagnostics.json \(No space left on device\); the one before'):
        diagnose.diagnose(str(run))
    monkeypatch.setattr(json, 'dump', dump)
    assert json.load(open(run / 'diagnostics.json')) == first


def tiny_run_files(out):
    """A tiny run's eval.csv, its resolved settings and its trained state, read back from its files."""
    evals = np.genfromtxt(os.path.join(out, 'eval.csv'), delimiter=',', names=True)
    recorded = json.load(open(os.path.join(out, 'config.json')))
    recorded.pop('code')
    cfg = ota.Config(**{k: tuple(v) if isinstance(v, list) else v for k, v in recorded.items()})
    state = ota.load_checkpoint(os.path.join(out, 'checkpoint.npz'), (ota.init_state(cfg, (2,), 2),), cfg)[0]
    return evals, cfg, state


@slow
def test_oracle_subgoals_evaluate_the_low_level_on_the_evaluations_own_episodes(tiny_runs, tmp_path):
    """The oracle's high level on a tiny HIQL run, on the evaluation's episodes of its last step: the learned column
    is eval.csv's figure recomputed, and a perfect low level (PointMaze's expert) reaches every goal."""
    out = os.path.join(tmp_path, 'run')
    tiny_runs('hiql', out)
    evals, cfg, _ = tiny_run_files(out)
    oracle = run_tool('diagnose.py', out, '--oracle_subgoals')
    assert oracle.returncode == 0 and '| goal | learned high level (%) | oracle high level (%) |' in oracle.stdout, (
        oracle.stderr
    )
    assert oracle.stdout.index('success (%) with the learned') < oracle.stdout.index('  task1: learned ')
    written = json.load(open(os.path.join(out, 'oracle_subgoals.json')))
    assert f'| mean | {100 * written["learned"]:.0f} | {100 * written["oracle"]:.0f} |' in oracle.stdout  # in %
    written = json.load(open(os.path.join(out, 'oracle_subgoals.json')))
    last = {name: float(evals[name][-1]) for name in evals.dtype.names[2:]}
    assert written['checkpoint_step'] == 300 and written['episodes_per_goal'] == 2
    assert [g['goal'] for g in written['goals']] == list(last) and written['recomputed'] == 'at every step'
    for task_id, goal in enumerate(written['goals'], start=1):
        assert goal['seeds'] == ota.episode_seeds(cfg, 300, task_id)  # the evaluation's own episodes
        assert goal['learned'] == last[goal['goal']]  # eval.csv's figure at that step, recomputed
    assert written['learned'] == pytest.approx(evals['success'][-1])

    def unit_step_to_the_subgoal(params, obs, subgoals):  # a perfect low level: PointMaze's expert
        direction = np.asarray(subgoals) - np.asarray(obs)
        return direction / (np.linalg.norm(direction, axis=-1, keepdims=True) + 1e-6)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(diagnose, 'jitted_low_action', unit_step_to_the_subgoal)
        perfect = diagnose.oracle_evaluation(out, episodes=1, workers=1)
    assert [g['oracle'] for g in perfect['goals']] == [1.0] * 5  # the oracle's subgoals lead to every goal


@slow
@pytest.mark.parametrize('agent', ['ota', 'hiql'])
def test_diagnose_gives_r_c_along_expert_paths_and_value_maps_of_a_run(tiny_runs, tmp_path, agent):
    """diagnose.py on a tiny run of each agent: r^c of the high-level value (V^h_OTA, or HIQL's V) along each goal's
    oracle path, recomputed by hand; each map's episode is the evaluation's; the map is NaN on walls only, finite
    along the path, and each point is the value computed on its own."""
    out = os.path.join(tmp_path, 'run')
    tiny_runs(agent, out)
    _, cfg, state = tiny_run_files(out)
    diagnosed = run_tool('diagnose.py', out, '--smooth', '3', '--map')
    assert diagnosed.returncode == 0, diagnosed.stderr[-3000:]
    written = json.load(open(os.path.join(out, 'diagnostics.json')))
    assert f'mean r^c = {written["mean_r_c"]:.3f}; ' in diagnosed.stdout
    assert written['value'].startswith('V^h_OTA' if agent == 'ota' else 'V (value)')
    assert written['k'] == cfg.k and written['smoothing_window'] == 3 and 'oracle' in written['trajectories_from']
    assert [r['trajectory'] for r in written['trajectories']] == [f'task{i}' for i in range(1, 6)]
    assert all(r['reached_goal'] and 0 <= r['r_c'] <= 1 for r in written['trajectories'])
    assert written['mean_r_c'] == pytest.approx(np.mean([r['r_c'] for r in written['trajectories']]))
    assert all(os.path.getsize(r['plot']) > 1000 for r in written['trajectories'])
    env, high = ota.make_env(cfg.task), state.params['option_value' if agent == 'ota' else 'value']
    pool = ota.EnvPool(cfg.task, cfg.max_episode_steps, 2, 1)  # the map's episodes, run as ota.py runs them
    for task_id, result in enumerate(written['trajectories'], start=1):  # r^c by hand from the high-level value
        observations, goal, _ = diagnose.oracle_trajectory(env, task_id)
        v = diagnose.moving_average(
            diagnose.mean_value(high, observations, np.broadcast_to(goal, observations.shape)), 3
        )
        assert result['r_c'] == pytest.approx(float(np.mean(v[25:] > v[:-25])))
        assert os.path.getsize(result['map']) > 1000 and isinstance(result['map_episode_success'], bool)
        success, length = ota.run_episodes(
            pool, ota.policy_of(ota.stack([state.params])), task_id, ota.episode_seeds(cfg, 300, task_id)
        )
        assert (result['map_episode_success'], result['map_episode_steps']) == (bool(success[0]), length[0])
    xs, ys, values = diagnose.value_map(high, env, goal)  # the last goal's map: 8 x 8 points per maze cell
    maze = env.unwrapped.maze_map
    per_cell = np.isnan(values).reshape(maze.shape[0], 8, maze.shape[1], 8)
    assert (per_cell.all((1, 3)) == (maze == 1)).all() and (per_cell.any((1, 3)) == (maze == 1)).all()
    for x, y in observations[:, :2]:  # the expert path runs through open cells only
        assert np.isfinite(values[np.abs(ys - y).argmin(), np.abs(xs - x).argmin()])
    at_y, at_x = np.argwhere(np.isfinite(values))[::97].T  # a spread of open points, each on its own
    one_by_one = [diagnose.mean_value(high, np.array([[xs[x], ys[y]]]), goal[None])[0] for y, x in zip(at_y, at_x)]
    assert values[at_y, at_x] == pytest.approx(np.array(one_by_one), rel=1e-5, abs=1e-5)


def test_the_shipped_oracle_rows_are_the_figures_of_their_runs():
    """docs/analyses-cpu.md's oracle table: each row is a shipped oracle_subgoals.json, beside its run (one of
    results-cpu.md's, or one trained again for the analysis under results-cpu/oracle/), whose learned figures are
    the run's eval.csv row at the checkpoint's step, on the evaluation's own episode seeds."""
    shipped = os.path.join(HERE, 'docs', 'results-cpu')
    page = open(os.path.join(HERE, 'docs', 'analyses-cpu.md')).read()
    files = sorted(glob.glob(os.path.join(shipped, '*', '*', '*', 'oracle_subgoals.json')))
    assert files and page.count('| oracle |') == len(files)
    for path in files:
        written, folder = json.load(open(path)), os.path.dirname(path)
        step = written['checkpoint_step']
        row = next(r for r in csv.DictReader(open(os.path.join(folder, 'eval.csv'))) if int(r['step']) == step)
        assert [g['learned'] for g in written['goals']] == [float(row[g['goal']]) for g in written['goals']]
        assert written['learned'] == pytest.approx(float(row['success']))
        cfg = ota.read_config(folder)
        for task_id, goal in enumerate(written['goals'], start=1):
            assert goal['seeds'] == ota.episode_seeds(cfg, step, task_id) and 0 <= goal['oracle'] <= 1
        for level in ('learned', 'oracle'):
            cells = ' | '.join(f'{100 * g[level]:.0f}' for g in written['goals'])
            assert f'| {written["task"]} | {level} | {cells} | {100 * written[level]:.0f} |' in page, level


@slow
def test_diagnose_needs_a_run_with_a_checkpoint(tmp_path):
    result = run_tool('diagnose.py', str(tmp_path))
    assert result.returncode == 2 and 'not a run folder' in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    missing = run_tool('diagnose.py', str(tmp_path / 'typo'))
    assert missing.returncode == 2 and missing.stderr.strip().splitlines() == [
        f'diagnose.py: error: {tmp_path / "typo"} does not exist'
    ]
    (tmp_path / 'a_file').write_text('')
    a_file = run_tool('diagnose.py', str(tmp_path / 'a_file'))
    assert a_file.returncode == 2 and a_file.stderr.strip().splitlines() == [
        f'diagnose.py: error: {tmp_path / "a_file"} is a file, not a run folder'
    ]
    json.dump(ota.dataclasses.asdict(make_cfg()), open(os.path.join(tmp_path, 'config.json'), 'w'))
    result = run_tool('diagnose.py', str(tmp_path))
    assert result.returncode == 2 and 'has no checkpoint.npz' in result.stderr, result.stderr


@slow
def test_diagnose_on_pixels_uses_validation_trajectories_named_a_proxy_and_refuses_a_map(tiny_pixel_run, tmp_path):
    out = os.path.join(tmp_path, 'run')
    tiny_pixel_run(out)
    diagnosed = run_tool('diagnose.py', out)  # no oracle for cubes: validation trajectories, named a proxy
    assert diagnosed.returncode == 0 and 'PROXY' in diagnosed.stdout, diagnosed.stderr[-3000:]
    written = json.load(open(os.path.join(out, 'diagnostics.json')))
    assert [r['length'] for r in written['trajectories']] == [7] and written['trajectories'][0]['r_c'] is None
    refused = run_tool('diagnose.py', out, '--map')
    assert refused.returncode == 2 and refused.stderr.strip().splitlines() == [
        'diagnose.py: error: --map needs a PointMaze or AntMaze run (whose observations start with x, y)'
    ]


@pytest.mark.parametrize(
    'damage, message',
    [
        ('[1, 2]', 'config.json holds no JSON object but a list: the file is damaged'),
        (dict(batch_size='abc'), 'config.json: its batch_size is "abc", not a whole number'),
        (dict(discount=True), 'config.json: its discount is true, not a number'),
    ],
)
def test_diagnose_refuses_a_damaged_config_in_one_line(tmp_path, capsys, damage, message):
    out = os.path.join(tmp_path, 'run')
    write_run(out, make_cfg(), 0.5)
    path = os.path.join(out, 'config.json')
    if isinstance(damage, dict):
        json.dump(dict(json.load(open(path)), **damage), open(path, 'w'))
    else:
        open(path, 'w').write(damage)
    with pytest.raises(SystemExit) as refused:
        diagnose.main([out])
    stderr = capsys.readouterr().err
    assert refused.value.code == 2 and message in stderr and len(stderr.strip().splitlines()) == 1, stderr


@pytest.mark.parametrize(
    'flags, message',
    [
        (['--oracle_subgoals', '--map'], '--map is for the value plots: --oracle_subgoals makes none'),
        (['--oracle_subgoals', '--smooth', '5'], '--smooth is for the value plots: --oracle_subgoals makes none'),
        (['--oracle_subgoals', '--expert', 'ant.npz'], '--expert is for the value plots: --oracle_subgoals makes none'),
        (['--episodes', '3'], '--episodes is for --oracle_subgoals (the value plots run no episodes)'),
    ],
)
def test_diagnose_refuses_a_flag_that_its_chosen_work_would_ignore(tmp_path, capsys, flags, message):
    out = os.path.join(tmp_path, 'run')
    write_run(out, make_cfg(), 0.5)
    with pytest.raises(SystemExit) as refused:
        diagnose.main([out, *flags])
    stderr = capsys.readouterr().err
    assert refused.value.code == 2 and stderr.strip().splitlines() == [f'diagnose.py: error: {message}']


def checkpointed_run(folder):
    """A run folder of pointmaze-medium-navigate with config.json and a checkpoint of freshly initialised networks."""
    cfg = make_cfg(out=str(folder), eval_episodes=2)
    os.makedirs(folder)
    ota.write_json(str(folder / 'config.json'), ota.dataclasses.asdict(cfg))
    env = ota.make_env(cfg.task)
    state = ota.init_state(cfg, env.observation_space.shape, env.action_space.shape[0])
    ota.save_checkpoint(str(folder / 'checkpoint.npz'), (state,), cfg)
    return str(folder)


class NoPool:
    """ota.EnvPool's place where the episodes are made up: it records that it was closed."""

    closed = False

    def __init__(self, *args, **kwargs):
        pass

    def close(self):
        NoPool.closed = True


@pytest.mark.parametrize('oracle', [True, False], ids=['oracle subgoals', 'diagnostics'])
def test_a_run_folder_that_cannot_be_written_is_refused_before_anything_runs(tmp_path, monkeypatch, capsys, oracle):
    """A folder in the way of the file's temporary one (root writes through a read-only mode, not into a folder):
    one line, before any episode or trajectory."""
    run = tmp_path / 'run'
    os.makedirs(run)
    ota.write_json(str(run / 'config.json'), ota.dataclasses.asdict(make_cfg()))
    name = 'oracle_subgoals.json' if oracle else 'diagnostics.json'
    os.makedirs(run / f'{name}.tmp')
    for late in ('last_state', 'oracle_trajectory'):
        monkeypatch.setattr(diagnose, late, lambda *args: pytest.fail('ran before the refusal'))
    with pytest.raises(SystemExit) as stop:
        diagnose.main([str(run), *(['--oracle_subgoals'] if oracle else [])])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count('\n') == 1, err
    assert err.startswith(f'diagnose.py: error: cannot write {run / name} (Is a directory); '), err
    assert sorted(os.listdir(run)) == ['config.json', f'{name}.tmp']


def test_oracle_subgoals_print_their_result_before_a_write_that_fails(tmp_path, monkeypatch, capsys):
    run = checkpointed_run(tmp_path / 'run')
    monkeypatch.setattr(ota, 'EnvPool', NoPool)
    monkeypatch.setattr(ota, 'run_episodes', lambda pool, policy, task_id, seeds: (np.ones(len(seeds)), None))
    monkeypatch.setattr(diagnose, 'oracle_episodes', lambda pool, params, task_id, seeds: np.zeros(len(seeds)))

    def full_disk(content, f, **kwargs):
        raise OSError(28, 'No space left on device')

    monkeypatch.setattr(json, 'dump', full_disk)
    with pytest.raises(SystemExit) as stop:
        diagnose.main([run, '--oracle_subgoals'])
    out, err = capsys.readouterr()
    assert stop.value.code == 2 and '| mean | 100 | 0 |' in out and out.count('| task') == 5, out
    assert err == (
        f'diagnose.py: error: cannot write {run}/oracle_subgoals.json (No space left on device); the result is the '
        'table above\n'
    )
    assert sorted(os.listdir(run)) == ['checkpoint.npz', 'config.json']


def test_ctrl_c_during_the_oracle_episodes_stops_in_one_line_with_exit_code_130(tmp_path, monkeypatch, capsys):
    run = checkpointed_run(tmp_path / 'run')
    NoPool.closed = False
    monkeypatch.setattr(ota, 'EnvPool', NoPool)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ota, 'run_episodes', interrupted)
    with pytest.raises(SystemExit) as stop:
        diagnose.main([run, '--oracle_subgoals'])
    assert stop.value.code == 130 and NoPool.closed
    assert capsys.readouterr().err == 'diagnose.py: interrupted (SIGINT); nothing was written\n'
    assert sorted(os.listdir(run)) == ['checkpoint.npz', 'config.json']
