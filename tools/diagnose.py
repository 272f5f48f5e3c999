"""Diagnostics of a trained run (sec. 3.2, 5.2, app. C.3): is the high-level value ordered along an expert path
toward a fixed goal? Writes diagnostics.json (r^c per trajectory and their mean) and one PNG per trajectory; on
PointMaze and AntMaze, --map adds a map of the value over the maze per goal, with the expert path and an evaluation
episode. The expert paths are PointMaze's oracle, and on AntMaze the ant expert (experts/ant.npz) driven by the
oracle's directions without noise, as tools/make_dataset.py drives it.

    python tools/diagnose.py runs/pointmaze-medium-navigate/ota_n5_seed0 [--smooth 10] [--map]

With --oracle_subgoals, instead, the low level with the maze's oracle as its high level (fig:HIQL_w_optimal_subgoal):
the success per goal with the learned and with the oracle high level, on the evaluation's episodes.

    python tools/diagnose.py runs/pointmaze-large-stitch/hiql_n1_cpu_seed0 --oracle_subgoals [--episodes N]

Both write into the run folder, which is checked first: one that cannot be written is refused in one line before
any trajectory or episode runs (and a write that fails after them, a full disk, comes after the result is printed).
Ctrl-C stops in one line, with exit code 130, and writes nothing.
"""

import dataclasses
import importlib.util
import os
import signal
import sys

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import ota  # noqa: E402
from tools import common, make_dataset, train_expert  # noqa: E402


def order_consistency(values, k):
    """r^c(V) = sum_{t=0}^{T-k} 1{V(s_{t+k}, g) > V(s_t, g)} / (T - k + 1) over values V(s_0..s_T, g) (sec. 5.2);
    None for a trajectory of fewer than k steps."""
    values = np.asarray(values)
    return float(np.mean(values[k:] > values[:-k])) if len(values) > k else None


def temporal_distance(v, discount):
    """d(s, g) = log(1 + (1 - gamma) V(s, g)) / log(gamma) (sec. 3.2), which inverts V* = -(1 - gamma^d)/(1 - gamma).
    A learned V below -1/(1 - gamma) has no distance; 1 + (1 - gamma) V is floored at 1e-6 there."""
    return np.log(np.maximum(1 + (1 - discount) * np.asarray(v, np.float64), 1e-6)) / np.log(discount)


def moving_average(x, window):
    """Centred moving average over `window` steps, shorter at the ends (app. C.3 smooths values so); 1: none."""
    if window <= 1:
        return np.asarray(x)
    kernel = np.ones(window)
    return np.convolve(x, kernel, 'same') / np.convolve(np.ones(len(x)), kernel, 'same')


def oracle_trajectory(env, task_id, seed=0):
    """An expert PointMaze path toward task goal task_id, as OGBench collects its data but without the noise: a unit
    action toward the environment's get_oracle_subgoal (the next maze cell on a BFS path) until the goal is reached
    or time runs out. Returns the observations s_0..s_T, the goal observation and whether the goal was reached."""
    obs, goal = ota.reset_env(env, task_id, seed)
    observations, done, success = [obs], False, False
    while not done:
        obs, done, success = ota.env_step(env, make_dataset.oracle_direction(env))
        observations.append(obs)
    return np.stack(observations), goal, bool(success)


def ant_trajectory(env, task_id, expert, seed=0):
    """An expert AntMaze path toward task goal task_id: the episode of make_dataset.py --check_expert (the
    evaluation's start, the oracle's directions, no noise, ending at the goal or the time limit). Returns the
    observations s_0..s_T, the goal observation and whether the goal was reached."""
    episode = make_dataset.ant_episode(env, dict(kind='evaluate', noise=0.0), seed, task_id * 1000, task_id)
    while not episode.step(np.asarray(expert(episode.expert_input()[None].astype(np.float32))[0])):
        pass
    observations = np.stack([row[0] for row in episode.rows] + [episode.ob])
    return observations, episode.goal, bool(episode.reached)


