"""What the tests share: one JAX compilation cache for the session, MuJoCo's GL chosen before anything loads
mujoco, the `slow` mark, and the helpers and fixtures that more than one test file uses (datasets in OGBench's
format, settings, runs, the numpy versions of the networks). Every test file imports its helpers from here."""

import atexit
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import warnings

# One JAX compilation cache for the session, shared with every process that the tests start: the same small update
# compiles once, not in every run. A compiled program from the cache computes the same numbers.
CACHE = tempfile.mkdtemp(prefix='ota-tests-jax-cache-')
atexit.register(shutil.rmtree, CACHE, ignore_errors=True)
os.environ.setdefault('JAX_COMPILATION_CACHE_DIR', CACHE)
os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS', '0')
os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES', '0')

import ota

ota.import_ogbench()  # first: it picks MuJoCo's GL back end before anything loads mujoco

import jax
import jax.numpy as jnp
import numpy as np
import ogbench
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
warnings.filterwarnings('ignore', category=pytest.PytestUnknownMarkWarning)
slow = pytest.mark.slow  # runs, subprocesses, environments: python -m pytest -q -m "not slow" leaves them out


def write_raw(path, lengths, obs_dim=2, action_dim=2, seed=0):
    """An OGBench-format file: trajectories of `lengths` rows each, terminals = 1 on each one's last row.
    Observation i is (i, 1 + trajectory id, 0, ...) so that tests can read a row's index and trajectory back. No
    observation is all zeros: phi([s; g]) of an all-zero pair is 0/0 (as OGBench's LengthNormalize computes it)."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    obs = np.zeros((n, obs_dim), np.float32)
    obs[:, 0] = np.arange(n)
    obs[:, 1] = 1 + np.repeat(np.arange(len(lengths)), lengths)
    terminals = np.zeros(n, bool)
    terminals[np.cumsum(lengths) - 1] = True
    np.savez(
        path, observations=obs, actions=rng.uniform(-1, 1, (n, action_dim)).astype(np.float32), terminals=terminals
    )


def load(tmp_path, lengths, **kwargs):
    path = os.path.join(tmp_path, 'raw.npz')
    write_raw(path, lengths, **kwargs)
    return ogbench.utils.load_dataset(path, compact_dataset=True)


def resolve(flags):
    return ota.settings(flags, ota.load_hparams())[0]


def make_cfg(**overrides):
    values = dict(
        task='pointmaze-medium-navigate',
        n=3,
        k=4,
        beta_h=1.0,
        beta_l=3.0,
        discount=0.99,
        batch_size=64,
        hidden=(16, 8),
        steps=10,
        eval_every=10,
        eval_episodes=0,
        out='unused',
    )
    values.update(overrides)
    values.setdefault('value_target', list(ota.TARGETS[values.get('agent', 'ota')])[0])  # the agent's own
    return ota.Config(**values)


@pytest.fixture(scope='module')
def many_trajectories(tmp_path_factory):
    lengths = list(np.random.default_rng(1).integers(3, 80, 60)) + [3000, 3000]
    return ota.device_dataset(load(tmp_path_factory.mktemp('many'), lengths, obs_dim=4, action_dim=3))


@pytest.fixture(scope='module')
def sampled(many_trajectories):
    """One large batch of rows, as sample_rows draws them, shared by the sampler's tests."""
    cfg = make_cfg(batch_size=30000, actor_goal_ratio=(0.0, 0.5, 0.5), k=5, n=4, discount=0.97)
    return cfg, sample(many_trajectories, cfg)


def sample(data, cfg, seed=0):
    rows, scalars = jax.jit(ota.sample_rows, static_argnums=2)(jax.random.PRNGKey(seed), data, cfg)
    return {k: np.asarray(v) for k, v in {**rows, **scalars}.items()}


def f64(x):
    return np.asarray(x, np.float64)


def np_gelu(x):
    """GELU in its tanh form, the default of flax's nn.gelu and of jax.nn.gelu."""
    return 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x**3)))


