"""Tests of ota.py: targets by hand, sampler properties, loss pieces, gradients, bad input, and an end-to-end run.

Every dataset here is written by the test in OGBench's file format and read back through ogbench's own loader.
"""

import atexit
import contextlib
import csv
import glob
import hashlib
import json
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.error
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

from tools import diagnose, report

HERE = os.path.dirname(os.path.abspath(__file__))
warnings.filterwarnings('ignore', category=pytest.PytestUnknownMarkWarning)
slow = pytest.mark.slow  # runs, subprocesses, environments: python -m pytest -q -m "not slow" leaves them out
pytestmark = pytest.mark.filterwarnings('ignore:.*precision lowered by casting to float32')  # gymnasium's, on pixels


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
    return ota.settings(flags, ota.load_hparams(), recorded=False)[0]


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
        value_target='option',
    )
    values.update(overrides)
    return ota.Config(**values)


# ---------------------------------------------------------------------------------------------- targets by hand


@pytest.fixture
def two_trajectories(tmp_path):
    """Raw rows 0-5 (trajectory A, final observation 5) and 6-9 (trajectory B, final observation 9):
    valid rows 0-4 and 6-8, end(t) = 4 on A and 8 on B."""
    dataset = load(tmp_path, [6, 4])
    return ota.device_dataset(dataset)


def option(t, end, goal, n, gamma=0.9):
    """OTA's target at one row, its bootstrap discount divided by gamma: the mask m of eq. 3."""
    row, reward, bootstrap = ota.option_target(
        None, jnp.array([t]), jnp.array([end]), jnp.array([goal]), make_cfg(n=n, discount=gamma)
    )
    assert float(bootstrap[0]) in (0.0, np.float32(gamma))  # one discount per option, or none at the goal
    return int(row[0]), float(reward[0]), float(bootstrap[0] / np.float32(gamma))


def test_loader_layout_and_trajectory_ends(two_trajectories):
    assert two_trajectories['valid_rows'].tolist() == [0, 1, 2, 3, 4, 6, 7, 8]
    assert two_trajectories['traj_end'].tolist()[:5] == [4] * 5
    assert two_trajectories['traj_end'].tolist()[6:9] == [8] * 3


def test_option_target_by_hand(two_trajectories):
    n = 3
    assert option(0, 4, 2, n) == (2, 0.0, 0.0)  # goal inside the option window: s^Omega = g, r = 0, m = 0
    assert option(0, 4, 3, n) == (3, 0.0, 0.0)  # goal on the option's last step still counts
    assert option(0, 4, 4, n) == (3, -1.0, 1.0)  # goal beyond the window: s^Omega = s_{t+n}, r = -1, m = 1
    assert option(3, 4, 7, n) == (5, -1.0, 1.0)  # trajectory ends inside the window: the final observation
    assert option(4, 4, 7, n) == (5, -1.0, 1.0)  # the last valid row: the option still moves, to row 5
    assert option(3, 4, 4, n) == (4, 0.0, 0.0)  # goal reached before the trajectory ends
    assert option(7, 8, 1, n) == (9, -1.0, 1.0)  # random goal of another (earlier) trajectory
    assert option(2, 4, 2, n) == (2, 0.0, 0.0)  # goal = current state
    obs = np.asarray(two_trajectories['observations'])
    assert obs[5, 1] == 1 and obs[9, 1] == 2  # the final observations belong to their own trajectory


def test_option_target_with_n1_is_hiqls_one_step_target_except_next_state(two_trajectories):
    valid = np.asarray(two_trajectories['valid_rows'])
    end = np.asarray(two_trajectories['traj_end'])
    t, goal = (jnp.array(x) for x in np.meshgrid(valid, valid, indexing='ij'))
    t, goal = t.ravel(), goal.ravel()
    cfg = make_cfg(n=1, discount=0.9)
    o_row, o_reward, o_mask = ota.option_target(None, t, jnp.asarray(end)[t], goal, cfg)
    h_row, h_reward, h_mask = ota.one_step_target(None, t, jnp.asarray(end)[t], goal, cfg)
    o_mask, h_mask = o_mask / np.float32(0.9), h_mask / np.float32(0.9)
    next_state = np.asarray(goal == t + 1)
    assert next_state.any() and (~next_state).any()
    for o, h in ((o_reward, h_reward), (o_mask, h_mask)):
        np.testing.assert_array_equal(np.asarray(o)[~next_state], np.asarray(h)[~next_state])
    bootstrapped = np.asarray(h_mask) == 1  # where the next row matters at all
    np.testing.assert_array_equal(
        np.asarray(o_row)[bootstrapped & ~next_state], np.asarray(t + 1)[bootstrapped & ~next_state]
    )
    # The goal is the next state: OTA's option reaches it (target 0); HIQL's one step does not (-1 + gamma V(g, g)).
    np.testing.assert_array_equal(np.asarray(o_reward)[next_state], 0.0)
    np.testing.assert_array_equal(np.asarray(o_mask)[next_state], 0.0)
    np.testing.assert_array_equal(np.asarray(h_reward)[next_state], -1.0)
    np.testing.assert_array_equal(np.asarray(h_mask)[next_state], 1.0)


def fixed_point(target, cfg, length, iters=3000):
    """Tabular V(t, g) on one deterministic chain of length rows (end(t) = length - 1) by iterating
    V <- r + b * V(s', g) with the rows, rewards and bootstrap discounts b of a target of ota.TARGETS."""
    t, g = np.meshgrid(np.arange(length), np.arange(length), indexing='ij')
    t, g = t.ravel(), g.ravel()
    row, reward, bootstrap = (
        np.asarray(x, np.float64) for x in target(None, jnp.array(t), jnp.full(t.shape, length - 1), jnp.array(g), cfg)
    )
    row = row.astype(int)
    v = np.zeros((length + 1, length))
    for _ in range(iters):
        v[t, g] = reward + bootstrap * v[row, g]
    return v


def test_fixed_points_on_a_chain_match_spec():
    length, gamma, n = 40, 0.9, 4
    v_ota = fixed_point(ota.option_target, make_cfg(n=n, discount=gamma), length)
    v_hiql = fixed_point(ota.one_step_target, make_cfg(discount=gamma), length)
    v_ota1 = fixed_point(ota.option_target, make_cfg(n=1, discount=gamma), length)
    for d in range(1, 30):
        np.testing.assert_allclose(v_ota[0, d], -(1 - gamma ** (math.ceil(d / n) - 1)) / (1 - gamma), rtol=1e-6)
        np.testing.assert_allclose(v_hiql[0, d], -(1 - gamma**d) / (1 - gamma), rtol=1e-6)
        # HIQL's fixed point: an increasing affine map of OTA's at n = 1
        np.testing.assert_allclose(v_hiql[0, d], gamma * v_ota1[0, d] - 1, rtol=1e-6)
    assert v_ota[5, 5] == 0 and v_hiql[5, 5] == 0


def test_nstep_target_by_hand():
    gamma, n = 0.9, 3
    cfg = make_cfg(n=n, discount=gamma)

    def nstep(t, end, goal):
        row, reward, bootstrap = ota.nstep_target(None, jnp.array([t]), jnp.array([end]), jnp.array([goal]), cfg)
        return int(row[0]), float(reward[0]), float(bootstrap[0])

    def close(a, b):
        return np.testing.assert_allclose(a, b, rtol=1e-6)

    close(nstep(0, 4, 4), (3, -(1 + gamma + gamma**2), gamma**3))  # n steps, then gamma^n V(s_{t+n})
    close(nstep(0, 4, 2), (3, -(1 + gamma), 0.0))  # goal after 2 steps: stop there
    close(nstep(0, 4, 0), (3, 0.0, 0.0))  # goal = current state
    close(nstep(3, 4, 7), (5, -(1 + gamma), gamma**2))  # trajectory ends after 2 steps
    v = fixed_point(ota.nstep_target, cfg, 40)
    for d in range(1, 30):  # the same fixed point as one-step TD
        np.testing.assert_allclose(v[0, d], -(1 - gamma**d) / (1 - gamma), rtol=1e-5)
    v_gamma = fixed_point(ota.gamma_target, cfg, 40)  # one step with gamma^(1/n)
    for d in range(1, 30):
        np.testing.assert_allclose(v_gamma[0, d], -(1 - gamma ** (d / n)) / (1 - gamma ** (1 / n)), rtol=1e-5)


@pytest.fixture(scope='module')
def target_batches(many_trajectories):
    """{value target: (cfg, the batch sample_batch draws)}, n = 4, all four from one key: the same rows and goals."""
    batches = {}
    for agent, target in (('ota', 'option'), ('hiql', 'onestep'), ('hiql', 'nstep'), ('hiql', 'gamma')):
        cfg = make_cfg(agent=agent, value_target=target, n=4, batch_size=4000)
        batches[target] = (
            cfg,
            jax.jit(ota.sample_batch, static_argnums=2)(jax.random.PRNGKey(3), many_trajectories, cfg),
        )
    return batches


def rows_of(batch):
    """The dataset row of each sampled observation (observation i holds i in its first entry)."""
    return {
        name: np.asarray(x[:, 0]).astype(int)
        for name, x in batch.items()
        if name.endswith(('observations', 'option_value_next_observations'))
    }


def test_ablation_targets_reach_the_value_loss(target_batches, many_trajectories):
    gamma, n = 0.99, 4
    hiql, ablation, nstep = (target_batches[target][1] for target in ('onestep', 'gamma', 'nstep'))
    np.testing.assert_allclose(
        ablation['value_bootstraps'] / gamma ** (1 / n), hiql['value_bootstraps'] / gamma, rtol=1e-6
    )
    far, rows = np.asarray(nstep['value_bootstraps']) > 0, rows_of(nstep)
    t, next_row = rows['observations'], rows['value_next_observations']
    assert far.mean() > 0.5 and np.allclose(np.asarray(nstep['value_bootstraps'])[far & (next_row == t + n)], gamma**n)
    end = np.asarray(many_trajectories['traj_end'])[t]
    np.testing.assert_array_equal(next_row[far], np.minimum(t + n, end + 1)[far])
    assert 'option_value_next_observations' not in nstep  # HIQL has no V^h_OTA to feed


@pytest.mark.parametrize('value_target', ['option', 'onestep', 'nstep', 'gamma'])
def test_low_actor_reads_s_t_plus_1_whatever_the_value_target(target_batches, many_trajectories, value_target):
    """Eq. 5's A^l = V(s_{t+1}, w) - V(s_t, w) for every value target; only V's bootstrap row follows the target."""
    cfg, batch = target_batches[value_target]
    rows = rows_of(batch)
    t, n = rows['observations'], cfg.n
    end = np.asarray(many_trajectories['traj_end'])[t]
    np.testing.assert_array_equal(rows['next_observations'], t + 1)
    np.testing.assert_array_equal(batch['actions'], np.asarray(many_trajectories['actions'])[t])  # a_t, of s_t
    expected = dict(option=t + 1, onestep=t + 1, gamma=t + 1, nstep=np.minimum(t + n, end + 1))[value_target]
    np.testing.assert_array_equal(rows['value_next_observations'], expected)
    if cfg.ota:
        reached = np.asarray(batch['option_value_bootstraps']) == 0
        np.testing.assert_array_equal(
            rows['option_value_next_observations'][~reached], np.minimum(t + n, end + 1)[~reached]
        )
    # The low actor's advantage, as total_loss computes it, is the one of s_{t+1} read from the dataset.
    state = ota.init_state(cfg, (4,), 3)
    loss_cfg = cfg if cfg.ota else target_batches['onestep'][0]  # total_loss reads no value_target: one compile
    _, metrics = jax.jit(ota.total_loss, static_argnums=3)(state.params, state.target, batch, loss_cfg)
    assert all(np.isfinite(np.asarray(x)) for x in metrics.values())
    s_next = many_trajectories['observations'][t + 1]

    def v(s):
        return jax.jit(ota.value)(state.params['value'], s, batch['low_goals']).mean(0)

    np.testing.assert_allclose(metrics['low_adv'], (v(s_next) - v(batch['observations'])).mean(), rtol=1e-4, atol=1e-6)


def test_unified_preset_is_hiqls_settings_except_the_tables_row():
    hparams = ota.load_hparams()
    unified = [task for task, entry in hparams.items() if 'unified' in entry]
    assert len(unified) == 14
    for task in unified:
        cfg = resolve(dict(task=task, preset='unified'))
        expected = dict(
            hparams[task]['hiql'], **{key: hparams[task]['unified'][key] for key in ('n', 'k', 'beta_h', 'beta_l')}
        )
        for key, value in expected.items():
            assert getattr(cfg, key) == (tuple(value) if isinstance(value, list) else value), (task, key)
        assert cfg.agent == 'ota' and cfg.value_target == 'option'
    giant = resolve(dict(task='pointmaze-giant-navigate', preset='unified'))
    assert giant.discount == 0.995 and giant.n == 5 and giant.k == 25


def test_ablation_flags():
    def flags(*a):
        return resolve(ota.parse_args(list(a)))

    assert flags('--agent', 'hiql').value_target == 'onestep' and flags().value_target == 'option'
    assert flags('--agent', 'hiql', '--value_target', 'nstep', '--n', '15').n == 15
    for bad in (
        ['--value_target', 'nstep'],
        ['--agent', 'hiql', '--value_target', 'gamma'],
        ['--agent', 'hiql', '--value_target', 'option'],
    ):
        with pytest.raises(ota.UserError):
            flags(*bad)


def test_a_new_target_is_one_function_and_one_targets_entry(many_trajectories, monkeypatch):
    """The README's recipe: an option target discounted by gamma^n (a variant of eq. 3), added by one function and
    one TARGETS entry, is a flag, a run name, the bootstrap that reaches V^h_OTA's loss, and a label in the report."""

    def option_gamma_n_target(key, t, end, goal, cfg):
        row, reward, bootstrap = ota.option_target(key, t, end, goal, cfg)
        return row, reward, bootstrap * cfg.discount ** (cfg.n - 1)

    monkeypatch.setitem(ota.TARGETS, 'ota', dict(ota.TARGETS['ota'], option_gamma_n=option_gamma_n_target))
    cfg = resolve(ota.parse_args(['--value_target', 'option_gamma_n', '--preset', 'cpu']))
    assert cfg.agent == 'ota' and cfg.value_target == 'option_gamma_n' and cfg.n == 5
    assert ota.run_name(cfg) == 'ota_option_gamma_n_n5_cpu' and resolve({}).value_target == 'option'  # still first
    cfg = ota.dataclasses.replace(cfg, batch_size=2000)
    batch = jax.jit(ota.sample_batch, static_argnums=2)(jax.random.PRNGKey(0), many_trajectories, cfg)
    bootstrap = np.asarray(batch['option_value_bootstraps'])
    assert set(np.unique(bootstrap)) == {0.0, np.float32(np.float32(0.99) * np.float32(0.99**4))}, bootstrap
    np.testing.assert_array_equal(
        batch['value_bootstraps'], np.where(np.asarray(batch['value_rewards']) == 0, 0, np.float32(0.99))
    )
    state, metrics = jax.jit(ota.update, static_argnums=2)(ota.init_state(cfg, (4,), 3), many_trajectories, cfg)
    assert np.isfinite(float(metrics['option_value_loss']))
    label = report.settings_label(cfg, report.identity(cfg), ota.load_hparams())
    assert label == 'cpu-option_gamma_n5 (batch_size 2000)', label
    with pytest.raises(ota.UserError, match='choose onestep, nstep, gamma'):
        resolve(dict(agent='hiql', value_target='option_gamma_n'))


def test_a_value_target_draws_from_a_key_of_its_own(many_trajectories, monkeypatch):
    """A target receives a PRNG key: its draws repeat with the batch's key and change with it, and drawing them leaves
    every other row, goal, reward and bootstrap of the batch as a target that draws nothing has them."""

    def noisy_option_target(key, t, end, goal, cfg):
        row, reward, bootstrap = ota.option_target(key, t, end, goal, cfg)
        return row, reward - jax.random.uniform(key, t.shape), bootstrap

    monkeypatch.setitem(ota.TARGETS, 'ota', dict(ota.TARGETS['ota'], noisy_option=noisy_option_target))
    noisy = resolve(dict(value_target='noisy_option', batch_size=2000))
    plain = ota.dataclasses.replace(noisy, value_target='option')
    sample = jax.jit(ota.sample_batch, static_argnums=2)
    first, again, other = (sample(jax.random.PRNGKey(seed), many_trajectories, noisy) for seed in (0, 0, 1))
    base = sample(jax.random.PRNGKey(0), many_trajectories, plain)
    noise = np.asarray(base['option_value_rewards'] - first['option_value_rewards'])
    assert noise.min() >= 0 and noise.max() < 1 and 0.25 < noise.std() < 0.33  # uniform on [0, 1)
    np.testing.assert_array_equal(first['option_value_rewards'], again['option_value_rewards'])
    assert not np.allclose(first['option_value_rewards'], other['option_value_rewards'])
    for name in base:
        if name != 'option_value_rewards':
            np.testing.assert_array_equal(first[name], base[name], err_msg=name)


def test_a_new_actor_loss_is_one_function_one_entry_a_flag_a_run_name_and_a_label(
    many_trajectories, monkeypatch, capsys
):
    """A policy extraction added as one function and one LOW_ACTOR_LOSSES entry (here deterministic behaviour cloning,
    the squared error of the actor's mean, as DDPG+BC's BC term) is a flag listed in --help, trains through
    total_loss with its own metrics, and names its run and its report label, so that it takes no baseline folder;
    an unknown name is refused in one line."""

    def bc_loss(params, batch, cfg, *, features):
        actor = params['low_actor']
        rep = jax.lax.stop_gradient(ota.goal_rep(params['value']['phi'], batch['observations'], batch['low_goals']))
        mean = ota.mlp(actor['mlp'], jnp.concatenate([ota.encode(actor, batch['observations']), rep], -1))
        loss = ((mean - batch['actions']) ** 2).sum(-1).mean()
        return loss, dict(low_actor_loss=loss, low_bc_mean=mean.mean())

    monkeypatch.setitem(ota.LOW_ACTOR_LOSSES, 'bc', bc_loss)
    cfg = resolve(ota.parse_args(['--low_actor', 'bc', '--preset', 'cpu']))
    assert cfg.low_actor == 'bc' and resolve({}).low_actor == 'awr'  # the default stays first
    assert ota.run_name(cfg) == 'ota_low-bc_n5_cpu' and ota.run_name(resolve(dict(preset='cpu'))) == 'ota_n5_cpu'
    label = report.settings_label(cfg, report.identity(cfg), ota.load_hparams())
    assert label == 'cpu-low-bc', label
    cfg = ota.dataclasses.replace(cfg, batch_size=500)
    state = ota.init_state(cfg, (4,), 3)
    batch = jax.jit(ota.sample_batch, static_argnums=2)(jax.random.PRNGKey(0), many_trajectories, cfg)
    _, metrics = jax.jit(ota.total_loss, static_argnums=3)(state.params, state.target, batch, cfg)
    expected = jax.jit(bc_loss, static_argnums=2)(state.params, batch, cfg, features=batch['observations'])[0]
    close(metrics['low_actor_loss'], expected, rtol=1e-6)
    assert 'low_bc_mean' in metrics and 'low_adv' not in metrics and 'high_adv' in metrics
    awr = jax.jit(ota.total_loss, static_argnums=3)(
        state.params, state.target, batch, ota.dataclasses.replace(cfg, low_actor='awr')
    )[1]
    assert not np.isclose(awr['low_actor_loss'], expected, rtol=1e-3)  # the flag changed the loss
    with pytest.raises(SystemExit):
        ota.parse_args(['--help'])
    assert 'registered: awr, bc' in ' '.join(capsys.readouterr().out.split())
    with pytest.raises(ota.UserError, match="unknown --high_actor 'bc': choose awr"):
        resolve(dict(high_actor='bc'))


def test_the_method_above_the_fence_calls_nothing_below_it_but_in_the_run_loop():
    """ota.py's shape: the networks, losses, sampler, update and evaluation use no name defined below the 'TRY NOT
    TO MODIFY' fence; train, the run loop, is where the method and the machinery meet. Config stays at the top."""
    import ast

    source = open(os.path.join(HERE, 'ota.py')).read()
    fence = source[: source.index('# TRY NOT TO MODIFY')].count('\n') + 1

    def defined(node):
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            return [node.name]
        if isinstance(node, ast.Assign):
            return [target.id for target in node.targets if isinstance(target, ast.Name)]
        return []

    body = ast.parse(source).body
    above = [node for node in body if node.lineno < fence]
    below = {name for node in body if node.lineno > fence for name in defined(node)}
    assert {'settings', 'main', 'parse_args', 'announce', 'load_dataset', 'Runs'} <= below
    assert {'Config', 'total_loss', 'sample_rows', 'update', 'train_chunk', 'stack', 'evaluate', 'train'} <= {
        name for node in above for name in defined(node)
    }
    crossings = {
        name: sorted({n.id for n in ast.walk(node) if isinstance(n, ast.Name)} & below)
        for node in above
        for name in defined(node)
    }
    assert {name: used for name, used in crossings.items() if used and name != 'train'} == {}
    assert crossings['train'], 'the run loop calls the machinery'
    assert [name for node in body for name in defined(node)].index('Config') < 10


# ---------------------------------------------------------------------------------------------- sampler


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


def trajectory_of(data, rows):
    return np.asarray(data['observations'])[rows, 1]


def test_sampler_never_crosses_a_trajectory_and_never_picks_a_final_observation(many_trajectories, sampled):
    cfg, b = sampled
    valid = set(np.asarray(many_trajectories['valid_rows']).tolist())

    def traj(rows):
        return trajectory_of(many_trajectories, rows)

    end = np.asarray(many_trajectories['traj_end'])[b['observations']]
    assert set(b['observations']) <= valid and set(b['value_goals']) <= valid and set(b['high_goals']) <= valid
    for name in ('next_observations', 'option_value_next_observations', 'low_goals', 'high_targets'):
        np.testing.assert_array_equal(traj(b[name]), traj(b['observations']), err_msg=name)
    np.testing.assert_array_equal(b['next_observations'], b['observations'] + 1)
    np.testing.assert_array_equal(b['low_goals'], np.minimum(b['observations'] + cfg.k, end))
    reached = b['option_value_bootstraps'] == 0
    np.testing.assert_array_equal(
        b['option_value_next_observations'][~reached], np.minimum(b['observations'] + cfg.n, end + 1)[~reached]
    )
    np.testing.assert_array_equal(b['option_value_next_observations'][reached], b['value_goals'][reached])
    assert (b['option_value_next_observations'] > b['observations'])[~reached].all()


def test_option_rewards_and_bootstraps_as_sample_rows_returns_them(many_trajectories, sampled):
    """Eq. 3 as V^h_OTA's loss receives it: where the option reaches g (g in [t, min(t + n, end(t) + 1)]) the target
    is g with r = 0 and b = 0, else the option's end with r = -1 and b = gamma, one discount per option and never
    gamma^n. Eq. 1 beside it: s_{t+1}, with r = 0 and b = 0 at g = s_t, else r = -1 and b = gamma."""
    cfg, b = sampled
    gamma, n = cfg.discount, cfg.n
    t, goal = b['observations'], b['value_goals']
    option_end = np.minimum(t + n, np.asarray(many_trajectories['traj_end'])[t] + 1)
    reached, at_goal = (goal >= t) & (goal <= option_end), goal == t
    assert 0.1 < at_goal.mean() < reached.mean() < 0.9 and (option_end < t + n).any()
    np.testing.assert_array_equal(b['option_value_next_observations'], np.where(reached, goal, option_end))
    np.testing.assert_array_equal(b['option_value_rewards'], np.where(reached, 0.0, -1.0))
    np.testing.assert_array_equal(b['option_value_bootstraps'], np.where(reached, 0.0, np.float32(gamma)))
    np.testing.assert_array_equal(b['value_next_observations'], t + 1)
    np.testing.assert_array_equal(b['value_rewards'], np.where(at_goal, 0.0, -1.0))
    np.testing.assert_array_equal(b['value_bootstraps'], np.where(at_goal, 0.0, np.float32(gamma)))


def test_goal_type_frequencies_match_the_ratios(many_trajectories, sampled):
    t = jnp.asarray(sampled[1]['observations'])
    end = many_trajectories['traj_end'][t]
    for ratio in ((0.2, 0.5, 0.3), (0.0, 0.5, 0.5), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0)):
        goal, from_traj = (
            np.asarray(x)
            for x in ota.sample_goals(
                jax.random.PRNGKey(1), t, end, many_trajectories['valid_rows'], ratio, geometric=True, discount=0.99
            )
        )
        at_cur = goal == np.asarray(t)
        assert abs(from_traj.mean() - (ratio[0] + ratio[1])) < 0.01
        assert abs(at_cur.mean() - ratio[0]) < 0.02  # plus a few trajectory goals capped at t = end(t)
        same = trajectory_of(many_trajectories, goal) == trajectory_of(many_trajectories, np.asarray(t))
        assert same[from_traj].all() and (goal >= np.asarray(t))[from_traj].all()


def test_value_goal_offsets_are_geometric(many_trajectories):
    gamma = 0.95
    start = int(np.nonzero(np.asarray(many_trajectories['observations'])[:, 1] == 61)[0][0])  # a 3000-row one
    t = jnp.asarray(start + np.arange(50000) % 1000, jnp.int32)
    end = many_trajectories['traj_end'][t]
    goal, _ = ota.sample_goals(
        jax.random.PRNGKey(2), t, end, many_trajectories['valid_rows'], (0.0, 1.0, 0.0), geometric=True, discount=gamma
    )
    offsets = np.asarray(goal - t)
    assert (np.asarray(end - t) > 1500).all() and offsets.min() == 1
    assert abs(offsets.mean() - 1 / (1 - gamma)) < 0.5  # mean of Geometric(1 - gamma) on {1, 2, ...}
    assert abs((offsets == 1).mean() - (1 - gamma)) < 0.005


def test_actor_goals_uniform_in_future_and_high_targets(many_trajectories, sampled):
    cfg, b = sampled
    t = b['observations']
    end = np.asarray(many_trajectories['traj_end'])[t]
    same = trajectory_of(many_trajectories, b['high_goals']) == trajectory_of(many_trajectories, t)
    traj_goal = same & (b['high_goals'] >= np.minimum(t + 1, end))
    valid = np.asarray(many_trajectories['valid_rows'])
    traj_of_valid = trajectory_of(many_trajectories, valid)
    lucky = np.mean(
        [
            np.mean((traj_of_valid == tr) & (valid >= lo))
            for tr, lo in zip(trajectory_of(many_trajectories, t[:3000]), np.minimum(t[:3000] + 1, end[:3000]))
        ]
    )
    assert abs(traj_goal.mean() - (0.5 + 0.5 * lucky)) < 0.015  # half trajectory goals, plus lucky random ones
    # Trajectory goals give min(t + k, goal); random goals min(t + k, end(t)), also those that land in t's future.
    by_goal, by_end = np.minimum(t + cfg.k, b['high_goals']), np.minimum(t + cfg.k, end)
    assert ((b['high_targets'] == by_goal) | (b['high_targets'] == by_end))[traj_goal].all()
    assert (b['high_targets'] != by_goal)[traj_goal].mean() < lucky
    near = traj_goal & (by_goal < by_end)  # a goal nearer than k: its own row, unless it was a random one
    assert near.sum() > 1000 and (b['high_targets'] == by_goal)[near].mean() > 0.9
    np.testing.assert_array_equal(b['high_targets'][~same], np.minimum(t + cfg.k, end)[~same])
    goal_only, _ = jax.jit(ota.sample_goals, static_argnums=4, static_argnames=('geometric', 'discount'))(
        jax.random.PRNGKey(4),
        jnp.asarray(t),
        jnp.asarray(end),
        many_trajectories['valid_rows'],
        (0.0, 1.0, 0.0),
        geometric=False,
        discount=cfg.discount,
    )
    assert ((np.asarray(goal_only) >= np.minimum(t + 1, end)) & (np.asarray(goal_only) <= end)).all()  # [t+1, end]
    two_left = end - t == 2  # rounded, as OGBench's np.round: t + 1 and end half each
    assert two_left.sum() > 100 and 0.35 < (np.asarray(goal_only)[two_left] == end[two_left]).mean() < 0.65
    long = traj_goal & (end - t >= 1000)  # uniform over the future of t
    fraction = (b['high_goals'][long] - t[long]) / (end[long] - t[long])
    assert abs(fraction.mean() - 0.5) < 0.03 and abs((fraction < 0.25).mean() - 0.25) < 0.03


# ---------------------------------------------------------------------------------------------- loss pieces


def test_expectile_loss_weights():
    adv, diff = jnp.array([1.0, -1.0, 0.0]), jnp.array([2.0, 2.0, -3.0])
    np.testing.assert_allclose(ota.expectile_loss(adv, diff, 0.7), [0.7 * 4, 0.3 * 4, 0.7 * 9], rtol=1e-6)