def validation_trajectories(cfg, k, count=5):
    """The proxy where no oracle is at hand: the last 5k steps of `count` validation trajectories spread over the
    set, each toward its own last state (which a behaviour policy, unlike the oracle, need not reach by a shortest
    path; a short segment keeps "steps left" close to a distance)."""
    dataset = ota.load_dataset(cfg, split='-val')
    finals = np.nonzero(dataset['valids'] == 0)[0]
    starts = np.maximum(np.concatenate([[0], finals[:-1] + 1]), finals - 5 * k)
    picks = np.unique(np.linspace(0, len(finals) - 1, count).round().astype(int))
    return [
        (f'val{i}', dataset['observations'][starts[i] : finals[i] + 1], dataset['observations'][finals[i]], True)
        for i in picks
    ]


@jax.jit
def mean_value(net, s, g):
    return ota.value(net, s, g).mean(0)


def values_along(net, observations, goal):
    """mean_value of each observation toward one goal, in chunks of 256."""
    return np.concatenate(
        [
            mean_value(net, chunk, np.broadcast_to(goal, chunk.shape))
            for chunk in np.array_split(observations, -(-len(observations) // 256))
        ]
    )


def value_map(net, env, goal, pose=None, per_cell=8):
    """The value toward `goal` on a grid of per_cell x per_cell positions per maze cell, NaN inside walls: where the
    value leads around a wall, and where it leads into a dead end. A position is an observation's first two entries,
    (x, y): PointMaze's whole observation, and the ant's body at `pose` (an observation: its joints, orientation and
    velocities) moved there. Returns xs, ys and values[y, x]."""
    maze = env.unwrapped
    unit, (rows, cols) = maze._maze_unit, maze.maze_map.shape
    x0, y0 = maze.ij_to_xy((0, 0))  # the centre of cell (0, 0)
    xs = x0 - unit / 2 + unit * (np.arange(cols * per_cell) + 0.5) / per_cell
    ys = y0 - unit / 2 + unit * (np.arange(rows * per_cell) + 0.5) / per_cell
    points = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2).astype(np.float32)
    wall = np.array([maze.maze_map[maze.xy_to_ij(p)] == 1 for p in points])
    if pose is not None:
        points = np.concatenate([points, np.broadcast_to(pose[2:], (len(points), len(pose) - 2))], 1)
    return xs, ys, np.where(wall, np.nan, values_along(net, points, goal)).reshape(len(ys), len(xs))


def evaluation_episode(pool, params, cfg, step, task_id):
    """The first evaluation episode of ota.py at `step` toward goal task_id, by ota.run_episodes in `pool` (one
    environment with the run's time limit): its seed and its rollout. The policy runs on this one episode only, so
    its actions may differ from ota.py's batched ones by rounding. Returns the positions, the episode's goal (the
    task's, with the reset's noise) and whether it was reached."""
    seed = ota.episode_seeds(dataclasses.replace(cfg, eval_episodes=1), step, task_id)[0]
    positions, goals = [], []

    def watch(obs, goal):
        positions.append(obs[0, :2].copy())
        goals.append(goal[0])

    success, _ = ota.run_episodes(pool, ota.policy_of(ota.stack([params])), task_id, [seed], watch=watch)
    return np.stack(positions), goals[0], bool(success[0])


def plot_map(path, title, xs, ys, values, expert, episode, goal, success):
    """value_map's values over the maze (walls grey), the expert path, and the episode from its start to `goal`."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8 * len(ys) / len(xs) + 0.5))
    cmap = plt.get_cmap('viridis').with_extremes(bad='0.75')
    half = (xs[1] - xs[0]) / 2  # the extent is the grid's edges, its points the pixels' centres
    image = ax.imshow(
        values,
        origin='lower',
        cmap=cmap,
        interpolation='none',
        extent=(xs[0] - half, xs[-1] + half, ys[0] - half, ys[-1] + half),
    )
    fig.colorbar(image, ax=ax, shrink=0.8, label='value')
    ax.plot(*expert[:, :2].T, 'w--', label='expert path')
    ax.plot(*episode.T, color='tab:red', label=f'evaluation episode ({"success" if success else "failure"})')
    ax.plot(*episode[0], 'o', color='tab:red'), ax.plot(*goal[:2], 'w*', ms=14)
    ax.set_title(title), ax.legend(loc='lower left', fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_trajectory(path, title, v, d, optimal_v, optimal_d):
    """V and d beside V* and d*, each min-max normalised as in fig:main-qualitative, against the step."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    def norm(x):
        return (x - x.min()) / max(x.max() - x.min(), 1e-12)

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for ax, learned, optimal, name in ((axes[0], v, optimal_v, 'V'), (axes[1], d, optimal_d, 'd')):
        ax.plot(norm(optimal), 'k--', label=f'{name}* (expert path)')
        ax.plot(norm(learned), color='tab:blue' if name == 'V' else 'tab:red', label=f'{name} (learned)')
        ax.set_xlabel('step t along the trajectory'), ax.set_ylabel(f'normalised {name}'), ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def last_state(run_dir, cfg, env):
    """The training state of the run's checkpoint.npz (the metric sums are not needed)."""
    template = ota.init_state(cfg, env.observation_space.shape, env.action_space.shape[0])
    path = os.path.join(run_dir, 'checkpoint.npz')
    if not os.path.exists(path):
        raise ota.UserError(f'{run_dir} has no checkpoint.npz to diagnose')
    return ota.load_checkpoint(path, (template,), cfg)[0]


def diagnose(run_dir, window=1, maps=False, expert=None):
    """r^c of a run's high-level value (V^h_OTA for OTA, V for HIQL) on expert PointMaze paths from each evaluation
    task's start to its goal, or the validation proxy elsewhere; writes diagnostics.json and, with matplotlib, one
    PNG per trajectory (V, d against V* = -(1 - gamma^d*)/(1 - gamma), d* = steps left). k is the task's HIQL k
    for both agents, so that their r^c compare: 25 on AntMaze and 100 on HumanoidMaze, as in sec. 5.2. With `maps`
    (PointMaze, AntMaze, matplotlib), also value_map_taskN.png per goal: the value over the maze toward the goal of
    ota.py's first evaluation episode at the checkpoint's step, with that episode and the expert path; the ant
    stands there in the pose of that goal's observation. expert: the ant expert's file (default experts/ant.npz)."""
    cfg = ota.read_config(run_dir)
    common.check_writable(run_dir, 'diagnostics.json', 'the diagnostics write it into the run folder')
    ant = cfg.task.startswith('antmaze')
    if maps and not (ant or cfg.task.startswith('pointmaze')):
        raise ota.UserError('--map needs a PointMaze or AntMaze run (whose observations start with x, y)')
    if maps and importlib.util.find_spec('matplotlib') is None:
        raise ota.UserError('--map needs matplotlib (pip install matplotlib)')
    hparams = ota.load_hparams()
    if cfg.task not in hparams:
        raise ota.UserError(
            f"{run_dir} is a run of {cfg.task}, which hparams.json has no entry for: r^c's k is the task's HIQL k there"
        )
    k = hparams[cfg.task]['hiql']['k']
    env = ota.make_env(cfg.task)
    state = last_state(run_dir, cfg, env)
    params = state.params
    goals = range(1, len(env.unwrapped.task_infos) + 1)
    if cfg.task.startswith('pointmaze'):
        source = 'expert paths of the oracle (get_oracle_subgoal, no noise), one per evaluation goal'
        trajectories = [(f'task{i}', *oracle_trajectory(env, i)) for i in goals]
    elif ant:
        actor, digest = make_dataset.expert_actor(expert or train_expert.EXPERT)
        source = (
            f'expert paths of the ant expert (sha256 {digest[:12]}) with the oracle directions, no noise, one '
            'per evaluation goal'
        )
        trajectories = [(f'task{i}', *ant_trajectory(env, i, actor)) for i in goals]
    else:
        source = 'PROXY: validation trajectories toward their own last state (no oracle here for this environment)'
        trajectories = validation_trajectories(cfg, k)
    net = params['option_value'] if cfg.ota else params['value']
    plots = importlib.util.find_spec('matplotlib') is not None
    results = []
    for name, observations, goal, reached in trajectories:
        v = moving_average(values_along(net, observations, goal), window)
        optimal_d = np.arange(len(v))[::-1].astype(np.float64)
        optimal_v = -(1 - cfg.discount**optimal_d) / (1 - cfg.discount)
        r_c = order_consistency(v, k)
        result = dict(trajectory=name, length=len(v) - 1, reached_goal=reached, r_c=r_c, plot=None)
        if plots:
            result['plot'] = os.path.join(run_dir, f'diagnose_{name}.png')
            r_text = 'n/a (shorter than k)' if r_c is None else f'{r_c:.3f}'
            title = f'{cfg.task} {cfg.agent} {name}: r^c = {r_text} (k {k}, window {window})'
            plot_trajectory(result['plot'], title, v, temporal_distance(v, cfg.discount), optimal_v, optimal_d)
        results.append(result)
    if maps:  # the trajectories are the goals' in order
        evaluation_pool = ota.EnvPool(cfg.task, cfg.max_episode_steps, 1, workers=1)
        for task_id, (result, (name, observations, _, _)) in enumerate(zip(results, trajectories), start=1):
            episode, goal, success = evaluation_episode(evaluation_pool, params, cfg, int(state.step), task_id)
            result.update(
                map=os.path.join(run_dir, f'value_map_{name}.png'),
                map_episode_success=success,
                map_episode_steps=len(episode) - 1,
            )
            title = f'{cfg.task} {cfg.agent} {name} at step {int(state.step)}: {"V^h_OTA" if cfg.ota else "V"}'
            plot_map(
                result['map'],
                title,
                *value_map(net, env, goal, goal if ant else None),
                observations,
                episode,
                goal,
                success,
            )
    scores = [r['r_c'] for r in results if r['r_c'] is not None]
    diagnostics = dict(
        run=run_dir,
        checkpoint_step=int(state.step),
        task=cfg.task,
        agent=cfg.agent,
        n=cfg.n,
        k=k,
        discount=cfg.discount,
        value='V^h_OTA (option_value)' if cfg.ota else 'V (value)',
        smoothing_window=window,
        trajectories_from=source,
        mean_r_c=float(np.mean(scores)) if scores else None,
        trajectories=results,
    )
    common.write_json(os.path.join(run_dir, 'diagnostics.json'), diagnostics, 'the one before (if any) is kept')
    print(
        f'{cfg.task} {cfg.agent} at step {diagnostics["checkpoint_step"]}: r^c of {diagnostics["value"]}, k = {k}, '
        f'smoothing window {window}; {source}'
    )
    for r in results:
        print(
            f'  {r["trajectory"]}: {r["length"]} steps, goal {"reached" if r["reached_goal"] else "NOT reached"}, '
            f'r^c = {"n/a (shorter than k)" if r["r_c"] is None else format(r["r_c"], ".3f")}'
        )
    written = (
        'plots: diagnose_*.png' + maps * ', value_map_*.png'
        if plots
        else 'plots skipped: matplotlib is not installed (pip install matplotlib)'
    )
    mean = diagnostics['mean_r_c']
    print(f'mean r^c = {"–" if mean is None else f"{mean:.3f}"}; {written}; diagnostics.json in {run_dir}')
    return diagnostics


# ------------------------------------------------ The low level under an oracle high level (fig:HIQL_w_optimal_subgoal)
# Sec. "Which is the bottleneck of HIQL?": HIQL's low-level policy kept, its high-level policy replaced by an oracle
# whose subgoal is the center of the adjacent maze cell on the shortest path to the goal (the figure's footnote).


def oracle_commands(envs, command, args):
    """EnvPool's commands for the oracle's episodes: ota.env_command's 'reset' and 'step', and 'subgoal' (args
    unused): for each environment, the maze's own oracle subgoal (get_oracle_subgoal: a BFS over the cells from the
    goal's; the center of the neighbouring cell nearest the goal) from the agent's position toward the episode's
    goal, and whether the agent is in the goal's cell, where the oracle returns that cell's own center."""
    if command != 'subgoal':
        return ota.env_command(envs, command, args)
    answers = []
    for env in envs:
        maze = env.unwrapped
        xy, goal_xy = maze.get_xy(), maze.cur_goal_xy
        subgoal_xy, _ = maze.get_oracle_subgoal(xy, goal_xy)
        answers.append((np.asarray(subgoal_xy), maze.xy_to_ij(xy) == maze.xy_to_ij(goal_xy)))
    return answers


def oracle_subgoal_states(observations, goals, subgoal_xy, in_goal_cell):
    """The subgoal states w that the low level is given, as the sampler gives it states (w = s_{min(t+k, end(t))},
    eq. 5): each observation with its x-y set to the oracle's cell center. On PointMaze x-y is the whole state. On
    AntMaze the oracle names a position only, and the rest of w (the joints, the orientation, the velocities) is the
    ant's current one, the state nearest to the ant's own state on arriving there that the episode has. In the goal's
    cell, where the oracle gives that cell's center, w is the goal itself, as the low level is trained to reach
    goals within k steps."""
    states = np.array(observations, np.float32)
    states[:, :2] = subgoal_xy
    return np.where(np.asarray(in_goal_cell)[:, None], goals, states)


jitted_low_action = jax.jit(
    lambda params, obs, subgoals: ota.low_action(params, obs, ota.goal_rep(params['value']['phi'], obs, subgoals))
)  # the low actor toward phi([s; w]), its input in eq. 5


def oracle_episodes(pool, params, task_id, seeds):
    """ota.run_episodes' episodes (the same starts and goals for the same seeds, in lockstep) with the oracle as the
    high level: before every step each environment's subgoal is recomputed, as HIQL's high level is queried at
    every step (the oracle's subgoal changes only when the agent enters another cell). Returns each success."""

    def oracle_policy(obs, goals):
        subgoals = pool.run('subgoal', [None] * pool.count)[: len(obs)]
        subgoal_xy, in_goal_cell = (np.array(x) for x in zip(*subgoals))
        return np.asarray(jitted_low_action(params, obs, oracle_subgoal_states(obs, goals, subgoal_xy, in_goal_cell)))

    return ota.run_episodes(pool, oracle_policy, task_id, seeds)[0]


def oracle_evaluation(run_dir, episodes=None, workers=None):
    """A run's success per evaluation goal with its learned high level and with the oracle's, on the evaluation's
    own episodes at the checkpoint's step (ota.episode_seeds: the same starts for both, and the learned figures are
    those of eval.csv's row at that step). Writes oracle_subgoals.json into the run folder; returns its contents."""
    cfg = ota.read_config(run_dir)
    if not cfg.task.startswith(('pointmaze', 'antmaze')):
        raise ota.UserError(
            f'--oracle_subgoals needs a PointMaze or AntMaze run (a maze oracle); {run_dir} is {cfg.task}'
        )
    common.check_writable(run_dir, 'oracle_subgoals.json', 'no episode was run: the result is written there')
    env = ota.make_env(cfg.task)
    state = last_state(run_dir, cfg, env)
    cfg = dataclasses.replace(cfg, eval_episodes=episodes or cfg.eval_episodes or 50)
    step = int(state.step)
    names = [task['task_name'] for task in env.unwrapped.task_infos]
    pool = ota.EnvPool(cfg.task, cfg.max_episode_steps, cfg.eval_episodes, workers or cfg.eval_workers, oracle_commands)
    goals = []
    print(
        f"{cfg.task} {cfg.agent} at step {step}, {cfg.eval_episodes} episodes per goal (the evaluation's seeds), "
        'success (%) with the learned and with the oracle high level:',
        flush=True,
    )
    try:
        for task_id, name in enumerate(names, start=1):
            seeds = ota.episode_seeds(cfg, step, task_id)
            learned = ota.run_episodes(pool, ota.policy_of(ota.stack([state.params])), task_id, seeds)[0]
            oracle = oracle_episodes(pool, state.params, task_id, seeds)
            goals.append(dict(goal=name, seeds=seeds, learned=float(learned.mean()), oracle=float(oracle.mean())))
            print(f'  {name}: learned {100 * learned.mean():.0f}, oracle {100 * oracle.mean():.0f}', flush=True)
    finally:
        pool.close()
    result = dict(
        run=run_dir,
        task=cfg.task,
        agent=cfg.agent,
        checkpoint_step=step,
        episodes_per_goal=cfg.eval_episodes,
        subgoal='the center of the next maze cell on the shortest path (get_oracle_subgoal), as a state: the '
        'observation with its x-y set there (PointMaze: the center; AntMaze: the ant as it is, moved there); in the '
        "goal's cell, the goal",
        recomputed='at every step',
        learned=float(np.mean([g['learned'] for g in goals])),
        oracle=float(np.mean([g['oracle'] for g in goals])),
        goals=goals,
    )
    print('| goal | learned high level (%) | oracle high level (%) |\n| --- | --- | --- |')
    for g in goals:
        print(f'| {g["goal"]} | {100 * g["learned"]:.0f} | {100 * g["oracle"]:.0f} |')
    print(f'| mean | {100 * result["learned"]:.0f} | {100 * result["oracle"]:.0f} |', flush=True)
    common.write_json(os.path.join(run_dir, 'oracle_subgoals.json'), result, 'the result is the table above')
    print(f"oracle_subgoals.json (success as fractions, with each goal's seeds) in {run_dir}")
    return result


# ----------------------------------------------------------------------------------------------------------------


def main(argv=None):
    parser = ota.Parser(description="r^c and value plots of a run's high-level value along expert trajectories.")
    parser.add_argument('run_dir', help='a run folder of ota.py, with its checkpoint.npz')
    parser.add_argument(
        '--smooth',
        type=int,
        default=1,
        metavar='W',
        help='moving-average window over the values, in steps (default: 1, no smoothing)',
    )
    parser.add_argument(
        '--map',
        action='store_true',
        help='PointMaze, AntMaze: also plot the value over the maze toward each goal, with the expert '
        "path and the first evaluation episode at the checkpoint's step (value_map_taskN.png)",
    )
    parser.add_argument(
        '--expert',
        metavar='PATH',
        help='AntMaze: the ant expert that walks the expert paths (default: experts/ant.npz)',
    )
    parser.add_argument(
        '--oracle_subgoals',
        action='store_true',
        help='PointMaze, AntMaze: instead, the success per goal of the low level with the learned high level and '
        "with the maze's oracle as the high level, on the evaluation's episodes (oracle_subgoals.json)",
    )
    parser.add_argument(
        '--episodes',
        type=int,
        metavar='N',
        help="--oracle_subgoals: episodes per goal (default: the run's --eval_episodes, or 50 where it had none)",
    )
    try:
        args = parser.parse_args(argv)
        if args.smooth < 1:
            raise ota.UserError(f'--smooth must be at least 1, got {args.smooth}')
        if args.episodes is not None and args.episodes < 1:
            raise ota.UserError(f'--episodes must be at least 1, got {args.episodes}')
        if args.oracle_subgoals:
            plot_flags = {'--map': args.map, '--smooth': args.smooth != 1, '--expert': args.expert is not None}
            for flag, given in plot_flags.items():
                if given:
                    raise ota.UserError(f'{flag} is for the value plots: --oracle_subgoals makes none')
            oracle_evaluation(args.run_dir, args.episodes)
        elif args.episodes is not None:
            raise ota.UserError('--episodes is for --oracle_subgoals (the value plots run no episodes)')
        else:
            diagnose(args.run_dir, args.smooth, args.map, args.expert)
    except ota.UserError as e:
        print(f'diagnose.py: error: {e}', file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print('diagnose.py: interrupted (SIGINT); nothing was written', file=sys.stderr)
        sys.exit(128 + signal.SIGINT)


if __name__ == '__main__':
    main()