def np_mlp(layers, x, eps=1e-6):
    """Dense and GELU, then LayerNorm (flax's eps 1e-6) where the layer has one, on each hidden layer; dense last."""
    x = f64(x)
    for layer in layers[:-1]:
        x = np_gelu(x @ f64(layer['w']) + f64(layer['b']))
        if 'ln_scale' in layer:
            x = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + eps)
            x = x * f64(layer['ln_scale']) + f64(layer['ln_bias'])
    return x @ f64(layers[-1]['w']) + f64(layers[-1]['b'])


def np_sphere(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True) * math.sqrt(x.shape[-1])


def np_phi(phi, s, g):
    return np_sphere(np_mlp(phi['mlp'], np.concatenate([f64(s), f64(g)], -1)))


def linear(rng, d_in, d_out, heads=None):
    """A hand-set one-layer MLP (no hidden layer: no GELU, no LayerNorm), x @ w + b, stacked over heads if given."""
    lead = () if heads is None else (heads,)
    return [
        {
            'w': jnp.asarray(rng.normal(0, 1, (*lead, d_in, d_out)), jnp.float32),
            'b': jnp.asarray(rng.normal(0, 1, (*lead, d_out)), jnp.float32),
        }
    ]


def close(actual, expected, rtol=1e-4, atol=1e-5):
    np.testing.assert_allclose(np.asarray(actual, np.float64), expected, rtol=rtol, atol=atol)


def run_tool(name, *args):
    return subprocess.run(
        [sys.executable, os.path.join(HERE, 'tools', name), *args], capture_output=True, text=True, timeout=600
    )


@pytest.fixture(scope='session')
def pointmaze_dir(tmp_path_factory):
    """A tiny pointmaze-medium-navigate dataset from rollouts of the real environment, in OGBench's file format."""
    from tools import quick_check

    folder = str(tmp_path_factory.mktemp('ogbench'))
    quick_check.random_walk_dataset(folder, episodes=4, steps=200)  # a smooth random walk, 4 + 1 episodes
    return folder


def run_cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, os.path.join(HERE, 'ota.py'), *args], capture_output=True, text=True, cwd=cwd, timeout=600
    )


@pytest.fixture(scope='session')
def tiny_runs(tmp_path_factory, pointmaze_dir):
    """tiny_runs(agent, into): a 300-step run of agent on pointmaze_dir, evaluated at steps 200 and 300 with 2
    episodes per goal (OTA's of 40 steps, over two workers), copied into the folder `into` (the tools write beside
    its files), with the stdout of the ota.py that trained it. Each agent's is trained once per test process."""

    trained = {}  # agent -> (run folder, ota.py's stdout)

    def tiny_run(agent, into):
        if agent not in trained:
            out = str(tmp_path_factory.mktemp(f'tiny-{agent}') / 'run')
            workers = ['--max_episode_steps', '40', '--eval_workers', '2'] if agent == 'ota' else []
            result = run_cli(
                *['--agent', agent, '--dataset_dir', pointmaze_dir, '--out', out, '--steps', '300'],
                *['--batch_size', '64', '--hidden', '32,32', '--log_every', '100', '--eval_every', '200'],
                *['--eval_episodes', '2', *workers],
            )
            assert result.returncode == 0, result.stderr[-3000:]
            trained[agent] = (out, result.stdout)
        out, stdout = trained[agent]
        shutil.copytree(out, into)
        return stdout

    return tiny_run


def write_run(folder, cfg, success, steps=(100, 200), status='finished', wall_s=None, r_c=None, code=None):
    """A run folder as ota.py writes one, with made-up figures: config.json, eval.csv, train.csv, summary.json (and
    diagnostics.json, given r_c). success: one figure, or one per step. code: config.json's 'code', if any."""
    os.makedirs(folder)
    json.dump(
        dict(ota.dataclasses.asdict(cfg), **({} if code is None else dict(code=code))),
        open(os.path.join(folder, 'config.json'), 'w'),
    )
    per_step = success if isinstance(success, dict) else {s: success for s in steps}
    ota.append_row(os.path.join(folder, 'eval.csv'), *[dict(step=s, success=per_step[s]) for s in steps])
    ota.append_row(os.path.join(folder, 'train.csv'), *[dict(step=s, total_loss=10.0 / s) for s in steps])
    json.dump(
        dict(status=status, success=float(np.mean(list(per_step.values()))), steps=steps[-1], wall_s=wall_s),
        open(os.path.join(folder, 'summary.json'), 'w'),
    )
    if r_c is not None:
        json.dump(dict(mean_r_c=r_c), open(os.path.join(folder, 'diagnostics.json'), 'w'))