def test_awr_weight_is_clipped_at_100():
    weights = ota.awr_weight(jnp.array([-1.0, 0.1, 2.0, 10.0]), 3.0)
    np.testing.assert_allclose(weights, [math.exp(-3), math.exp(0.3), 100.0, 100.0], rtol=1e-6)


def test_goal_representation_has_length_sqrt_rep_dim():
    cfg = make_cfg()
    params = ota.init_params(jax.random.PRNGKey(0), cfg, (4,), 3)
    x = jnp.asarray(np.random.default_rng(1).normal(0, 10, (100, 4)), jnp.float32)
    rep = jax.jit(ota.goal_rep)(params['value']['phi'], x, x[::-1])
    np.testing.assert_allclose(jnp.linalg.norm(rep, axis=-1), math.sqrt(cfg.rep_dim), rtol=1e-5)
    np.testing.assert_allclose(
        jnp.linalg.norm(ota.length_normalize(jnp.array([[3.0, 4.0]])), axis=-1), math.sqrt(2), rtol=1e-6
    )


def test_network_layout_follows_ogbench():
    cfg = make_cfg()
    assert cfg.hidden == (16, 8)
    params = ota.init_params(jax.random.PRNGKey(0), cfg, (4,), 3)
    heads = params['value']['heads']
    assert [layer['w'].shape for layer in heads] == [(2, 14, 16), (2, 16, 8), (2, 8, 1)]  # two members
    assert [('ln_scale' in layer) for layer in heads] == [True, True, False]
    assert [('ln_scale' in layer) for layer in params['value']['phi']['mlp']] == [True, True, False]
    assert not any('ln_scale' in layer for layer in params['low_actor']['mlp'] + params['high_actor']['mlp'])
    assert params['low_actor']['mlp'][0]['w'].shape == (4 + cfg.rep_dim, 16)
    assert params['high_actor']['mlp'][-1]['w'].shape == (8, cfg.rep_dim)
    limit = math.sqrt(3 * 1e-2 / ((8 + 3) / 2))  # the mean layer is initialised at scale 1e-2
    assert float(jnp.abs(params['low_actor']['mlp'][-1]['w']).max()) <= limit
    high_limit = math.sqrt(3 * 1e-2 / ((8 + cfg.rep_dim) / 2))  # and so is the high actor's
    assert 0.5 * high_limit < float(jnp.abs(params['high_actor']['mlp'][-1]['w']).max()) <= high_limit
    assert not jnp.allclose(heads[0]['w'][0], heads[0]['w'][1])  # members are initialised independently
    for a, b in zip(jax.tree.leaves(params['value']), jax.tree.leaves(params['option_value'])):
        assert a.shape == b.shape and (float(a.std()) == 0 or not jnp.allclose(a, b))  # V's layout, its own draw
    assert 'option_value' in params and 'option_value' not in ota.init_params(
        jax.random.PRNGKey(0), make_cfg(agent='hiql'), (4,), 3
    )


# ---------------------------------------------------------------------------------------------- written out by hand
# numpy (float64) versions of the networks and losses, written from the paper's equations and OGBench's layers, so
# that each test below compares ota.py with an independent computation on hand-set or random parameters.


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


def np_heads(net, features, rep):
    """(V_1, V_2)([features; rep]), each head from its own slice of the stacked parameters."""
    x = np.concatenate([f64(features), f64(rep)], -1)
    return np.stack(
        [np_mlp([{k: v[i] for k, v in layer.items()} for layer in net['heads']], x)[..., 0] for i in range(2)]
    )


def np_value(net, s, g):
    return np_heads(net, s, np_phi(net['phi'], s, g))


def np_log_normal(mean, x):
    """log of the product of unit-variance normal densities, one per dimension."""
    return np.log(np.prod(np.exp(-0.5 * (f64(x) - f64(mean)) ** 2) / math.sqrt(2 * math.pi), -1))


def np_awr(adv, beta):
    return np.minimum(np.exp(beta * adv), 100.0)


def random_mlp(rng, sizes, layer_norm, bias=0.1):
    """An MLP in ota.py's layout (LayerNorm on hidden layers if asked), its parameters drawn at random (outputs of
    about unit scale, biases of scale `bias`, LayerNorm's away from its initial 1 and 0)."""
    layers = []
    for i, (d_in, d_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        layer = {'w': rng.normal(0, 1 / math.sqrt(d_in), (d_in, d_out)), 'b': rng.normal(0, bias, d_out)}
        if layer_norm and i < len(sizes) - 2:
            layer.update(ln_scale=rng.uniform(0.5, 2.0, d_out), ln_bias=rng.normal(0, 1, d_out))
        layers.append({k: jnp.asarray(v, jnp.float32) for k, v in layer.items()})
    return layers


def linear(rng, d_in, d_out, heads=None):
    """A hand-set one-layer MLP (no hidden layer: no GELU, no LayerNorm), x @ w + b, stacked over heads if given."""
    lead = () if heads is None else (heads,)
    return [
        {
            'w': jnp.asarray(rng.normal(0, 1, (*lead, d_in, d_out)), jnp.float32),
            'b': jnp.asarray(rng.normal(0, 1, (*lead, d_out)), jnp.float32),
        }
    ]


def hand_value(rng, obs_dim, rep_dim=3):
    return {'phi': {'mlp': linear(rng, 2 * obs_dim, rep_dim)}, 'heads': linear(rng, obs_dim + rep_dim, 1, heads=2)}


def close(actual, expected, rtol=1e-4, atol=1e-5):
    np.testing.assert_allclose(np.asarray(actual, np.float64), expected, rtol=rtol, atol=atol)


def test_mlp_is_dense_gelu_and_layer_norm_on_each_hidden_layer():
    rng = np.random.default_rng(0)
    normed = random_mlp(rng, (6, 5, 4, 3), layer_norm=True, bias=1e-3)
    plain = random_mlp(rng, (6, 5, 4, 3), layer_norm=False)
    mlp = jax.jit(ota.mlp)
    for scale in (3.0, 1e-3):  # GELU far from linear; activations so small that eps counts
        x = rng.normal(0, scale, (20, 6)).astype(np.float32)
        close(mlp(normed, x), np_mlp(normed, x))
        close(mlp(plain, x), np_mlp(plain, x), atol=1e-9)
    assert not np.allclose(np_mlp(normed, x), np_mlp(normed, x, eps=1e-5), rtol=1e-2)  # eps is seen at 1e-3


def test_gaussian_log_prob_is_the_written_out_density():
    mean, x = np.random.default_rng(1).normal(0, 1.5, (2, 7, 3)).astype(np.float32)
    close(ota.gaussian_log_prob(jnp.asarray(mean), jnp.asarray(x)), np_log_normal(mean, x), rtol=1e-6)


def test_phi_both_value_heads_and_their_input_order():
    """phi([s; g]) rescaled to the sphere, and V_i([s; phi]) for i = 1, 2. The state and phi have the same size
    here, so that a swapped concatenation would still run."""
    rng, dim = np.random.default_rng(2), 10
    net = {
        'phi': {'mlp': random_mlp(rng, (2 * dim, 16, 8, dim), layer_norm=True)},
        'heads': jax.tree.map(lambda *h: jnp.stack(h), *[random_mlp(rng, (2 * dim, 16, 8, 1), True) for _ in 'ab']),
    }
    s, g = rng.normal(0, 1, (2, 9, dim)).astype(np.float32)
    rep = jax.jit(ota.goal_rep)(net['phi'], s, g)
    close(rep, np_phi(net['phi'], s, g))
    heads = jax.jit(ota.value_heads)(net, s, rep)
    assert heads.shape == (2, 9) and not np.allclose(heads[0], heads[1])
    close(heads, np_heads(net, s, rep))
    close(jax.jit(ota.value)(net, s, g), np_value(net, s, g))


def test_max_pool_equals_reduce_window_in_value_and_gradient():
    def reduce_window(x):
        return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 3, 3, 1), (1, 2, 2, 1), 'SAME')

    rng = np.random.default_rng(3)
    for shape in ((2, 64, 64, 3), (1, 7, 9, 2), (1, 8, 5, 1)):
        x = jnp.asarray(rng.normal(0, 1, shape), jnp.float32)  # distinct values: no ties
        np.testing.assert_array_equal(jax.jit(ota.max_pool)(x), reduce_window(x))
        weights = jnp.asarray(rng.normal(0, 1, reduce_window(x).shape), jnp.float32)

        def grad(pool, x=x, weights=weights):
            return jax.jit(jax.grad(lambda x: (pool(x) * weights).sum()))(x)

        np.testing.assert_allclose(grad(ota.max_pool), grad(reduce_window), rtol=1e-6, atol=1e-7)


def np_conv(layer, x):
    """3x3 cross-correlation, zero padding of one pixel (SAME), HWIO weights."""
    height, width = x.shape[1:3]
    padded = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    return sum(
        padded[:, dy : dy + height, dx : dx + width] @ f64(layer['w'][dy, dx]) for dy in range(3) for dx in range(3)
    ) + f64(layer['b'])


def np_max_pool(x):
    """3x3 windows at stride 2 with SAME padding: ceil(size / 2) outputs, an odd padding pixel at the far end."""
    out_h, out_w = (x.shape[1] + 1) // 2, (x.shape[2] + 1) // 2
    pad_h, pad_w = 2 * out_h + 1 - x.shape[1], 2 * out_w + 1 - x.shape[2]
    x = np.pad(
        x, ((0, 0), (pad_h // 2, pad_h - pad_h // 2), (pad_w // 2, pad_w - pad_w // 2), (0, 0)), constant_values=-np.inf
    )
    out = np.empty((x.shape[0], out_h, out_w, x.shape[3]))
    for i in range(out_h):
        for j in range(out_w):
            out[:, i, j] = x[:, 2 * i : 2 * i + 3, 2 * j : 2 * j + 3].max((1, 2))
    return out


def np_impala(params, images):
    def relu(x):
        return np.maximum(x, 0)

    x = f64(images) / 255
    for stack in params['stacks']:
        x = np_max_pool(np_conv(stack['conv'], x))
        x = x + np_conv(stack['block'][1], relu(np_conv(stack['block'][0], relu(x))))
    return np_gelu(relu(x).reshape(len(x), -1) @ f64(params['dense']['w']) + f64(params['dense']['b']))


def test_impala_is_the_written_out_encoder():
    """OGBench's Impala "small": per stack a conv, a max-pool, a residual block (ReLU, conv, ReLU, conv); then ReLU,
    flatten, Dense 512, GELU, on uint8 pixels rescaled to [0, 1]."""
    rng = np.random.default_rng(4)
    params = jax.tree.map(
        lambda x: x + jnp.asarray(rng.normal(0, 0.1, x.shape), jnp.float32),  # biases nonzero
        ota.impala_init(jax.random.PRNGKey(4), 6),
    )
    images = rng.integers(0, 256, (2, 64, 64, 6), dtype=np.uint8)
    expected = np_impala(params, images)
    close(jax.jit(ota.impala)(params, images), expected, atol=1e-5 * np.abs(expected).max())


def test_value_loss_on_hand_set_heads():
    """Eq. 1 in OGBench's IVL form, written out: q = r + b min_i V̄_i(s', g), adv = q - mean_i V̄_i(s, g), and
    loss = sum_i mean |tau - 1(adv < 0)| (r + b V̄_i(s', g) - V_i(s, g))^2, with phi the online one throughout."""
    rng = np.random.default_rng(5)
    cfg = make_cfg()
    net, target = hand_value(rng, 3), {'heads': hand_value(rng, 3)['heads']}
    s, s_next, g = rng.normal(0, 1, (3, 256, 3)).astype(np.float32)
    reward = rng.choice([-1.0, 0.0], 256).astype(np.float32)
    bootstrap = (cfg.discount * rng.choice([0.0, 1.0], 256)).astype(np.float32)
    batch = dict(observations=s, next_observations=s_next, goals=g, rewards=reward, bootstraps=bootstrap)
    loss, metrics = jax.jit(ota.value_loss, static_argnums=3)(net, target, batch, cfg, features=s)
    v_mean = metrics['v_mean']
    assert set(metrics) == {'value_loss', 'v_mean'} and metrics['value_loss'] == loss
    rep, next_rep = np_phi(net['phi'], s, g), np_phi(net['phi'], s_next, g)
    v, v_bar, next_v_bar = np_heads(net, s, rep), np_heads(target, s, rep), np_heads(target, s_next, next_rep)

    def ivl(adv_next, q_next, baseline, discount=bootstrap):
        adv = reward + discount * adv_next - baseline
        q = reward + discount * q_next
        return (np.where(adv >= 0, cfg.expectile, 1 - cfg.expectile) * (q - v) ** 2).mean(-1).sum()

    expected = ivl(next_v_bar.min(0), next_v_bar, v_bar.mean(0))
    close(loss, expected, rtol=1e-5)
    close(v_mean, v.mean(), rtol=1e-5)
    for slip in (
        ivl(next_v_bar.mean(0), next_v_bar, v_bar.mean(0)),  # the mean of the heads in adv
        ivl(next_v_bar.min(0), next_v_bar.min(0), v_bar.mean(0)),  # one q for both heads
        ivl(next_v_bar.min(0), next_v_bar, v.mean(0)),  # the online heads as baseline
        ivl(next_v_bar.min(0), next_v_bar, v_bar.mean(0), cfg.discount),
    ):  # the mask ignored
        assert abs(slip - expected) > 1e-3 * abs(expected)  # each would fail the test


def test_actor_losses_on_hand_set_parameters():
    """Eq. 5: -mean(min(exp(beta_l A^l), 100) log N(a; pi^l(s, phi([s; w])), I)), A^l = V(s', w) - V(s, w).
    Eq. 4: -mean(min(exp(beta_h A^h), 100) log N(phi([s; s_{t+k}]); pi^h(s, g), I)),
    A^h = V^h(s_{t+k}, g) - V^h(s, g), with V^h = V^h_OTA for OTA and V for HIQL; V's phi gives the target z.
    V means the mean of the two heads."""
    rng = np.random.default_rng(6)
    params = dict(
        value=hand_value(rng, 3),
        option_value=hand_value(rng, 3),
        low_actor={'mlp': linear(rng, 6, 2)},
        high_actor={'mlp': linear(rng, 6, 3)},
    )
    batch = {
        name: rng.normal(0, 1, (256, 3)).astype(np.float32)
        for name in ('observations', 'next_observations', 'low_goals', 'high_goals', 'high_targets')
    }
    batch['actions'] = rng.uniform(-1, 1, (256, 2)).astype(np.float32)
    s, w, g, subgoal = (batch[name] for name in ('observations', 'low_goals', 'high_goals', 'high_targets'))
    cfg = make_cfg(beta_l=3.0, beta_h=1.0)

    v = params['value']
    adv = np_value(v, batch['next_observations'], w).mean(0) - np_value(v, s, w).mean(0)
    weight = np_awr(adv, cfg.beta_l)
    mean = np_mlp(params['low_actor']['mlp'], np.concatenate([s, np_phi(v['phi'], s, w)], -1))
    assert 0 < (weight == 100).mean() < 0.5  # some weights are clipped
    loss, metrics = jax.jit(ota.low_actor_loss, static_argnums=2)(params, batch, cfg, features=s)
    expected = (-(weight * np_log_normal(mean, batch['actions'])).mean(), adv.mean(), weight.mean())
    close((loss, metrics['low_adv'], metrics['low_weight']), expected)
    assert set(metrics) == {'low_actor_loss', 'low_adv', 'low_weight'} and metrics['low_actor_loss'] == loss

    expected = {}
    for agent, v_high in (('ota', params['option_value']), ('hiql', params['value'])):
        adv = np_value(v_high, subgoal, g).mean(0) - np_value(v_high, s, g).mean(0)
        weight = np_awr(adv, cfg.beta_h)
        z = np_phi(params['value']['phi'], s, subgoal)
        mean = np_mlp(params['high_actor']['mlp'], np.concatenate([s, g], -1))
        expected[agent] = (-(weight * np_log_normal(mean, z)).mean(), adv.mean(), weight.mean())
        loss, metrics = jax.jit(ota.high_actor_loss, static_argnums=2)(
            params, batch, make_cfg(agent=agent, beta_l=3.0, beta_h=1.0), features=s
        )
        close((loss, metrics['high_adv'], metrics['high_weight']), expected[agent])
        assert set(metrics) == {'high_actor_loss', 'high_adv', 'high_weight'}
    assert not np.allclose(expected['ota'], expected['hiql'], rtol=1e-2)  # the one change shows in the loss


def test_act_on_hand_set_parameters():
    """The deterministic action: pi^l's mean at [s; z], z = pi^h's mean at [s; g] rescaled to the sphere, clipped."""
    rng = np.random.default_rng(7)
    params = dict(high_actor={'mlp': linear(rng, 6, 4)}, low_actor={'mlp': linear(rng, 7, 2)})
    obs, goal = rng.normal(0, 1, (2, 50, 3)).astype(np.float32)
    subgoal = np_sphere(np_mlp(params['high_actor']['mlp'], np.concatenate([obs, goal], -1)))
    expected = np.clip(np_mlp(params['low_actor']['mlp'], np.concatenate([obs, subgoal], -1)), -1, 1)
    assert 0.1 < (np.abs(expected) == 1).mean() < 0.9  # some actions are clipped
    close(jax.jit(ota.act)(params, obs, goal), expected, atol=1e-6)


# ---------------------------------------------------------------------------------------------- gradients


@pytest.fixture(scope='module')
def small_data(tmp_path_factory):
    """Three trajectories of 4-D observations and 3-D actions, for the tests that train."""
    return ota.device_dataset(load(tmp_path_factory.mktemp('grad'), [30, 40, 25], obs_dim=4, action_dim=3))


@pytest.fixture(scope='module')
def batch_and_state(small_data):
    cfg = make_cfg()
    state = ota.init_state(cfg, (4,), 3)
    batch = jax.jit(ota.sample_batch, static_argnums=2)(jax.random.PRNGKey(0), small_data, cfg)
    return cfg, state, batch


def nonzero(tree):
    return [bool(jnp.any(leaf != 0)) for leaf in jax.tree.leaves(tree)]


def assert_trained_finite(carry):
    """Training stayed finite: no seed diverged, and every parameter is a number."""
    assert (np.asarray(carry.diverged_at) == 0).all(), f'diverged at {carry.diverged_at}'
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(carry.state.params))


def test_ota_and_hiql_train_the_same_low_level_and_differ_only_above_it(small_data):
    """OTA's one change is the value behind the high level: with one seed, V (= V^l), its target, phi and the low
    actor follow the same trajectory under both agents, update after update, and the high actors part."""
    data, states = small_data, {}
    for agent, target in (('ota', 'option'), ('hiql', 'onestep')):
        cfg = make_cfg(agent=agent, value_target=target, n=3 if agent == 'ota' else 1, hidden=(16,))
        carry = ota.train_chunk(ota.init_carry([cfg], (4,), 3, data), data, 5, cfg)
        assert_trained_finite(carry)
        states[agent] = ota.unstack(carry.state, 0)
    ota_state, hiql_state = states['ota'], states['hiql']
    for a, b in zip(
        *(
            jax.tree.leaves((s.params['value'], s.target['value'], s.params['low_actor']))
            for s in (ota_state, hiql_state)
        )
    ):
        np.testing.assert_array_equal(a, b)
    high = [s.params['high_actor']['mlp'][0]['w'] for s in (ota_state, hiql_state)]
    assert not np.allclose(*high)


def test_total_loss_trains_every_parameter_and_no_target(batch_and_state):
    cfg, state, batch = batch_and_state
    (_, metrics), grads = jax.jit(
        jax.value_and_grad(
            lambda params, target: ota.total_loss(params, target, batch, cfg), argnums=(0, 1), has_aux=True
        )
    )(state.params, state.target)
    assert all(np.isfinite(np.asarray(x)) for x in metrics.values())
    assert all(nonzero(grads[0])) and not any(nonzero(grads[1]))


def test_actor_losses_train_only_their_actor(batch_and_state):
    cfg, state, batch = batch_and_state
    s = batch['observations']
    low = jax.jit(jax.grad(lambda p: ota.low_actor_loss(p, batch, cfg, features=s)[0]))(state.params)
    high = jax.jit(jax.grad(lambda p: ota.high_actor_loss(p, batch, cfg, features=s)[0]))(state.params)
    assert all(nonzero(low['low_actor'])) and all(nonzero(high['high_actor']))
    for name in ('value', 'option_value', 'high_actor'):
        assert not any(nonzero(low[name])), name  # phi gets nothing from the low actor for states
    for name in ('value', 'option_value', 'low_actor'):
        assert not any(nonzero(high[name])), name
    low_pixels = jax.jit(
        jax.grad(
            lambda p: ota.low_actor_loss(p, batch, ota.dataclasses.replace(cfg, low_actor_rep_grad=True), features=s)[0]
        )
    )(state.params)
    assert any(nonzero(low_pixels['value']['phi'])) and not any(nonzero(low_pixels['value']['heads']))


def test_value_loss_is_a_semi_gradient():
    """Eq. 1's target carries no gradient: value_loss's gradient is that of the same loss with q and adv held fixed,
    and would differ if the gradient went through the target's input (the online phi) with only its parameters
    held."""
    rng = np.random.default_rng(9)
    cfg = make_cfg()
    net, target = hand_value(rng, 3), {'heads': hand_value(rng, 3)['heads']}
    s, s_next, g = (jnp.asarray(x) for x in rng.normal(0, 1, (3, 256, 3)).astype(np.float32))
    reward = jnp.asarray(rng.choice([-1.0, 0.0], 256).astype(np.float32))
    bootstrap = jnp.asarray((cfg.discount * rng.choice([0.0, 1.0], 256)).astype(np.float32))
    batch = dict(observations=s, next_observations=s_next, goals=g, rewards=reward, bootstraps=bootstrap)

    def written_out(net, hold):
        rep, next_rep = ota.goal_rep(net['phi'], s, g), ota.goal_rep(net['phi'], s_next, g)
        v = ota.value_heads(net, s, rep)
        v_bar, next_v_bar = (hold(ota.value_heads(target, x, r)) for x, r in ((s, rep), (s_next, next_rep)))
        adv = reward + bootstrap * next_v_bar.min(0) - v_bar.mean(0)
        q = reward + bootstrap * next_v_bar
        return (jnp.where(adv >= 0, cfg.expectile, 1 - cfg.expectile) * (q - v) ** 2).mean(-1).sum()

    grads = jax.jit(jax.grad(lambda n: ota.value_loss(n, target, batch, cfg, features=s)[0]))(net)
    held = jax.jit(jax.grad(lambda n: written_out(n, jax.lax.stop_gradient)))(net)
    through = jax.jit(jax.grad(lambda n: written_out(n, lambda x: x)))(net)
    for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(held)):
        close(a, np.asarray(b), rtol=1e-5, atol=1e-7)
    assert not np.allclose(grads['phi']['mlp'][0]['w'], through['phi']['mlp'][0]['w'], rtol=1e-3)  # it would show


def test_every_draw_of_an_update_has_a_key_of_its_own(small_data, monkeypatch):
    """Distinct keys: the batch's and the crop's in update, the value goals' and the actor goals' in sample_rows, and
    the parameters' at init and the run's key that training goes on with."""
    seen = {}

    def recording(name, real):
        def record(key, *args, **kwargs):
            seen.setdefault(name, []).append(tuple(np.asarray(key).ravel().tolist()))
            return real(key, *args, **kwargs)

        return record

    for name in ('sample_batch', 'random_crop', 'sample_goals', 'init_params'):
        monkeypatch.setattr(ota, name, recording(name, getattr(ota, name)))
    cfg = make_cfg(hidden=(8,), batch_size=16, p_aug=1.0)
    state = ota.init_state(cfg, (4,), 3)
    ota.update(state, small_data, cfg)  # not jitted: the keys are values
    keys = [seen['init_params'][0], tuple(np.asarray(state.rng).ravel().tolist())]
    keys += [seen['sample_batch'][0], seen['random_crop'][0], *seen['sample_goals']]
    assert len(seen['sample_goals']) == 2 and len(set(keys)) == len(keys) == 6, seen


def test_each_value_loss_trains_its_own_value(batch_and_state):
    cfg, state, batch = batch_and_state

    def option_loss(p):
        return ota.value_loss(
            p['option_value'],
            state.target['option_value'],
            ota.value_batch(batch, 'option_value'),
            cfg,
            features=batch['observations'],
        )[0]

    grads = jax.jit(jax.grad(option_loss))(state.params)
    assert all(nonzero(grads['option_value']))
    assert not any(nonzero(grads['value'])) and not any(nonzero(grads['high_actor']))


def test_target_update_uses_the_parameters_before_the_step(small_data):
    """target <- tau * params + (1 - tau) * target, with the params from before the step. The first update starts
    from target = params, where any rate gives the same; the second, after params have moved, tells them apart."""
    cfg = make_cfg(hidden=(16,))  # the OTA run above: its compiled update
    state, carry = ota.init_state(cfg, (4,), 3), ota.init_carry([cfg], (4,), 3, small_data)
    for a, b in zip(jax.tree.leaves(ota.unstack(carry.state, 0)), jax.tree.leaves(state)):
        np.testing.assert_array_equal(a, b)  # init_carry starts from init_state
    states = [state]
    for _ in range(2):
        carry = ota.train_chunk(carry, small_data, 1, cfg)
        assert_trained_finite(carry)
        states.append(ota.unstack(carry.state, 0))
    for before, after in zip(states[:-1], states[1:]):
        expected = jax.tree.map(
            lambda p, t: cfg.tau * p + (1 - cfg.tau) * t, ota.target_part(before.params), before.target
        )
        for a, b in zip(jax.tree.leaves(after.target), jax.tree.leaves(expected)):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)
    moved = [
        float(jnp.abs(p - t).max())
        for p, t in zip(jax.tree.leaves(ota.target_part(states[1].params)), jax.tree.leaves(states[1].target))
    ]
    assert int(states[2].step) == 2 and max(moved) == pytest.approx(cfg.lr, rel=1e-2)  # Adam's first step: lr
    keys = [np.asarray(s.rng) for s in states]
    assert not np.array_equal(keys[0], keys[1]) and not np.array_equal(keys[1], keys[2])  # a fresh batch each step


