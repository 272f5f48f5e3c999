"""Make an OGBench dataset on this machine, offline, by OGBench's own recipe.

OGBench makes its datasets with the scripts of data_gen_scripts/ (github.com/seohongpark/ogbench) at the sizes of
its commands.sh. This tool follows them, in the project's style, for three families:

  PointMaze (generate_locomaze.py). The action is the unit direction from the point to the maze oracle's subgoal,
      plus N(0, 0.5^2) noise per coordinate, clipped to [-1, 1]. An episode starts in a random free cell.
      navigate: the goal is a random vertex cell (not a corridor's middle), and a new one is drawn each time the
      goal is reached. stitch: the goal is a random cell 4 cells away (breadth-first), kept all episode.
  AntMaze (generate_locomaze.py): the same starts and goals, with the ant driven by the expert of
      tools/train_expert.py (--expert, default experts/ant.npz), which sees the ant's state without its x-y and the
      unit direction to the oracle's subgoal, and acts by the mean of its policy; then N(0, 0.2^2) noise, clipped.
      explore: a random direction, redrawn every 10 steps, instead of the oracle's, and noise N(0, 1).
  Manipulation (generate_manipspace.py): cube, scene and puzzle, and their visual- versions (the same episodes,
      with 64x64x3 images as observations). play: the plan oracles (noise 0.1, smoothing 0.5). noisy: the Markov
      oracles (minimum action norm 0.4), with an action noise N(0, xi^2 (1, 1, 1, 3^2, 10^2)) where xi ~ U(0, 0.1)
      once per episode, and a uniform random action with probability p_random_action (0.1; puzzle 0.2). When the
      oracle finishes a subtask, the environment draws the next (set_new_target, with a per-episode stacking
      probability). scene: an episode whose cube leaves the view outside the drawer is drawn again (OGBench's
      health check).

Each episode lasts max_episode_steps rows. The validation file has episodes // 10 more episodes (at least one).
The files have the keys and dtypes of OGBench's: observations (float32; uint8 images), actions, terminals (bool),
qpos, qvel, and button_states (int64) where the environment has buttons.

What differs from OGBench's scripts, and why: they draw from numpy's global generator and reset environments
without a seed, so they cannot be run twice to the same bytes. Here the same --seed gives the same bytes:
  PointMaze draws from np.random.default_rng(seed) (starts, goals, reset seeds, noise) after np.random.seed(seed)
      (the environment's own start noise), one stream in episode order, as the datasets of docs/results-cpu.md.
  Manipulation gives each episode its own seed, SeedSequence([seed, episode, attempt]), for numpy's global
      generator (the oracles' draws and the noise), the environment's generator (starts and subtasks) and the
      action space (random actions): an episode depends on its seed alone, so worker processes can run episodes
      side by side in any split and give the same bytes. scene's redrawn episode takes the next attempt.
  AntMaze gives each episode its own generator too, and steps LOCKSTEP episodes side by side over the workers; the
      expert acts for all of them in one jitted call per step, on a batch of fixed shape.

HumanoidMaze and AntSoccer drive their robots with other trained experts and are not made here.

    python tools/make_dataset.py pointmaze-medium-navigate            # into ~/.ogbench/data, where ogbench looks
    python tools/make_dataset.py visual-cube-double-noisy --episodes 20 --dataset_dir data
    python tools/make_dataset.py antmaze-medium-navigate --check_expert 20      # the expert's success per goal

A stopped run (Ctrl-C, SIGTERM, or a kill) keeps its finished episodes in a folder beside the files,
TASK-v0.partial, and the same command goes on from them to the same bytes. The dataset files appear only when whole
(a temporary file, renamed), and the folder goes only once both are written: a stop at any moment, the final writes
included, leaves a state that the same command finishes; a full disk at any write, the small JSON files included, is
one line. One process at a time makes a dataset into a folder: a second is refused while the first holds the lock
file .TASK-v0.lock, which the first removes when it ends. The expert is read before any folder is made, and a
refusal leaves no folder that this run made and left empty.
"""

import contextlib
import difflib
import functools
import hashlib
import json
import math
import os
import re
import shutil
import signal
import sys
import time
import zipfile
from collections import deque

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import ota  # noqa: E402
from tools import (
    common,  # noqa: E402
    train_expert,  # noqa: E402
)

MAZES = ('medium', 'large', 'giant', 'teleport')
SPLITS = (('train', ''), ('val', '-val'))  # a dataset's two files: TASK-v0.npz and TASK-v0-val.npz
P_RANDOM_ACTION = dict(  # manipulation environment -> p_random_action of its noisy set (commands.sh)
    **{f'cube-{n}': 0.1 for n in ('single', 'double', 'triple', 'quadruple')},
    scene=0.1,
    **{f'puzzle-{n}': 0.2 for n in ('3x3', '4x4', '4x5', '4x6')},
)
P_STACK = {'cube-double': (0.0, 0.25), 'cube-triple': (0.05, 0.35), 'cube-quadruple': (0.1, 0.5)}  # U(lo, hi)
EXPERT_MAZES = {
    'humanoidmaze': "HumanoidMaze's recipe drives the humanoid with an expert policy trained for 40M SAC steps "
    "(OGBench's commands.sh), a GPU job",
    'antsoccer': "AntSoccer's recipe drives the ant with two expert policies trained by SAC (400K and 12M steps)",
}
SAVE_SECONDS = 30  # finished episodes go to the resume folder about this often
LOCKSTEP = 64  # AntMaze episodes stepped side by side; the expert acts for all of them in one call
CHUNK = re.compile(r'\d{7}\.npz')  # a finished chunk of kept episodes: the number of episodes after it
MAKING_ROWS_PER_S = dict(pointmaze=2700, antmaze=1900, manipulation=250, visual=3.4)  # two cores: performance.md
SMALL_DATA = 'data-small'  # where making_time puts its small set: not OGBench's folder, nor its size


def recipes():
    """Every dataset this tool makes, with the settings of OGBench's commands.sh: name -> recipe. The episodes and
    rows per episode are ota.py's `ogbench_episodes` (making_time times them)."""
    table = {}
    for robot, noise in (('pointmaze', 0.5), ('antmaze', 0.2)):
        for maze in MAZES:
            table[f'{robot}-{maze}-navigate'] = dict(family=robot, kind='navigate', noise=noise)
            table[f'{robot}-{maze}-stitch'] = dict(family=robot, kind='stitch', noise=noise)
            if robot == 'antmaze' and maze != 'giant':
                table[f'antmaze-{maze}-explore'] = dict(family=robot, kind='explore', noise=1.0)
    for env, p_random_action in P_RANDOM_ACTION.items():
        for visual in ('', 'visual-'):
            table[f'{visual}{env}-play'] = dict(
                family='manipulation',
                env=env,
                kind='play',
                noise=0.1,
                noise_smoothing=0.5,
                p_random_action=0.0,
            )
            table[f'{visual}{env}-noisy'] = dict(
                family='manipulation',
                env=env,
                kind='noisy',
                noise=0.1,
                min_norm=0.4,
                p_random_action=p_random_action,
            )
    for name, recipe in table.items():
        _, recipe['episodes'], recipe['max_episode_steps'] = ota.ogbench_episodes(name)
    return table


