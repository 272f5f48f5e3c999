"""The whole path in about a minute on a CPU: a tiny dataset, both agents trained and evaluated, the report, the plot.

It checks that the installation works end to end before a 25-minute run; its figures mean nothing. The dataset is a
few episodes of a smooth random walk in the real pointmaze-medium environment, written in OGBench's file format
(not OGBench's recipe, which drives a noisy oracle toward goals: that takes minutes, the random walk a second).
Then ota.py trains OTA and HIQL for --steps steps at batch 64 and hidden 64x2, with an evaluation halfway and at
the end (2 episodes per goal, episodes cut at 100 steps), tools/report.py puts them side by side, and
matplotlib draws their curves.

    python tools/quick_check.py [--out quick_check] [--steps 400]
"""

import os
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import ota  # noqa: E402
from tools import report  # noqa: E402

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TASK = 'pointmaze-medium-navigate'


def random_walk_dataset(folder, episodes=6, steps=200, seed=0):
    """TASK-v0.npz and TASK-v0-val.npz in folder: episodes of a smooth random walk of the real environment, with
    OGBench's keys (observations, actions, terminals, qpos, qvel)."""
    ota.import_ogbench()  # registers OGBench's environments with gymnasium
    import gymnasium  # comes with ogbench

    env = gymnasium.make('pointmaze-medium-v0', max_episode_steps=steps)
    rng = np.random.default_rng(seed)
    os.makedirs(folder, exist_ok=True)
    for suffix, count in (('', episodes), ('-val', 1)):
        data = {key: [] for key in ('observations', 'actions', 'terminals', 'qpos', 'qvel')}
        for episode in range(count):
            obs, _ = env.reset(seed=seed + episode)
            action, done = rng.uniform(-1, 1, 2), False
            while not done:
                action = np.clip(action + rng.normal(0, 0.3, 2), -1, 1)
                next_obs, _, terminated, truncated, info = env.step(action)
                done = terminated or truncated
                for key, value in zip(data, (obs, action, done, info['prev_qpos'], info['prev_qvel'])):
                    data[key].append(value)
                obs = next_obs
        np.savez(
            os.path.join(folder, f'{TASK}-v0{suffix}.npz'),
            **{k: np.array(v, dtype=bool if k == 'terminals' else np.float32) for k, v in data.items()},
        )
    env.close()


def main(argv=None):
    parser = ota.Parser(description='Train, evaluate, report and plot both agents on a tiny dataset, in a minute.')
    parser.add_argument('--out', default='quick_check', help='where the data, runs and plot go (default: quick_check)')
    parser.add_argument('--steps', type=int, default=400, help='training steps per agent (default: 400)')
    try:
        args = parser.parse_args(argv)
        if args.steps < 2 or args.steps % 2:
            raise ota.UserError(f'--steps must be an even number of at least 2, got {args.steps}')
        start, data, runs = time.perf_counter(), os.path.join(args.out, 'data'), os.path.join(args.out, 'runs')
        if os.path.exists(runs):
            raise ota.UserError(f'{runs} already holds runs: give another --out, or remove it')
        random_walk_dataset(data)
        print(f'data: {data} ({time.perf_counter() - start:.0f} s)', flush=True)
        for agent in ('ota', 'hiql'):
            command = [
                sys.executable,
                os.path.join(HERE, 'ota.py'),
                '--task',
                TASK,
                '--agent',
                agent,
                '--dataset_dir',
                data,
                '--out',
                os.path.join(runs, TASK, agent),
                '--steps',
                str(args.steps),
                '--batch_size',
                '64',
                '--hidden',
                '64,64',
                '--log_every',
                str(args.steps // 2),
                '--eval_every',
                str(args.steps // 2),
                '--eval_episodes',
                '2',
                '--max_episode_steps',
                '100',
            ]
            print(f'{agent}: ' + ' '.join(command[1:]), flush=True)
            if subprocess.run(command).returncode != 0:
                raise ota.UserError(f'the {agent} run failed; its output is above')
        plots = os.path.join(args.out, 'plots')
        print(report.report(runs, ota.load_hparams(), plots=plots, at=[args.steps // 2, args.steps]))
        print(
            f'quick check done in {time.perf_counter() - start:.0f} s: the path works (the figures of a few hundred '
            f'steps on a random walk mean nothing); plots in {plots}'
        )
    except ota.UserError as e:
        print(f'quick_check.py: error: {e}', file=sys.stderr)
        sys.exit(2)


if __name__ == '__main__':
    main()