def test_checkpoint_round_trip_and_refusals(batch_and_state, tmp_path):
    cfg, state, _ = batch_and_state
    path = os.path.join(tmp_path, 'checkpoint.npz')
    ota.save_checkpoint(path, (state,), cfg)
    restored = ota.load_checkpoint(path, (state,), cfg)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(restored)):
        np.testing.assert_array_equal(a, b)
    other = make_cfg(hidden=(16, 16), k=5)
    with pytest.raises(ota.UserError, match=r'another configuration \(k: 4 -> 5; hidden: \[16, 8\] -> \[16, 16\]\)'):
        ota.load_checkpoint(path, (ota.init_state(other, (4,), 3),), other)
    with pytest.raises(ota.UserError, match='does not match'):  # same settings, other shapes: another dataset
        ota.load_checkpoint(path, (ota.init_state(cfg, (5,), 3),), cfg)
    content = open(path, 'rb').read()
    open(path, 'wb').write(content[: len(content) // 2])
    with pytest.raises(ota.UserError, match='truncated or not a checkpoint'):
        ota.load_checkpoint(path, (state,), cfg)
    assert not os.path.exists(path + '.tmp')


# ---------------------------------------------------------------------------------------------- configuration


def test_hparams_entries_are_complete_and_agents_get_their_own_settings():
    hparams = ota.load_hparams()
    assert len(hparams) == 27
    ota_keys, hiql_keys = (
        set(hparams['pointmaze-medium-navigate']['ota']),
        set(hparams['pointmaze-medium-navigate']['hiql']),
    )
    assert all(set(e['ota']) == ota_keys and set(e['hiql']) == hiql_keys for e in hparams.values())

    def flags(*a):
        return resolve(ota.parse_args(list(a)))

    giant_ota, giant_hiql = (
        flags('--task', 'pointmaze-giant-navigate-v0'),
        flags('--task', 'pointmaze-giant-navigate', '--agent', 'hiql'),
    )
    assert (giant_ota.discount, giant_ota.k, giant_ota.n) == (0.99, 20, 5)
    assert (giant_hiql.discount, giant_hiql.k, giant_hiql.n, giant_hiql.beta_h) == (0.995, 25, 1, 3.0)
    explore = flags('--task', 'antmaze-medium-explore', '--agent', 'hiql')
    assert explore.beta_l == 10.0 and explore.actor_goal_ratio == (0.0, 0.0, 1.0)
    assert flags('--task', 'humanoidmaze-giant-stitch', '--n', '7').n == 7
    assert flags('--seed', '3').out == os.path.join('runs', 'pointmaze-medium-navigate', 'ota_n5_seed3')


def test_settings_resolve_in_one_order_defaults_table_preset_flags_recorded(tmp_path):
    hparams = ota.load_hparams()
    paper, cpu = (
        resolve(dict(task='antmaze-large-navigate')),
        resolve(dict(task='antmaze-large-navigate', preset='cpu')),
    )
    assert (paper.batch_size, paper.hidden, paper.steps, paper.expectile) == (1024, (512, 512, 512), 1000000, 0.7)
    assert (cpu.batch_size, cpu.hidden, cpu.steps, cpu.eval_every, cpu.eval_episodes) == (
        256,
        (256, 256, 256),
        50000,
        25000,
        20,
    )
    assert cpu.k == hparams['antmaze-large-navigate']['ota']['k'] and cpu.out.endswith('ota_n5_cpu_seed0')
    assert resolve(dict(task='antmaze-large-navigate', preset='cpu', batch_size=64)).batch_size == 64
    out = os.path.join(tmp_path, 'run')
    recorded = ota.settings(dict(preset='cpu', batch_size=64, dataset_dir='/recorded', out=out), hparams)[0]
    os.makedirs(out)
    json.dump(ota.dataclasses.asdict(recorded), open(os.path.join(out, 'config.json'), 'w'))
    resumed = ota.settings(dict(out=out), hparams, resume=True)[0]
    assert resumed == recorded  # every recorded setting, dataset_dir included
    moved = ota.settings(dict(out=out, dataset_dir='/moved', eval_workers=3), hparams, resume=True)[0]
    assert (moved.dataset_dir, moved.eval_workers, moved.batch_size) == ('/moved', 3, 64)
    with pytest.raises(ota.UserError, match=r'--batch_size 32 \(recorded: 64\)'):
        ota.settings(dict(out=out, batch_size=32), hparams, resume=True)
    with pytest.raises(ota.UserError, match='pass --resume'):
        ota.settings(dict(out=out), hparams)


@slow
def test_list_tasks_gives_the_run_folder_names_that_ota_py_uses():
    listed = run_cli('--list_tasks', '--agent', 'hiql', '--preset', 'cpu')
    assert listed.returncode == 0, listed.stderr
    names = dict(line.split() for line in listed.stdout.splitlines())
    assert len(names) == 27 and names['pointmaze-medium-navigate'] == 'hiql_n1_cpu'
    cfg = resolve(dict(task='humanoidmaze-giant-stitch', agent='hiql', preset='cpu'))
    assert cfg.out == os.path.join('runs', 'humanoidmaze-giant-stitch', names['humanoidmaze-giant-stitch'] + '_seed0')
    ablation = resolve(dict(agent='hiql', value_target='nstep', n=15))
    assert ablation.out.endswith('hiql_nstep_n15_seed0')
    unified = run_cli('--list_tasks', '--preset', 'unified').stdout.splitlines()
    assert len(unified) == 14 and 'antmaze-large-explore ota_n10_unified' in unified


def test_chunks_end_at_every_due_step_and_last_about_chunk_seconds():
    cfg = make_cfg(steps=100000, log_every=5000, eval_every=20000, save_every=20000)
    assert ota.chunk_steps(0, cfg, []) == 1  # the first chunk compiles
    assert ota.chunk_steps(1, cfg, [(1, 30.0)]) == 1  # compilation is not a speed
    assert ota.chunk_steps(1, cfg, [(1, 30.0), (1, 0.001)]) == 9  # up to the early row at step 10
    fast = [(1000, 0.1)]
    assert ota.chunk_steps(1000, cfg, fast) == 4000  # up to the next row
    assert ota.chunk_steps(19500, cfg, fast) == 500  # the evaluation at 20000
    slow = [(100, 10.0)]  # 10 steps/s: CHUNK_SECONDS of them
    assert ota.chunk_steps(5000, cfg, slow) == int(10 * ota.CHUNK_SECONDS)
    assert ota.chunk_steps(99990, cfg, fast) == 10  # the end
    pixels = ota.dataclasses.replace(cfg, encoder='impala_small')
    assert ota.chunk_steps(1000, pixels, fast) == (1 if ota.jax.default_backend() == 'cpu' else 4000)


# ---------------------------------------------------------------------------------------------- command line


def run_cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, os.path.join(HERE, 'ota.py'), *args], capture_output=True, text=True, cwd=cwd, timeout=600
    )


def run_tool(name, *args):
    return subprocess.run(
        [sys.executable, os.path.join(HERE, 'tools', name), *args], capture_output=True, text=True, timeout=600
    )


@slow
@pytest.mark.parametrize(
    'args, message',
    [
        (['--task', 'pointmaze-medum-navigate'], 'did you mean pointmaze-medium-navigate'),
        (['--n', '0'], '--n must be at least 1'),
        (['--k', '-2'], '--k must be at least 1'),
        (['--batch_size', '0'], '--batch_size must be at least 1'),
        (['--steps', '0'], '--steps must be at least 1'),
        (['--expectile', '1.5'], '--expectile must lie in (0, 1)'),
        (['--discount', '0'], '--discount must lie in (0, 1)'),
        (['--hidden', '256,x'], 'malformed --hidden'),
        (['--agent', 'hiql', '--n', '4'], 'no effect with --agent hiql'),
        (['--seeds', '0,1'], 'is one folder for 2 seeds: put {seed} in it'),
        (['--seeds', '0,x'], 'malformed --seeds'),
        (['--seeds', '0,1', '--seed', '2'], 'give --seed or --seeds'),
        (['--batchsize', '64'], 'did you mean --batch_size?'),
        (['--preset', 'gpu'], "unknown --preset 'gpu'"),
        (['--seed', '0,1'], 'invalid int value'),
        (['--seed', '0,1'], 'for several seeds give --seeds 0,1'),
        (['--agent', 'hiql', '--value_target', 'gamma'], '--value_target gamma needs --n'),
        (['--seed', '-1'], '--seed must be a whole number from 0 to 4294967295, got -1'),
        (['--dataset_on', 'gpu'], "--dataset_on must be 'auto', 'device' or 'host', got gpu"),
        (['--value_target', 'dbl'], "unknown --value_target 'dbl': choose option"),
    ],
)
def test_bad_flags_exit_2_with_one_line(tmp_path, args, message):
    out = os.path.join(tmp_path, 'run')
    result = run_cli(*args, '--out', out, '--dataset_dir', str(tmp_path))
    assert result.returncode == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert not os.path.exists(out)


@slow
def test_missing_dataset_without_network(tmp_path, monkeypatch, capsys):
    def no_network(*args, **kwargs):
        raise urllib.error.URLError('no network')

    monkeypatch.setattr(ogbench.utils.urllib.request, 'urlopen', no_network)
    out = os.path.join(tmp_path, 'run')
    with pytest.raises(SystemExit) as stop:
        ota.main(['--dataset_dir', str(tmp_path), '--out', out])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and str(tmp_path) in err and 'download_datasets' in err
    assert len(err.strip().splitlines()) == 1 and not os.path.exists(out)