def make_dataset(*args):
    from tools import make_dataset as tool

    tool.main([*args, '--workers', '1'] if '--workers' not in args else list(args))


def fresh_expert(path, **changes):
    """An expert.npz with a freshly initialised actor."""
    from tools import train_expert as te

    s = te.Settings(**changes)
    te.save(str(path), te.flat(te.init_params(jax.random.PRNGKey(1), s, 29, 8)['actor'], 'actor'), s)
    return str(path)


def rows(path):
    return open(path).read().count('\n') - 1 if os.path.exists(path) else 0


def wait_for_lock(process, path):
    """Wait until `process` holds the lock file at path (ota.hold_lock writes the holder's PID into it), then freeze
    it with SIGSTOP: it keeps the lock and writes nothing more while a second process runs."""
    deadline = time.time() + 300
    while not (os.path.exists(path) and open(path).read().strip() == str(process.pid)):
        assert process.poll() is None and time.time() < deadline, process.communicate()[1][-3000:]
        time.sleep(0.05)
    os.kill(process.pid, signal.SIGSTOP)


def files_and_times(folder):
    """Everything under folder, with sizes and modification times: what any process left there."""
    found = {}
    for parent, folders, files in os.walk(folder):
        for name in folders + files:
            path = os.path.join(parent, name)
            found[path] = (os.stat(path).st_size, os.stat(path).st_mtime_ns)
    return found


def damage_npz(path, how):
    """Cut a .npz file of train_expert.save in half ('truncated'), or change a byte of its settings ('crc')."""
    content = open(path, 'rb').read()
    if how == 'truncated':
        content = content[: len(content) // 2]
    else:
        at = content.index(b'online-ant-xy-v0')
        content = content[:at] + b'online-ant-xy-v1' + content[at + 16 :]
    open(path, 'wb').write(content)


def assert_trained_finite(carry):
    """Training stayed finite: no seed diverged, and every parameter is a number."""
    assert (np.asarray(carry.diverged_at) == 0).all(), f'diverged at {carry.diverged_at}'
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(carry.state.params))


@pytest.fixture(scope='session')
def visual_dir(tmp_path_factory):
    """A tiny visual-cube-double-noisy dataset made by tools/make_dataset.py: OGBench's noisy Markov oracle in the
    real visual-cube-double environment, 2 + 1 episodes of 8 frames."""
    folder = str(tmp_path_factory.mktemp('visual'))
    make_dataset('visual-cube-double-noisy', '--episodes', '2', '--max_episode_steps', '8', '--dataset_dir', folder)
    raw = np.load(os.path.join(folder, 'visual-cube-double-noisy-v0.npz'))
    assert raw['observations'].shape == (16, 64, 64, 3) and raw['observations'].dtype == np.uint8
    assert raw['qpos'].shape[0] == 16 and len(np.unique(raw['observations'][:, 32, 32, 0])) > 1
    return folder


@pytest.fixture(scope='session')
def tiny_pixel_run(tmp_path_factory, visual_dir):
    """tiny_pixel_run(into): a 2-step OTA run (n = 4) on visual_dir's pixels, evaluated once (one 3-step episode per
    goal), copied into the folder `into`, with the (stdout, stderr) of the ota.py that trained it, once per process."""
    trained = {}

    def tiny_run(into):
        if not trained:
            out = str(tmp_path_factory.mktemp('tiny-pixels') / 'run')
            result = run_cli(
                *['--task', 'visual-cube-double-noisy', '--n', '4', '--dataset_dir', visual_dir, '--out', out],
                *['--steps', '2', '--batch_size', '4', '--hidden', '16', '--log_every', '1'],
                *['--eval_episodes', '1', '--max_episode_steps', '3'],
            )
            assert result.returncode == 0, result.stderr[-3000:]
            trained['run'] = (out, result.stdout, result.stderr)
        out, stdout, stderr = trained['run']
        shutil.copytree(out, into)
        return stdout, stderr

    return tiny_run
