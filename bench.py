"""Benchmarks of ota.py (scripts that print figures; nothing here is a test).

    python bench.py eval                          # evaluation: one episode at a time versus all in lockstep
    python bench.py eval --run runs/pointmaze-medium-navigate/ota_n5_seed0 --tasks pointmaze-medium-navigate

Without --run the policy has freshly initialised parameters (hidden 512x3), so every episode runs to the
environment's time limit: the timing is that of the full protocol's worst case.
"""
import argparse
import os
import time

import jax
import numpy as np

import ota


def policy_params(task, run_dir):
    """Parameters of a finished run, or freshly initialised ones with the task's OTA settings."""
    if run_dir:
        cfg = ota.load_run_config(run_dir)
    else:
        cfg = ota.resolve_config(ota.parse_args(['--task', task, '--out', '-']), ota.load_hparams())
    env = ota.make_env(cfg.task)
    template = ota.init_state(cfg, env.observation_space.shape, env.action_space.shape[-1])
    if run_dir:
        template = ota.load_checkpoint(os.path.join(run_dir, 'checkpoint.npz'), (template,), cfg)[0]
    return cfg, template.params


def bench_eval(args):
    print(f'{jax.devices()[0].platform}, {os.cpu_count()} CPUs, {args.episodes} episodes of task goal 1 per task')
    for task, run_dir in zip(args.tasks, args.run or [None] * len(args.tasks)):
        cfg, params = policy_params(task, run_dir)
        cfg = ota.dataclasses.replace(cfg, eval_episodes=args.episodes)
        seeds = ota.episode_seeds(cfg, 0, 1)
        single, batched = ota.EnvPool(task, args.max_episode_steps, 1, 1), ota.EnvPool(
            task, args.max_episode_steps, len(seeds), args.eval_workers)
        ota.run_episodes(single, params, 1, seeds[:1]), ota.run_episodes(batched, params, 1, seeds)   # compile
        start = time.perf_counter()
        plain = [ota.run_episodes(single, params, 1, [seed]) for seed in seeds]
        plain_time = time.perf_counter() - start
        start = time.perf_counter()
        success, length = ota.run_episodes(batched, params, 1, seeds)
        batched_time = time.perf_counter() - start
        batched.close()
        plain_success, plain_length = (np.concatenate(x) for x in zip(*plain))
        same = np.array_equal(plain_success, success) and np.array_equal(plain_length, length)
        steps = int(length.sum())
        print(f'{task}: {steps} env steps, success {success.mean():.2f}; one at a time {steps / plain_time:.0f} '
              f'steps/s, lockstep ({args.eval_workers} worker(s)) {steps / batched_time:.0f} steps/s, '
              f'ratio {plain_time / batched_time:.1f}x; identical episodes: {same}')


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest='command', required=True)
    evaluation = commands.add_parser('eval', help='evaluation speed, plain versus lockstep')
    evaluation.add_argument('--tasks', nargs='+', default=['pointmaze-medium-navigate', 'antmaze-large-navigate'])
    evaluation.add_argument('--run', nargs='+', help='run folders with a checkpoint, one per task (optional)')
    evaluation.add_argument('--episodes', type=int, default=50, help='episodes (of task goal 1) per task')
    evaluation.add_argument('--eval_workers', type=int, default=1, help='worker processes of the lockstep pool')
    evaluation.add_argument('--max_episode_steps', type=int, default=None, help="default: the environment's own")
    args = parser.parse_args()
    bench_eval(args)


if __name__ == '__main__':
    main()