@slow
@pytest.mark.parametrize('damage', ['garbage', 'truncated', 'text', 'no observations'])
def test_corrupt_dataset_is_named(tmp_path, damage):
    path = os.path.join(tmp_path, 'pointmaze-medium-navigate-v0.npz')
    write_raw(path, [50, 50])
    if damage == 'no observations':
        np.savez(path, actions=np.zeros((100, 2), np.float32), terminals=np.zeros(100, bool))
    elif damage == 'garbage':
        open(path, 'wb').write(b'not a zip file at all')
    elif damage == 'text':
        np.savetxt(path, np.zeros((3, 2)))
    else:
        content = open(path, 'rb').read()
        open(path, 'wb').write(content[: len(content) // 2])
    out = os.path.join(tmp_path, 'run')
    result = run_cli('--dataset_dir', str(tmp_path), '--out', out)
    assert result.returncode == 2 and path in result.stderr and 'Traceback' not in result.stderr, result.stderr
    assert 'is not an OGBench dataset' in result.stderr and 'pickle' not in result.stderr, result.stderr
    assert not os.path.exists(out) and len(result.stderr.strip().splitlines()) == 1
    if damage == 'no observations':
        assert "(it has no 'observations' array)" in result.stderr, result.stderr


@slow
def test_missing_dataset_folder_is_named_and_not_created(tmp_path):
    folder = os.path.join(tmp_path, 'no', 'such')
    result = run_cli('--dataset_dir', folder, '--out', os.path.join(tmp_path, 'run'))
    assert result.returncode == 2 and f'--dataset_dir {folder} does not exist' in result.stderr, result.stderr
    assert not os.path.exists(os.path.join(tmp_path, 'no')) and not os.path.exists(os.path.join(tmp_path, 'run'))


def test_an_unreadable_dataset_folder_is_named_and_nothing_is_downloaded(tmp_path, monkeypatch):
    """A folder that cannot be listed hides its files: it is named as unreadable, not as missing the dataset, and
    no download is tried (os.access is faked: root reads through file modes)."""
    access = os.access
    monkeypatch.setattr(os, 'access', lambda path, mode: path != str(tmp_path) and access(path, mode))
    monkeypatch.setattr(ogbench, 'download_datasets', lambda *a: pytest.fail('a download was tried'))
    cfg = make_cfg(dataset_dir=str(tmp_path))
    with pytest.raises(ota.UserError, match=f'--dataset_dir {tmp_path} cannot be read \\(permission denied\\)$'):
        ota.load_dataset(cfg)


# ---------------------------------------------------------------------------------------------- end to end


@pytest.fixture(scope='module')
def pointmaze_dir(tmp_path_factory):
    """A tiny pointmaze-medium-navigate dataset from rollouts of the real environment, in OGBench's file format."""
    from tools import quick_check

    folder = str(tmp_path_factory.mktemp('ogbench'))
    quick_check.random_walk_dataset(folder, episodes=4, steps=200)  # a smooth random walk, 4 + 1 episodes
    return folder


@slow
@pytest.mark.parametrize('agent', ['ota', 'hiql'])
def test_end_to_end_on_the_real_environment(pointmaze_dir, tmp_path, agent):
    out = os.path.join(tmp_path, 'run')
    workers = ['--max_episode_steps', '40', '--eval_workers', '2'] if agent == 'ota' else []
    result = run_cli(
        '--agent',
        agent,
        '--dataset_dir',
        pointmaze_dir,
        '--out',
        out,
        '--steps',
        '300',
        '--batch_size',
        '64',
        '--hidden',
        '32,32',
        '--log_every',
        '100',
        '--eval_every',
        '200',
        '--eval_episodes',
        '2',
        *workers,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    if agent == 'ota':
        import imageio

        video = run_tool(
            'video.py', out, '--goals', '1,2', '--size', '64', '--max_episode_steps', '60', '--frames', '10'
        )
        assert video.returncode == 0 and 'task1: rolling out one episode ...\n' in video.stdout, video.stderr[-3000:]
        gifs = sorted(name for name in os.listdir(out) if name.endswith('.gif'))
        assert gifs == ['video_300_task1.gif', 'video_300_task2.gif']
        frames = imageio.mimread(os.path.join(out, gifs[0]))
        assert '10 frames of 64x64' in video.stdout and 1 <= len(frames) <= 10 and frames[0].shape == (64, 64, 3)
    for name in ('config.json', 'train.csv', 'eval.csv', 'summary.json', 'checkpoint.npz'):
        assert os.path.exists(os.path.join(out, name)), name
    rows = np.genfromtxt(os.path.join(out, 'train.csv'), delimiter=',', names=True)
    assert rows['step'].tolist() == [1, 10, 100, 200, 300] and np.isfinite(rows['total_loss']).all()
    assert ('option_value_loss' in rows.dtype.names) == (agent == 'ota')
    evals = np.genfromtxt(os.path.join(out, 'eval.csv'), delimiter=',', names=True)
    assert evals['step'].tolist() == [200, 300] and len(evals.dtype.names) == 2 + 5
    summary = json.load(open(os.path.join(out, 'summary.json')))
    assert summary['status'] == 'finished' and summary['steps'] == 300  # not diverged: every number finite
    assert summary['evaluated_at'] == [200, 300] and 0 <= summary['success'] <= 1
    assert summary['success'] == pytest.approx(evals['success'].mean())
    done = f'done: {out}: success {summary["success"]:.3f} (mean of evaluations at [200, 300])'
    assert done in result.stdout, result.stdout[-500:]  # rounded, as every printed success
    assert summary['wall_s'] > 0 and summary['steps_per_s'] > 0
    recorded = json.load(open(os.path.join(out, 'config.json')))
    assert recorded.pop('code')['ota_sha256'] == summary['code']['ota_sha256']  # the rest is the Config
    cfg = ota.Config(**{k: tuple(v) if isinstance(v, list) else v for k, v in recorded.items()})
    state = ota.load_checkpoint(os.path.join(out, 'checkpoint.npz'), (ota.init_state(cfg, (2,), 2),), cfg)[0]
    assert int(state.step) == 300 and all(np.isfinite(x).all() for x in jax.tree.leaves(state.params))

    if agent == 'hiql':  # the oracle's high level, on the evaluation's episodes of the last step
        oracle = run_tool('diagnose.py', out, '--oracle_subgoals')
        assert oracle.returncode == 0 and '| goal | learned high level | oracle high level |' in oracle.stdout, (
            oracle.stderr
        )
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

    diagnosed = run_tool('diagnose.py', out, '--smooth', '3', '--map')
    assert diagnosed.returncode == 0, diagnosed.stderr[-3000:]
    assert f'mean r^c = {json.load(open(os.path.join(out, "diagnostics.json")))["mean_r_c"]:.3f}; ' in diagnosed.stdout
    report = json.load(open(os.path.join(out, 'diagnostics.json')))
    assert report['value'].startswith('V^h_OTA' if agent == 'ota' else 'V (value)')
    assert report['k'] == cfg.k and report['smoothing_window'] == 3 and 'oracle' in report['trajectories_from']
    assert [r['trajectory'] for r in report['trajectories']] == [f'task{i}' for i in range(1, 6)]
    assert all(r['reached_goal'] and 0 <= r['r_c'] <= 1 for r in report['trajectories'])
    assert report['mean_r_c'] == pytest.approx(np.mean([r['r_c'] for r in report['trajectories']]))
    assert all(os.path.getsize(r['plot']) > 1000 for r in report['trajectories'])
    env, high = ota.make_env(cfg.task), state.params['option_value' if agent == 'ota' else 'value']
    pool = ota.EnvPool(cfg.task, cfg.max_episode_steps, 2, 1)  # the map's episodes, run as ota.py runs them
    for task_id, result in enumerate(report['trajectories'], start=1):  # r^c by hand from the high-level value
        observations, goal, _ = diagnose.oracle_trajectory(env, task_id)
        v = diagnose.moving_average(
            diagnose.mean_value(high, observations, np.broadcast_to(goal, observations.shape)), 3
        )
        assert result['r_c'] == pytest.approx(float(np.mean(v[25:] > v[:-25])))
        assert os.path.getsize(result['map']) > 1000 and isinstance(result['map_episode_success'], bool)
        success, length = ota.run_episodes(
            pool, jax.tree.map(lambda x: x[None], state.params), task_id, ota.episode_seeds(cfg, 300, task_id)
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


@slow
def test_a_log_gets_progress_lines_and_runs_record_the_code_that_trained_them(pointmaze_dir, tmp_path):
    """stdout to a file: plain progress lines, no carriage returns. config.json and summary.json record ota.py's
    SHA-256; resumed under an edited ota.py, the run goes on with a one-line warning naming both hashes."""
    out = os.path.join(tmp_path, 'run')
    args = [
        '--dataset_dir',
        pointmaze_dir,
        '--out',
        out,
        '--steps',
        '30',
        '--batch_size',
        '16',
        '--hidden',
        '16',
        '--log_every',
        '10',
        '--eval_episodes',
        '0',
    ]
    result = run_cli(*args)
    assert result.returncode == 0, result.stderr[-3000:]
    assert '\r' not in result.stdout + result.stderr
    lines = [line for line in result.stdout.splitlines() if line.startswith('step ')]
    assert any(
        line.startswith('step 30/30 (100%), ') and 'step/s, ETA ' in line and ', loss=' in line for line in lines
    ), result.stdout
    counts = [line.split(',')[0] for line in lines]
    assert len(counts) == len(set(counts)), result.stdout  # one line per count: none printed twice
    for row in ('step 1/30', 'step 10/30', 'step 20/30'):  # each row of train.csv has its line, with its loss
        assert any(line.startswith(row + ' ') and ', loss=' in line for line in lines), result.stdout
    sha = hashlib.sha256(open(os.path.join(HERE, 'ota.py'), 'rb').read()).hexdigest()
    for name in ('config.json', 'summary.json'):
        code = json.load(open(os.path.join(out, name)))['code']
        assert code['ota_sha256'] == sha and code['earlier'] == [], code
        assert code['git_commit'] is None or len(code['git_commit']) == 40
    edited = os.path.join(tmp_path, 'edited')
    os.makedirs(edited)
    open(os.path.join(edited, 'ota.py'), 'w').write(open(os.path.join(HERE, 'ota.py')).read() + '# edited\n')
    open(os.path.join(edited, 'hparams.json'), 'w').write(open(os.path.join(HERE, 'hparams.json')).read())
    new_sha = hashlib.sha256(open(os.path.join(edited, 'ota.py'), 'rb').read()).hexdigest()
    summary = json.load(open(os.path.join(out, 'summary.json')))
    json.dump(dict(summary, status='stopped'), open(os.path.join(out, 'summary.json'), 'w'))  # as if stopped
    resumed = subprocess.run(
        [sys.executable, os.path.join(edited, 'ota.py'), *args, '--resume'], capture_output=True, text=True, timeout=600
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    warning = [line for line in resumed.stderr.splitlines() if line.startswith('warning:')]
    assert warning == [f'warning: {out} was trained by ota.py sha256 {sha} and goes on under sha256 {new_sha}'], (
        resumed.stderr
    )
    for name in ('config.json', 'summary.json'):
        code = json.load(open(os.path.join(out, name)))['code']
        assert code['ota_sha256'] == new_sha and code['earlier'] == [sha] and code['git_commit'] is None, code
    assert report.code_of(out) == {sha, new_sha}


def test_the_gpu_scale_note_follows_the_resolved_work(capsys):
    """--preset cpu's work or less (batch x width^2 x steps) gets no note on a CPU, whatever the preset's name."""
    dataset = dict(observations=np.zeros((10, 2), np.float32))
    data = dict(valid_rows=np.arange(8))  # 10 rows, 2 episodes
    for flags, note in (
        (dict(batch_size=16, hidden=(64,)), False),
        (dict(preset='cpu'), False),
        ({}, True),
        (dict(preset='cpu', steps=200_000), True),
    ):
        ota.announce([resolve(flags)], dataset['observations'], data, ('device', 'as asked'), None, 0)
        printed = capsys.readouterr().out
        assert ('GPU-scale' in printed) == (note and jax.default_backend() == 'cpu'), (flags, printed)
        assert '0 MiB on ' in printed and '(--dataset_on auto: device, as asked)' in printed and 'scale: ' in printed
        assert "(2,), 2 of OGBench's 1,000 episodes: a smaller set than the paper's, 0 MiB" in printed, printed


def test_a_pixel_run_is_gpu_work_at_every_preset_and_a_full_dataset_is_not_called_small(capsys, monkeypatch):
    monkeypatch.setattr(os, 'cpu_count', lambda: 4)
    pixels = np.zeros((1_001_000, 1, 1, 1), np.uint8)  # OGBench's 1,000 episodes of 1,001 frames
    data = dict(valid_rows=np.zeros(1_000_000))
    for flags, rate in ((dict(preset='cpu'), 2 * ota.PIXEL_STEPS_PER_S), (dict(preset='cpu', batch_size=64), None)):
        cfg = resolve(dict(flags, task='visual-cube-double-noisy'))
        ota.announce([cfg], pixels, data, ('device', 'as asked'), None, 0)
        printed = capsys.readouterr().out
        if jax.default_backend() == 'cpu':
            assert '; GPU work at every preset: an image encoder trains at about ' in printed, printed
            assert rate is None or f'about {rate:.2g} steps/s on 4 CPUs' in printed, printed
            assert 'GPU-scale' not in printed and '--preset cpu fits one' not in printed
        assert "OGBench's" not in printed  # its own size


# ---------------------------------------------------------------------------------------------- runs that survive


def start_run(pointmaze_dir, out, *extra):
    args = [
        '--dataset_dir',
        pointmaze_dir,
        '--out',
        out,
        '--steps',
        '2000',
        '--batch_size',
        '32',
        '--hidden',
        '16',
        '--log_every',
        '100',
        '--eval_every',
        '500',
        '--save_every',
        '200',
        '--eval_episodes',
        '2',
        '--max_episode_steps',
        '50',
        '--eval_workers',
        '1',
        *extra,
    ]
    return subprocess.Popen(
        [sys.executable, os.path.join(HERE, 'ota.py'), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def stop_after_rows(process, out, rows, signum):
    """Send signum to the run's process group (as a terminal's Ctrl-C or a scheduler does) once train.csv has
    `rows` rows; returns the exit code and stderr."""
    path = os.path.join(out, 'train.csv')
    while process.poll() is None and not (os.path.exists(path) and len(open(path).readlines()) > rows):
        time.sleep(0.05)
    os.killpg(process.pid, signum)
    _, err = process.communicate(timeout=300)
    return process.returncode, err


@slow
def test_stopped_and_resumed_run_equals_one_that_never_stopped(pointmaze_dir, tmp_path):
    straight, again, stopped = (os.path.join(tmp_path, name) for name in ('straight', 'again', 'stopped'))
    for out in (straight, again):
        assert start_run(pointmaze_dir, out).wait(timeout=300) == 0
    for name in ('train.csv', 'eval.csv'):  # determinism: the same command twice, the same files
        assert open(os.path.join(straight, name)).read() == open(os.path.join(again, name)).read()

    code, err = stop_after_rows(start_run(pointmaze_dir, stopped), stopped, 5, signal.SIGTERM)
    assert code == 143 and 'SIGTERM: stopped at step' in err, err[-2000:]
    summary = json.load(open(os.path.join(stopped, 'summary.json')))
    assert summary['status'] == 'stopped' and 300 <= summary['steps'] < 2000
    workers = start_run(pointmaze_dir, stopped, '--resume', '--eval_workers', '2')  # SIGINT reaches them too
    code, err = stop_after_rows(workers, stopped, 11, signal.SIGINT)
    assert code == 130 and 'SIGINT: stopped at step' in err and 'Traceback' not in err, err[-2000:]
    resumed_summary = json.load(open(os.path.join(stopped, 'summary.json')))
    assert resumed_summary['steps'] > summary['steps'] and resumed_summary['wall_s'] > summary['wall_s'] > 0

    conflict = run_cli('--dataset_dir', pointmaze_dir, '--out', stopped, '--resume', '--k', '7', '--hidden', '16')
    assert conflict.returncode == 2 and '--k 7 (recorded: 25)' in conflict.stderr, conflict.stderr
    assert len(conflict.stderr.strip().splitlines()) == 1
    fresh = run_cli('--dataset_dir', pointmaze_dir, '--out', stopped)
    assert fresh.returncode == 2 and 'pass --resume' in fresh.stderr

    resumed = run_cli('--out', stopped, '--resume', cwd=str(tmp_path))  # no --dataset_dir: the recorded one
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    for name in ('train.csv', 'eval.csv'):  # logs appended once, numbers equal step for step
        assert open(os.path.join(stopped, name)).read() == open(os.path.join(straight, name)).read(), name
    assert json.load(open(os.path.join(stopped, 'summary.json')))['status'] == 'finished'

    def files():  # the run's files; the lock file names its last holder's PID, and is no run file
        return {
            name: (open(os.path.join(stopped, name), 'rb').read(), os.stat(os.path.join(stopped, name)).st_mtime_ns)
            for name in os.listdir(stopped)
            if name != '.lock'
        }

    before = files()
    finished = run_cli('--out', stopped, '--resume')
    assert finished.returncode == 0 and 'is finished (step 2000' in finished.stdout, finished.stderr[-2000:]
    assert files() == before

    summary = json.load(open(os.path.join(stopped, 'summary.json')))
    json.dump(dict(summary, status='stopped'), open(os.path.join(stopped, 'summary.json'), 'w'))
    checkpoint = os.path.join(stopped, 'checkpoint.npz')
    content = open(checkpoint, 'rb').read()
    open(checkpoint, 'wb').write(content[: len(content) // 3])
    truncated = run_cli('--dataset_dir', pointmaze_dir, '--out', stopped, '--resume')
    assert truncated.returncode == 2 and 'truncated or not a checkpoint' in truncated.stderr, truncated.stderr
    assert len(truncated.stderr.strip().splitlines()) == 1


@slow
def test_a_finished_run_trained_longer_equals_the_longer_run(pointmaze_dir, tmp_path):
    """--resume --steps N: 450 steps (an end off the row, evaluation and checkpoint grids), then 600 (off the
    evaluation grid), then 700, give the train.csv of a run started with --steps 700, byte for byte; eval.csv has
    its rows plus those of the earlier ends, which summary.json leaves out; fewer steps are refused in one line."""
    straight, longer = os.path.join(tmp_path, 'straight'), os.path.join(tmp_path, 'longer')
    assert start_run(pointmaze_dir, straight, '--steps', '700').wait(timeout=300) == 0
    assert start_run(pointmaze_dir, longer, '--steps', '450').wait(timeout=300) == 0
    for steps in (600, 700):
        process = start_run(pointmaze_dir, longer, '--resume', '--steps', str(steps))
        out, err = process.communicate(timeout=300)
        assert process.returncode == 0 and f'resumed at step {600 if steps == 700 else 450}' in out, err[-2000:]
        assert json.load(open(os.path.join(longer, 'summary.json')))['steps'] == steps

    def read(out, name):
        return open(os.path.join(out, name)).read()

    assert read(longer, 'train.csv') == read(straight, 'train.csv')

    def rows(out):
        return list(csv.DictReader(open(os.path.join(out, 'eval.csv'))))

    assert [r['step'] for r in rows(longer)] == ['450', '500', '600', '700']
    assert [r for r in rows(longer) if r['step'] in ('500', '700')] == rows(straight)
    summaries = [json.load(open(os.path.join(out, 'summary.json'))) for out in (straight, longer)]
    assert summaries[1]['evaluated_at'] == summaries[0]['evaluated_at'] == [500, 700]
    assert summaries[1]['success'] == summaries[0]['success'] and summaries[1]['status'] == 'finished'
    assert json.load(open(os.path.join(longer, 'config.json')))['steps'] == 700
    with np.load(os.path.join(longer, 'checkpoint.npz')) as f:
        identity = json.loads(f['config'].tobytes())
    with np.load(os.path.join(straight, 'checkpoint.npz')) as f:
        assert identity == json.loads(f['config'].tobytes()) and identity['steps'] == 700
    files = {name: read(longer, name) for name in ('train.csv', 'eval.csv', 'config.json')}
    shorter = run_cli('--out', longer, '--resume', '--steps', '600')
    assert shorter.returncode == 2 and 'was run for 700 steps; --steps 600 would cut it' in shorter.stderr
    assert len(shorter.stderr.strip().splitlines()) == 1 and 'Traceback' not in shorter.stderr
    again = run_cli('--out', longer, '--resume', '--steps', '700')
    assert again.returncode == 0 and 'is finished (step 700' in again.stdout, again.stderr[-2000:]
    assert files == {name: read(longer, name) for name in files}


@slow
def test_first_signal_is_heard_at_once_and_a_second_exits_with_a_whole_checkpoint(pointmaze_dir, tmp_path):
    out = os.path.join(tmp_path, 'run')
    process = start_run(
        pointmaze_dir,
        out,
        '--hidden',
        '512,512,512',
        '--batch_size',
        '512',
        '--steps',
        '100000',
        '--save_every',
        '10',
        '--eval_every',
        '100000',
        '--eval_episodes',
        '0',
    )
    checkpoint = os.path.join(out, 'checkpoint.npz')
    while process.poll() is None and not os.path.exists(checkpoint):
        time.sleep(0.05)
    time.sleep(1.0)  # inside a chunk of about CHUNK_SECONDS
    os.killpg(process.pid, signal.SIGINT)
    time.sleep(0.5)
    os.killpg(process.pid, signal.SIGINT)
    _, err = process.communicate(timeout=300)
    assert process.returncode == 130, err[-2000:]
    assert 'SIGINT: stopping after this chunk' in err and 'SIGINT again: exiting now' in err, err[-2000:]
    assert 'stopped at step' not in err  # it did not wait for the chunk to end
    cfg = ota.read_config(out)
    state = ota.load_checkpoint(checkpoint, (ota.init_state(cfg, (2,), 2),), cfg)[0]
    assert int(state.step) >= 10 and int(state.step) % 10 == 0
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(state.params))


@slow
def test_seeds_in_one_process_equal_the_seeds_run_alone(pointmaze_dir, tmp_path):
    args = [
        '--dataset_dir',
        pointmaze_dir,
        '--steps',
        '300',
        '--batch_size',
        '32',
        '--hidden',
        '16,16',
        '--log_every',
        '100',
        '--eval_every',
        '300',
        '--eval_episodes',
        '2',
        '--max_episode_steps',
        '60',
    ]
    together = run_cli(*args, '--seeds', '0,1', '--out', os.path.join(tmp_path, 'seed{seed}'))
    assert together.returncode == 0, together.stderr[-3000:]
    for seed in (1,):
        alone = run_cli(*args, '--seed', str(seed), '--out', os.path.join(tmp_path, f'alone{seed}'))
        assert alone.returncode == 0, alone.stderr[-3000:]
        mine, theirs = (os.path.join(tmp_path, name) for name in (f'seed{seed}', f'alone{seed}'))
        a, b = (np.genfromtxt(os.path.join(d, 'train.csv'), delimiter=',', names=True) for d in (mine, theirs))
        assert a.dtype.names == b.dtype.names and a['step'].tolist() == [1, 10, 100, 200, 300]
        for name in a.dtype.names:
            np.testing.assert_allclose(a[name], b[name], rtol=2e-3, atol=1e-5, err_msg=name)
        assert open(os.path.join(mine, 'eval.csv')).read() == open(os.path.join(theirs, 'eval.csv')).read()
        cfg = ota.read_config(mine)
        assert cfg.seed == seed and json.load(open(os.path.join(mine, 'summary.json')))['status'] == 'finished'
        template = (ota.init_state(cfg, (2,), 2),)
        params = [
            ota.load_checkpoint(os.path.join(d, 'checkpoint.npz'), template, cfg)[0].params for d in (mine, theirs)
        ]
        for x, y in zip(*map(jax.tree.leaves, params)):
            np.testing.assert_allclose(x, y, rtol=1e-2, atol=5e-3)  # Adam amplifies rounding differences
    again = run_cli('--resume', '--out', os.path.join(tmp_path, 'seed1'), '--dataset_dir', pointmaze_dir)
    assert again.returncode == 0, again.stderr[-2000:]  # a seed of the group resumes alone, with its seed
    seeds = [np.genfromtxt(os.path.join(tmp_path, f'seed{s}', 'train.csv'), delimiter=',', names=True) for s in (0, 1)]
    assert not np.allclose(seeds[0]['value_loss'], seeds[1]['value_loss'], rtol=1e-2)  # the seeds differ


@slow
def test_vmapped_seeds_equal_seeds_in_turn(batch_and_state, tmp_path):
    cfg, _, _ = batch_and_state
    data = ota.device_dataset(load(tmp_path, [30, 40], obs_dim=4, action_dim=3))
    cfgs = [ota.dataclasses.replace(cfg, seed=seed) for seed in (0, 1)]
    carry = ota.init_carry(cfgs, (4,), 3, data)
    results = {
        vmapped: ota.train_chunk(carry, data, 1, cfg, vmap_seeds=vmapped)  # the GPU's way, the CPU's way
        for vmapped in (True, False)
    }
    alone = ota.train_chunk(ota.init_carry(cfgs[1:], (4,), 3, data), data, 1, cfg)
    for part, tolerance in ((1, 1e-6), (0, 1e-3)):  # metric sums; the state, where Adam's first step is lr * sign(g)
        for a, b, c in zip(*(jax.tree.leaves(x[part]) for x in (results[True], results[False], alone))):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=tolerance)
            np.testing.assert_allclose(a[1], c[0], rtol=1e-5, atol=tolerance)
    assert not np.allclose(results[True].sums['value_loss'][0], results[True].sums['value_loss'][1])
    for trained in (*results.values(), alone):
        assert_trained_finite(trained)


@slow
def test_divergence_stops_and_keeps_the_last_good_checkpoint(pointmaze_dir, tmp_path, monkeypatch, capsys):
    real_update = ota.update

    def poisoned(state, data, cfg, observations=None):  # step 251 leaves NaN parameters, its losses finite
        state, metrics = real_update(state, data, cfg, observations)
        nan = jnp.where(state.step > 250, jnp.nan, 0.0)
        return state._replace(params=jax.tree.map(lambda p: p + nan, state.params)), metrics

    monkeypatch.setattr(ota, 'update', poisoned)
    ota.train_chunk.clear_cache()
    out = os.path.join(tmp_path, 'runs', 'diverging')
    with pytest.raises(SystemExit) as stop:
        ota.main(
            [
                '--dataset_dir',
                pointmaze_dir,
                '--out',
                out,
                '--steps',
                '1000',
                '--batch_size',
                '16',
                '--hidden',
                '8',
                '--log_every',
                '50',
                '--eval_every',
                '1000',
                '--save_every',
                '100',
                '--eval_episodes',
                '0',
                '--lr',
                '1e-4',
            ]
        )
    ota.train_chunk.clear_cache()
    err = capsys.readouterr().err
    assert stop.value.code == 1 and 'diverged at step 251: non-finite' in err and 'total_loss' in err, err
    summary = json.load(open(os.path.join(out, 'summary.json')))
    assert summary['status'] == 'diverged' and summary['diverged_at'] == 251 and summary['steps'] == 250
    cfg = ota.read_config(out)
    state = ota.load_checkpoint(os.path.join(out, 'checkpoint.npz'), (ota.init_state(cfg, (2,), 2),), cfg)[0]
    assert int(state.step) == 250 and all(np.isfinite(x).all() for x in jax.tree.leaves(state))
    rows = np.genfromtxt(os.path.join(out, 'train.csv'), delimiter=',', names=True)
    assert rows['step'].tolist() == [1, 10, 50, 100, 150, 200, 250] and np.isfinite(rows['total_loss']).all()
    assert '1 diverged' in report.report(os.path.join(tmp_path, 'runs'), ota.load_hparams())
    files = {name: open(os.path.join(out, name), 'rb').read() for name in os.listdir(out)}
    ota.main(['--out', out, '--resume'])  # a diverged run is left as it is
    assert 'is diverged (step 250' in capsys.readouterr().out
    assert files == {name: open(os.path.join(out, name), 'rb').read() for name in os.listdir(out)}


def test_read_log_and_the_recorded_types_by_hand(tmp_path):
    """read_log: rows as written, a last line without its end left out, and a damaged line named; check_types and
    read_config: each field of its kind, true and false no numbers."""
    path = os.path.join(tmp_path, 'train.csv')
    open(path, 'w', newline='').write('step,loss\r\n1,0.5\r\n10,nan\r\n2')
    assert ota.read_log(path) == [dict(step='1', loss='0.5'), dict(step='10', loss='nan')] and ota.log_is_cut(path)
    for text, message in (
        ('step,loss\r\n1.5,0.5\r\n', "line 2 holds '1.5'"),
        ('step,loss\r\n1,\r\n', "line 2 holds ''"),
        ('step,loss\r\n1,0.5,7\r\n', 'line 2 has 3 of its 2 cells'),
        ('loss\r\n0.5\r\n', "has no step column (its header is 'loss')"),
    ):
        open(path, 'w', newline='').write(text)
        with pytest.raises(ota.UserError, match=re.escape(message)):
            ota.read_log(path)
    open(path, 'w', newline='').write('step,return\r\n1,\r\n2,3.5\r\n')
    assert ota.read_log(path, blanks=True) == [{'step': '1', 'return': ''}, {'step': '2', 'return': '3.5'}]
    assert not ota.log_is_cut(path) and ota.read_log(os.path.join(tmp_path, 'none.csv')) == []
    kinds = dict(steps=(int,), success=(int, float), status=(str,), flag=(bool,))
    ota.check_types('f', dict(steps=3, success=1, status='finished', flag=False, other='x'), kinds)
    for content, message in (
        (dict(steps=True), 'f: its steps is true, not a whole number'),
        (dict(success=False), 'f: its success is false, not a number'),
        (dict(steps=2.0), 'f: its steps is 2.0, not a whole number'),
        (dict(status=3), 'f: its status is 3, not a string'),
        (dict(flag=1), 'f: its flag is 1, not true or false'),
    ):
        with pytest.raises(ota.UserError, match=re.escape(message)):
            ota.check_types('f', content, kinds)
    run = os.path.join(tmp_path, 'run')
    os.makedirs(run)
    for damage, message in ((dict(batch_size=64.0), 'its batch_size is 64.0'), (dict(hidden=[16, True]), 'its 1 is')):
        json.dump(dict(ota.dataclasses.asdict(make_cfg()), **damage), open(os.path.join(run, 'config.json'), 'w'))
        with pytest.raises(ota.UserError, match=re.escape(message)):
            ota.read_config(run)
    json.dump(ota.dataclasses.asdict(make_cfg()), open(os.path.join(run, 'config.json'), 'w'))
    assert ota.read_config(run) == make_cfg()


@pytest.fixture(scope='module')
def stopped_run(pointmaze_dir, tmp_path_factory):
    """A run stopped halfway (its summary 'stopped', a checkpoint at step 20 of 40), for damaging copies of."""
    out = str(tmp_path_factory.mktemp('stopped') / 'run')
    flags = ['--dataset_dir', pointmaze_dir, '--batch_size', '16', '--hidden', '16', '--log_every', '10']
    result = run_cli(*flags, '--out', out, '--steps', '20', '--eval_every', '10', '--eval_episodes', '1')
    assert result.returncode == 0, result.stderr[-2000:]
    return out


@slow
@pytest.mark.parametrize(
    'file, damage, message',
    [
        ('config.json', '[1, 2]', 'config.json holds no JSON object but a list: the file is damaged'),
        ('config.json', '"a run"', 'config.json holds no JSON object but a str: the file is damaged'),
        ('config.json', dict(batch_size='abc'), 'config.json: its batch_size is "abc", not a whole number'),
        ('config.json', dict(hidden=[16, 'x']), 'config.json: its 1 is "x", not a number'),
        ('config.json', dict(discount=True), 'config.json: its discount is true, not a number'),
        ('summary.json', '[]', 'summary.json holds no JSON object but a list'),
        ('summary.json', dict(wall_s='abc'), 'summary.json: its wall_s is "abc", not a number'),
        ('summary.json', dict(steps=1.5), 'summary.json: its steps is 1.5, not a whole number'),
        ('train.csv', 'step,total_loss\r\nx1,0.5\r\n', "train.csv line 2 holds 'x1', not a number of its log"),
        ('train.csv', 'step,total_loss\r\n1.5,0.5\r\n', "train.csv line 2 holds '1.5', not a number of its log"),
        ('eval.csv', 'step,success\r\n10\r\n20,0.0\r\n', 'eval.csv line 2 has 1 of its 2 cells'),
        ('eval.csv', 'stop,success\r\n10,0.0\r\n', "eval.csv has no step column (its header is 'stop,success')"),
    ],
)
def test_resume_refuses_run_files_of_the_wrong_type_in_one_line_and_rewrites_nothing(
    stopped_run, pointmaze_dir, tmp_path, capsys, file, damage, message
):
    out = os.path.join(tmp_path, 'run')
    shutil.copytree(stopped_run, out, ignore=shutil.ignore_patterns('.lock'))  # the lock is the writer's, not data
    path = os.path.join(out, file)
    if isinstance(damage, dict):
        json.dump(dict(json.load(open(path)), **damage), open(path, 'w'))
    else:
        open(path, 'w', newline='').write(damage)
    files = {name: open(os.path.join(out, name), 'rb').read() for name in os.listdir(out)}
    capsys.readouterr()
    with pytest.raises(SystemExit) as refused:  # in this process: ota.main as the command line calls it
        ota.main(['--out', out, '--resume', '--dataset_dir', pointmaze_dir, '--steps', '40'])
    stderr = capsys.readouterr().err
    assert refused.value.code == 2 and stderr.startswith('ota.py: error: '), stderr[-2000:]
    assert f'{path}{":" if file.endswith(".json") and "holds" not in message else ""}' in stderr
    assert message in stderr and len(stderr.strip().splitlines()) == 1, stderr
    assert files == {name: open(os.path.join(out, name), 'rb').read() for name in os.listdir(out) if name != '.lock'}
    if file == 'config.json':
        with pytest.raises(SystemExit) as refused:
            diagnose.main([out])
        stderr = capsys.readouterr().err
        assert refused.value.code == 2 and message in stderr and len(stderr.strip().splitlines()) == 1, stderr


@slow
def test_resume_leaves_out_a_log_line_cut_by_a_stop_and_goes_on_as_if_uninterrupted(
    stopped_run, pointmaze_dir, tmp_path
):
    """A kill while train.csv was written leaves a line without its end: --resume cuts the log back to the
    checkpoint's step (that line is after it) and trains on to the bytes of a run that never stopped."""
    out = os.path.join(tmp_path, 'run')
    shutil.copytree(stopped_run, out)
    with open(os.path.join(out, 'train.csv'), 'a') as f:
        f.write('3')  # the start of the row of step 30
    open(os.path.join(out, 'checkpoint.npz.tmp'), 'wb').write(b'half a checkpoint')  # a kill while it was written
    flags = ['--dataset_dir', pointmaze_dir, '--steps', '40']
    resumed = run_cli('--out', out, '--resume', *flags)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    whole = os.path.join(tmp_path, 'whole')
    args = ['--batch_size', '16', '--hidden', '16', '--log_every', '10', '--eval_every', '10', '--eval_episodes', '1']
    alone = run_cli(*args, '--out', whole, *flags)
    assert alone.returncode == 0, alone.stderr[-2000:]
    for name in ('train.csv', 'eval.csv'):
        assert open(os.path.join(out, name)).read() == open(os.path.join(whole, name)).read(), name
    assert not os.path.exists(os.path.join(out, 'checkpoint.npz.tmp'))  # the stale temporary file is gone


def test_a_full_disk_while_a_checkpoint_or_an_expert_is_written_leaves_no_partial_file(tmp_path, monkeypatch):
    from tools import train_expert

    path = os.path.join(tmp_path, 'checkpoint.npz')
    cfg = make_cfg()
    ota.save_checkpoint(path, dict(w=np.ones(3)), cfg)
    before = open(path, 'rb').read()

    def full(f, **arrays):
        f.write(b'part of it')
        raise OSError(28, 'No space left on device')

    monkeypatch.setattr(np, 'savez', full)
    with pytest.raises(ota.UserError, match='No space left on device; the previous checkpoint'):
        ota.save_checkpoint(path, dict(w=np.zeros(3)), cfg)
    assert os.listdir(tmp_path) == ['checkpoint.npz'] and open(path, 'rb').read() == before
    with pytest.raises(OSError):
        train_expert.save(os.path.join(tmp_path, 'expert.npz'), dict(w=np.zeros(3)), train_expert.Settings())
    assert os.listdir(tmp_path) == ['checkpoint.npz']
    monkeypatch.undo()
    synced = []
    monkeypatch.setattr(os, 'fsync', lambda fd: synced.append(fd))
    train_expert.save(os.path.join(tmp_path, 'expert.npz'), dict(w=np.zeros(3)), train_expert.Settings())
    assert len(synced) == 1  # on disk before the rename, as ota.py's checkpoints


@slow
def test_unwritable_out_is_refused_before_training(pointmaze_dir, tmp_path):
    readonly = os.path.join(tmp_path, 'readonly')
    os.makedirs(readonly)
    os.chmod(readonly, 0o555)
    if os.geteuid() == 0:  # root writes through file modes; /sys refuses even root
        readonly = '/sys'
    result = run_cli('--dataset_dir', pointmaze_dir, '--out', readonly, '--steps', '10')
    assert result.returncode == 2 and f'cannot write to --out {readonly}' in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


# ---------------------------------------------------------------------------------------------- what users do to runs


def write_dataset(path, damage):
    """A pointmaze-medium-navigate file (2-D observations and actions) of 100 rows, with one kind of damage."""
    rng = np.random.default_rng(0)
    arrays = dict(
        observations=rng.normal(size=(100, 2)).astype(np.float32),
        actions=rng.uniform(-1, 1, (100, 2)).astype(np.float32),
        terminals=np.repeat([0, 1], [99, 1]),
    )
    if damage == 'short actions':
        arrays['actions'] = arrays['actions'][:60]
    elif damage == 'narrow observations':
        arrays['observations'] = arrays['observations'][:, :1]
    elif damage == 'wide actions':
        arrays['actions'] = rng.uniform(-1, 1, (100, 3)).astype(np.float32)
    elif damage == 'nan':
        arrays['observations'][37, 1] = np.nan
    elif damage == 'terminal 0.5':
        arrays['terminals'] = np.where(np.arange(100) == 17, 0.5, arrays['terminals'])
    elif damage == 'no terminal':  # 20 episodes that would train as one trajectory
        arrays['terminals'] = np.zeros(100)
    elif damage == 'one row':
        arrays = {name: array[:1] for name, array in arrays.items()}
    elif damage == 'zero rows':
        arrays = {name: array[:0] for name, array in arrays.items()}
    np.savez(path, **arrays)
    if damage == 'garbage array':  # the archive is whole, one array's bytes are not an array
        import zipfile

        with zipfile.ZipFile(path, 'w') as archive:
            for name in arrays:
                archive.writestr(f'{name}.npy', b'garbage bytes' * 10 if name == 'observations' else b'')
    return path


@slow
@pytest.mark.parametrize(
    'damage, message',
    [
        ('short actions', 'different numbers of rows (observations 100, actions 60, terminals 100)'),
        ('narrow observations', 'observations have shape (1,) per row; pointmaze-medium-navigate observes (2,)'),
        ('wide actions', 'actions have shape (3,) per row; pointmaze-medium-navigate acts with (2,)'),
        ('nan', 'observations holds a non-finite value at row 37'),
        ('garbage array', 'an array header cannot be read'),
        ('terminal 0.5', 'terminals holds 0.5 at row 17; a terminal is 1 on the last row of an episode'),
        ('no terminal', 'its last row 99 ends no episode (terminals 0; no row has a terminal)'),
        ('one row', 'it has 1 row; a dataset needs two or more'),
        ('zero rows', 'it has 0 rows; a dataset needs two or more'),
    ],
)
def test_data_of_the_wrong_shape_is_refused_before_anything_is_written(tmp_path, damage, message):
    """Refused in one line, with no run folder left, nor the folders above it that the run made."""
    path = write_dataset(os.path.join(tmp_path, 'pointmaze-medium-navigate-v0.npz'), damage)
    out = os.path.join(tmp_path, 'runs', 'pointmaze-medium-navigate', 'run')
    result = run_cli('--dataset_dir', str(tmp_path), '--out', out, '--steps', '10')
    assert result.returncode == 2 and message in result.stderr and path in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not os.path.exists(os.path.join(tmp_path, 'runs'))


@pytest.mark.parametrize('seed', ['-1', str(2**32), '0,1', 'x'])
def test_every_tool_takes_a_seed_of_numpy_and_jax_or_refuses_it_at_parse(tmp_path, capsys, seed):
    """A seed is a uint32 in ota.py and every tool that has one, refused at parse, before anything is written
    (make_dataset.py and train_expert.py took -1 and crashed after writing)."""
    from tools import make_dataset, sweep_n, train_expert

    said = f"argument --seed: '{seed}' is not a seed: give a whole number from 0 to {2**32 - 1}"
    for parse in (
        lambda: make_dataset.parse(['pointmaze-medium-navigate', '--seed', seed]),
        lambda: train_expert.parse(['--out', os.path.join(tmp_path, 'expert'), '--seed', seed]),
    ):
        with pytest.raises(ota.UserError) as refused:
            parse()
        assert str(refused.value) == said  # no hint at --seeds, which these tools do not have
    with pytest.raises(SystemExit) as stop:
        sweep_n.main([str(tmp_path), '--seed', seed])
    assert stop.value.code == 2 and capsys.readouterr().err == f'sweep_n.py: error: {said}\n'
    with pytest.raises(ota.UserError, match='seed'):
        ota.settings(ota.parse_args(['--seed', seed, '--out', os.path.join(tmp_path, 'run')]), ota.load_hparams())
    with pytest.raises(ota.UserError, match=f'expected distinct whole numbers from 0 to {2**32 - 1}'):
        ota.parse_args(['--seeds', f'2,{seed}' if ',' not in seed else '1,1'])
    assert not os.listdir(tmp_path)
    assert ota.parse_seeds(f'0,{2**32 - 1}') == (0, 2**32 - 1)


def test_video_stops_on_ctrl_c_in_one_line(tmp_path, capsys, monkeypatch):
    from tools import video

    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(video, 'record', interrupted)
    with pytest.raises(SystemExit) as stop:
        video.main([str(tmp_path)])
    assert stop.value.code == 130
    assert capsys.readouterr().err == 'video.py: interrupted (SIGINT); the GIFs written so far are kept\n'


@pytest.mark.parametrize('argv', [['--jobs', '0'], ['--goal', '-2'], ['--goal', 'one']])
def test_the_tools_numeric_flags_are_refused_at_parse(tmp_path, capsys, argv):
    from tools import sweep_n, video

    with pytest.raises(SystemExit) as stop:
        sweep_n.main([str(tmp_path), *argv])
    assert stop.value.code == 2
    assert (
        capsys.readouterr().err
        == f"sweep_n.py: error: argument {argv[0]}: '{argv[1]}': give a whole number of at least 1\n"
    )
    with pytest.raises(SystemExit) as stop:
        video.main([str(tmp_path), '--max_episode_steps', '0'])
    assert stop.value.code == 2 and "'0': give a whole number of at least 1" in capsys.readouterr().err


def test_a_dataset_is_a_set_of_episodes(tmp_path):
    """check_episodes on hand-made terminals: each case of the rule, and the row it names."""
    ota.check_episodes('f', np.array([0, 1, 0, 0, 1], np.float32))  # two episodes, of 2 and 3 rows
    ota.check_episodes('f', np.array([1, 0, 1], np.float32))  # an episode of one row beside one of two
    for terminals, message in (
        ([0, 7.5, 0, 1], 'f: terminals holds 7.5 at row 1; a terminal is 1'),
        ([0, 1, np.nan, 1], 'f: terminals holds nan at row 2'),
        ([0, 0, 1, 0, 0], 'f: its last row 4 ends no episode (terminals 0; the last terminal is at row 2)'),
        ([1, 1, 1], 'f: every episode is one row long (every terminal is 1)'),
        ([1], 'f: it has 1 row'),
    ):
        with pytest.raises(ota.UserError, match=re.escape(message)):
            ota.check_episodes('f', np.array(terminals, np.float32))
    path = os.path.join(tmp_path, 'raw.npz')
    write_raw(path, [3, 4])
    ota.read_compact_dataset(path, np.float32)
    np.savez(path, **dict(np.load(path), terminals=np.zeros(7)))
    with pytest.raises(ota.UserError, match='its last row 6 ends no episode'):  # the loader checks the file's own
        ota.read_compact_dataset(path, np.float32)


# ---------------------------------------------------------------------------------------------- data in memory


@pytest.mark.parametrize('stored', ['compressed', 'plain'])
def test_the_loader_gives_ogbenchs_arrays_aligned_and_a_piece_at_a_time(tmp_path, monkeypatch, stored):
    """read_compact_dataset returns ogbench.utils.load_dataset(compact_dataset=True)'s arrays, keys and dtypes, from
    files of other dtypes (float64 states, bool or float terminals, uint8 pixels, an array in Fortran order), read
    in pieces that do not divide the rows; the arrays that go to the device start on a 64-byte boundary."""
    monkeypatch.setattr(ota, 'PIECE_BYTES', 100)
    rng = np.random.default_rng(0)
    terminals = np.zeros(57, bool)
    terminals[[19, 40, 56]] = True
    save = np.savez_compressed if stored == 'compressed' else np.savez
    files = dict(
        states=(np.float32, dict(observations=rng.normal(size=(57, 3)), terminals=terminals)),
        pixels=(np.uint8, dict(observations=rng.integers(0, 256, (57, 4, 4, 3), np.uint8), terminals=1.0 * terminals)),
        fortran=(np.float32, dict(observations=np.asfortranarray(rng.normal(size=(57, 5))), terminals=terminals)),
    )
    for name, (ob_dtype, arrays) in files.items():
        path = os.path.join(tmp_path, f'{name}.npz')
        save(path, actions=rng.uniform(-1, 1, (57, 2)), **arrays)
        ours = ota.read_compact_dataset(path, ob_dtype)
        theirs = ogbench.utils.load_dataset(path, ob_dtype=ob_dtype, compact_dataset=True)
        assert list(ours) == list(theirs), name
        for key in theirs:
            assert ours[key].dtype == theirs[key].dtype and ours[key].shape == theirs[key].shape, (name, key)
            np.testing.assert_array_equal(ours[key], theirs[key], err_msg=f'{name} {key}')
        assert ours['observations'].ctypes.data % 64 == 0 and ours['actions'].ctypes.data % 64 == 0


def test_on_a_cpu_the_device_takes_the_data_without_a_copy(tmp_path):
    """device_dataset hands the loaded observations and actions to the device as they are: on a CPU, the device
    arrays are the host's memory (the data is held once). --dataset_on host leaves the observations out."""
    path = os.path.join(tmp_path, 'raw.npz')
    write_raw(path, [30, 20], obs_dim=5)
    dataset = ota.read_compact_dataset(path, np.float32)
    data = ota.device_dataset(dataset)
    np.testing.assert_array_equal(data['observations'], dataset['observations'])
    if jax.default_backend() == 'cpu':
        for name in ('observations', 'actions'):
            assert data[name].unsafe_buffer_pointer() == dataset[name].ctypes.data, name
    on_host = ota.device_dataset(dataset, observations_on_host=True)
    assert 'observations' not in on_host and set(on_host) == set(data) - {'observations'}
    np.testing.assert_array_equal(on_host['traj_end'], data['traj_end'])


def test_the_finite_check_names_the_first_bad_row_across_pieces(tmp_path, monkeypatch):
    monkeypatch.setattr(ota, 'PIECE_BYTES', 24)  # 3 rows of 2 float32 a piece
    dataset = dict(observations=np.zeros((50, 2), np.float32), terminals=np.zeros(50, np.float32))
    dataset['observations'][[37, 44], 1] = np.inf
    with pytest.raises(ota.UserError, match='observations holds a non-finite value at row 37$'):
        ota.check_finite('the file', dataset)
    dataset['observations'][:] = 0
    dataset['terminals'][49] = np.nan
    with pytest.raises(ota.UserError, match='terminals holds a non-finite value at row 49$'):
        ota.check_finite('the file', dataset)


class FakeAccelerator:
    platform = 'gpu'

    def __init__(self, limit):
        self.limit = limit

    def memory_stats(self):
        return dict(bytes_limit=self.limit)


def test_auto_keeps_the_data_on_the_host_beyond_its_share_of_an_accelerator(monkeypatch):
    """--dataset_on auto: the device on a CPU; on an accelerator, the host where the observations would take more
    than DEVICE_SHARE of the device's memory; device or host as given."""
    observations = np.zeros((1000, 64), np.uint8)  # 64,000 bytes
    auto = make_cfg(dataset_on='auto')
    if jax.default_backend() == 'cpu':
        assert ota.dataset_place(auto, observations)[0] == 'device'
    for limit, place in ((10**6, 'device'), (128_000, 'device'), (127_999, 'host'), (10_000, 'host')):
        monkeypatch.setattr(ota.jax, 'devices', lambda limit=limit: [FakeAccelerator(limit)])
        where, why = ota.dataset_place(auto, observations)
        assert where == place and 'DEVICE_SHARE 50%' in why, (limit, where, why)
    for asked in ('device', 'host'):
        assert ota.dataset_place(make_cfg(dataset_on=asked), observations) == (asked, 'as asked')


def test_host_batches_train_two_seeds_to_the_bits_of_batches_gathered_on_the_device(tmp_path, monkeypatch):
    """HostBatches (rows drawn ahead by chunk_rows from the seeds' keys, their observations gathered on the host,
    chunks cut by train.csv's rows, by the rows drawn so far, by its room of 3 updates and by the run's end) trains
    two seeds chunk for chunk to the same bits as train_chunk gathering each batch on the device."""
    dataset = load(tmp_path, [30, 40, 25], obs_dim=4, action_dim=3)
    cfgs = [make_cfg(seed=seed, steps=7, log_every=7, eval_every=7, save_every=7) for seed in (0, 1)]
    cfg = cfgs[0]
    on_device, on_host = ota.device_dataset(dataset), ota.device_dataset(dataset, observations_on_host=True)
    assert 'observations' not in on_host
    carry = ota.init_carry(cfgs, (4,), 3, on_device)
    row_sets = len(ota.chunk_rows(carry.state.rng, on_host, 1, cfg)[1])
    monkeypatch.setattr(ota, 'HOST_CHUNK_BYTES', 3 * row_sets * 2 * cfg.batch_size * 4 * 4)  # float32 rows of 4
    batches = ota.HostBatches(dataset['observations'], on_host, carry.state.rng, cfg)
    assert batches.capacity == 3
    on_the_device, on_the_host, step, sizes = carry, carry, 0, []
    while step < cfg.steps:
        num, gathered = batches.next(step, [(3, 1.0)])
        on_the_device = ota.train_chunk(on_the_device, on_device, num, cfg)
        on_the_host = ota.train_chunk(on_the_host, on_host, num, cfg, None, gathered)
        step, sizes = step + num, [*sizes, num]
    batches.close()
    assert sizes == [1, 2, 3, 1]  # train.csv's row at step 1, the rest of the rows drawn, a full room, the end
    for device_leaf, host_leaf in zip(jax.tree.leaves(on_the_device), jax.tree.leaves(on_the_host)):
        np.testing.assert_array_equal(np.asarray(device_leaf), np.asarray(host_leaf))
    assert (
        int(on_the_host.state.step[0]) == 7
        and nonzero(on_the_host.sums)
        and all(
            not np.array_equal(a[0], a[1]) for a in jax.tree.leaves(on_the_host.state.params) if np.asarray(a[0]).any()
        )
    )  # both seeds trained, each its own way


@slow
def test_data_on_the_host_gives_the_numbers_of_data_on_the_device(pointmaze_dir, tmp_path, monkeypatch, capsys):
    """--dataset_on host (the rows drawn ahead, a few updates at a time, their observations gathered on the host)
    gives the train.csv bytes of --dataset_on device, for two seeds in one process, with chunks cut short by the
    room of a host chunk (HOST_CHUNK_BYTES) and by the rows of train.csv."""
    monkeypatch.setattr(ota, 'HOST_CHUNK_BYTES', 40 * 8 * 2 * 32 * 8)  # 40 updates: 8 row sets, 2 seeds, batch 32
    flags = ['--steps', '300', '--batch_size', '32', '--hidden', '16', '--log_every', '50', '--seeds', '0,1']
    files = {}
    for place in ('device', 'host'):
        out = os.path.join(tmp_path, place, 'seed{seed}')
        ota.main(['--dataset_dir', pointmaze_dir, '--out', out, '--eval_episodes', '0', *flags, '--dataset_on', place])
        files[place] = [open(out.format(seed=seed) + '/train.csv', 'rb').read() for seed in (0, 1)]
    assert files['host'] == files['device'] and files['host'][0] != files['host'][1]
    assert len(files['host'][0].splitlines()) == 1 + 2 + 6  # rows 1, 10 and every 50th step
    assert 'on the host, gathered there up to 40 update(s) at a time' in capsys.readouterr().out


@slow
def test_a_run_stopped_on_the_host_resumes_on_the_device_to_the_same_bytes(pointmaze_dir, tmp_path):
    straight, stopped = os.path.join(tmp_path, 'straight'), os.path.join(tmp_path, 'stopped')
    assert start_run(pointmaze_dir, straight, '--steps', '1000', '--dataset_on', 'device').wait(timeout=300) == 0
    process = start_run(pointmaze_dir, stopped, '--steps', '1000', '--dataset_on', 'host')
    code, err = stop_after_rows(process, stopped, 5, signal.SIGTERM)
    assert code == 143 and 'SIGTERM: stopped at step' in err, err[-2000:]
    assert json.load(open(os.path.join(stopped, 'summary.json')))['steps'] < 1000
    resumed = run_cli('--out', stopped, '--resume', '--dataset_on', 'device')
    assert resumed.returncode == 0 and '(--dataset_on device: device, as asked)' in resumed.stdout, resumed.stderr
    for name in ('train.csv', 'eval.csv'):
        assert open(os.path.join(stopped, name)).read() == open(os.path.join(straight, name)).read(), name
    assert json.load(open(os.path.join(stopped, 'config.json')))['dataset_on'] == 'device'


@slow
def test_pixels_on_the_host_give_the_numbers_of_pixels_on_the_device(visual_dir, tmp_path):
    """The pixel path (one update per call on a CPU, random crops) on the host and on the device: the same bytes."""
    flags = ['--task', 'visual-cube-double-noisy', '--n', '4', '--steps', '10', '--batch_size', '4', '--hidden', '16']
    files = {}
    for place in ('device', 'host'):
        out = os.path.join(tmp_path, place)
        ota.main(
            [
                '--dataset_dir',
                visual_dir,
                '--out',
                out,
                '--eval_episodes',
                '0',
                *flags,
                '--log_every',
                '1',
                '--dataset_on',
                place,
            ]
        )
        files[place] = open(os.path.join(out, 'train.csv'), 'rb').read()
    assert files['host'] == files['device'] and len(files['host'].splitlines()) == 11


def test_the_validation_file_is_checked_too(tmp_path):
    write_dataset(os.path.join(tmp_path, 'pointmaze-medium-navigate-v0-val.npz'), 'nan')
    cfg = make_cfg(dataset_dir=str(tmp_path))
    with pytest.raises(ota.UserError, match='v0-val.npz: observations holds a non-finite value at row 37'):
        ota.load_dataset(cfg, split='-val')


@slow
def test_one_writer_per_run_folder_and_no_stale_lock_after_a_kill(pointmaze_dir, tmp_path):
    out = os.path.join(tmp_path, 'run')
    first = start_run(pointmaze_dir, out)
    while first.poll() is None and not os.path.exists(os.path.join(out, 'train.csv')):
        time.sleep(0.05)
    os.killpg(first.pid, signal.SIGSTOP)  # held, lock and all, so that it cannot finish before the second starts
    assert first.poll() is None, first.communicate()[1][-2000:]
    logs = {name: open(os.path.join(out, name)).read() for name in ('config.json',)}
    second = run_cli('--dataset_dir', pointmaze_dir, '--out', out, '--resume')
    assert second.returncode == 2 and len(second.stderr.strip().splitlines()) == 1, second.stderr
    assert f'--out {out} is in use by process {first.pid}' in second.stderr, second.stderr
    assert {name: open(os.path.join(out, name)).read() for name in logs} == logs
    os.killpg(first.pid, signal.SIGKILL)  # the kernel drops the lock with the process
    first.wait(timeout=60)
    again = run_cli(
        '--dataset_dir',
        pointmaze_dir,
        '--out',
        out,
        '--resume',
        '--steps',
        '2000',
        '--eval_episodes',
        '2',
        '--max_episode_steps',
        '50',
        '--eval_workers',
        '1',
    )
    assert again.returncode == 0, again.stderr[-2000:]
    assert json.load(open(os.path.join(out, 'summary.json')))['status'] == 'finished'


@slow
def test_seeds_in_one_process_take_every_folder_or_none(pointmaze_dir, tmp_path):
    pattern = os.path.join(tmp_path, 'seed{seed}')
    busy = os.path.join(tmp_path, 'seed1')
    os.makedirs(busy)
    holder = subprocess.Popen(
        [
            sys.executable,
            '-c',
            'import sys, time, ota; ota.hold_lock(sys.argv[1], "x"); print("held", flush=True); time.sleep(60)',
            os.path.join(busy, '.lock'),
        ],
        cwd=HERE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline().strip() == 'held'
    try:
        result = run_cli('--dataset_dir', pointmaze_dir, '--seeds', '0,1', '--out', pattern, '--steps', '10')
    finally:
        holder.kill()
        holder.wait()
    assert result.returncode == 2 and f'--out {busy} is in use by process {holder.pid}' in result.stderr
    assert not os.path.exists(os.path.join(tmp_path, 'seed0')), 'a refused set of seeds left a folder behind'
    assert os.listdir(busy) == ['.lock']


def short_run(pointmaze_dir, out, *extra):
    args = [
        '--dataset_dir',
        pointmaze_dir,
        '--out',
        out,
        '--steps',
        '200',
        '--batch_size',
        '32',
        '--hidden',
        '16',
        '--log_every',
        '100',
        '--eval_every',
        '100',
        '--eval_episodes',
        '1',
        '--max_episode_steps',
        '20',
        '--eval_workers',
        '1',
        *extra,
    ]
    return subprocess.run(
        [sys.executable, os.path.join(HERE, 'ota.py'), *args], capture_output=True, text=True, timeout=600
    )


@slow
def test_a_refused_resume_leaves_every_file_as_it_was(pointmaze_dir, tmp_path):
    out = os.path.join(tmp_path, 'run')
    assert short_run(pointmaze_dir, out).returncode == 0
    checkpoint = os.path.join(out, 'checkpoint.npz')
    content = open(checkpoint, 'rb').read()
    open(checkpoint, 'wb').write(content[: len(content) // 2])

    def files():  # the lock file holds the PID of its last holder, and is no run file
        return {name: open(os.path.join(out, name), 'rb').read() for name in sorted(os.listdir(out)) if name != '.lock'}

    before = files()
    result = run_cli('--out', out, '--resume', '--steps', '500')
    assert result.returncode == 2 and 'truncated or not a checkpoint' in result.stderr, result.stderr
    assert files() == before


@slow
def test_old_runs_resume_when_a_setting_with_a_default_is_added(pointmaze_dir, tmp_path):
    out = os.path.join(tmp_path, 'run')
    assert short_run(pointmaze_dir, out).returncode == 0
    newer = os.path.join(tmp_path, 'newer')
    os.makedirs(newer)
    source = open(os.path.join(HERE, 'ota.py')).read()
    anchor = "    rep_dim: int = flag(10, 'size of the goal representation phi', cli=False)\n"
    assert anchor in source
    added = "    new_setting: int = flag(3, 'a setting that a later version adds')\n"
    open(os.path.join(newer, 'ota.py'), 'w').write(source.replace(anchor, anchor + added))
    open(os.path.join(newer, 'hparams.json'), 'w').write(open(os.path.join(HERE, 'hparams.json')).read())
    result = subprocess.run(
        [sys.executable, os.path.join(newer, 'ota.py'), '--out', out, '--resume', '--steps', '300'],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.load(open(os.path.join(out, 'summary.json')))
    assert summary['status'] == 'finished' and summary['steps'] == 300


def test_the_code_version_says_whether_the_work_tree_differs_from_its_commit(tmp_path):
    script = os.path.join(tmp_path, 'ota.py')
    open(script, 'w').write('print(1)\n')
    git = ['git', '-C', str(tmp_path), '-c', 'user.name=t', '-c', 'user.email=t@t']
    for command in (['init', '-q'], ['add', 'ota.py'], ['commit', '-q', '-m', 'one']):
        subprocess.run(git + command, check=True, capture_output=True)
    clean = ota.code_version(script)
    assert len(clean['git_commit']) == 40 and clean['git_dirty'] is False
    open(script, 'a').write('print(2)\n')
    assert ota.code_version(script)['git_dirty'] is True


def test_an_interrupt_before_or_after_training_gives_one_line(monkeypatch, capsys, tmp_path):
    def interrupted(cfgs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ota, 'train', interrupted)
    with pytest.raises(SystemExit) as stop:
        ota.main(['--out', os.path.join(tmp_path, 'run'), '--dataset_dir', str(tmp_path)])
    err = capsys.readouterr().err
    assert stop.value.code == 130 and 'interrupted' in err and len(err.strip().splitlines()) == 1
    assert not os.path.exists(os.path.join(tmp_path, 'run'))


@slow
def test_a_stop_during_the_final_write_still_finishes_the_run(pointmaze_dir, tmp_path, monkeypatch, capsys):
    finish = ota.Runs.finish

    def interrupted_finish(self, step, speed):
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C as the run writes its end
        return finish(self, step, speed)

    monkeypatch.setattr(ota.Runs, 'finish', interrupted_finish)
    out = os.path.join(tmp_path, 'run')
    ota.main(
        [
            '--dataset_dir',
            pointmaze_dir,
            '--out',
            out,
            '--steps',
            '20',
            '--batch_size',
            '16',
            '--hidden',
            '8',
            '--eval_episodes',
            '0',
        ]
    )
    assert json.load(open(os.path.join(out, 'summary.json')))['status'] == 'finished'
    printed = capsys.readouterr().out
    assert f'done: {out} (no evaluation: --eval_episodes 0)' in printed and 'None' not in printed, printed


def test_the_value_target_flag_lists_the_registered_targets(monkeypatch, capsys):
    monkeypatch.setitem(ota.TARGETS, 'hiql', dict(ota.TARGETS['hiql'], mine=ota.one_step_target))
    with pytest.raises(SystemExit):
        ota.parse_args(['--help'])
    text = ' '.join(capsys.readouterr().out.split())
    assert 'registered: ota: option; hiql: onestep, nstep, gamma, mine' in text, text


def test_the_report_shows_a_dash_where_a_finished_run_has_no_evaluation_at_a_step(tmp_path):
    runs = os.path.join(tmp_path, 'runs')
    for agent in ('ota', 'hiql'):
        write_run(os.path.join(runs, agent), resolve(dict(agent=agent, preset='cpu')), 0.5, steps=(100,))
    row = report.report(runs, ota.load_hparams(), at=[200]).splitlines()[2].split(' | ')
    assert row[2] == '– / –' and row[3:5] == ['–', '–'], row


# ---------------------------------------------------------------------------------------------- pixels


@pytest.fixture(scope='module')
def pixel_net():
    """A pixel OTA agent's parameters: 64x64x3 observations, 5-D actions."""
    cfg = make_cfg(encoder='impala_small', hidden=(16,))
    return cfg, ota.init_params(jax.random.PRNGKey(0), cfg, (64, 64, 3), 5)


def test_impala_encoder_shapes_and_uint8_input(pixel_net):
    params = ota.impala_init(jax.random.PRNGKey(0), 6)
    images = jax.random.randint(jax.random.PRNGKey(1), (3, 64, 64, 6), 0, 256).astype(jnp.uint8)
    features = jax.jit(ota.impala)(params, images)
    assert features.shape == (3, 512) and features.dtype == jnp.float32
    np.testing.assert_allclose(features, jax.jit(ota.impala)(params, images.astype(jnp.float32)), rtol=1e-5, atol=1e-6)
    assert params['stacks'][0]['conv']['w'].shape == (3, 3, 6, 16) and params['dense']['w'].shape == (2048, 512)
    cfg, net = pixel_net
    rep = jax.jit(ota.goal_rep)(net['value']['phi'], images[..., :3], images[..., 3:])
    np.testing.assert_allclose(jnp.linalg.norm(rep, axis=-1), math.sqrt(cfg.rep_dim), rtol=1e-5)
    assert jax.eval_shape(ota.value, net['value'], images[..., :3], images[..., 3:]).shape == (2, 3)
    assert jax.eval_shape(ota.act, net, images[..., :3], images[..., 3:]).shape == (3, 5)
    encoder = net['value']['encoder']  # uniform, scale 1 over fan_avg (dense); xavier uniform (conv): limits
    for w, limit in (
        (encoder['dense']['w'], math.sqrt(3 / ((2048 + 512) / 2))),
        (encoder['stacks'][1]['conv']['w'], math.sqrt(6 / (9 * 16 + 9 * 32))),
    ):
        assert 0.98 * limit < float(jnp.abs(w).max()) <= limit, w.shape
    encoders = [path for path, _ in jax.tree_util.tree_flatten_with_path(net)[0] if 'encoder' in str(path)]
    owners = {str(path[:2]) for path in encoders}
    assert len(owners) == 6  # phi and V's state encoder for each value, and one per actor


def pixel_images(rng):
    """Random 64x64x3 uint8 images, two per row of a pixel batch that total_loss reads."""
    names = (
        'observations',
        'next_observations',
        'value_next_observations',
        'value_goals',
        'option_value_next_observations',
        'low_goals',
        'high_goals',
        'high_targets',
    )
    return {name: jnp.asarray(rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)) for name in names}


def test_total_loss_gives_each_loss_its_own_rows_and_encoder(pixel_net):
    """total_loss = V's loss (eq. 1, bootstrapping from s_{t+1}) + V^h_OTA's (eq. 3, from the option's end) + the low
    actor's (eq. 5) + the high actor's (eq. 4), each fed enc(s_t) from its own value's encoder. On pixels, where
    V and V^h_OTA have encoders of their own, and on a batch whose every entry differs."""
    cfg, params = pixel_net
    target = jax.tree.map(lambda x: x * 5 + 0.01, ota.target_part(params))  # not the online heads
    rng = np.random.default_rng(8)
    batch = pixel_images(rng)
    batch.update(
        actions=jnp.asarray(rng.uniform(-1, 1, (2, 5)), jnp.float32),
        value_rewards=jnp.array([-1.0, 0.0]),
        value_bootstraps=jnp.array([0.99, 0.0]),
        option_value_rewards=jnp.array([-1.0, -1.0]),
        option_value_bootstraps=jnp.array([0.99, 0.99]),
    )

    @jax.jit
    def total_and_parts(params, target, batch):
        s, g = batch['observations'], batch['value_goals']
        enc = {name: ota.encode(params[name], s) for name in ('value', 'option_value')}

        def v_loss(name, rows_of):
            """value_loss of the value `name`, with s', r and b read from the rows of value `rows_of`."""
            rows = dict(
                observations=s,
                goals=g,
                next_observations=batch[f'{rows_of}_next_observations'],
                rewards=batch[f'{name}_rewards'],
                bootstraps=batch[f'{name}_bootstraps'],
            )
            return ota.value_loss(params[name], target[name], rows, cfg, features=enc[name])[0]

        parts = dict(
            value_loss=v_loss('value', 'value'),
            option_value_loss=v_loss('option_value', 'option_value'),
            low_actor_loss=ota.low_actor_loss(params, batch, cfg, features=enc['value'])[0],
            high_adv=ota.high_actor_loss(params, batch, cfg, features=enc['option_value'])[1]['high_adv'],
        )
        slips = [
            v_loss('option_value', 'value'),
            ota.high_actor_loss(params, batch, cfg, features=enc['value'])[1]['high_adv'],
        ]
        return ota.total_loss(params, target, batch, cfg), parts, slips

    (loss, metrics), parts, slips = total_and_parts(params, target, batch)
    assert all(np.isfinite(np.asarray(x)) for x in [loss, *metrics.values(), *parts.values(), *slips])
    for name, value in parts.items():
        close(metrics[name], value, rtol=1e-5, atol=1e-6)
    close(
        loss,
        sum(metrics[name] for name in ('value_loss', 'option_value_loss', 'low_actor_loss', 'high_actor_loss')),
        rtol=1e-6,
    )
    assert not np.isclose(slips[0], parts['option_value_loss'], rtol=1e-3)  # the wrong rows would show,
    assert not np.isclose(slips[1], parts['high_adv'], rtol=1e-3)  # and so would the wrong encoder


def test_the_pixel_path_sends_each_gradient_to_its_own_encoder(pixel_net):
    """Pixels: total_loss trains every encoder (none is cut off by a stop_gradient); the low actor's loss trains its
    own encoder over s_t and not V's, whose features it gets for the advantage only; V's target reads the target's
    own encoder (another encoder there changes the loss)."""
    cfg, params = pixel_net
    target = ota.target_part(params)
    rng = np.random.default_rng(10)
    batch = pixel_images(rng)
    batch.update(
        actions=jnp.asarray(rng.uniform(-1, 1, (2, 5)), jnp.float32),
        value_rewards=jnp.array([-1.0, -1.0]),
        value_bootstraps=jnp.array([0.99, 0.99]),
        option_value_rewards=jnp.array([-1.0, -1.0]),
        option_value_bootstraps=jnp.array([0.99, 0.99]),
    )
    grads = jax.jit(jax.grad(lambda p: ota.total_loss(p, target, batch, cfg)[0]))(params)
    encoders = {name: grads[name]['encoder'] for name in ('value', 'option_value', 'low_actor', 'high_actor')}
    for name, encoder in encoders.items():
        assert all(nonzero(encoder)), name

    def low(p):
        return ota.low_actor_loss(p, batch, cfg, features=ota.encode(p['value'], batch['observations']))[0]

    low_grads = jax.jit(jax.grad(low))(params)
    assert all(nonzero(low_grads['low_actor']['encoder'])) and not any(nonzero(low_grads['value']['encoder']))

    value_loss = jax.jit(ota.value_loss, static_argnums=3)
    features = ota.encode(params['value'], batch['observations'])
    other = dict(target['value'], encoder=params['low_actor']['encoder'])  # the same shapes, other weights
    losses = [
        value_loss(params['value'], t, ota.value_batch(batch, 'value'), cfg, features=features)[0]
        for t in (target['value'], other)
    ]
    assert not np.isclose(losses[0], losses[1], rtol=1e-4), losses


def crop_offsets(originals, cropped):
    """For each sample, the (dy, dx) in [0, 6]^2 with cropped = the edge-padded original from (dy, dx) on; every
    sample must have exactly one."""
    size = originals.shape[1]
    padded = np.pad(originals, ((0, 0), (3, 3), (3, 3), (0, 0)), mode='edge')
    matches = np.array(
        [[(padded[:, dy : dy + size, dx : dx + size] == cropped).all((1, 2, 3)) for dx in range(7)] for dy in range(7)]
    )
    assert (matches.sum((0, 1)) == 1).all(), 'a cropped image that is no shift of its original'
    return [divmod(int(i), 7) for i in matches.reshape(49, -1).argmax(0)]


def test_random_crop_draws_every_offset_one_per_sample_and_shifts_by_it():
    """Pad 3 pixels by edge replication and crop back at an offset drawn uniformly from [0, 6]^2 per sample, the same
    for every image of the sample; one coin per batch."""
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (3000, 8, 8, 3), dtype=np.uint8)
    batch = dict(
        observations=jnp.asarray(images),
        value_goals=jnp.asarray(images[::-1]),
        high_targets=jnp.asarray(images),
        value_rewards=jnp.zeros(3000),
    )
    crop = jax.jit(ota.random_crop)
    cropped = {k: np.asarray(v) for k, v in crop(jax.random.PRNGKey(3), batch, 1.0).items()}
    offsets = crop_offsets(images, cropped['observations'])
    assert (
        crop_offsets(images[::-1], cropped['value_goals']) == offsets == crop_offsets(images, cropped['high_targets'])
    )
    counts = np.bincount([7 * dy + dx for dy, dx in offsets], minlength=49)
    assert len(counts) == 49 and counts.min() > 0 and counts.max() < 3 * len(offsets) / 49  # all 49, uniformly
    np.testing.assert_array_equal(cropped['value_rewards'], 0)
    np.testing.assert_array_equal(crop(jax.random.PRNGKey(3), batch, 0.0)['observations'], images)
    coins = [bool(jnp.any(crop(jax.random.PRNGKey(i), batch, 0.5)['observations'] != images)) for i in range(40)]
    assert 8 < sum(coins) < 32  # one coin per batch, heads about half the time


@pytest.fixture(scope='module')
def visual_dir(tmp_path_factory):
    """A tiny visual-cube-double-noisy dataset made by tools/make_dataset.py: OGBench's noisy Markov oracle in the
    real visual-cube-double environment, 2 + 1 episodes of 8 frames."""
    folder = str(tmp_path_factory.mktemp('visual'))
    make_dataset('visual-cube-double-noisy', '--episodes', '2', '--max_episode_steps', '8', '--dataset_dir', folder)
    raw = np.load(os.path.join(folder, 'visual-cube-double-noisy-v0.npz'))
    assert raw['observations'].shape == (16, 64, 64, 3) and raw['observations'].dtype == np.uint8
    assert raw['qpos'].shape[0] == 16 and len(np.unique(raw['observations'][:, 32, 32, 0])) > 1
    return folder


@slow
def test_end_to_end_on_pixels(visual_dir, tmp_path):
    out = os.path.join(tmp_path, 'run')
    result = run_cli(
        '--task',
        'visual-cube-double-noisy',
        '--n',
        '4',
        '--dataset_dir',
        visual_dir,
        '--out',
        out,
        '--steps',
        '2',
        '--batch_size',
        '4',
        '--hidden',
        '16',
        '--log_every',
        '1',
        '--eval_episodes',
        '1',
        '--max_episode_steps',
        '3',
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert 'rows of uint8 (64, 64, 3)' in result.stdout and 'on cpu' in result.stdout
    assert 'precision lowered' not in result.stderr, result.stderr[-2000:]  # gymnasium's, filtered
    rows = np.genfromtxt(os.path.join(out, 'train.csv'), delimiter=',', names=True)
    assert rows['step'].tolist() == [1, 2] and np.isfinite(rows['total_loss']).all()
    config = json.load(open(os.path.join(out, 'config.json')))
    assert config['encoder'] == 'impala_small' and config['p_aug'] == 0.5 and config['low_actor_rep_grad']
    summary = json.load(open(os.path.join(out, 'summary.json')))
    assert summary['status'] == 'finished' and summary['steps'] == 2  # not diverged: every number finite
    assert summary['evaluated_at'] == [2] and len(summary['success_per_task']) == 5
    diagnosed = run_tool('diagnose.py', out)  # no oracle for cubes: validation trajectories, named a proxy
    assert diagnosed.returncode == 0 and 'PROXY' in diagnosed.stdout, diagnosed.stderr[-3000:]
    report = json.load(open(os.path.join(out, 'diagnostics.json')))
    assert [r['length'] for r in report['trajectories']] == [7] and report['trajectories'][0]['r_c'] is None
    refused = run_tool('diagnose.py', out, '--map')
    assert refused.returncode == 2 and refused.stderr.strip().splitlines() == [
        'diagnose.py: error: --map needs a PointMaze or AntMaze run (whose observations start with x, y)'
    ]


# ---------------------------------------------------------------------------------------------- evaluation


def goal_seeking_params():
    """A hand-made policy for 2-D PointMaze: subgoal direction g - s, action along it. Each MLP has one hidden
    layer kept in GELU's linear range by a +100 bias that the output layer takes back off."""

    def linear(w_in):  # (in, out) -> an MLP computing x @ w_in
        d_in, d_out = w_in.shape
        return [
            {'w': jnp.asarray(w_in), 'b': jnp.full(d_out, 100.0)},
            {'w': jnp.eye(d_out), 'b': jnp.full(d_out, -100.0) @ jnp.eye(d_out)},
        ]

    high = np.zeros((4, 10), np.float32)
    high[0, 0], high[1, 1], high[2, 0], high[3, 1] = -1, -1, 1, 1  # [s; g] -> (g - s, 0, ..., 0)
    low = np.zeros((12, 2), np.float32)
    low[2, 0] = low[3, 1] = 1.0  # [s; subgoal] -> subgoal[:2]
    return {'high_actor': {'mlp': linear(high)}, 'low_actor': {'mlp': linear(low)}}


@slow
def test_a_manipulation_episode_depends_on_its_seed_alone():
    """The manipulation envs draw warm-up actions from an action space they build anew, unseeded, at each access;
    make_env keeps one, which reset_env seeds: the same seed gives the same start and goal."""
    env = ota.make_env('cube-double-noisy')  # the class of the visual cube tasks, with states
    (obs, goal), (obs_again, goal_again), (_, other_goal) = (ota.reset_env(env, 1, seed) for seed in (0, 0, 1))
    np.testing.assert_array_equal(obs, obs_again)
    np.testing.assert_array_equal(goal, goal_again)
    assert not np.array_equal(goal, other_goal)
    assert env.unwrapped.action_space is env.action_space


def test_batched_evaluation_equals_one_episode_at_a_time():
    params = ota.stack([goal_seeking_params()])  # one parameter set on the seed axis
    cfg = make_cfg(eval_episodes=6)
    one = ota.EnvPool(cfg.task, 400, 1, 1)
    for task_id in (1, 2):
        seeds = ota.episode_seeds(cfg, 1000, task_id)
        alone = [ota.run_episodes(one, params, task_id, [seed]) for seed in seeds]
        success, length = (np.concatenate(x) for x in zip(*alone))
        for workers in (1, 2):
            pool = ota.EnvPool(cfg.task, 400, len(seeds), workers)
            batched = ota.run_episodes(pool, params, task_id, seeds)
            pool.close()
            np.testing.assert_array_equal(batched[0], success)
            np.testing.assert_array_equal(batched[1], length)
        assert len(set(length)) > 1 and success.any()  # episodes differ: the comparison can fail


def test_the_evaluation_workers_default_to_the_cpus_the_process_may_use(monkeypatch):
    """Under a scheduler a task may use a share of the node's CPUs (its affinity): one worker per CPU of the node
    would crowd that share. A process limited to one CPU steps its environments itself."""
    monkeypatch.setattr(os, 'sched_getaffinity', lambda pid: {0}, raising=False)
    pool = ota.EnvPool('pointmaze-medium-navigate', 5, 3)
    assert len(pool.parts) == 1 and len(pool.envs) == 3 and not pool.conns
    pool.close()
    limited = subprocess.run(
        ['taskset', '-c', '0', sys.executable, '-c', 'import ota; print(ota.usable_cpus())'],
        capture_output=True, text=True, cwd=HERE, timeout=120,
    )  # fmt: skip
    assert limited.stdout.strip() == '1', limited.stderr


# ---------------------------------------------------------------------------------------------- --diagnose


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
    json.dump(ota.dataclasses.asdict(make_cfg()), open(os.path.join(tmp_path, 'config.json'), 'w'))
    result = run_tool('diagnose.py', str(tmp_path))
    assert result.returncode == 2 and 'has no checkpoint.npz' in result.stderr, result.stderr


# ---------------------------------------------------------------------------------------------- run_all.sh, --report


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


def test_report_groups_runs_by_settings_and_sets_only_the_papers_beside_the_paper(tmp_path, capsys):
    runs = os.path.join(tmp_path, 'runs')
    cpu = resolve(dict(preset='cpu'))
    paper = resolve(dict())
    for seed, success in ((0, 0.5), (1, 0.7)):
        write_run(os.path.join(runs, f'cpu{seed}'), ota.dataclasses.replace(cpu, seed=seed), success)
    write_run(os.path.join(runs, 'again0'), ota.dataclasses.replace(cpu, seed=0), 0.5)  # a seed twice: one seed
    write_run(os.path.join(runs, 'paper0'), paper, 0.9)
    write_run(os.path.join(runs, 'diverged'), ota.dataclasses.replace(paper, seed=1), 0.0, status='diverged')
    text = report.report(runs, ota.load_hparams(), plots=os.path.join(tmp_path, 'plots'))
    rows = [line for line in text.splitlines() if line.startswith('| pointmaze-medium-navigate |')]
    assert len(rows) == 2, text
    assert rows[0] == '| pointmaze-medium-navigate | ota | 2 | 90.0 ± 0.0 (1), 1 diverged | 86 | 79 |', rows[0]
    assert rows[1].startswith("| pointmaze-medium-navigate | ota-cpu (not the paper's settings) |"), rows[1]
    assert rows[1].endswith('| 2 | 60.0 ± 10.0 (2) | not comparable | not comparable |'), rows[1]  # seed 0 once
    warning = capsys.readouterr().err
    assert warning.count('\n') == 1 and 'seed 0 of pointmaze-medium-navigate ota-cpu is in two folders' in warning
    assert os.path.join(runs, 'again0') in warning and os.path.join(runs, 'cpu0') in warning, warning
    png = os.path.join(tmp_path, 'plots', 'curves_pointmaze-medium-navigate.png')
    assert os.path.getsize(png) > 10000 and png in text


def test_report_at_steps_sets_ota_beside_hiql_and_says_who_is_ahead(tmp_path):
    runs = os.path.join(tmp_path, 'runs')
    for task, ota_success, hiql_success in (
        ('pointmaze-medium-navigate', {100: 0.4, 200: 0.9}, {100: 0.5, 200: 0.7}),
        ('pointmaze-large-stitch', {100: 0.0, 200: 0.0}, {100: 0.0, 200: 0.0}),
    ):
        for agent, success, r_c in (('ota', ota_success, 0.9), ('hiql', hiql_success, 0.6)):
            cfg = resolve(dict(task=task, agent=agent, preset='cpu'))
            write_run(
                os.path.join(runs, task, agent), cfg, success, wall_s=1200.0 if agent == 'ota' else 600.0, r_c=r_c
            )
    write_run(
        os.path.join(runs, 'medium', 'ota1'),
        resolve(dict(agent='ota', preset='cpu', seed=1)),
        {100: 0.6, 200: 0.7},
        wall_s=1800.0,
        r_c=0.8,
    )
    write_run(
        os.path.join(runs, 'stitch', 'hiql1'),
        resolve(dict(task='pointmaze-large-stitch', agent='hiql', preset='cpu', seed=1)),
        0.0,
        steps=(100,),
        status='stopped',
    )  # not yet at step 200
    text = report.report(runs, ota.load_hparams(), at=[100, 200]).split('\n\n')[0]  # the first table
    rows = {line.split(' | ')[0][2:]: line for line in text.splitlines()[2:]}
    assert text.splitlines()[0].startswith('| task | settings | seeds OTA / HIQL | OTA 100 | OTA 200 | HIQL 100 |')
    assert rows['pointmaze-medium-navigate'] == (
        '| pointmaze-medium-navigate | cpu | 2 / 1 | 50 ± 10 (sd 14) | 80 ± 10 (sd 14) | 50 ± 5 | 70 ± 5 | '
        'within noise at 200 (+10.0 ± 11.0) | 0.85 ± 0.07 / 0.60 | 25 ± 7 / 10 | 86 / 79 |'
    ), text  # the seeds' sample sd, the one in the standard error: 0.1 sqrt(2) for two seeds 0.2 apart
    assert '| cpu | 1 / 1 (+1 unfinished) |' in rows['pointmaze-large-stitch'], rows['pointmaze-large-stitch']
    assert '| both at 0 at 200 (+0.0 ± 0.0) |' in rows['pointmaze-large-stitch'] and rows[
        'pointmaze-large-stitch'
    ].endswith('| 66 / 13 |')
    assert 'pointmaze-giant-navigate' not in rows  # no runs, no row
    assert text.splitlines()[1].count('---') == text.splitlines()[0].count('|') - 1


@pytest.mark.parametrize(
    'task, ota_success, hiql_success, ahead',
    [
        ('antmaze-giant-stitch', 0.01, 0.0, 'within noise at 50K (+1.0 ± 1.0); both below 10%'),  # 1 episode of 100
        ('antmaze-medium-explore', 0.06, 0.03, 'within noise at 50K (+3.0 ± 2.9); both below 10%'),
        ('antmaze-giant-navigate', 0.19, 0.15, 'within noise at 50K (+4.0 ± 5.3)'),
        ('antmaze-large-explore', 0.25, 0.1, 'OTA at 50K (+15.0 ± 5.3)'),
        ('antmaze-medium-stitch', 0.3, 0.6, 'HIQL at 50K (-30.0 ± 6.7)'),
        ('antmaze-large-navigate', 0.0, 0.0, 'both at 0 at 50K (+0.0 ± 0.0)'),
    ],
)
def test_report_says_who_is_ahead_only_beyond_twice_the_standard_error(
    tmp_path, task, ota_success, hiql_success, ahead
):
    """Success s of 100 episodes (20 per goal) has standard error sqrt(s (1 - s) / 100); a difference counts where it
    exceeds twice sqrt(se_OTA^2 + se_HIQL^2), e.g. 19 against 15: 2 sqrt(.19 x .81 / 100 + .15 x .85 / 100) = 10.6.
    The verdict stands at the last step of --at that both agents reached (here 50K of 25K, 50K, 200K); where both
    are below 10% there (but not both at 0), the row says so: 10% itself (large-explore's HIQL) is not below."""
    runs = os.path.join(tmp_path, 'runs')
    for agent, success in (('ota', ota_success), ('hiql', hiql_success)):
        cfg = resolve(dict(task=task, agent=agent, preset='cpu'))
        assert cfg.eval_episodes == 20
        write_run(os.path.join(runs, agent), cfg, {25000: 0.5, 50000: success}, steps=(25000, 50000))
    row = report.report(runs, ota.load_hparams(), at=[25000, 50000, 200000]).splitlines()[2].split(' | ')
    se = [math.sqrt(s * (1 - s) / 100) for s in (ota_success, hiql_success)]
    assert row[4:9] == [
        f'{100 * ota_success:.0f} ± {100 * se[0]:.0f}',
        '–',
        '50 ± 5',
        f'{100 * hiql_success:.0f} ± {100 * se[1]:.0f}',
        '–',
    ], row
    assert row[9] == ahead, row
    assert row[2] == '1 / 1'  # the seeds at 50K, none unfinished


@pytest.mark.parametrize(
    'ota_seeds, hiql_seeds, ahead',
    [
        # the seeds agree: their sd / sqrt(3) (1.2 and 1.2) is below the episodes' SE (2.8 and 2.3), which stands
        ((0.60, 0.62, 0.58), (0.20, 0.22, 0.18), 'OTA at 50K (+40.0 ± 3.6)'),
        # one seed carries the lead: the seeds' SE, sd(0.9, 0.1, 0.1) / sqrt(3) = 26.7, is the figure's
        ((0.90, 0.10, 0.10), (0.10, 0.10, 0.10), 'within noise at 50K (+26.7 ± 26.7)'),
        # one seed each: the episodes' binomial SE alone, as before
        ((0.25,), (0.10,), 'OTA at 50K (+15.0 ± 5.3)'),
    ],
)
def test_the_verdict_counts_how_much_the_seeds_differ(tmp_path, ota_seeds, hiql_seeds, ahead):
    """Each figure's SE is the larger of the episodes' binomial SE, sqrt(sum_s p_s (1 - p_s) / 100) / S, and the
    seeds' sample sd / sqrt(S); the verdict needs a difference beyond twice sqrt(SE_OTA^2 + SE_HIQL^2)."""
    runs = os.path.join(tmp_path, 'runs')
    for agent, seeds in (('ota', ota_seeds), ('hiql', hiql_seeds)):
        for seed, success in enumerate(seeds):
            cfg = resolve(dict(task='pointmaze-large-stitch', agent=agent, preset='cpu', seed=seed))
            write_run(os.path.join(runs, f'{agent}{seed}'), cfg, {25000: 0.5, 50000: success}, steps=(25000, 50000))
    row = report.report(runs, ota.load_hparams(), at=[25000, 50000]).splitlines()[2].split(' | ')
    assert row[7] == ahead, row
    figure = report.success_at([dict(episodes=20, evals=[dict(step=1, success=p)]) for p in ota_seeds], 1)
    binomial = math.sqrt(sum(p * (1 - p) / 100 for p in ota_seeds)) / len(ota_seeds)
    spread = np.std(ota_seeds, ddof=1) / math.sqrt(len(ota_seeds)) if len(ota_seeds) > 1 else 0.0
    assert figure[1] == pytest.approx(max(binomial, spread))
    assert 'sd / sqrt' in report.SE_RULE


REPORT_DAMAGES = {  # a damage: the run file it writes, and what it writes there
    'summary list': ('summary.json', '[]'),
    'diagnostics cut': ('diagnostics.json', '{"mean_r'),
    'eval cell': ('eval.csv', 'step,success\n100,0.2\n200,abc\n'),
    'train step': ('train.csv', 'step,total_loss\nx1,0.1\n200,0.05\n'),
    'eval cut inside': ('eval.csv', 'step,success\n100\n200,0.2\n'),
    'eval header': ('eval.csv', 'stop,success\n100,0.2\n'),
}


@pytest.mark.parametrize(
    'damage, why',
    [
        ('config cut', 'config.json cannot be read (cut short, or not JSON)'),
        ('summary list', 'summary.json holds no JSON object'),
        ('diagnostics cut', 'diagnostics.json cannot be read (cut short, or not JSON)'),
        ('unknown agent', "config.json names an unknown agent 'crl'"),
        ('eval cell', "eval.csv line 3 holds 'abc', not a number of its log: the file is damaged"),
        ('train step', "train.csv line 2 holds 'x1', not a number of its log: the file is damaged"),
        ('eval cut inside', 'eval.csv line 2 has 1 of its 2 cells: the file is damaged'),
        ('eval header', "eval.csv has no step column (its header is 'stop,success'): the file is damaged"),
        ('summary success', 'summary.json: its success is "abc", not a number: the file is damaged'),
        ('summary steps', 'summary.json: its steps is 2.5, not a whole number: the file is damaged'),
    ],
)
def test_the_report_skips_a_bad_run_folder_with_a_warning_and_still_prints_the_table(tmp_path, capsys, damage, why):
    runs = os.path.join(tmp_path, 'runs')
    write_run(os.path.join(runs, 'good'), resolve(dict(agent='ota', preset='cpu')), 0.5)
    bad = os.path.join(runs, 'bad')
    write_run(bad, resolve(dict(agent='hiql', preset='cpu')), 0.2, r_c=0.5)
    config = os.path.join(bad, 'config.json')
    if damage == 'config cut':
        open(config, 'w').write(open(config).read()[:40])
    elif damage in REPORT_DAMAGES:
        name, text = REPORT_DAMAGES[damage]
        open(os.path.join(bad, name), 'w').write(text)
    elif damage.startswith('summary '):
        field, value = dict(success=('success', 'abc'), steps=('steps', 2.5))[damage.split()[1]]
        summary = os.path.join(bad, 'summary.json')
        json.dump(dict(json.load(open(summary)), **{field: value}), open(summary, 'w'))
    else:
        json.dump(dict(json.load(open(config)), agent='crl'), open(config, 'w'))
    text = report.report(runs, ota.load_hparams(), at=[100, 200])
    assert '| pointmaze-medium-navigate | cpu | 1 / 0 |' in text, text
    warning = capsys.readouterr().err
    assert warning == f'report.py: warning: skipping {bad}: {why}\n', warning


def test_the_report_says_when_a_task_has_no_curves_to_plot(tmp_path, capsys):
    run = os.path.join(tmp_path, 'runs', 'run')
    write_run(run, resolve(dict(agent='ota', preset='cpu')), 0.5)
    open(os.path.join(run, 'eval.csv'), 'w').close()  # a run of --eval_episodes 0
    text = report.report(os.path.join(tmp_path, 'runs'), ota.load_hparams(), plots=str(tmp_path), at=[100])
    assert text.endswith('\n\nno curves for pointmaze-medium-navigate: none of its runs has an evaluation (eval.csv)')
    assert not glob.glob(os.path.join(tmp_path, '*.png'))


def test_a_full_disk_under_report_into_keeps_the_file_and_leaves_no_partial_one(tmp_path, monkeypatch):
    page = os.path.join(tmp_path, 'results.md')
    open(page, 'w').write(f'prose\n{report.BEGIN}\nold\n{report.END}\nmore prose\n')
    before = open(page).read()
    monkeypatch.setattr(os, 'replace', lambda *a: (_ for _ in ()).throw(OSError(28, 'No space left on device')))
    with pytest.raises(ota.UserError, match='No space left on device; the file is as it was'):
        report.write_into(page, report.read_around(page), 'new table')
    assert os.listdir(tmp_path) == ['results.md'] and open(page).read() == before


def test_the_report_leaves_out_a_last_row_being_written_says_so_and_keeps_the_rest(tmp_path, capsys):
    run = os.path.join(tmp_path, 'runs', 'run')
    write_run(run, resolve(dict(agent='ota', preset='cpu')), 0.5)
    with open(os.path.join(run, 'eval.csv'), 'a') as f:
        f.write('300,0.')  # ota.py is writing this row, or the file was cut here
    assert report.read_rows(os.path.join(run, 'eval.csv')) == [dict(step=100, success=0.5), dict(step=200, success=0.5)]
    assert report.read_rows(os.path.join(run, 'none.csv')) == []
    text = report.report(os.path.join(tmp_path, 'runs'), ota.load_hparams(), at=[100, 200])
    assert '| pointmaze-medium-navigate | cpu | 1 / 0 |' in text, text
    warning = capsys.readouterr().err
    assert f'{run}/eval.csv ends in a line cut short, left out' in warning and warning.count('\n') == 1, warning


def test_report_into_rewrites_the_tables_between_its_lines_and_keeps_the_prose(tmp_path, capsys):
    runs, doc = os.path.join(tmp_path, 'runs'), os.path.join(tmp_path, 'docs', 'results.md')
    cfg = resolve(dict(agent='ota', preset='cpu'))
    write_run(os.path.join(runs, 'ota'), cfg, 0.5, wall_s=600.0)
    os.remove(os.path.join(runs, 'ota', 'eval.csv'))  # one with goals, as ota.py writes
    ota.append_row(
        os.path.join(runs, 'ota', 'eval.csv'),
        *[dict(step=step, success=0.6, task1=1.0, task2=0.25) for step in (100, 200, 300)],
    )
    write_run(
        os.path.join(runs, 'hiql'), resolve(dict(agent='hiql', preset='cpu')), 0.0, steps=(100,), status='stopped'
    )  # not yet at step 300
    ota.append_row(os.path.join(runs, 'hiql', 'train.csv'), dict(step=150, total_loss=1.0))  # and running again
    write_run(
        os.path.join(runs, 'large'), resolve(dict(task='pointmaze-large-navigate', preset='cpu')), 0.0, status='stopped'
    )
    os.remove(os.path.join(runs, 'large', 'eval.csv'))  # started, never evaluated
    os.makedirs(os.path.dirname(doc))
    open(doc, 'w', newline='').write(f'# Intro\r\nprose before\r\n{report.BEGIN}\r\nold\r\n{report.END}\r\nafter\r\n')
    texts = []
    for _ in range(2):  # a second pass writes the same
        assert (
            report.report(
                runs,
                ota.load_hparams(),
                plots=os.path.join(tmp_path, 'docs', 'curves'),
                at=[300],
                tasks_glob='pointmaze-medium-navigate,pointmaze-[lg]*-navigate',
                into=doc,
            )
            == f'wrote {doc}'
        )
        texts.append(open(doc, newline='').read())
    assert texts[0] == texts[1] and '\n' not in texts[0].replace('\r\n', '')  # its CRLF lines kept
    text = texts[0].replace('\r\n', '\n')
    assert text.startswith(f'# Intro\nprose before\n{report.BEGIN}\n') and text.endswith(f'{report.END}\nafter\n')
    assert 'old' not in text and text.count(report.BEGIN) == 1
    rows = [line for line in text.splitlines() if line.startswith('| pointmaze')]
    assert [row.split(' | ')[0] for row in rows] == [
        '| pointmaze-medium-navigate',
        '| pointmaze-large-navigate',
        '| pointmaze-giant-navigate',
    ] + ['| pointmaze-medium-navigate'] * 2 + ['| pointmaze-large-navigate'], rows  # hparams.json's order, OTA first
    assert rows[0].startswith('| pointmaze-medium-navigate | cpu | 1 / 0 (+1 unfinished) | 60 ± 8 | – | n/a |'), text
    assert rows[1].startswith('| pointmaze-large-navigate | cpu | 0 (+1 unfinished) / 0 |'), rows[1]
    assert rows[2].startswith('| pointmaze-giant-navigate | – | 0 / 0 | – | – | not run yet |'), rows[2]
    assert rows[3] == '| pointmaze-medium-navigate | ota-cpu | 0 | finished | 200 | 10 | – | 100/25 | – |', rows[3]
    assert rows[4] == '| pointmaze-medium-navigate | hiql-cpu | 0 | in progress | 150 | – | – | – | – |', rows[4]
    assert '![curves_pointmaze-medium-navigate.png](../docs/curves/curves_pointmaze-medium-navigate.png)' not in text
    assert '![curves_pointmaze-medium-navigate.png](curves/curves_pointmaze-medium-navigate.png)' in text
    assert 'curves_pointmaze-large' not in text and sorted(os.listdir(os.path.join(tmp_path, 'docs', 'curves'))) == [
        'curves_pointmaze-medium-navigate.png'
    ]  # no evaluation, no curve
    assert 'stitch' not in text  # --tasks keeps the others out
    for content, args, message in (
        ('# no lines to write between\n', (), 'needs one line'),
        (f'{report.END}\n{report.BEGIN}\n', (), 'needs one line'),  # in the wrong order
        (text, ('--no_plots',), '--into writes the curves too'),
        (text, ('--tasks', 'pointmaze-huge-*'), 'no task matches'),
    ):
        open(doc, 'w').write(content)
        with pytest.raises(SystemExit) as stop:
            report.main([runs, '--at', '300', '--into', doc, *args])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and err.count('\n') == 1 and message in err, err
        assert open(doc).read() == content
    assert sorted(os.listdir(os.path.dirname(doc))) == ['curves', 'results.md']  # no .tmp left, no plot beside


def test_report_rows_name_every_setting_that_differs_and_mark_mixed_code(tmp_path):
    """Two OTA groups at --preset cpu, one of them at batch 32: two rows in both modes, each labelled by what it
    is; OTA and HIQL pair only where their labels agree. A group trained by two ota.py says so."""
    runs = os.path.join(tmp_path, 'runs')
    cpu, hiql = resolve(dict(preset='cpu')), resolve(dict(preset='cpu', agent='hiql'))

    def code(sha, *earlier):
        return dict(ota_sha256=sha * 64, git_commit=None, earlier=[e * 64 for e in earlier])

    write_run(os.path.join(runs, 'b256'), cpu, {100: 0.2, 200: 0.4}, code=code('a'))
    write_run(
        os.path.join(runs, 'b256s1'), ota.dataclasses.replace(cpu, seed=1), {100: 0.2, 200: 0.6}, code=code('b', 'a')
    )  # resumed under another ota.py
    write_run(
        os.path.join(runs, 'b32'), ota.dataclasses.replace(cpu, batch_size=32), {100: 0.1, 200: 0.3}, code=code('a')
    )
    write_run(os.path.join(runs, 'hiql'), hiql, {100: 0.0, 200: 0.1}, code=code('a'))
    write_run(os.path.join(runs, 'nstep'), resolve(dict(agent='hiql', value_target='nstep', n=15, preset='cpu')), 0.0)
    first, second = report.report(runs, ota.load_hparams(), at=[100, 200]).split('\n\n')
    rows = [line.split(' | ')[:3] + [line.split(' | ')[4]] for line in first.splitlines()[2:]]
    assert rows == [
        ['| pointmaze-medium-navigate', 'cpu (OTA: [2 versions of ota.py])', '2 / 1', '50 ± 10 (sd 14)'],
        ['| pointmaze-medium-navigate', 'cpu (batch_size 32)', '1 / 0', '30 ± 5'],
        ['| pointmaze-medium-navigate', 'cpu-nstep15', '0 / 1', '–'],
    ], first
    names = [(line.split(' | ')[1], line.split(' | ')[2], line.split(' | ')[-1]) for line in second.splitlines()[2:]]
    assert names == [
        ('ota-cpu', '0', 'aaaaaaaaaaaa |'),
        ('ota-cpu', '1', 'aaaaaaaaaaaa, bbbbbbbbbbbb |'),
        ('ota-cpu (batch_size 32)', '0', 'aaaaaaaaaaaa |'),
        ('hiql-cpu', '0', 'aaaaaaaaaaaa |'),
        ('hiql-cpu-nstep15', '0', '– |'),
    ], second
    default = [
        line.split(' | ')[1]
        for line in report.report(runs, ota.load_hparams(), plots=None).splitlines()
        if line.startswith('| pointmaze-medium-navigate |')
    ]
    assert len(default) == 4
    assert sum(label.startswith('ota-cpu (batch_size 32) (not the paper') for label in default) == 1, default
    assert (
        sum(
            label.startswith('ota-cpu (not the paper') and label.endswith('[2 versions of ota.py]') for label in default
        )
        == 1
    ), default


def test_video_help_shows_its_defaults_and_names_a_bad_goal_list():
    shown = run_tool('video.py', '--help').stdout
    assert '(default: 128)' in shown and '(default: 24)' in shown and '(default: all)' in shown, shown
    refused = run_tool('video.py', 'no_run', '--goals', '1,a')
    assert refused.returncode == 2 and "malformed --goals '1,a'" in refused.stderr, refused.stderr


def test_quick_check_writes_an_ogbench_dataset_and_refuses_to_overwrite_runs(tmp_path, capsys):
    from tools import quick_check

    quick_check.random_walk_dataset(str(tmp_path), episodes=2, steps=30)
    for suffix, rows in (('', 60), ('-val', 30)):
        path = os.path.join(tmp_path, f'pointmaze-medium-navigate-v0{suffix}.npz')
        raw = np.load(path)
        assert sorted(raw.files) == ['actions', 'observations', 'qpos', 'qvel', 'terminals']
        assert raw['observations'].shape == (rows, 2) and raw['terminals'].sum() == rows // 30
        assert np.abs(raw['actions']).max() <= 1 and len(np.unique(raw['observations'][:, 0])) > rows // 2
        compact = ogbench.utils.load_dataset(path, compact_dataset=True)  # the loader ota.py uses
        assert compact['valids'].sum() == rows - rows // 30
    os.makedirs(os.path.join(tmp_path, 'runs'))
    for args, message in ((['--out', str(tmp_path)], 'already holds runs'), (['--steps', '3'], 'an even number')):
        with pytest.raises(SystemExit) as stop:
            quick_check.main(args)
        err = capsys.readouterr().err
        assert stop.value.code == 2 and message in err and err.count('\n') == 1, err


# ---------------------------------------------------------------------------------------------- datasets made here


def make_dataset(*args):
    from tools import make_dataset as tool

    tool.main([*args, '--workers', '1'] if '--workers' not in args else list(args))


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
    out here) are those that make_dataset.py makes and that the missing-dataset error times; the times are rows over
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
    assert ota.making_time('humanoidmaze-medium-navigate') == ''
    monkeypatch.setattr(os, 'cpu_count', lambda: 4)  # twice the rows per second of two cores
    rate = 2 * ota.MAKING_ROWS_PER_S['pointmaze']
    minutes = round((1000 + 100) * 1001 / rate / 60)
    assert ota.making_time('pointmaze-medium-navigate') == f' (about {minutes} min on 4 CPUs)'
    rate = 2 * ota.MAKING_ROWS_PER_S['manipulation']
    hours = (3000 + 300) * 1001 / rate / 3600
    text = ota.making_time('cube-triple-play')
    assert text.startswith(f' (about {hours:.2g} h on 4 CPUs; a small set of ') and hours > 1
    small = int(text.split('a small set of ')[1].split()[0])
    assert small * 1.1 * 1001 / rate <= 600 < 2.5 * small * 1.1 * 1001 / rate  # about ten minutes, rounded down
    assert f'`python tools/make_dataset.py cube-triple-play --dataset_dir data-small --episodes {small}`' in text
    assert text.endswith(
        '`python ota.py --task cube-triple-play --dataset_dir data-small --out runs/small-cube-triple-play '
        '--preset cpu --steps 2000 --eval_episodes 5`)'
    )  # a folder of its own, not OGBench's, with the run that goes with it
    visual = ota.making_time('visual-cube-double-noisy')
    assert '--max_episode_steps 101`' in visual and ' h on 4 CPUs; ' in visual
    assert '--dataset_dir data-small --out runs/small-visual-cube-double-noisy --steps 20 --batch_size 8' in visual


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


# ---------------------------------------------------------------------------------------------------- the ant expert


def sac_settings(**changes):
    from tools import train_expert as te

    return te.Settings(
        **dict(
            dict(
                steps=130,
                seed_steps=40,
                episode_steps=30,
                hidden=(16, 16),
                batch_size=8,
                eval_every=100,
                eval_episodes=1,
                log_every=50,
            ),
            **changes,
        )
    )


def numpy_mlp(layers, x):
    """OGBench's MLP written out in float64: Dense, GELU (tanh form) on all but the last layer."""
    x = np.asarray(x, np.float64)
    for i, layer in enumerate(layers):
        x = x @ np.asarray(layer['w'], np.float64) + np.asarray(layer['b'], np.float64)
        if i < len(layers) - 1:
            x = 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x**3)))
    return x


def test_sac_losses_on_hand_made_numbers():
    from tools import train_expert as te

    jitted = lambda f: jax.jit(f, static_argnames='settings')  # noqa: E731   (one compilation, not one per op)
    key = jax.random.PRNGKey(3)
    mean, log_std = jnp.array([[0.3, -1.2], [2.0, 0.1]]), jnp.array([[-0.5, 0.2], [-2.0, 0.7]])
    actions, log_probs = te.tanh_gaussian_sample(key, mean, log_std)
    u, std = np.arctanh(np.asarray(actions, np.float64)), np.exp(np.asarray(log_std, np.float64))
    direct = -0.5 * ((u - mean) / std) ** 2 - np.log(std * np.sqrt(2 * np.pi)) - np.log(1 - np.tanh(u) ** 2)
    np.testing.assert_allclose(log_probs, direct.sum(-1), rtol=1e-4)

    s = sac_settings(hidden=(5, 4))
    params = dict(te.init_params(jax.random.PRNGKey(0), s, 3, 2), log_alpha=jnp.log(0.5))
    target = jax.tree.map(lambda x: 1.5 * x + 0.1, params['critic'])
    rng = np.random.default_rng(0)
    batch = dict(
        observations=rng.normal(size=(4, 3)),
        actions=rng.uniform(-1, 1, (4, 2)),
        rewards=np.array([1.0, 0.0, 2.0, -1.0]),
        masks=np.array([1.0, 0.0, 1.0, 1.0]),
        next_observations=rng.normal(size=(4, 3)),
    )
    batch = {k: jnp.asarray(v, jnp.float32) for k, v in batch.items()}
    layers = lambda critic, i: [jax.tree.map(lambda x: x[i], layer) for layer in critic]  # noqa: E731

    def q(critic, s_, a):
        return np.stack([numpy_mlp(layers(critic, i), np.concatenate([s_, a], -1))[:, 0] for i in (0, 1)])  # noqa: E731

    next_actions, next_log_probs = jax.jit(te.tanh_gaussian_sample)(
        key, *te.actor_outputs(params['actor'], batch['next_observations'], s)
    )  # the draw the critic loss makes with this key
    y = batch['rewards'] + 0.99 * batch['masks'] * (
        q(target, batch['next_observations'], next_actions).min(0) - 0.5 * np.asarray(next_log_probs)
    )
    assert y[1] == batch['rewards'][1]  # the ant fell over: no bootstrap
    expected = np.mean((q(params['critic'], batch['observations'], batch['actions']) - y) ** 2)
    loss, _ = jitted(te.critic_loss)(params, target, batch, key, settings=s)
    np.testing.assert_allclose(loss, expected, rtol=1e-4)

    sampled, sampled_log_probs = jax.jit(te.tanh_gaussian_sample)(
        key, *te.actor_outputs(params['actor'], batch['observations'], s)
    )
    pi_loss, pi_log_probs = jitted(te.actor_loss)(params, batch, key, settings=s)
    expected = np.mean(0.5 * np.asarray(sampled_log_probs) - q(params['critic'], batch['observations'], sampled).min(0))
    np.testing.assert_allclose(pi_loss, expected, rtol=1e-4)
    np.testing.assert_array_equal(pi_log_probs, sampled_log_probs)
    grads = jax.jit(jax.grad(lambda p: te.actor_loss(p, batch, key, s)[0]))(params)
    assert all(not np.any(g) for g in jax.tree.leaves((grads['critic'], grads['log_alpha'])))
    assert any(np.any(g) for g in jax.tree.leaves(grads['actor']))

    alpha_loss, entropy = te.temperature_loss(jnp.log(0.5), jnp.array([-1.0, -3.0]), -1.0)
    assert entropy == 2.0 and np.isclose(alpha_loss, 0.5 * (2.0 + 1.0))  # alpha (H - H_target)
    slope = jax.grad(lambda la: te.temperature_loss(la, jnp.array([-1.0, -3.0]), -1.0)[0])(jnp.log(0.5))
    assert np.isclose(slope, 1.5)  # entropy above the target: alpha goes down
    total, metrics = jitted(te.total_loss)(params, target, batch, key, settings=s)  # target entropy -0.5 dim(A) = -1
    parts = metrics['critic_loss'] + metrics['actor_loss'] + 0.5 * (metrics['entropy'] + 1.0)
    assert np.isclose(metrics['alpha'], 0.5) and np.isclose(total, parts, rtol=1e-5)

    state = dict(te.init_state(s, 3, 2), target_critic=target)
    new_state, _ = te.update(state, batch, s)
    moved = jax.tree.map(lambda p, t: 0.005 * p + 0.995 * t, state['params']['critic'], target)
    for new, expected in zip(jax.tree.leaves(new_state['target_critic']), jax.tree.leaves(moved)):
        np.testing.assert_allclose(new, expected, rtol=1e-6)  # from the critic before the step
    assert all(np.any(a != b) for a, b in zip(jax.tree.leaves(new_state['params']), jax.tree.leaves(state['params'])))


class StopAtThirdEpisode:
    """ota.StopSignals, as if a SIGINT came during the second episode: heard at the third's start."""

    checks = 0

    def __enter__(self):
        return self

    def __exit__(self, *exception):
        pass

    @property
    def received(self):
        self.checks += 1
        return 'SIGINT' if self.checks >= 3 else None


def test_expert_training_stops_and_resumes_to_the_same_bytes(tmp_path, monkeypatch, capsys):
    from tools import train_expert as te

    s = sac_settings()
    for name in ('whole', 'stopped'):
        os.makedirs(tmp_path / name)
    whole = te.train(s, str(tmp_path / 'whole'), resume=False)
    monkeypatch.setattr(te.ota, 'StopSignals', StopAtThirdEpisode)
    with pytest.raises(InterruptedError):
        te.train(s, str(tmp_path / 'stopped'), resume=False)
    monkeypatch.undo()
    curve = list(csv.DictReader(open(tmp_path / 'stopped' / 'curve.csv')))
    assert [r['step'] for r in curve] == ['30', '50', '60'] and not (tmp_path / 'stopped' / 'expert.npz').exists()
    damaged = tmp_path / 'damaged'
    shutil.copytree(tmp_path / 'stopped', damaged)
    text = open(damaged / 'curve.csv').read()
    open(damaged / 'curve.csv', 'w').write(text.replace('\n50,', '\n5x,'))
    files = {name: open(damaged / name, 'rb').read() for name in os.listdir(damaged)}
    with pytest.raises(ota.UserError, match="curve.csv line 3 holds '5x', not a number of its log"):
        te.train(s, str(damaged), resume=True)
    assert files == {name: open(damaged / name, 'rb').read() for name in os.listdir(damaged)}
    resumed = te.train(s, str(tmp_path / 'stopped'), resume=True)
    assert 'going on from step 60 (2 episodes)' in capsys.readouterr().out
    for name in ('expert.npz', 'curve.csv', 'eval.csv'):
        assert open(tmp_path / 'whole' / name, 'rb').read() == open(tmp_path / 'stopped' / name, 'rb').read(), name
    assert open(whole, 'rb').read() == open(resumed, 'rb').read()
    curve = list(csv.DictReader(open(tmp_path / 'whole' / 'curve.csv')))
    assert [r['step'] for r in curve if r['return']] == ['30', '60', '90', '120']
    assert [r['step'] for r in curve if r['critic_loss']] == ['50', '100']  # losses from the first update on
    assert [r['step'] for r in csv.DictReader(open(tmp_path / 'whole' / 'eval.csv'))] == ['100', '130']
    actor, settings = te.load_expert(whole)
    assert settings == s and jax.tree.structure(actor) == jax.tree.structure(
        te.init_params(jax.random.PRNGKey(0), s, 29, 8)['actor']
    )
    for args, message in (
        ([], 'holds a run; give --resume'),
        (['--resume'], 'made with other settings'),
        (['--resume', '--out', str(tmp_path / 'none')], 'does not exist'),
        (['--steps', '0', '--out', str(tmp_path / 'none')], '--steps must be at least 1'),
    ):
        with pytest.raises(SystemExit) as stop:
            te.main(['--out', str(tmp_path / 'stopped'), *args])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and message in err and err.count('\n') == 1, err


def fresh_expert(path, **changes):
    """An expert.npz with a freshly initialised actor."""
    from tools import train_expert as te

    s = te.Settings(**changes)
    te.save(str(path), te.flat(te.init_params(jax.random.PRNGKey(1), s, 29, 8)['actor'], 'actor'), s)
    return str(path)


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
    assert not os.path.exists(tmp_path / 'data') or os.listdir(tmp_path / 'data') == []


def test_the_shipped_runs_remake_the_tables_of_results_cpu(tmp_path):
    """docs/results-cpu.md's tables, written again by tools/report.py --into from the run files that ship beside it
    (as its commands write them), are the ones it holds; and their figures are those of the runs' eval.csv, with
    each figure's standard error the larger of the episodes' and (two seeds or more) the seeds'."""
    runs, shipped = os.path.join(HERE, 'docs', 'results-cpu', 'runs'), os.path.join(HERE, 'docs', 'results-cpu.md')
    folders = sorted(
        os.path.dirname(os.path.relpath(path, runs)) for path in glob.glob(os.path.join(runs, '*', '*', 'config.json'))
    )
    tasks, n = sorted(os.listdir(runs)), ota.load_hparams()
    assert 'pointmaze-medium-navigate' in tasks

    def seeds_of(task, agent):
        prefix = 'hiql_n1_cpu_seed' if agent == 'hiql' else f'ota_n{n[task]["ota"]["n"]}_cpu_seed'
        return sorted(int(f.split('_seed')[1]) for f in folders if f.startswith(f'{task}/{prefix}'))

    for task in tasks:  # both agents, the same seeds, and nothing else
        assert seeds_of(task, 'ota') == seeds_of(task, 'hiql') and seeds_of(task, 'ota'), (task, folders)
        assert len([f for f in folders if f.startswith(f'{task}/')]) == 2 * len(seeds_of(task, 'ota')), folders
    for folder in folders:
        names = set(os.listdir(os.path.join(runs, folder)))
        assert {'config.json', 'train.csv', 'eval.csv', 'summary.json', 'diagnostics.json'} <= names, names
        assert (
            'checkpoint.npz' not in names
            and json.load(open(os.path.join(runs, folder, 'summary.json')))['status'] == 'finished'
        )
    doc = os.path.join(tmp_path, 'docs', 'results-cpu.md')
    os.makedirs(os.path.dirname(doc))
    open(doc, 'w').write(open(shipped).read())
    at = (25000, 50000)
    written = report.report(
        runs,
        ota.load_hparams(),
        plots=os.path.join(tmp_path, 'docs', 'results-cpu'),
        at=list(at),
        tasks_glob=','.join(tasks),
        into=doc,
    )
    assert written == f'wrote {doc}'
    assert open(doc).read() == open(shipped).read()
    for task in tasks:  # every figure and verdict, from eval.csv again
        row = next(line for line in open(shipped) if line.startswith(f'| {task} | cpu')).split(' | ')
        evals = {}
        for agent in ('ota', 'hiql'):
            name = 'hiql_n1' if agent == 'hiql' else f'ota_n{n[task]["ota"]["n"]}'
            evals[agent] = [
                {
                    int(r['step']): float(r['success'])
                    for r in csv.DictReader(open(os.path.join(runs, task, f'{name}_cpu_seed{seed}', 'eval.csv')))
                }
                for seed in seeds_of(task, agent)
            ]

        def figure(agent, step, evals=evals):  # mean and standard error over the seeds, 20 episodes x 5 goals each
            p = np.array([e[step] for e in evals[agent]])
            episodes = math.sqrt(np.sum(p * (1 - p) / 100)) / len(p)
            spread = p.std(ddof=1) / math.sqrt(len(p)) if len(p) > 1 else 0.0
            return p.mean(), max(episodes, spread), p

        def cell(agent, step, evals=evals):
            if not all(step in e for e in evals[agent]):
                return '–'
            mean, se, p = figure(agent, step)
            return f'{100 * mean:.0f} ± {100 * se:.0f}' + (f' (sd {100 * p.std(ddof=1):.0f})' if len(p) > 1 else '')

        assert row[3:7] == [cell(a, step) for a in ('ota', 'hiql') for step in at], (row, evals)
        step = max(s for s in at if all(s in e for a in evals for e in evals[a]))
        (a, se_a, _), (b, se_b, _) = figure('ota', step), figure('hiql', step)
        se = math.hypot(se_a, se_b)
        word = 'both at 0' if a == b == 0 else 'OTA' if a - b > 2 * se else 'HIQL' if b - a > 2 * se else 'within noise'
        low = '; both below 10%' if word != 'both at 0' and a < 0.1 and b < 0.1 else ''
        assert row[7] == f'{word} at {step // 1000}K ({100 * (a - b):+.1f} ± {100 * se:.1f}){low}', row


@slow
def test_results_script_trains_both_on_where_both_fail_and_writes_the_row(tmp_path):
    """tools/results_cpu.sh at a tiny scale: both agents below 10% at the check go on to --longer with
    ota.py --resume --steps, are diagnosed on their last checkpoint, and ship into --docs with the report's row;
    a second call finds every step done and writes the same files."""
    data, runs, docs = (str(tmp_path / name) for name in ('data', 'runs', 'docs'))
    make_dataset('pointmaze-giant-navigate', '--episodes', '2', '--max_episode_steps', '101', '--dataset_dir', data)
    os.makedirs(docs)
    open(os.path.join(docs, 'results-cpu.md'), 'w').write(f'# Results\n{report.BEGIN}\n{report.END}\n')
    command = [
        'bash',
        os.path.join(HERE, 'tools', 'results_cpu.sh'),
        '--tasks',
        'pointmaze-giant-navigate',
        '--data',
        data,
        '--runs',
        runs,
        '--docs',
        docs,
        '--checked_at',
        '100',
        '--longer',
        '300',
        '--',
        '--steps',
        '200',
        '--eval_every',
        '100',
        '--log_every',
        '100',
        '--eval_episodes',
        '1',
        '--batch_size',
        '16',
        '--hidden',
        '16',
        '--max_episode_steps',
        '20',
    ]
    env = dict(os.environ, PYTHON=sys.executable)
    first = subprocess.run(command, capture_output=True, text=True, env=env, timeout=900)
    assert first.returncode == 0, (first.stdout + first.stderr)[-3000:]
    assert 'dataset: ' in first.stdout and 'on to 300' in first.stdout, first.stdout
    shipped = os.path.join(docs, 'results-cpu', 'runs', 'pointmaze-giant-navigate')
    assert sorted(os.listdir(shipped)) == ['hiql_n1_cpu_seed0', 'ota_n5_cpu_seed0']
    for name in os.listdir(shipped):
        run = os.path.join(runs, 'pointmaze-giant-navigate', name)
        summary = json.load(open(os.path.join(run, 'summary.json')))
        assert summary['status'] == 'finished' and summary['steps'] == 300
        assert json.load(open(os.path.join(run, 'config.json')))['steps'] == 300
        assert [int(r['step']) for r in csv.DictReader(open(os.path.join(run, 'eval.csv')))] == [100, 200, 300]
        assert json.load(open(os.path.join(run, 'diagnostics.json')))['checkpoint_step'] == 300
        files = sorted(os.listdir(os.path.join(shipped, name)))
        longest = max(
            json.load(open(os.path.join(run, 'diagnostics.json')))['trajectories'], key=lambda r: r['length']
        )['trajectory']
        assert files == sorted(
            [
                'config.json',
                'diagnostics.json',
                'eval.csv',
                'summary.json',
                'train.csv',
                f'diagnose_{longest}.png',
                f'value_map_{longest}.png',
            ]
        ), files
        assert open(os.path.join(shipped, name, 'eval.csv')).read() == open(os.path.join(run, 'eval.csv')).read()
    text = open(os.path.join(docs, 'results-cpu.md')).read()
    row = next(line for line in text.splitlines() if line.startswith('| pointmaze-giant-navigate | cpu ('))
    assert 'steps 300' in row and '| – | 0 ± 0 | 0 ± 0 | – | 0 ± 0 | 0 ± 0 | both at 0 at 300 (+0.0 ± 0.0) |' in row, (
        row
    )
    assert os.path.exists(os.path.join(docs, 'results-cpu', 'curves_pointmaze-giant-navigate.png'))
    again = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    assert again.returncode == 0 and 'are finished' in again.stdout and 'start ' not in again.stdout, again.stdout
    assert (
        'on to 300' in again.stdout
        and 'is finished (step 300'
        in open(os.path.join(runs, 'pointmaze-giant-navigate', 'ota_n5_cpu_seed0.log')).read()
    )  # ota.py: nothing to do
    assert open(os.path.join(docs, 'results-cpu.md')).read() == text
    refused = subprocess.run(
        command[:2] + ['--tasks', 'antmaze-huge-navigate'], capture_output=True, text=True, timeout=60
    )
    assert refused.returncode == 2 and refused.stderr.startswith('results_cpu.sh: error: --tasks: antmaze-huge')
    refused = subprocess.run(command[:2] + ['--longer', '-5'], capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and '--longer -5: give a whole number' in refused.stderr


@slow
def test_run_all_runs_concurrently_skips_finished_and_report_counts(pointmaze_dir, tmp_path):
    out = os.path.join(tmp_path, 'runs')
    command = [
        'bash',
        os.path.join(HERE, 'run_all.sh'),
        '--tasks',
        'pointmaze-medium-*',
        '--seeds',
        '0,1',
        '--jobs',
        '2',
        '--out',
        out,
        '--',
        '--dataset_dir',
        pointmaze_dir,
        '--steps',
        '20',
        '--batch_size',
        '16',
        '--hidden',
        '16',
        '--log_every',
        '10',
        '--eval_episodes',
        '1',
        '--max_episode_steps',
        '5',
    ]
    env = dict(os.environ, PYTHON=sys.executable)
    usage = subprocess.run(command[:2] + ['--help'], capture_output=True, text=True, env=env)
    assert usage.returncode == 0 and usage.stdout.startswith('usage: run_all.sh') and not usage.stderr
    assert len(usage.stdout.strip().splitlines()) == 1
    dry = subprocess.run(command[:2] + ['--dry-run'] + command[2:], capture_output=True, text=True, env=env)
    assert dry.returncode == 0 and len(dry.stdout.splitlines()) == 4  # medium-navigate and -stitch, 2 seeds
    assert sorted(line.split(' --seed ')[1].split()[0] for line in dry.stdout.splitlines()) == ['0', '0', '1', '1']
    spaced = subprocess.run(
        command[:2] + ['--dry-run'] + command[2:5] + ['0 1'] + command[6:], capture_output=True, text=True, env=env
    )
    assert spaced.stdout == dry.stdout  # '0 1' as 0,1
    for bad, message in (
        (['--seeds', '0,x'], '--seeds: x is not a seed'),
        (['--jobs', '0'], '--jobs 0: give'),
        (['--agent', 'both2'], '--agent both2: choose'),
        (['--seeds'], '--seeds needs a value'),
    ):
        refused = subprocess.run(command[:2] + bad, capture_output=True, text=True, env=env)
        assert refused.returncode == 2 and refused.stderr.startswith(f'run_all.sh: error: {message}'), refused.stderr
        assert len(refused.stderr.splitlines()) == 2 and refused.stderr.splitlines()[1].startswith('usage: ')
    command[3] = 'pointmaze-medium-navigate'
    first = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    assert first.returncode == 0, first.stdout + first.stderr

    def starts(result):
        return sum(line.startswith('start ') for line in result.stdout.splitlines())

    assert starts(first) == 2 and 'done: 2 started, 0 failed' in first.stdout
    assert not first.stderr, first.stderr  # no shell noise on a fresh folder (wc of a log not yet there)
    for seed in (0, 1):
        assert os.path.exists(os.path.join(out, 'pointmaze-medium-navigate', f'ota_n5_seed{seed}', 'summary.json'))
        assert os.path.exists(os.path.join(out, 'pointmaze-medium-navigate', f'ota_n5_seed{seed}.log'))
    os.remove(os.path.join(out, 'pointmaze-medium-navigate', 'ota_n5_seed1', 'summary.json'))  # now unfinished
    table = run_tool('report.py', out, '--no_plots').stdout
    row = next(line for line in table.splitlines() if line.startswith('| pointmaze-medium-navigate | ota'))
    assert "(not the paper's settings) | 2 | 0.0 ± 0.0 (1), 1 unfinished |" in row, row  # no setting named twice
    assert row.endswith('| not comparable | not comparable |'), row
    assert '| missing |' not in table and f'{len(ota.load_hparams()) - 1} more tasks of hparams.json' in table
    listed = run_tool('report.py', out, '--no_plots', '--tasks', '*').stdout
    assert '| pointmaze-large-navigate | missing | 0 | | 85 | 58 |' in listed
    again = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    assert 'skip' in again.stdout and starts(again) == 1 and 'resume' in again.stdout
    longer = subprocess.run(command + ['--steps', '30'], capture_output=True, text=True, env=env, timeout=600)
    assert longer.returncode == 0 and starts(longer) == 2 and 'skip' not in longer.stdout, longer.stdout
    assert [
        json.load(open(os.path.join(out, 'pointmaze-medium-navigate', f'ota_n5_seed{seed}', 'summary.json')))['steps']
        for seed in (0, 1)
    ] == [30, 30]  # the finished runs trained on
    grouped = subprocess.run(
        command[:2] + ['--vmap', '--agent', 'hiql'] + command[2:], capture_output=True, text=True, env=env, timeout=600
    )  # both seeds in one process
    assert grouped.returncode == 0 and starts(grouped) == 1, grouped.stdout + grouped.stderr
    for seed in (0, 1):
        summary = json.load(open(os.path.join(out, 'pointmaze-medium-navigate', f'hiql_n1_seed{seed}', 'summary.json')))
        assert summary['status'] == 'finished' and summary['seeds_in_process'] == 2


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
    sweep_n.main(['--from', path])
    table = open(os.path.join(tmp_path, 'sweep_n.md')).read()
    assert table == capsys.readouterr().out.split('sweep_n.json, sweep_n.md')[0]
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
    assert json.load(open(path))['runs'] == rows  # the file read is rewritten as it was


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


def test_run_all_slurm_writes_the_array_its_options_and_refuses_bad_input(tmp_path):
    """run_all.sh --slurm without a Slurm: commands.txt has every run (finished or not), array.sbatch one task per
    line; --sbatch options are passed through and replace the defaults they name; --setup comes before the command;
    --gres=gpu:1 is the default only where sinfo lists GPUs; --vmap gives one line per task and agent."""
    fake = os.path.join(tmp_path, 'bin')
    os.makedirs(fake)
    with open(os.path.join(fake, 'sinfo'), 'w') as f:
        f.write('#!/bin/sh\necho "gpu:a100:4(S:0-1)"\n')
    os.chmod(os.path.join(fake, 'sinfo'), 0o755)
    env = dict(os.environ, PYTHON=sys.executable, PATH=fake + os.pathsep + os.environ['PATH'])
    out = os.path.join(tmp_path, 'runs')
    finished = os.path.join(out, 'pointmaze-medium-navigate', 'ota_n5_seed1')
    write_run(finished, make_cfg(task='pointmaze-medium-navigate', seed=1), 0.5)
    base = ['bash', os.path.join(HERE, 'run_all.sh'), '--tasks', 'pointmaze-medium-*', '--seeds', '0,1', '--out', out]

    def run_all(*args):
        return subprocess.run(base + list(args), capture_output=True, text=True, env=env, timeout=120)

    array = os.path.join(tmp_path, 'array')
    setup = 'source /opt/venv/bin/activate && module load cuda'
    written = run_all('--slurm', array, '--setup', setup, '--sbatch', '--partition=gpu --time=2-00:00:00')
    assert written.returncode == 0, written.stderr
    assert written.stdout.splitlines()[-1] == f'submit it: sbatch {array}/array.sbatch'
    assert '(--gres=gpu:1: the cluster has GPUs (sinfo -o %G))' in written.stdout
    lines = open(os.path.join(array, 'commands.txt')).read().splitlines()
    assert len(lines) == 4 and f'--out {finished} --resume' in lines[1]  # the finished run keeps its line
    assert all(line.startswith(f'{sys.executable} ota.py --task pointmaze-medium-') for line in lines)
    script = open(os.path.join(array, 'array.sbatch')).read()
    options = [line.split(' ', 1)[1] for line in script.splitlines() if line.startswith('#SBATCH ')]
    assert options == [
        '--array=1-4',
        '--job-name=ota',
        '--cpus-per-task=8',
        '--gres=gpu:1',
        '--signal=B:TERM@120',
        '--requeue',
        f'--output={array}/slurm/%A_%a.out',
        '--open-mode=append',
        '--partition=gpu',
        '--time=2-00:00:00',
    ]
    assert script.index(setup + '\n') < script.index('exec "${command[@]}"')
    assert os.path.isdir(os.path.join(array, 'slurm'))  # Slurm makes no folder for --output
    mine = run_all('--slurm', array, '--sbatch', '-c 3 --gpus=2 -o /tmp/o_%a.out --no-requeue', '--', '--steps', '9')
    assert mine.returncode == 0 and 'GPUs as --sbatch asks' in mine.stdout, mine.stderr
    options = [
        line.split(' ', 1)[1] for line in open(os.path.join(array, 'array.sbatch')) if line.startswith('#SBATCH')
    ]
    assert options == [
        '--array=1-4\n',
        '--job-name=ota\n',
        '--signal=B:TERM@120\n',
        '-c\n',
        '3\n',
        '--gpus=2\n',
        '-o\n',
        '/tmp/o_%a.out\n',
        '--no-requeue\n',
    ]
    grouped = run_all('--slurm', array, '--vmap', '--agent', 'hiql', '--', '--eval_workers', '2')
    assert grouped.returncode == 0, grouped.stderr
    lines = open(os.path.join(array, 'commands.txt')).read().splitlines()
    words = [shlex.split(line) for line in lines]
    assert [w[w.index('--seeds') + 1] for w in words] == ['0,1', '0,1'] and len(lines) == 2, lines
    assert all(w[w.index('--out') + 1].endswith('/hiql_n1_seed{seed}') for w in words), lines
    assert '#SBATCH --cpus-per-task=2\n' in open(os.path.join(array, 'array.sbatch')).read()
    open(os.path.join(tmp_path, 'a_file'), 'w').close()
    for args, message in (
        (['--slurm', array, '--dry-run'], '--slurm writes the commands into DIR/commands.txt; leave out --dry-run'),
        (['--slurm', os.path.join(tmp_path, 'a_file')], f'--slurm {tmp_path}/a_file is a file; give a folder'),
        (['--slurm', array, '--jobs', '2'], '--jobs is for runs on this machine'),
        (['--submit'], '--submit goes with --slurm DIR'),
        (['--sbatch', '-p gpu'], '--sbatch goes with --slurm DIR'),
        (['--setup', 'true'], '--setup goes with --slurm DIR'),
        (['--slurm'], '--slurm needs a value'),
    ):
        refused = run_all(*args)
        assert refused.returncode == 2 and refused.stderr.startswith(f'run_all.sh: error: {message}'), refused.stderr
        assert len(refused.stderr.splitlines()) == 2  # the line, then the usage


class SlurmCluster:
    """A one-node Slurm of Debian's slurm-wlm and munge, for the tests: munged, slurmctld and slurmd in the
    foreground as children of the test (their PIDs are the Popen objects'), on free ports of their own, with their
    key, sockets, logs and state in one temporary folder. `run` calls a client (sbatch, scontrol, squeue) with
    SLURM_CONF pointing at it. The node says it has 4 CPUs (config_overrides), so that four one-CPU tasks run at once
    whatever this machine has."""

    DAEMONS = ('munged', 'slurmctld', 'slurmd')

    def __init__(self, folder):
        self.folder = folder
        self.env = dict(os.environ, SLURM_CONF=os.path.join(folder, 'slurm.conf'))
        self.processes = []
        key = os.path.join(folder, 'munge.key')
        with open(os.open(key, os.O_WRONLY | os.O_CREAT, 0o600), 'wb') as f:
            f.write(os.urandom(1024))
        socket_path = os.path.join(folder, 'munge.socket')
        node = subprocess.run(['hostname', '-s'], capture_output=True, text=True, check=True).stdout.strip()
        controller_port, node_port = free_ports(2)
        for name in ('state', 'spool'):
            os.makedirs(os.path.join(folder, name))
        settings = dict(
            ClusterName='otatest',
            SlurmctldHost=node,
            SlurmctldPort=controller_port,
            SlurmdPort=node_port,
            SlurmUser='root',
            SlurmdUser='root',
            AuthType='auth/munge',
            AuthInfo=f'socket={socket_path}',
            StateSaveLocation=os.path.join(folder, 'state'),
            SlurmdSpoolDir=os.path.join(folder, 'spool'),
            SlurmctldPidFile=os.path.join(folder, 'slurmctld.pid'),
            SlurmdPidFile=os.path.join(folder, 'slurmd.pid'),
            SlurmctldLogFile=os.path.join(folder, 'slurmctld.log'),
            SlurmdLogFile=os.path.join(folder, 'slurmd.log'),
            ProctrackType='proctrack/linuxproc',
            TaskPlugin='task/none',
            SelectType='select/cons_tres',
            SelectTypeParameters='CR_CPU',
            SchedulerType='sched/builtin',
            JobAcctGatherType='jobacct_gather/none',
            AccountingStorageType='accounting_storage/none',
            MpiDefault='none',
            ReturnToService=2,
            SlurmdParameters='config_overrides',
        )
        lines = [f'{k}={v}' for k, v in settings.items()]
        lines.append(f'NodeName={node} CPUs=4 RealMemory=1000 State=UNKNOWN')
        lines.append('PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP')
        with open(self.env['SLURM_CONF'], 'w') as f:
            f.write('\n'.join(lines) + '\n')
        munge_flags = [f'--socket={socket_path}', f'--key-file={key}', f'--seed-file={folder}/munged.seed']
        munge_flags += [f'--pid-file={folder}/munged.pid', f'--log-file={folder}/munged.log']
        self.start(['munged', '-F', '-f', *munge_flags], socket_path)
        self.start(['slurmctld', '-D', '-i', '-f', self.env['SLURM_CONF']])
        self.start(['slurmd', '-D', '-f', self.env['SLURM_CONF']])
        self.until(lambda: self.run('sinfo', '-h', '-o', '%T').stdout.strip() == 'idle', 60, 'the node to be idle')

    def start(self, command, ready_path=None):
        log = open(os.path.join(self.folder, command[0] + '.out'), 'w')
        self.processes.append(subprocess.Popen(command, env=self.env, stdout=log, stderr=subprocess.STDOUT))
        if ready_path:
            self.until(lambda: os.path.exists(ready_path), 30, f'{command[0]} to listen')

    def run(self, *command, check=False):
        return subprocess.run(command, capture_output=True, text=True, env=self.env, timeout=60, check=check)

    def until(self, condition, seconds, what):
        deadline = time.monotonic() + seconds
        while not condition():
            for process in self.processes:
                assert process.poll() is None, f'{process.args[0]} ended: {self.logs()}'
            assert time.monotonic() < deadline, f'waited {seconds} s for {what}: {self.logs()}'
            time.sleep(0.5)

    def logs(self):
        tails = []
        for name in ('slurmctld.log', 'slurmd.log', 'munged.out'):
            path = os.path.join(self.folder, name)
            if os.path.exists(path):
                tails.append(f'{name}: ' + ''.join(open(path).readlines()[-5:]))
        return '\n'.join(tails)

    def jobs(self, job):
        """The array tasks of job still in the queue: {task id: state}, as squeue gives them."""
        listed = self.run('squeue', '-h', '-r', '-j', job, '-o', '%K %T').stdout.split()
        return dict(zip(listed[::2], listed[1::2]))

    def wait_gone(self, job, seconds=600):
        self.until(lambda: not self.jobs(job), seconds, f'job {job} to end')

    def stop(self):
        self.run('scancel', '--full', '-u', 'root')
        if any(process.poll() is None for process in self.processes):
            self.until(lambda: not self.run('squeue', '-h').stdout.strip(), 60, 'the queue to empty')
        for process in reversed(self.processes):
            process.terminate()
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def free_ports(count):
    """Ports that no process listens on now (the OS picks them)."""
    import socket

    sockets = [socket.socket() for _ in range(count)]
    for s in sockets:
        s.bind(('127.0.0.1', 0))
    ports = [s.getsockname()[1] for s in sockets]
    for s in sockets:
        s.close()
    return ports


@pytest.fixture(scope='module')
def slurm(tmp_path_factory):
    """A running one-node Slurm, or a skip that says in one line why there cannot be one here."""
    missing = [name for name in ('munged', 'slurmctld', 'slurmd', 'sbatch') if shutil.which(name) is None]
    if missing:
        pytest.skip(f'no Slurm here: {", ".join(missing)} not on PATH (apt-get install slurm-wlm munge)')
    if os.geteuid() != 0:
        pytest.skip('no Slurm here: starting munged, slurmctld and slurmd takes root')
    cluster = SlurmCluster(str(tmp_path_factory.mktemp('slurm')))
    yield cluster
    cluster.stop()


def rows(path):
    return open(path).read().count('\n') - 1 if os.path.exists(path) else 0


def process_of(words):
    """The PID of the process whose command line holds `words` in a row."""
    for entry in os.listdir('/proc'):
        try:
            line = open(f'/proc/{entry}/cmdline', 'rb').read().decode().split('\0')
        except (OSError, ValueError):
            continue
        if any(line[i : i + len(words)] == words for i in range(len(line))):
            return int(entry)
    raise AssertionError(f'no process runs {" ".join(words)}')


def sigterm_came(pid):
    """Whether a SIGTERM waits for the stopped process (its ShdPnd mask in /proc), or came with the SIGCONT that
    slurmstepd sends beside a signal, so that the process has already ended."""
    try:
        status = open(f'/proc/{pid}/status').read().splitlines()
    except FileNotFoundError:
        return True
    pending = next(line.split(':', 1)[1] for line in status if line.startswith('ShdPnd:'))
    return bool(int(pending, 16) & (1 << (signal.SIGTERM - 1)))


def submitted(result):
    """The job id that `sbatch` printed ('Submitted batch job 12')."""
    assert result.returncode == 0, result.stdout + result.stderr
    return re.search(r'Submitted batch job (\d+)', result.stdout).group(1)


def uninterrupted(commands, into):
    """Each line of a commands.txt run outside Slurm, in one process each, its --out moved under `into`."""
    folders = []
    for line in open(commands).read().splitlines():
        command = shlex.split(line)
        at = command.index('--out') + 1
        folders.append((command[at], os.path.join(into, os.path.basename(command[at]))))
        command[at] = folders[-1][1]
        result = subprocess.run(command, capture_output=True, text=True, cwd=HERE, timeout=600)
        assert result.returncode == 0, result.stderr[-3000:]
    return folders


def same_logs(run, alone):
    for name in ('train.csv', 'eval.csv'):
        assert open(os.path.join(run, name)).read() == open(os.path.join(alone, name)).read(), (run, name)


@slow
def test_a_slurm_array_trains_every_run_through_a_requeue_and_a_time_limit_as_if_uninterrupted(
    slurm, pointmaze_dir, tmp_path
):
    """run_all.sh --slurm on a real one-node Slurm. Array A, four short runs (both agents, seeds 0 and 1): one task is
    requeued while it trains (Slurm's SIGTERM: it saves and starts again from its checkpoint), all four finish with
    the train.csv and eval.csv of the same runs trained without a stop, a second submission changes nothing, and
    report.py reads them. Array B, one run: its time limit is cut to one minute while it trains, so the SIGTERM
    that --signal asks for comes ahead of the limit; it saves and stops, and the array submitted again finishes it,
    again as if uninterrupted. (The run is held with SIGSTOP until the signal is pending, so that a short run is
    still training when slurmctld's round sends it.)"""
    env = dict(slurm.env, PYTHON=sys.executable)  # the commands' interpreter
    out = os.path.join(tmp_path, 'runs')
    flags = ['--dataset_dir', pointmaze_dir, '--batch_size', '16', '--hidden', '16', '--eval_episodes', '1']
    flags += ['--max_episode_steps', '5', '--eval_workers', '1']
    array = os.path.join(tmp_path, 'array')
    command = ['bash', os.path.join(HERE, 'run_all.sh'), '--tasks', 'pointmaze-medium-navigate', '--out', out]
    written = subprocess.run(
        command + ['--agent', 'both', '--seeds', '0,1', '--slurm', array, '--submit', '--'] + flags
        + ['--steps', '30000', '--log_every', '1000', '--eval_every', '15000'],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    job = submitted(written)
    assert f'wrote {array}/commands.txt (4 runs) and {array}/array.sbatch (no GPU asked' in written.stdout
    script = open(os.path.join(array, 'array.sbatch')).read()
    for line in (
        '#SBATCH --array=1-4',
        '#SBATCH --cpus-per-task=1',
        '#SBATCH --signal=B:TERM@120',
        '#SBATCH --requeue',
    ):
        assert line + '\n' in script, script
    lines = open(os.path.join(array, 'commands.txt')).read().splitlines()
    dry = subprocess.run(
        command + ['--agent', 'both', '--seeds', '0,1', '--dry-run', '--'] + flags
        + ['--steps', '30000', '--log_every', '1000', '--eval_every', '15000'],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert [line.strip() for line in lines] == [line.strip() for line in dry.stdout.splitlines()]  # as --dry-run's
    runs = [os.path.join(out, 'pointmaze-medium-navigate', name) for name in ('ota_n5_seed0', 'ota_n5_seed1')]
    runs += [os.path.join(out, 'pointmaze-medium-navigate', name) for name in ('hiql_n1_seed0', 'hiql_n1_seed1')]
    requeued = runs[1]
    slurm.until(lambda: rows(os.path.join(requeued, 'train.csv')) >= 3, 300, 'task 2 to train')
    slurm.run('scontrol', 'requeue', f'{job}_2', check=True)
    slurm.until(lambda: slurm.jobs(job).get('2') == 'PENDING', 60, 'task 2 to be pending again')
    slurm.run('scontrol', 'update', f'JobId={job}_2', 'StartTime=now', check=True)
    slurm.wait_gone(job)
    log = open(requeued + '.log').read()
    assert f'slurm: job {job}_2 on ' in log and ', start 1\n' in log and ', start 2\n' in log, log
    assert 'SIGTERM: stopped at step' in log and '\r' not in log, log
    for run in runs:
        assert json.load(open(os.path.join(run, 'summary.json')))['status'] == 'finished'
    references = uninterrupted(os.path.join(array, 'commands.txt'), os.path.join(tmp_path, 'alone'))
    assert [run for run, _ in references] == runs
    for run, alone in references:
        same_logs(run, alone)
    before = {run: os.stat(os.path.join(run, 'checkpoint.npz')).st_mtime_ns for run in runs}
    slurm.wait_gone(submitted(slurm.run('sbatch', os.path.join(array, 'array.sbatch'))))
    assert {run: os.stat(os.path.join(run, 'checkpoint.npz')).st_mtime_ns for run in runs} == before
    for run, alone in references:
        same_logs(run, alone)
        assert 'is finished (step 30000' in open(run + '.log').read()  # ota.py: nothing to do
    table = run_tool('report.py', out, '--no_plots').stdout
    for agent in ('ota', 'hiql'):
        row = next(line for line in table.splitlines() if line.startswith(f'| pointmaze-medium-navigate | {agent}'))
        assert '| 2 | ' in row and 'unfinished' not in row, row

    limited_array = os.path.join(tmp_path, 'limited')
    written = subprocess.run(
        command + ['--agent', 'ota', '--seeds', '2', '--slurm', limited_array, '--submit', '--'] + flags
        + ['--steps', '40000', '--log_every', '1000', '--eval_every', '20000'],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    job = submitted(written)
    limited = os.path.join(out, 'pointmaze-medium-navigate', 'ota_n5_seed2')
    slurm.until(lambda: rows(os.path.join(limited, 'train.csv')) >= 2, 300, 'the run to train')
    pid = process_of(['--out', limited, '--resume'])
    os.kill(pid, signal.SIGSTOP)  # held while slurmctld's next round (every 30 s) sends the signal, at no CPU cost
    slurm.run('scontrol', 'update', f'JobId={job}_1', 'TimeLimit=1', check=True)  # signal due: the limit is near
    slurm.until(lambda: sigterm_came(pid), 120, "the time limit's SIGTERM")
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGCONT)
    slurm.wait_gone(job, 120)
    log = open(limited + '.log').read()
    stop = re.search(r'SIGTERM: stopped at step (\d+)', log)
    assert stop and 1000 <= int(stop.group(1)) < 40000, log
    assert json.load(open(os.path.join(limited, 'summary.json')))['status'] == 'stopped'
    slurm.wait_gone(submitted(slurm.run('sbatch', os.path.join(limited_array, 'array.sbatch'))))
    assert json.load(open(os.path.join(limited, 'summary.json')))['status'] == 'finished'
    ((_, alone),) = uninterrupted(os.path.join(limited_array, 'commands.txt'), os.path.join(tmp_path, 'alone'))
    same_logs(limited, alone)
    print('the task at its time limit printed:', log[log.index('slurm: job') :], sep='\n')
    slurm_out = glob.glob(os.path.join(limited_array, 'slurm', f'{job}_1.out'))
    print('and Slurm:', *(open(path).read() for path in slurm_out), sep='\n')


@slow
def test_run_all_twice_over_one_folder_trains_each_run_once(pointmaze_dir, tmp_path):
    out = os.path.join(tmp_path, 'runs')
    command = [
        'bash',
        os.path.join(HERE, 'run_all.sh'),
        '--tasks',
        'pointmaze-medium-navigate',
        '--seeds',
        '0',
        '--out',
        out,
        '--',
        '--dataset_dir',
        pointmaze_dir,
        '--steps',
        '1500',
        '--batch_size',
        '32',
        '--hidden',
        '16',
        '--log_every',
        '100',
        '--eval_every',
        '500',
        '--eval_episodes',
        '1',
        '--max_episode_steps',
        '20',
        '--eval_workers',
        '1',
    ]
    env = dict(os.environ, PYTHON=sys.executable)
    first = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    run = os.path.join(out, 'pointmaze-medium-navigate', 'ota_n5_seed0')
    while first.poll() is None and not os.path.exists(os.path.join(run, 'train.csv')):
        time.sleep(0.05)
    holder = int(open(os.path.join(run, '.lock')).read())  # the first's ota.py, paused while the second runs:
    os.kill(holder, signal.SIGSTOP)  # however fast the first would end, the second meets it at work
    try:
        second = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    finally:
        os.kill(holder, signal.SIGCONT)
    first_out, first_err = first.communicate(timeout=600)
    assert first.returncode == 0, first_out + first_err
    assert second.returncode == 0 and f'skip {run} (in use by process' in second.stdout, second.stdout + second.stderr
    assert 'done: 1 started, 0 failed' in second.stdout
    steps = [int(row['step']) for row in csv.DictReader(open(os.path.join(run, 'train.csv')))]
    assert steps == sorted(set(steps)) and steps[-1] == 1500
    evaluated = [int(row['step']) for row in csv.DictReader(open(os.path.join(run, 'eval.csv')))]
    assert evaluated == [500, 1000, 1500]


# ---------------------------------------------------------------------------------------------- the GPU check

STUB_HIQL = """
import os
import re
from typing import NamedTuple
import jax
import jax.numpy as jnp


def get_config():
    return dict(batch_size=1)


class HIQLAgent(NamedTuple):      # a stand-in for OGBench's agent: its interface, one jitted update
    w: jax.Array

    @staticmethod
    def create(seed, observations, actions, config):
        return HIQLAgent(jnp.zeros(actions.shape[-1]))

    @jax.jit
    def update(self, batch):
        return HIQLAgent(self.w + batch['actions'].mean(0)), {}
"""
STUB_DATASETS = """
import os
import re
import numpy as np


class Dataset(dict):
    @classmethod
    def create(cls, **arrays):
        with open(os.environ['STUB_ROWS'], 'a') as f:
            f.write(f"{len(arrays['observations'])} {arrays['observations'].dtype}\\n")
        return cls(arrays)


class HGCDataset:
    def __init__(self, dataset, config):
        self.dataset = dataset

    def sample(self, n):
        rows = np.random.randint(len(self.dataset['observations']), size=n)
        return {k: self.dataset[k][rows] for k in ('observations', 'actions')}
"""


@slow
def test_gpu_check_runs_every_part_at_tiny_sizes_and_its_bundle_commands(pointmaze_dir, tmp_path, monkeypatch):
    import shlex

    from tools import gpu_check

    impls, bundle = os.path.join(tmp_path, 'impls'), os.path.join(tmp_path, 'bundle')
    for path, text in (
        ('agents/hiql.py', STUB_HIQL),
        ('utils/datasets.py', STUB_DATASETS),
        ('agents/__init__.py', ''),
        ('utils/__init__.py', ''),
    ):
        os.makedirs(os.path.dirname(os.path.join(impls, path)), exist_ok=True)
        open(os.path.join(impls, path), 'w').write(text)
    wheels = sorted(
        f'{w.split("==")[0].replace("-", "_").lower()}-{w.split("==")[1]}-py3-none-any.whl' for w in gpu_check.WHEELS
    )
    os.makedirs(os.path.join(bundle, 'whl'))
    for name in wheels:  # already in the bundle: prepare downloads none of them
        open(os.path.join(bundle, 'whl', name), 'w').write('')
    monkeypatch.setenv('PIP_NO_INDEX', '1')  # and a download would fail here, not reach the network
    result = run_tool(
        'gpu_check.py',
        'prepare',
        '--bundle',
        bundle,
        '--dataset_dir',
        pointmaze_dir,
        '--ogbench',
        impls,
        '--visual_episodes',
        '2',
        '--visual_steps',
        '8',
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert sorted(os.listdir(os.path.join(bundle, 'whl'))) == wheels
    assert sorted(os.listdir(os.path.join(bundle, 'data'))) == [
        'pointmaze-medium-navigate-v0.npz',
        'visual-cube-double-play-v0-val.npz',
        'visual-cube-double-play-v0.made.json',
        'visual-cube-double-play-v0.npz',
    ]  # make_dataset's, with its record of what made them
    frames = np.load(os.path.join(bundle, 'data', 'visual-cube-double-play-v0.npz'))['observations']
    assert frames.shape == (16, 64, 64, 3) and frames.dtype == np.uint8
    assert open(os.path.join(bundle, 'impls', 'agents', 'hiql.py')).read() == STUB_HIQL
    lines = result.stdout.strip().splitlines()
    commands = gpu_check.node_commands(bundle, with_ogbench=True)
    assert len(commands) == 2 and lines[-2:] == commands, result.stdout  # the two commands, exactly, at the end
    assert any(line.startswith(f'{bundle}/: ') and 'MiB of wheels' in line for line in lines), result.stdout
    for word in ('$OUT', 'carry', 'timeout_s', 'lent', 'session', 'device call'):
        assert word not in result.stdout.lower() and word not in ' '.join(commands).lower(), word
    install, check = map(shlex.split, commands)
    assert install[:4] == ['python3', '-m', 'pip', 'install'] and '--no-index' in install and '--no-deps' in install
    assert install[install.index('--target') + 1] == '/tmp/site' and install[-1] == f'{bundle}/whl/*.whl'
    assert (
        check[:4] == ['PYTHONPATH=/tmp/site', 'XLA_PYTHON_CLIENT_PREALLOCATE=false', 'python3', 'tools/gpu_check.py']
        and check[4] == 'check'
    )
    options = dict(zip(check[5::2], check[6::2]))
    assert options == {'--data': f'{bundle}/data', '--ogbench': f'{bundle}/impls', '--out': 'gpu_check_out'}
    assert gpu_check.node_commands()[1].endswith('--data .gpu/data --out gpu_check_out')
    assert gpu_check.node_commands()[0].endswith(' .gpu/whl/*.whl')

    # the check, on the bundle's data and impls/ as the second command names them, at tiny sizes
    monkeypatch.setenv('STUB_ROWS', os.path.join(tmp_path, 'rows.txt'))
    out = os.path.join(tmp_path, 'out')
    result = run_tool(
        'gpu_check.py',
        'check',
        '--tiny',
        '--data',
        options['--data'],
        '--out',
        out,
        '--budget',
        '900',  # an upper bound: at --tiny sizes each part takes what it needs, and a busy machine needs more
        '--ogbench',
        options['--ogbench'],
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    figures = json.load(open(os.path.join(out, 'gpu_check.json')))
    seeds = 'ota.py --agent ota --seeds 0,...,1'
    assert list(figures['states']) == ['ota.py --agent hiql', "OGBench's HIQL", 'ota.py --agent ota', seeds]
    host = 'ota.py --agent ota --dataset_on host'
    assert list(figures['pixels']) == ['ota.py --agent ota', host, 'ota.py --agent hiql', "OGBench's HIQL"]
    for part in ('states', 'pixels'):
        for label, r in figures[part].items():
            assert 'error' not in r and r['steps_per_s'] > 0 and r['compile_s'] > 0, (label, r)
    assert figures['pixels']['ota.py --agent ota']['rows'] == 192  # 16 rendered frames, tiled 12 times
    assert figures['pixels'][host]['rows'] == 192 and figures['pixels'][host]['host_chunk_updates'] >= 1
    assert open(os.path.join(tmp_path, 'rows.txt')).read().split('\n')[1] == '192 uint8'  # OGBench's, tiled too
    evaluation = figures['evaluation']
    assert evaluation['episodes'] == 4 and 4 <= evaluation['env_steps'] <= 4 * 20, evaluation
    learning = figures['learning']
    assert learning['exit_code'] == 0 and learning['success'] is not None, learning
    assert [row['step'] for row in learning['train']][-1] == 20
    ratios = {r['ratio']: r['value'] for r in figures['ratios']}
    assert set(ratios) == {
        f"ours ({agent}) / OGBench's HIQL, {data}"
        for agent in ('--agent hiql', 'OTA')
        for data in ('states', 'visual-cube')
    } | {f'{seeds} aggregate / one seed', 'pixels, OTA: --dataset_on host / device'}
    assert ratios["ours (OTA) / OGBench's HIQL, states"] == pytest.approx(
        figures['states']['ota.py --agent ota']['steps_per_s'] / figures['states']["OGBench's HIQL"]['steps_per_s']
    )
    assert ratios['pixels, OTA: --dataset_on host / device'] == pytest.approx(
        figures['pixels'][host]['steps_per_s'] / figures['pixels']['ota.py --agent ota']['steps_per_s']
    )
    report = open(os.path.join(out, 'gpu_check.md')).read()
    assert f'| {host} |' in report and '| pixels, OTA: --dataset_on host / device |' in report
    assert f'| {seeds} |' in report and '## Learning check' in report and 'exit 0' in report


# ---------------------------------------------------------------------------------------------- the mutation check


def test_every_mutant_changes_one_place_of_ota_py_and_its_catcher_is_read_back():
    from tools import mutants

    names = [m.name for m in mutants.MUTANTS]
    assert len(names) == len(set(names)) >= 20
    for mutant in mutants.MUTANTS:
        source = open(os.path.join(HERE, mutant.path)).read()
        mutated = mutants.mutate(source, mutant)  # ValueError unless the text is there exactly once
        assert mutated != source, mutant.name
        compile(mutated, 'ota.py', 'exec')
    folded = 'def f(x):\n    return g(\n        x,\n        2 * x,\n    )\n\n\ndef h(x):\n    return g(x, 2 * x)\n'
    mutated = mutants.mutate(folded, mutants.Mutant('folded', 'f', 'g(x, 2 * x', 'g(x, 3 * x', ''))
    assert mutated == 'def f(x):\n    return g(x, 3 * x,\n    )\n\n\ndef h(x):\n    return g(x, 2 * x)\n'
    with pytest.raises(ValueError, match='occurs 0 times'):
        mutants.mutate(
            open(os.path.join(HERE, 'ota.py')).read(), mutants.Mutant('stale', 'option_target', 'no such text', '', '')
        )
    output = (
        '..F\n=== short test summary info ===\nFAILED test_ota.py::test_value_loss_on_hand_set_heads - '
        'AssertionError: Not equal\n!!! stopping after 1 failures !!!\n1 failed, 12 passed in 9.1s\n'
    )
    assert mutants.first_failure(output) == ('test_value_loss_on_hand_set_heads', 'AssertionError: Not equal')
    assert mutants.first_failure('ERROR test_ota.py::test_x\n') == ('test_x', 'error')
    assert mutants.first_failure('12 passed in 3.0s\n') is None
    assert mutants.first_failure('FAILED test_ota.py::test_v[a-within noise (+1.0 ± 1.0)] - AssertionError: x\n') == (
        'test_v',
        'AssertionError: x',
    )  # parameters with spaces


# ---------------------------------------------------------------------------------------------- the tools' faults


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
def test_a_second_train_expert_into_the_same_out_is_refused_and_writes_nothing(tmp_path):
    out = tmp_path / 'expert'
    command = [sys.executable, os.path.join(HERE, 'tools', 'train_expert.py'), '--out', str(out), '--steps', '100000']
    first = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_lock(first, out / '.lock')
        before = files_and_times(out), os.stat(out).st_mtime_ns
        second = subprocess.run(command, capture_output=True, text=True, timeout=300)
        assert second.returncode == 2 and second.stderr.count('\n') == 1, second.stderr
        assert f'train_expert.py: error: --out {out} is in use by process {first.pid}' in second.stderr, second.stderr
        assert (files_and_times(out), os.stat(out).st_mtime_ns) == before
    finally:
        first.kill()
        first.communicate()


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


def damage_npz(path, how):
    """Cut a .npz file of train_expert.save in half ('truncated'), or change a byte of its settings ('crc')."""
    content = open(path, 'rb').read()
    if how == 'truncated':
        content = content[: len(content) // 2]
    else:
        at = content.index(b'online-ant-xy-v0')
        content = content[:at] + b'online-ant-xy-v1' + content[at + 16 :]
    open(path, 'wb').write(content)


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


def test_the_tools_take_one_seed_and_do_not_point_at_ota_pys_seeds(tmp_path, capsys):
    from tools import make_dataset as tool
    from tools import train_expert as te

    for main, args in (
        (tool.main, ['pointmaze-medium-navigate', '--dataset_dir', str(tmp_path)]),
        (te.main, ['--out', str(tmp_path / 'run')]),
    ):
        with pytest.raises(SystemExit) as stop:
            main([*args, '--seed', '0,1'])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and "'0,1' is not a seed" in err and '--seeds' not in err and err.count('\n') == 1
    assert os.listdir(tmp_path) == []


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


@pytest.mark.parametrize(
    'case, message',
    [
        ('out is a file', 'is a file, not a folder'),
        ('finished expert', 'holds a finished expert.npz (its checkpoint.npz is gone); give --force'),
        ('truncated checkpoint', 'checkpoint.npz is damaged or not a checkpoint of train_expert.py (BadZipFile: '),
        ('crc checkpoint', "(BadZipFile: Bad CRC-32 for file 'settings.npy')"),
        ('resume and force', 'give --resume (go on from the checkpoint) or --force (start again), not both'),
    ],
)
def test_train_expert_refuses_in_one_line_and_overwrites_nothing(tmp_path, capsys, case, message):
    from tools import train_expert as te

    out = tmp_path / 'run'
    args = ['--out', str(out), '--steps', '130', '--seed_steps', '40']
    if case == 'out is a file':
        open(out, 'w').write('notes')
    else:
        os.makedirs(out)
    if case == 'finished expert':
        fresh_expert(out / 'expert.npz')
        for name in ('curve.csv', 'eval.csv'):
            open(out / name, 'w').write('step,return\n100,1.0\n')
    if case.endswith('checkpoint'):
        te.save(str(out / 'checkpoint.npz'), dict(step=np.array(60)), te.Settings(steps=130, seed_steps=40))
        damage_npz(out / 'checkpoint.npz', case.split()[0])
        args.append('--resume')
    if case == 'resume and force':
        args += ['--resume', '--force']

    def contents():
        if os.path.isfile(out):
            return open(out, 'rb').read()
        return {name: open(out / name, 'rb').read() for name in os.listdir(out) if name != '.lock'}

    before = contents()
    with pytest.raises(SystemExit) as stop:
        te.main(args)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and message in err and err.count('\n') == 1, err
    assert contents() == before


def test_train_expert_force_deletes_the_old_run_and_trains_from_the_start(tmp_path, monkeypatch, capsys):
    from tools import train_expert as te

    out = tmp_path / 'run'
    os.makedirs(out)
    for name in ('checkpoint.npz', 'expert.npz', 'curve.csv', 'eval.csv'):
        open(out / name, 'w').write('old')
    calls = []

    def train(settings, folder, resume):
        calls.append((sorted(os.listdir(folder)), resume))
        return fresh_expert(out / 'expert.npz')

    monkeypatch.setattr(te, 'train', train)
    te.main(['--out', str(out), '--steps', '130', '--seed_steps', '40', '--force'])
    assert calls == [(['.lock'], False)]
    assert capsys.readouterr().out.strip().endswith(f'  {out / "expert.npz"}')


@slow
def test_a_stop_in_the_last_expert_episode_exits_as_a_stop_and_resume_finishes_it(tmp_path, monkeypatch, capsys):
    from tools import train_expert as te

    s = sac_settings()
    for name in ('whole', 'stopped'):
        os.makedirs(tmp_path / name)
    whole = te.train(s, str(tmp_path / 'whole'), resume=False)
    evaluate = te.evaluate

    def stopped_at_the_last_evaluation(actor, settings, episodes, seed):
        if seed == 10_000 + settings.steps:  # the evaluation of the last step, in the last episode
            os.kill(os.getpid(), signal.SIGTERM)
        return evaluate(actor, settings, episodes, seed)

    monkeypatch.setattr(te, 'evaluate', stopped_at_the_last_evaluation)
    with pytest.raises(InterruptedError, match='SIGTERM'):
        te.train(s, str(tmp_path / 'stopped'), resume=False)
    monkeypatch.undo()
    assert not (tmp_path / 'stopped' / 'expert.npz').exists()
    resumed = te.train(s, str(tmp_path / 'stopped'), resume=True)
    assert f'going on from step {s.steps}' in capsys.readouterr().out
    for name in ('expert.npz', 'curve.csv', 'eval.csv'):
        assert open(tmp_path / 'whole' / name, 'rb').read() == open(tmp_path / 'stopped' / name, 'rb').read(), name
    assert open(whole, 'rb').read() == open(resumed, 'rb').read()


def test_diagnose_refuses_a_run_of_a_task_without_hparams_in_one_line(tmp_path, capsys):
    os.makedirs(tmp_path / 'run')
    ota.write_json(str(tmp_path / 'run' / 'config.json'), dict(task='cube-double-noisy', agent='ota'))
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
    with pytest.raises(OSError):
        diagnose.diagnose(str(run))
    monkeypatch.setattr(json, 'dump', dump)
    assert json.load(open(run / 'diagnostics.json')) == first


def test_video_refuses_a_goal_that_the_task_does_not_have(tmp_path, capsys):
    from tools import video

    os.makedirs(tmp_path / 'run')
    ota.write_json(str(tmp_path / 'run' / 'config.json'), dict(task='pointmaze-medium-navigate', agent='ota'))
    for goal in (9, 0):
        with pytest.raises(SystemExit) as stop:
            video.main([str(tmp_path / 'run'), '--goals', f'1,{goal}'])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and err.count('\n') == 1, err
        assert f'pointmaze-medium-navigate has no goal {goal}; its evaluation goals are 1 to 5' in err, err
    assert os.listdir(tmp_path / 'run') == ['config.json']


def heading_anchor(heading):
    """The anchor that GitHub gives a Markdown heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r'[^\w\- ]', '', heading.strip().lower()).replace(' ', '-')


def test_every_relative_link_of_the_docs_resolves_to_a_file_and_a_heading_of_the_repository():
    """Every relative link of the README and docs/ names a file of the repository, and its #anchor, if any, a
    heading of that file: a page moved or a heading renamed breaks no reader's path."""
    pages = ['README.md', 'experts/README.md', *sorted(glob.glob(os.path.join(HERE, 'docs', '*.md')))]
    checked = 0
    for page in pages:
        page = os.path.join(HERE, page)
        for link in re.findall(r'\]\(([^)\s]+)\)', open(page).read()):
            if re.match(r'^[a-z]+:', link):
                continue
            path, _, anchor = link.partition('#')
            target = os.path.normpath(os.path.join(os.path.dirname(page), path)) if path else page
            assert os.path.exists(target), f'{os.path.relpath(page, HERE)}: {link} names no file'
            if anchor and target.endswith('.md'):
                headings = re.findall(r'^#+ (.+)$', open(target).read(), flags=re.M)
                assert anchor in map(heading_anchor, headings), (
                    f'{os.path.relpath(page, HERE)}: {link} names no heading'
                )
            checked += 1
    assert checked > 50  # the README and the pages link to each other throughout