def making_time(task, episodes=None, rows=None):
    """' (about 3.6 h on 2 CPUs; ...)': how long this tool takes to make `task`'s dataset of `episodes` episodes of
    `rows` rows (default: OGBench's size) on this machine, from the rows per second measured on two cores, scaled by
    the number of CPUs, and, where that is over an hour, a smaller set of about ten minutes by --episodes (pixels:
    two episodes of 101 rows, the README's small pixel run); '' for a task that the tool does not make."""
    size = ota.ogbench_episodes(task)
    if size is None:
        return ''
    family, episodes, rows = size[0], episodes or size[1], rows or size[2]
    cpus = os.cpu_count() or 1
    rows_per_s = MAKING_ROWS_PER_S[family] * cpus / 2

    def seconds(episodes, rows):  # the training file and its validation file, of episodes // 10 more episodes
        return (episodes + max(1, episodes // 10)) * rows / rows_per_s

    whole = seconds(episodes, rows)
    text = f' ({ota.duration(whole)} on {cpus} CPUs'
    if whole > 3600:
        small_rows = 101 if family == 'visual' else rows
        small = max(1, int(600 * rows_per_s / (1.1 * small_rows)))
        small = max(n for n in (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000) if n <= small)
        if family == 'visual':  # a check of the pixel path, not a set to learn from: the README's, on any machine
            small = 2
        shorter = ' --max_episode_steps 101' if family == 'visual' else ''
        scale = (
            '--steps 20 --batch_size 8 --log_every 10 --eval_episodes 1 --max_episode_steps 20'
            if family == 'visual'
            else '--preset cpu --steps 2000 --eval_episodes 5'
        )
        text += (
            f'; a small set of {small} episodes in {ota.duration(seconds(small, small_rows))}, in a folder of its '
            f'own: `python tools/make_dataset.py {task} --dataset_dir {SMALL_DATA} --episodes {small}{shorter}`, '
            f'then a run of minutes on it: `python ota.py --task {task} --dataset_dir {SMALL_DATA} --out '
            f'runs/small-{task} {scale}`'
        )
    return text + ')'


def recipe_of(task):
    """The recipe of task (with or without -v0), or a one-line refusal."""
    task = task.removesuffix('-v0')
    table = recipes()
    if task in table:
        return task, table[task]
    robot = task.removeprefix('visual-').split('-')[0]
    if robot in EXPERT_MAZES:
        raise ota.UserError(
            f'{task}: {EXPERT_MAZES[robot]}; where there is internet, '
            f"ogbench.download_datasets(['{task}-v0']) fetches OGBench's published files: copy both "
            'into --dataset_dir'
        )
    close = difflib.get_close_matches(task, table, n=3, cutoff=0.5)
    raise ota.UserError(
        f'unknown task {task!r}'
        + (f'; did you mean {", ".join(close)}?' if close else '; python tools/make_dataset.py --list shows them')
    )


# -------------------------------------------------------------------------------------------------------- PointMaze


def maze_cells(maze):
    """The free cells of a maze map, row by row, and those of them that are vertex cells (not the middle of a
    straight corridor): the starts and the navigate goals of generate_locomaze.py."""
    cells = [(i, j) for i in range(maze.shape[0]) for j in range(maze.shape[1]) if maze[i, j] == 0]

    def corridor(i, j):
        vertical = maze[i - 1, j] == 0 and maze[i + 1, j] == 0 and maze[i, j - 1] == 1 and maze[i, j + 1] == 1
        return vertical or (maze[i, j - 1] == 0 and maze[i, j + 1] == 0 and maze[i - 1, j] == 1 and maze[i + 1, j] == 1)

    return cells, [cell for cell in cells if not corridor(*cell)]


def cells_at(maze, start, distance):
    """The free cells at `distance` steps from start, breadth-first, in the order the search finds them."""
    steps, queue, found = {start: 0}, deque([start]), []
    while queue:
        i, j = queue.popleft()
        for cell in ((i - 1, j), (i, j - 1), (i + 1, j), (i, j + 1)):
            if maze[cell] == 0 and cell not in steps:
                steps[cell] = steps[(i, j)] + 1
                queue.append(cell)
                if steps[cell] == distance:
                    found.append(cell)
    return found


def oracle_direction(env):
    """The unit direction from the point to the maze oracle's subgoal toward the current goal."""
    u = env.unwrapped
    subgoal, _ = u.get_oracle_subgoal(u.get_xy(), u.cur_goal_xy)
    direction = subgoal - u.get_xy()
    return direction / (np.linalg.norm(direction) + 1e-6)


class MazeEpisode:
    """One episode of generate_locomaze.py, stepped from outside, so that an expert can act for many at once.
    expert_input() is what the expert sees: the state without x-y, and the unit direction to the maze oracle's
    subgoal (explore: a random direction, held for 10 steps). step(action) adds N(0, noise^2), clips, steps, draws a
    new goal when navigate's is reached, and keeps the row. The draws come from rng in generate_locomaze.py's order:
    start, goal, the reset's seed, then per step (explore's direction), the noise, (a new goal).
    With task_id, an evaluation episode instead: ota.reset_env's start toward that goal, which ends there.
    The maze itself draws from numpy's global generator (the start's and goals' noise, the teleporters): with
    numpy_seed, the episode keeps a state of its own of it, so that episodes stepped in turn do not share it."""

    def __init__(self, env, recipe, rng, cells, vertices, task_id=None, numpy_seed=None):
        self.env, self.recipe, self.rng, self.vertices = env, recipe, rng, vertices
        self.numpy_state = None if numpy_seed is None else np.random.RandomState(numpy_seed).get_state()
        with self.own_numpy():
            if task_id is not None:
                self.ob, self.goal = ota.reset_env(env, task_id, int(rng.integers(2**31)))
            else:
                start = cells[rng.integers(len(cells))]
                if recipe['kind'] == 'stitch':
                    near = cells_at(env.unwrapped.maze_map, start, 4)
                    goal = near[rng.integers(len(near))] if near else start
                else:
                    goal = vertices[rng.integers(len(vertices))]
                self.ob, _ = env.reset(
                    seed=int(rng.integers(2**31)), options=dict(task_info=dict(init_ij=start, goal_ij=goal))
                )
        self.rows, self.reached, self.direction = [], 0, None

    @contextlib.contextmanager
    def own_numpy(self):
        if self.numpy_state is None:
            yield
            return
        np.random.set_state(self.numpy_state)
        try:
            yield
        finally:
            self.numpy_state = np.random.get_state()

    def expert_input(self):
        if self.recipe['kind'] != 'explore':
            self.direction = oracle_direction(self.env)
        elif len(self.rows) % 10 == 0:
            direction = self.rng.standard_normal(2)
            self.direction = direction / (np.linalg.norm(direction) + 1e-6)
        return np.concatenate([self.env.unwrapped.get_ob(ob_type='states')[2:], self.direction])

    def step(self, action):
        """Returns whether the episode has ended."""
        if self.recipe['noise']:
            action = action + self.rng.normal(0, self.recipe['noise'], action.shape)
        action = np.clip(action, -1, 1)
        with self.own_numpy():
            next_ob, _, terminated, truncated, info = self.env.step(action)
            if info['success'] and self.recipe['kind'] == 'navigate':
                self.env.unwrapped.set_goal(self.vertices[self.rng.integers(len(self.vertices))])
        done = terminated or truncated
        if info['success']:
            self.reached = self.reached + 1 if self.recipe['kind'] == 'navigate' else 1
        self.rows.append((self.ob, action, done, info['prev_qpos'], info['prev_qvel']))
        self.ob = next_ob
        return done

    def arrays(self):
        return episode_arrays(self.rows, ('observations', 'actions', 'terminals', 'qpos', 'qvel'))


def pointmaze_episode(env, recipe, rng, cells, vertices):
    """One episode of the point, whose oracle action is the direction itself (generate_locomaze.py's actor_fn for
    the point). Returns its rows and the goals reached (navigate: every one; stitch: 1 if reached)."""
    episode = MazeEpisode(env, recipe, rng, cells, vertices)
    while not episode.step(episode.expert_input()[-2:]):
        pass
    return episode.arrays(), episode.reached


def pointmaze_episodes(env, recipe, seed, start, total, state):
    """Episodes start..total-1 from one stream (state: where a stopped run left it, or None to start at seed):
    yields each one's arrays, goals reached, the stream's state after it, and True (each episode ends its batch)."""
    if state is None:
        rng = np.random.default_rng(seed)
        np.random.seed(seed)
    else:
        rng = restore_generator_state(state)
    cells, vertices = maze_cells(env.unwrapped.maze_map)
    for _ in range(start, total):
        arrays, reached = pointmaze_episode(env, recipe, rng, cells, vertices)
        yield arrays, reached, generator_state(rng), True


def generator_state(rng):
    """rng's state and numpy's global generator's, as one JSON text: what the next PointMaze episode draws from."""
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    return json.dumps(dict(rng=rng.bit_generator.state, numpy=[name, keys.tolist(), pos, has_gauss, gauss]))


def restore_generator_state(text):
    state = json.loads(text)
    name, keys, pos, has_gauss, gauss = state['numpy']
    np.random.set_state((name, np.array(keys, np.uint32), pos, has_gauss, gauss))
    rng = np.random.default_rng()
    rng.bit_generator.state = state['rng']
    return rng


# ----------------------------------------------------------------------------------------------------- Manipulation


def oracles(env, recipe):
    """generate_manipspace.py's oracles for the environment: its task type -> oracle."""
    from ogbench.manipspace.oracles.markov.button_markov import ButtonMarkovOracle
    from ogbench.manipspace.oracles.markov.cube_markov import CubeMarkovOracle
    from ogbench.manipspace.oracles.markov.drawer_markov import DrawerMarkovOracle
    from ogbench.manipspace.oracles.markov.window_markov import WindowMarkovOracle
    from ogbench.manipspace.oracles.plan.button_plan import ButtonPlanOracle
    from ogbench.manipspace.oracles.plan.cube_plan import CubePlanOracle
    from ogbench.manipspace.oracles.plan.drawer_plan import DrawerPlanOracle
    from ogbench.manipspace.oracles.plan.window_plan import WindowPlanOracle

    name = recipe['env']
    if recipe['kind'] == 'noisy':
        norm = dict(min_norm=recipe['min_norm'])
        if name.startswith('cube'):
            return dict(cube=CubeMarkovOracle(env=env, **norm))
        if name == 'scene':
            return dict(
                cube=CubeMarkovOracle(env=env, max_step=100, **norm),
                button=ButtonMarkovOracle(env=env, **norm),
                drawer=DrawerMarkovOracle(env=env, **norm),
                window=WindowMarkovOracle(env=env, **norm),
            )
        return dict(button=ButtonMarkovOracle(env=env, gripper_always_closed=True, **norm))
    noise = dict(noise=recipe['noise'], noise_smoothing=recipe['noise_smoothing'])
    if name.startswith('cube'):
        return dict(cube=CubePlanOracle(env=env, **noise))
    if name == 'scene':
        return dict(
            cube=CubePlanOracle(env=env, **noise),
            button=ButtonPlanOracle(env=env, **noise),
            drawer=DrawerPlanOracle(env=env, **noise),
            window=WindowPlanOracle(env=env, **noise),
        )
    return dict(button=ButtonPlanOracle(env=env, gripper_always_closed=True, **noise))


def episode_seed(seed, episode, attempt):
    return int(np.random.SeedSequence([seed, episode, attempt]).generate_state(1)[0])


def healthy(qpos):
    """scene's health check: the cube never goes too far right, nor too far left outside the drawer."""
    y, z = qpos[:, 15], qpos[:, 16]
    return not ((y >= 0.29).any() or ((y <= -0.3) & ((z < 0.06) | (z > 0.08))).any())


def manipulation_episode(env, recipe, seed, episode):
    """One episode of generate_manipspace.py, a function of (seed, episode) alone; scene redraws an unhealthy one
    with the next attempt's seed. Returns its rows and the subtasks the oracle completed."""
    for attempt in range(1000):
        arrays, completed = manipulation_attempt(env, recipe, episode_seed(seed, episode, attempt))
        if recipe['env'] != 'scene' or healthy(arrays['qpos']):
            return arrays, completed
    raise RuntimeError(f'episode {episode}: 1000 unhealthy attempts')


def manipulation_attempt(env, recipe, seed):
    np.random.seed(seed)
    env.action_space.seed(seed)  # one space, kept by ota.make_env
    ob, info = env.reset(seed=seed)
    p_stack = (
        np.random.uniform(*P_STACK[recipe['env']])
        if recipe['env'] in P_STACK
        else (0.0 if recipe['env'] == 'cube-single' else 0.5)
    )
    noisy = recipe['kind'] == 'noisy'
    xi = np.random.uniform(0, recipe['noise']) if noisy else None
    by_task = oracles(env, recipe)
    agent = by_task[info['privileged/target_task']]
    agent.reset(ob, info)
    buttons = hasattr(env.unwrapped, '_cur_button_states')
    rows, done, completed = [], False, 0
    while not done:
        if np.random.rand() < recipe['p_random_action']:
            action = env.action_space.sample()
        else:
            action = np.array(agent.select_action(ob, info))
            if noisy:
                action = action + np.random.normal(0, [xi, xi, xi, xi * 3, xi * 10], action.shape)
        action = np.clip(action, -1, 1)
        next_ob, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        if agent.done:
            agent_ob, agent_info = env.unwrapped.set_new_target(p_stack=p_stack)
            agent = by_task[agent_info['privileged/target_task']]
            agent.reset(agent_ob, agent_info)
            completed += 1
        rows.append(
            (ob, action, done, info['prev_qpos'], info['prev_qvel'], *([info['prev_button_states']] if buttons else []))
        )
        ob = next_ob
    keys = ('observations', 'actions', 'terminals', 'qpos', 'qvel', 'button_states')
    return episode_arrays(rows, keys[: len(rows[0])]), completed


def data_commands(envs, command, args):
    """The data workers' commands for ota.EnvPool, with one entry per environment (None: idle):
    'episode' with (recipe, seed, episode) -> a manipulation episode's (rows, subtasks completed);
    'maze_start' with (recipe, seed, episode, task_id) -> the expert's input; 'maze_step' with the expert's action ->
    the next input, or None once the episode has ended; 'maze_rows' -> (rows, goals reached)."""
    if command == 'episode':
        return [None if a is None else manipulation_episode(env, *a) for env, a in zip(envs, args)]
    if command == 'maze_start':
        for env, a in zip(envs, args):
            env.maze_episode = None if a is None else ant_episode(env, *a)
        return [None if a is None else env.maze_episode.expert_input() for env, a in zip(envs, args)]
    if command == 'maze_step':
        return [
            None if a is None or env.maze_episode.step(a) else env.maze_episode.expert_input()
            for env, a in zip(envs, args)
        ]
    assert command == 'maze_rows'
    return [None if a is None else (env.maze_episode.arrays(), env.maze_episode.reached) for env, a in zip(envs, args)]


# ---------------------------------------------------------------------------------------------------------- AntMaze


def ant_episode(env, recipe, seed, episode, task_id=None):
    """An ant episode of its own seeds (as a manipulation episode's), so that any split over workers gives the same
    bytes."""
    cells, vertices = maze_cells(env.unwrapped.maze_map)
    return MazeEpisode(
        env,
        recipe,
        np.random.default_rng(episode_seed(seed, episode, 0)),
        cells,
        vertices,
        task_id,
        numpy_seed=episode_seed(seed, episode, 1),
    )


def drive(pool, act, starts):
    """Episodes started by pool.run('maze_start', starts) (LOCKSTEP entries, None: idle), stepped together until
    all have ended, the expert acting for all in one call per step on a batch of fixed shape (so that an episode's
    actions do not depend on the others'). Returns their (rows, goals reached)."""
    inputs = pool.run('maze_start', starts)
    blank = next(x for x in inputs if x is not None) * 0
    while any(x is not None for x in inputs):
        actions = np.asarray(act(np.stack([blank if x is None else x for x in inputs]).astype(np.float32)))
        inputs = pool.run('maze_step', [None if x is None else a for x, a in zip(inputs, actions)])
    return pool.run('maze_rows', starts)


def expert_actor(path):
    """The expert of tools/train_expert.py as a jitted function of a batch of expert inputs, and its file's sum."""
    actor, settings = train_expert.load_expert(path)
    return functools.partial(train_expert.expert_action, actor, settings=settings), sha256(path)


def ant_episodes(task, recipe, seed, start, total, workers, expert, env_kwargs):
    """Episodes start..total-1, LOCKSTEP at a time over worker processes (ota.EnvPool): yields each one's arrays,
    goals reached, None and whether it is the last of its batch (a stop keeps the whole batch), in episode order."""
    pool = ota.EnvPool(task, recipe['max_episode_steps'], LOCKSTEP, workers, commands=data_commands, **env_kwargs)
    try:
        for first in range(start, total, LOCKSTEP):
            batch = range(first, min(first + LOCKSTEP, total))
            starts = [(recipe, seed, e) for e in batch] + [None] * (LOCKSTEP - len(batch))
            results = drive(pool, expert, starts)[: len(batch)]
            for i, (arrays, reached) in enumerate(results):
                yield arrays, reached, None, i == len(results) - 1
    finally:
        pool.close()


def check_expert(task, path, episodes, workers, seed=0):
    """The expert as the recipe drives it, without noise, from each evaluation goal's start toward that goal
    (the task's time limit; an episode ends at the goal): the success rate per goal."""
    expert, digest = expert_actor(path)
    env = ota.make_env(task)
    goals = range(1, len(env.unwrapped.task_infos) + 1)
    env.close()
    recipe = dict(kind='evaluate', noise=0.0)
    starts = [(recipe, seed, goal * 1000 + i, goal) for goal in goals for i in range(episodes)]
    pool = ota.EnvPool(task, None, LOCKSTEP, workers, commands=data_commands)
    successes = []
    try:
        for first in range(0, len(starts), LOCKSTEP):
            part = starts[first : first + LOCKSTEP]
            results = drive(pool, expert, part + [None] * (LOCKSTEP - len(part)))
            successes += [reached for _, reached in results[: len(part)]]
    finally:
        pool.close()
    rates = [float(np.mean(successes[i * episodes : (i + 1) * episodes])) for i in range(len(goals))]
    print(f'{task}: expert {path} (sha256 {digest[:12]}), oracle directions, no noise, {episodes} episodes per goal')
    for goal, rate in zip(goals, rates):
        print(f'  goal {goal}: success {rate:.0%}')
    print(f'  mean: {np.mean(rates):.0%}')
    return rates


# ------------------------------------------------------------------------------------------------------ The dataset


def manipulation_episodes(task, recipe, seed, start, total, workers, env_kwargs):
    """Episodes start..total-1, `workers` at a time side by side in worker processes (ota.EnvPool): yields each
    one's arrays, subtasks completed, None and whether it is the last of its batch, in episode order."""
    pool = ota.EnvPool(task, recipe['max_episode_steps'], workers, workers, commands=data_commands, **env_kwargs)
    try:
        for first in range(start, total, workers):
            batch = range(first, min(first + workers, total))
            results = pool.run('episode', [(recipe, seed, e) for e in batch] + [None] * (workers - len(batch)))
            results = results[: len(batch)]
            for i, (arrays, completed) in enumerate(results):
                yield arrays, completed, None, i == len(results) - 1
    finally:
        pool.close()


# ------------------------------------------------------------------------------------------------------ The dataset


def episode_arrays(rows, keys):
    """Rows of (observation, action, terminal, ...) -> arrays with OGBench's dtypes."""
    dtypes = dict(terminals=bool, button_states=np.int64)
    columns = {key: np.array(column) for key, column in zip(keys, zip(*rows))}
    return {
        key: column.astype(np.uint8 if column.dtype == np.uint8 else dtypes.get(key, np.float32))
        for key, column in columns.items()
    }


def remove_kept(folder, force=False):
    """A folder of kept episodes, its settings.json first; without force, only the files this tool writes (a folder
    holding others stays, and kept_settings refuses it)."""
    if force:
        shutil.rmtree(folder, ignore_errors=True)
        return
    with contextlib.suppress(FileNotFoundError):
        os.remove(os.path.join(folder, 'settings.json'))
    for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        if kept_file(name):
            os.remove(os.path.join(folder, name))
    with contextlib.suppress(OSError):
        os.rmdir(folder)


def sha256(path):
    digest = hashlib.sha256()
    with open(path, 'rb') as f:
        for block in iter(lambda: f.read(1 << 20), b''):
            digest.update(block)
    return digest.hexdigest()


def warn(message):
    print(f'make_dataset.py: warning: {message}', file=sys.stderr, flush=True)


def kept_settings(folder, force=False):
    """The settings recorded in a folder of kept episodes, or {} where it or its settings.json is missing. A file of
    the folder's name, a settings.json that cannot be read (this tool writes it whole, by a rename) and a folder
    that holds files this tool does not write are refused, unless --force: they are no folder of this tool's, and
    nothing in them is deleted."""
    if os.path.lexists(folder) and not os.path.isdir(folder):
        raise ota.UserError(
            f'{folder} is a file, where this tool keeps the episodes of a run in progress; move it away or delete it'
        )
    if force or not os.path.isdir(folder):
        return {}
    foreign = sorted(name for name in os.listdir(folder) if not kept_file(name))
    if foreign:
        raise ota.UserError(
            f'{folder} holds files that this tool does not write ({", ".join(foreign[:3])}); move them away, or give '
            '--force to delete the folder'
        )
    path = os.path.join(folder, 'settings.json')
    try:
        with open(path) as f:
            settings = json.load(f)
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as e:
        raise ota.UserError(
            f'{path} cannot be read ({type(e).__name__}), and this tool writes it whole: move the folder away, or '
            'give --force to delete it'
        ) from None
    if not isinstance(settings, dict):
        raise ota.UserError(f'{path} holds no settings of this tool: move the folder away, or give --force')
    return settings


def kept_file(name):
    """Whether `name` is a file that this tool writes into a folder of kept episodes."""
    stem = name.removesuffix('.tmp')
    return stem in ('settings.json', 'written.json') or bool(CHUNK.fullmatch(stem.removeprefix('.')))


def made_record(folder, task):
    """TASK-v0.made.json beside the dataset files: the settings that made them and their sha256, written once both
    are whole and before the kept episodes are removed. With it, the same command knows its finished files after
    a stop at any point of that clean-up."""
    return os.path.join(folder, f'{task}-v0.made.json')


def made_with(record, paths):
    """The settings that a made record gives for `paths`, where the files are still those it names; else None."""
    try:
        with open(record) as f:
            made = json.load(f)
        hashes = made['sha256']
        if all(hashes.get(os.path.basename(path)) == sha256(path) for path in paths):
            return made['settings']
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass
    return None


class Episodes:
    """The episodes made so far, kept in `folder` (TASK-v0.partial/ beside the files) in chunks saved about every
    SAVE_SECONDS, with the settings that made them: a stopped run goes on from them, with the same bytes. The folder
    also records the dataset files written from them (written.json), and is removed once both are written."""

    def __init__(self, folder, settings, force):
        self.folder, self.chunks, self.pending, self.saved = folder, [], [], time.time()
        recorded = kept_settings(folder, force)
        if recorded:
            if recorded != settings:
                raise ota.UserError(f'{folder} holds episodes made with other settings; give --force to discard them')
            self.chunks = self.finished_chunks()
        else:
            self.remove(force)
            os.makedirs(folder)
            common.write_json(
                os.path.join(folder, 'settings.json'),
                settings,
                'the files written before stay whole, and the same command goes on from them',
            )

    def remove(self, force=False):
        """The folder, its settings.json first: a stop halfway leaves a folder without settings, which holds nothing
        to go on from and is made anew. Only this tool's own files are removed, by name, unless --force."""
        remove_kept(self.folder, force)

    def finished_chunks(self):
        """The chunks that a resumed run goes on from: the finished ones (renamed once whole), each following the one
        before from episode 0. A temporary chunk (a process stopped while it wrote it) is removed, and a damaged chunk
        (a machine that went down before its disk had it) is removed with the chunks after it, each in one line of
        warning: their episodes are made again."""
        names = sorted(os.listdir(self.folder))
        for name in names:
            if name.startswith('.') and CHUNK.fullmatch(name[1:]):
                os.remove(os.path.join(self.folder, name))
                warn(
                    f'removed {os.path.join(self.folder, name)}, a chunk whose writing was cut short; its episodes '
                    'are made again'
                )
        finished, chunks, end = [name for name in names if CHUNK.fullmatch(name)], [], 0
        for i, name in enumerate(finished):
            problem = self.chunk_problem(name, end)
            if problem:
                for dropped in finished[i:]:
                    os.remove(os.path.join(self.folder, dropped))
                later = len(finished) - i - 1
                warn(
                    f'dropped {os.path.join(self.folder, name)} ({problem})'
                    f'{f" and the {later} chunks after it" if later else ""}; their episodes are made again'
                )
                break
            chunks.append(name)
            end = int(name[:7])
        return chunks

    def chunk_problem(self, name, start):
        """What is wrong with the finished chunk `name`, which should hold the episodes from `start` on; None if
        nothing. Every member is read through, so that a damaged byte shows as a failed CRC check."""
        path = os.path.join(self.folder, name)
        try:
            with zipfile.ZipFile(path) as archive:
                damaged = archive.testzip()
            if damaged is not None:
                return f'its {damaged} fails its CRC check'
            with np.load(path, allow_pickle=False) as chunk:
                end, lengths, rows = int(chunk['end']), chunk['lengths'], len(chunk['terminals'])
        except (zipfile.BadZipFile, KeyError, ValueError, OSError, EOFError) as e:
            return f'{type(e).__name__}: {e}'
        if end != int(name[:7]) or end - len(lengths) != start or int(np.sum(lengths)) != rows:
            return f'it does not hold episodes {start} to {int(name[:7]) - 1} whole'
        return None

    def done(self):
        """How many episodes are kept, and the generator state after the last one (PointMaze) or None."""
        if not self.chunks:
            return 0, None
        with np.load(os.path.join(self.folder, self.chunks[-1])) as last:
            return int(last['end']), str(last['state']) if 'state' in last else None

    def add(self, arrays, reached, end, state=None, final=False):
        self.pending.append((arrays, reached))
        if final or time.time() - self.saved > SAVE_SECONDS:
            name = f'{end:07d}.npz'
            merged = {key: np.concatenate([a[key] for a, _ in self.pending]) for key in self.pending[0][0]}
            lengths = [len(a['terminals']) for a, _ in self.pending]
            extra = {} if state is None else dict(state=np.array(state))
            temporary = os.path.join(self.folder, f'.{name}')
            try:
                with open(temporary, 'wb') as f:
                    np.savez(f, **merged, lengths=lengths, end=end, reached=[r for _, r in self.pending], **extra)
                    f.flush()
                    os.fsync(f.fileno())  # on disk before the rename: whole after a crash of the machine too
                os.replace(temporary, os.path.join(self.folder, name))
            except OSError as e:  # a full disk: no partial chunk stays to fill it
                ota.remove_if_there(temporary)
                raise ota.UserError(
                    f'cannot keep episodes {end - len(lengths)} to {end - 1} in {self.folder} ({e.strerror}); the '
                    'episodes kept before stay, and the same command goes on from them'
                ) from None
            self.chunks.append(name)
            self.pending, self.saved = [], time.time()

    def index(self):
        """Each kept episode's rows and goals reached (or subtasks completed), and the arrays' shapes and dtypes."""
        lengths, reached, shapes = [], [], {}
        for name in self.chunks:
            with np.load(os.path.join(self.folder, name)) as chunk:
                lengths.extend(chunk['lengths'].tolist())
                reached.extend(chunk['reached'].tolist())
                shapes = shapes or {
                    k: (chunk[k].shape[1:], chunk[k].dtype)
                    for k in chunk
                    if k not in ('lengths', 'end', 'state', 'reached')
                }
        return lengths, reached, shapes

    def split(self, train_episodes):
        """The kept episodes as the train and validation arrays (the first train_episodes episodes in the first),
        filled chunk by chunk, and the goals or subtasks reached per episode."""
        lengths, reached, shapes = self.index()
        cut = sum(lengths[:train_episodes])
        parts = [
            {k: np.empty((rows, *shape), dtype) for k, (shape, dtype) in shapes.items()}
            for rows in (cut, sum(lengths) - cut)
        ]
        row = 0
        for name in self.chunks:
            with np.load(os.path.join(self.folder, name)) as chunk:
                rows = len(chunk['terminals'])
                for key in shapes:
                    train_part = chunk[key][: max(0, cut - row)]
                    parts[0][key][row : row + len(train_part)] = train_part
                    parts[1][key][max(0, row - cut) : max(0, row + rows - cut)] = chunk[key][len(train_part) :]
                row += rows
        return parts[0], parts[1], reached

    def written(self):
        """The dataset files written from these episodes so far: file name -> sha256."""
        return ota.read_summary(self.folder, 'written.json')

    def record(self, path):
        written = dict(self.written(), **{os.path.basename(path): sha256(path)})
        common.write_json(
            os.path.join(self.folder, 'written.json'),
            written,
            'the files written before stay whole, and the same command goes on from them',
        )


class StopSignals(ota.StopSignals):
    """ota.StopSignals in this tool's terms: the first SIGINT or SIGTERM stops once the episodes in progress are kept
    (or the dataset file being written is whole); a second exits at once, and the episodes saved before stay."""

    def handle(self, signum, frame):
        name = signal.Signals(signum).name
        if self.received:
            print(
                f'\n{name} again: exiting now; the episodes saved so far are kept, and the same command goes on from '
                'them',
                file=sys.stderr,
                flush=True,
            )
            os._exit(128 + signum)
        self.received = name
        print(
            f'\n{name}: stopping once the episodes in progress are kept (send it again to exit at once)',
            file=sys.stderr,
            flush=True,
        )


def write_files(task, store, paths, train_episodes, stop):
    """The dataset files from the kept episodes, each written to a temporary file, renamed when whole and recorded in
    the kept folder; one recorded there and still as written is not written again. A stop is heard after each file."""
    written = store.written()
    missing = [
        path
        for path in paths
        if not (
            os.path.basename(path) in written
            and os.path.exists(path)
            and sha256(path) == written[os.path.basename(path)]
        )
    ]
    if not missing:
        return
    arrays = dict(zip(paths, store.split(train_episodes)[:2]))
    print(f'{task}: writing {", ".join(missing)}', flush=True)
    for path in missing:
        temporary = f'{path}.writing'
        try:
            with open(temporary, 'wb') as f:
                np.savez_compressed(f, **arrays[path])
            os.replace(temporary, path)
        except BaseException as e:  # a full disk, or an exception: no half-written file stays behind
            with contextlib.suppress(OSError):
                os.remove(temporary)
            if isinstance(e, OSError):
                raise ota.UserError(
                    f'cannot write {path} ({e.strerror}); the episodes stay kept, and the same '
                    'command writes the files from them'
                ) from None
            raise
        store.record(path)
        if stop.received:
            raise InterruptedError(stop.received)


def make(task, recipe, args, folder, expert=(None, None)):
    """Make task's episodes (continuing those kept in the resume folder) and write both files. Returns the paths.
    Existing files are refused without --force, unless the kept episodes are of these settings: a run that stopped
    in its final writes, which this one finishes (writing what is missing) to the same bytes. expert: AntMaze's
    expert_actor, read before any folder is made."""
    episodes, steps = recipe['episodes'], recipe['max_episode_steps']
    total = episodes + max(1, episodes // 10)
    manipulation = recipe['family'] == 'manipulation'
    kwargs = dict(terminate_at_goal=False, **(dict(mode='data_collection') if manipulation else {}))
    expert, digest = expert
    settings = dict(task=task, seed=args.seed, **recipe, **({'expert': digest} if digest else {}))
    kept = os.path.join(folder, f'{task}-v0.partial')
    paths = [os.path.join(folder, f'{task}-v0{suffix}.npz') for _, suffix in SPLITS]
    record = made_record(folder, task)
    for path in paths:  # what a kill while a file was written left, now stale (the dataset's lock is held)
        ota.remove_if_there(f'{path}.writing')
    recorded = kept_settings(kept, args.force)
    existing = [path for path in paths if os.path.exists(path)]
    if len(existing) == len(paths) and not args.force and made_with(record, paths) == settings:
        remove_kept(kept)  # what a stop in the last clean-up left
        print(f'{task}: {paths[0]} and {os.path.basename(paths[1])} are made with these settings ({record})')
        return paths
    if existing and not args.force and recorded != settings:  # kept episodes of these settings: a run to finish
        if os.path.isdir(kept) and not recorded:  # what a stop while the folder was removed leaves behind
            remove_kept(kept)
        raise ota.UserError(f'{existing[0]} exists; give --force to make it again')
    probe = renderer_check(task, steps, kwargs)
    store = Episodes(kept, settings, args.force)
    if digest:
        print(f'{task}: the expert is {args.expert} (sha256 {digest})')
    start, state = store.done()
    if start:
        print(f'{task}: going on from the {start} episodes kept in {kept}')
    if start < total:
        left = max(1, round(episodes * (total - start) / total))  # the time of what is left, not of the whole
        print(f'{task}: {total - start} episodes of {steps} steps to make{making_time(task, left, steps)}')
    if recipe['family'] == 'pointmaze' and start < total:
        episodes_made = pointmaze_episodes(probe, recipe, args.seed, start, total, state)
    else:
        probe.close()
        if start == total:
            episodes_made = (item for item in ())
        elif recipe['family'] == 'antmaze':
            episodes_made = ant_episodes(task, recipe, args.seed, start, total, args.workers, expert, kwargs)
        else:
            workers = max(1, min(args.workers or os.cpu_count() or 1, total - start))
            episodes_made = manipulation_episodes(task, recipe, args.seed, start, total, workers, kwargs)
    word = 'subtasks completed' if recipe['family'] == 'manipulation' else 'goals reached'
    bar, reached = ota.progress_bar(total, start, unit='episode'), []
    with StopSignals() as stop:
        for episode, (arrays, count, state, batch_end) in enumerate(episodes_made, start):
            stopping = bool(stop.received) and batch_end  # a batch's episodes are all finished: all are kept
            store.add(arrays, count, episode + 1, state, final=episode + 1 == total or stopping)
            reached.append(count)
            bar.update(1)
            bar.set_postfix_str(f'{word} per episode {np.mean(reached):.2f}', refresh=False)
            if stopping:
                episodes_made.close()
                raise InterruptedError(stop.received)
        bar.close()
        write_files(task, store, paths, episodes, stop)
        lengths, reached, _ = store.index()
        common.write_json(
            record,
            dict(settings=settings, sha256=store.written()),
            'the files written before stay whole, and the same command goes on from them',
        )
        store.remove()
        rows = sum(lengths[:episodes])
        print(
            f'{task}: {rows} training rows ({episodes} episode{"s" * (episodes != 1)} of {steps}) and '
            f'{sum(lengths) - rows} validation rows; {word} per episode: mean {np.mean(reached):.2f}, '
            f'min {min(reached)}, max {max(reached)}'
        )
        if stop.received:
            raise InterruptedError(stop.received, 'finished')
    return paths


# --------------------------------------------------------------------------------------- Checking a made dataset


STATISTICS = os.path.join(
    os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'docs', 'dataset-statistics.json'
)
MEAN_TOLERANCE = 4  # |a column's mean - the doc's| in standard errors of that difference: docs/datasets.md#checking


def file_statistics(path):
    """What a dataset file holds, in terms that agree across CPUs where its bytes do not: its rows, its episodes
    (terminals that are 1) and, per array, each column's mean, standard deviation and standard error (of an image,
    each channel's, over all its pixels), summed in float64 a piece of the file at a time. The standard error is
    that of a mean over independent episodes: the spread of the episodes' own means over the root of their count.
    With the file's sha256."""
    with zipfile.ZipFile(path) as archive:
        terminals = ota.read_array(archive, 'terminals', np.float64)
        episode_of_row = np.concatenate([[0], np.cumsum(terminals[:-1])]).astype(np.int64)
        episodes = int(episode_of_row[-1]) + 1
        episode_rows = np.bincount(episode_of_row, minlength=episodes)
        arrays = {}
        for entry in sorted(archive.namelist()):
            name = entry.removesuffix('.npy')
            with archive.open(entry) as f:
                shape, fortran_order, stored = ota.read_npy_header(f)
                columns = shape[-1] if len(shape) > 1 else 1
                pixels = math.prod(shape[1:]) // columns
                row_sums = np.zeros((episodes, columns))
                squares = np.zeros(columns)
                for start, piece in ota.array_pieces(f, name, shape, fortran_order, stored):
                    values = piece.reshape(len(piece), pixels, columns).astype(np.float64)
                    episode = episode_of_row[start : start + len(piece)]
                    per_row = values.sum(1)
                    for column in range(columns):
                        row_sums[:, column] += np.bincount(episode, per_row[:, column], minlength=episodes)
                    squares += np.einsum('rpc,rpc->c', values, values)  # no second copy of the piece
            count = shape[0] * pixels
            mean = row_sums.sum(0) / count
            std = np.sqrt(np.maximum(squares / count - mean**2, 0))
            episode_means = row_sums / (episode_rows[:, None] * pixels)
            error = episode_means.std(0) / math.sqrt(episodes)
            arrays[name] = dict(
                per='channel' if len(shape) > 2 else 'column',
                mean=mean.tolist(),
                std=std.tolist(),
                standard_error=error.tolist(),
            )
    return dict(sha256=sha256(path), rows=len(terminals), episodes=int(terminals.sum()), arrays=arrays)


def comparisons(made, expected_rows, expected_episodes, reference):
    """(line, agrees) for one made file's statistics against its recipe's size and the doc's statistics (reference,
    or None where the doc has none for this task)."""
    lines = [
        (f'rows {made["rows"]:,} (the recipe: {expected_rows:,})', made['rows'] == expected_rows),
        (f'episodes {made["episodes"]:,} (the recipe: {expected_episodes:,})', made['episodes'] == expected_episodes),
    ]
    if reference is None:
        return lines
    if made['arrays'].keys() != reference['arrays'].keys():
        lines.append((f'arrays {", ".join(made["arrays"])} (the doc: {", ".join(reference["arrays"])})', False))
        return lines
    for name, listed in reference['arrays'].items():
        ours = made['arrays'][name]
        difference = np.abs(np.array(ours['mean']) - np.array(listed['mean']))
        error = np.hypot(ours['standard_error'], listed['standard_error'])
        off = np.where(difference == 0, 0.0, difference / np.maximum(error, 1e-300))
        plural = 's' * (len(difference) != 1)
        lines.append(
            (
                f'{name}: {len(difference)} {listed["per"]} mean{plural} within {off.max():.2f} standard errors of the '
                f"doc's (tolerance {MEAN_TOLERANCE})",
                bool(off.max() <= MEAN_TOLERANCE),
            )
        )
    return lines


def read_statistics():
    """The doc's statistics of made datasets, task -> {cpu, files: {train, val}}; empty where there are none yet."""
    if not os.path.exists(STATISTICS):
        return {}
    with open(STATISTICS) as f:
        return json.load(f)


def check_made(task, recipe, folder, statistics=None):
    """Check task's two made files against the recipe's sizes and the doc's statistics, printing each check and its
    verdict; True where every check agrees. The bytes are compared too, but only said: they differ across CPUs.
    statistics: the files' file_statistics by split, where they are computed already (--record)."""
    documented = read_statistics().get(task)
    train_episodes = recipe['episodes']
    differ = 0
    checks = 0
    for (split, _), path in zip(SPLITS, made_paths(task, folder)):
        reference = documented['files'][split] if documented else None
        made = statistics[split] if statistics else file_statistics(path)
        said = f'sha256 {made["sha256"][:16]}...'
        if reference is not None and made['sha256'] == reference['sha256']:
            said += ', the bytes the doc lists'
        elif reference is not None:
            said += f", other bytes than the doc's {reference['sha256'][:16]}... (bytes differ across CPUs)"
        print(f'{path}: {said}')
        episodes = train_episodes if split == 'train' else max(1, train_episodes // 10)
        for line, ok in comparisons(made, episodes * recipe['max_episode_steps'], episodes, reference):
            print(f'  {"ok  " if ok else "DIFF"} {line}')
            differ += not ok
            checks += 1
    where = f'made on {documented["cpu"]}' if documented else 'none for this task, so rows and episodes only'
    print(f"the doc's statistics: {os.path.relpath(STATISTICS)} ({where})")
    against = 'the recipe' + ' and the doc' * bool(documented)
    if differ:
        print(f'{task}: {differ} of {checks} checks DIFFER from {against}')
    else:
        print(f'{task}: all {checks} checks agree with {against}')
    agree = not differ
    return agree


def made_paths(task, folder):
    """The paths of task's two dataset files in folder, or a one-line refusal naming the first that is missing."""
    paths = [os.path.join(folder, f'{task}-v0{suffix}.npz') for _, suffix in SPLITS]
    for path in paths:
        if not os.path.exists(path):
            where = '' if folder == os.path.expanduser(ota.Config.dataset_dir) else f' --dataset_dir {folder}'
            raise ota.UserError(f'{path} is not there: make it first (python tools/make_dataset.py {task}{where})')
        ota.array_headers(path)  # a file that is not an OGBench dataset is refused in one line
    return paths


def record_made(task, folder, cpu):
    """Write the statistics of task's two made files into the doc's file, as its reference made on `cpu`; returns
    them by split."""
    documented = read_statistics()
    files = {split: file_statistics(path) for (split, _), path in zip(SPLITS, made_paths(task, folder))}
    documented[task] = dict(cpu=cpu, files=files)
    common.write_json(STATISTICS, dict(sorted(documented.items())), 'the file is as it was')
    return files


def renderer_check(task, steps, kwargs):
    """The environment, made here once: a visual task renders its first observation, which fails without an
    off-screen renderer (EGL or OSMesa)."""
    try:
        return ota.make_env(task, steps, **kwargs)
    except Exception as e:  # MuJoCo's renderer raises its own types, which differ between EGL and OSMesa
        if not task.startswith('visual-'):
            raise
        raise ota.UserError(
            f'{task} renders its observations with MuJoCo off screen (MUJOCO_GL='
            f'{os.environ.get("MUJOCO_GL")}), which failed here ({type(e).__name__}: '
            f'{str(e).splitlines()[0] if str(e) else ""}); install EGL or OSMesa '
            '(apt-get install libegl1 libosmesa6) or set MUJOCO_GL'
        ) from None


def hold_dataset(folder, task):
    """One writer per dataset: ota.hold_lock on the file .TASK-v0.lock in the dataset folder, taken before anything
    is written. release_dataset removes the file again, as the folder is shared by many datasets (ogbench's own
    included); a lock file that its holder removed between this process's opening it and locking it is taken again,
    so that two processes never hold locks on two files of one name. Returns (path, open lock file)."""
    path = os.path.join(folder, f'.{task}-v0.lock')
    while True:
        handle = ota.hold_lock(path, f'dataset {task}-v0 in {folder}')
        try:
            if os.path.samestat(os.stat(path), os.fstat(handle.fileno())):
                return path, handle
        except FileNotFoundError:
            pass
        ota.release_lock(handle)


def release_dataset(lock):
    """Remove the lock file while still holding it, then let the lock go (a caller may make the dataset again in
    this process)."""
    path, handle = lock
    with contextlib.suppress(FileNotFoundError):
        os.remove(path)
    ota.release_lock(handle)


def parse(argv):
    parser = ota.Parser(description="Make an OGBench dataset here, offline, by OGBench's recipe (data_gen_scripts/).")
    parser.add_argument('task', nargs='?', help='the dataset, e.g. pointmaze-medium-navigate (with or without -v0)')
    parser.add_argument(
        '--dataset_dir',
        default=ota.Config.dataset_dir,
        help=f'where the two .npz files go (default: {ota.Config.dataset_dir}, where ogbench looks)',
    )
    parser.add_argument(
        '--seed', type=common.seed_number, default=0, help='the same seed gives the same bytes (default: 0)'
    )
    parser.add_argument('--episodes', type=int, help="training episodes (default: OGBench's commands.sh)")
    parser.add_argument(
        '--max_episode_steps', type=int, help="rows per episode (default: OGBench's commands.sh: 1001, or 201 and 2001)"
    )
    parser.add_argument('--workers', type=int, help='processes for manipulation episodes (default: one per CPU)')
    expert = os.path.relpath(train_expert.EXPERT)
    parser.add_argument(
        '--expert', default=expert, help=f'AntMaze: the ant expert of tools/train_expert.py (default: {expert})'
    )
    parser.add_argument(
        '--check_expert',
        type=int,
        metavar='EPISODES',
        help="AntMaze: instead of a dataset, the expert's success on each evaluation goal over "
        'EPISODES episodes, with the oracle directions and no noise',
    )
    parser.add_argument(
        '--force', action='store_true', help='make it again over existing files, discarding the kept episodes'
    )
    parser.add_argument('--list', action='store_true', help='print every dataset this tool makes, and exit')
    parser.add_argument(
        '--check',
        action='store_true',
        help="check the made files in --dataset_dir against the recipe's rows and episodes and the per-column "
        'means of docs/dataset-statistics.json, which agree across CPUs where the bytes do not, and exit',
    )
    parser.add_argument(
        '--record',
        metavar='CPU',
        help="write the made files' statistics into docs/dataset-statistics.json as the task's reference, made on "
        'CPU (its model, e.g. "AMD EPYC, CPU family 25"), and exit',
    )
    return parser.parse_args(argv)


def missing_folders(folder):
    """The folders that os.makedirs(folder) would make: folder and each one above it that is missing."""
    missing = []
    while not os.path.exists(folder):
        missing.append(folder)
        folder = os.path.dirname(os.path.abspath(folder))
    return missing


def remove_if_empty(folders):
    """A refused run leaves no folder of its own: each of `folders` that it made and that is empty is removed, the
    deepest first."""
    for folder in sorted(folders, key=lambda path: -os.path.abspath(path).count(os.sep)):
        with contextlib.suppress(OSError):
            os.rmdir(folder)


def main(argv=None):
    lock, made = None, []
    try:
        args = parse(argv)
        if args.list:
            for name, recipe in recipes().items():
                how_long = making_time(name).removeprefix(' (').split(';')[0].removesuffix(')')
                print(f'{name:32s} {recipe["episodes"]:5d} x {recipe["max_episode_steps"]:<5d} {how_long}')
            return
        if not args.task:
            raise ota.UserError('name the task, e.g. python tools/make_dataset.py pointmaze-medium-navigate')
        task, recipe = recipe_of(args.task)
        folder = os.path.expanduser(args.dataset_dir)
        if args.check_expert is not None:
            if recipe['family'] != 'antmaze' or args.check_expert < 1:
                raise ota.UserError('--check_expert takes an AntMaze task and a number of episodes of at least 1')
            ota.import_ogbench()
            check_expert(task, args.expert, args.check_expert, args.workers)
            return
        for name in ('episodes', 'max_episode_steps', 'workers'):
            value = getattr(args, name)
            if value is not None and value < (2 if name == 'max_episode_steps' else 1):
                raise ota.UserError(f'--{name} must be at least {2 if name == "max_episode_steps" else 1}, got {value}')
            if value is not None and name != 'workers':
                recipe[name] = value
        if args.record and (args.episodes or args.max_episode_steps):
            raise ota.UserError(
                "--record writes a reference of OGBench's size: give no --episodes or --max_episode_steps"
            )
        if args.check or args.record:
            recorded = record_made(task, folder, args.record) if args.record else None
            sys.exit(0 if check_made(task, recipe, folder, recorded) else 1)
        expert = expert_actor(args.expert) if recipe['family'] == 'antmaze' else (None, None)  # before any folder
        made.extend(missing_folders(folder))
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as e:
            raise ota.UserError(f'--dataset_dir {args.dataset_dir} cannot be written ({e.strerror})') from None
        lock = hold_dataset(folder, task)  # its lock file is the first thing written, and shows the folder writable
        ota.import_ogbench()
        started = time.time()
        paths = make(task, recipe, args, folder, expert)
        print(f'{task}: made in {time.time() - started:.0f} s')
        for path in paths:
            print(f'{sha256(path)}  {path}')
    except ota.UserError as e:
        if lock is not None:
            release_dataset(lock)
            lock = None
        remove_if_empty(made)
        print(f'make_dataset.py: error: {e}', file=sys.stderr)
        sys.exit(2)
    except InterruptedError as e:
        name = e.args[0]
        if e.args[1:] == ('finished',):
            print(f'{name}: stopped after the dataset was written whole', file=sys.stderr)
        else:
            again = 'the same command without --force' if args.force else 'the same command'
            print(f'{name}: stopped; the finished episodes are kept, and {again} goes on from them', file=sys.stderr)
        sys.exit(128 + signal.Signals[name])
    except BrokenPipeError:  # the reader of stdout has gone (--list | head): nothing more to tell it
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(128 + signal.SIGPIPE)
    finally:
        if lock is not None:
            release_dataset(lock)


if __name__ == '__main__':
    main()
