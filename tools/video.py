"""Rollouts of a trained run as animated GIFs: one episode per evaluation goal, with the run's deterministic policy
from its checkpoint.npz, written into the run folder as video_<step>_<goal>.gif. On a state task the frames are
small (--size) and only --frames of them are rendered, evenly spaced over the episode after it ends, so that a GIF
costs seconds of software rendering. A pixel task renders its 64x64 observation at every step of the episode (the
policy reads it), so there a GIF costs the whole episode's rendering whatever --frames is: minutes on a CPU. The
tool says what it does from its start (making the environment and loading the checkpoint take a while, on pixels
most), and each rollout when it starts, how far it is at least every PROGRESS_SECONDS (its steps, their speed and
the time to the episode's time limit, which it may not reach), and when it ends, with its time; Ctrl-C stops in
one line, the GIFs written so far kept. Pixel tasks show the goal image beside the observation instead of a
rendered scene.

    python tools/video.py runs/pointmaze-medium-navigate/ota_n5_cpu_seed0 [--goals 1,2] [--size 96]
"""

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import ota  # noqa: E402
from tools import common  # noqa: E402

PROGRESS_SECONDS = 30  # an episode in progress says how far it is at least this often


class EpisodeProgress:
    """Called with an episode's step count after each step: a line of its progress once PROGRESS_SECONDS have
    passed since the episode started or since the last line."""

    def __init__(self, name, limit):
        self.name, self.limit = name, limit
        self.start = self.last = time.perf_counter()

    def __call__(self, step):
        now = time.perf_counter()
        if not step or now - self.last < PROGRESS_SECONDS:
            return
        rate = step / (now - self.start)
        left = f', {ota.duration((self.limit - step) / rate)} to its time limit' if self.limit else ''
        print(
            f'{self.name}: step {step}{f" of at most {self.limit}" if self.limit else ""}, {rate:.2f} steps/s{left}',
            flush=True,
        )
        self.last = now


def rollout(pool, params, task_id, seed, progress=lambda step: None):
    """One episode by ota.run_episodes in the pool's one environment, in this process, calling progress(steps)
    after each step. Returns each step's observation and MuJoCo state (qpos, qvel), the episode's goal and whether
    it was reached: the frames are rendered afterwards, from the states."""
    sim = pool.envs[0].unwrapped
    shown, goals = [], []

    def watch(obs, goal):
        shown.append((obs[0].copy(), sim.data.qpos.copy(), sim.data.qvel.copy()))
        goals.append(goal[0])
        progress(len(shown) - 1)

    success, _ = ota.run_episodes(pool, ota.policy_of(ota.stack([params])), task_id, [seed], watch=watch)
    return shown, goals[0], bool(success[0])


def record(run_dir, goals=None, size=128, frames=40, max_episode_steps=None):
    cfg = ota.read_config(run_dir)
    options = {} if cfg.encoder else dict(width=size, height=size)  # pixel tasks keep their 64x64 observations
    print(f'{run_dir}: making the {cfg.task} environment ...', flush=True)
    pool = ota.EnvPool(cfg.task, max_episode_steps, 1, workers=1, **options)  # one environment, in this process
    env = pool.envs[0]
    names = [task['task_name'] for task in env.unwrapped.task_infos]
    unknown = [goal for goal in goals or () if not 1 <= goal <= len(names)]
    if unknown:
        raise ota.UserError(f'--goals: {cfg.task} has no goal {unknown[0]}; its evaluation goals are 1 to {len(names)}')
    path = os.path.join(run_dir, 'checkpoint.npz')
    if not os.path.exists(path):
        raise ota.UserError(f'{run_dir} has no checkpoint.npz to record')
    print(f'{run_dir}: loading checkpoint.npz ...', flush=True)
    state = ota.load_checkpoint(
        path, (ota.init_state(cfg, env.observation_space.shape, env.action_space.shape[-1]),), cfg
    )[0]
    import imageio  # comes with ogbench

    sim, written = env.unwrapped, []
    for task_id in goals or range(1, len(names) + 1):
        start = time.perf_counter()
        renders = ' (a pixel task renders every step)' if cfg.encoder else ''
        print(f'{names[task_id - 1]}: rolling out one episode{renders} ...', flush=True)
        limit = max_episode_steps or getattr(env, '_max_episode_steps', None)  # gymnasium's TimeLimit
        progress = EpisodeProgress(names[task_id - 1], limit)
        shown, goal, success = rollout(pool, state.params, task_id, seed=task_id, progress=progress)
        images = []
        for i in np.unique(np.linspace(0, len(shown) - 1, frames).round().astype(int)):
            if cfg.encoder:
                images.append(np.concatenate([goal, shown[i][0]], 1))
            else:
                sim.set_state(shown[i][1], shown[i][2])
                images.append(env.render())
        out = os.path.join(run_dir, f'video_{int(state.step)}_{names[task_id - 1]}.gif')
        imageio.mimsave(out, images, duration=max(20, 1000 * (len(shown) / len(images)) / 30), loop=0)
        written.append(out)
        print(
            f'{names[task_id - 1]}: {len(shown) - 1} steps, {"success" if success else "no success"}, '
            f'{len(images)} frames of {images[0].shape[1]}x{images[0].shape[0]}, '
            f'{time.perf_counter() - start:.1f} s -> {out}',
            flush=True,
        )
    env.close()
    return written


def goal_list(text):
    """'1,2' as (1, 2), for --goals."""
    try:
        return ota.parse_seeds(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f'malformed --goals {text!r}: expected goal numbers such as 1,2') from None


def main(argv=None):
    parser = ota.Parser(description='Record one rollout per evaluation goal of a trained run as a GIF.')
    parser.add_argument('run_dir', help='a run folder of ota.py, with its checkpoint.npz')
    parser.add_argument('--goals', type=goal_list, metavar='G,G,...', help='evaluation goals (default: all)')
    parser.add_argument(
        '--size', type=int, default=128, help='frame width and height in pixels, state tasks (default: 128)'
    )
    parser.add_argument(
        '--frames', type=int, default=24, help='frames per GIF, evenly spaced over the episode (default: 24)'
    )
    parser.add_argument(
        '--max_episode_steps', type=common.at_least(1), help="episode time limit (default: the environment's own)"
    )
    try:
        args = parser.parse_args(argv)
        if args.size < 16 or args.frames < 2:
            raise ota.UserError('--size must be at least 16 and --frames at least 2')
        record(args.run_dir, args.goals, args.size, args.frames, args.max_episode_steps)
    except ota.UserError as e:
        print(f'video.py: error: {e}', file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print('video.py: interrupted (SIGINT); the GIFs written so far are kept', file=sys.stderr)
        sys.exit(128 + 2)


if __name__ == '__main__':
    main()
