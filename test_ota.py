"""Tests of ota.py: targets by hand, sampler properties, loss pieces, gradients, bad input, and an end-to-end run.

Every dataset here is written by the test in OGBench's file format and read back through ogbench's own loader.
"""

import csv
import glob
import hashlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import types
import urllib.error

import jax
import jax.numpy as jnp
import numpy as np
import ogbench
import pytest

import ota
from conftest import (
    HERE,
    assert_trained_finite,
    close,
    f64,
    linear,
    load,
    make_cfg,
    np_gelu,
    np_mlp,
    np_phi,
    np_sphere,
    resolve,
    run_cli,
    slow,
    write_raw,
)

pytestmark = pytest.mark.filterwarnings('ignore:.*precision lowered by casting to float32')  # gymnasium's, on pixels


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
    one TARGETS entry, is a flag, a run name and the bootstrap that reaches V^h_OTA's loss (its report label:
    tools/test_report.py)."""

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
    with pytest.raises(ota.UserError, match=f'choose {", ".join(ota.TARGETS["hiql"])}'):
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
    total_loss with its own metrics, and names its run, so that it takes no baseline folder (its report label:
    tools/test_report.py); an unknown name is refused in one line. A high actor of HIQL that reads no value (plain
    BC toward phi of s_{t+k}) trains with the one V."""

    def bc_loss(params, target, batch, cfg, *, features):
        actor = params['low_actor']
        rep = jax.lax.stop_gradient(ota.goal_rep(params['value']['phi'], batch['observations'], batch['low_goals']))
        mean = ota.mlp(actor['mlp'], jnp.concatenate([ota.encode(actor, batch['observations']), rep], -1))
        loss = ((mean - batch['actions']) ** 2).sum(-1).mean()
        return loss, dict(low_actor_loss=loss, low_bc_mean=mean.mean())

    monkeypatch.setitem(ota.LOW_ACTOR_LOSSES, 'bc', bc_loss)
    cfg = resolve(ota.parse_args(['--low_actor', 'bc', '--preset', 'cpu']))
    assert cfg.low_actor == 'bc' and resolve({}).low_actor == 'awr'  # the default stays first
    assert ota.run_name(cfg) == 'ota_low-bc_n5_cpu' and ota.run_name(resolve(dict(preset='cpu'))) == 'ota_n5_cpu'
    cfg = ota.dataclasses.replace(cfg, batch_size=500)
    state = ota.init_state(cfg, (4,), 3)
    batch = jax.jit(ota.sample_batch, static_argnums=2)(jax.random.PRNGKey(0), many_trajectories, cfg)
    _, metrics = jax.jit(ota.total_loss, static_argnums=3)(state.params, state.target, batch, cfg)
    expected = jax.jit(bc_loss, static_argnums=3)(state.params, None, batch, cfg, features=batch['observations'])[0]
    close(metrics['low_actor_loss'], expected, rtol=1e-6)
    assert 'low_bc_mean' in metrics and 'low_adv' not in metrics and 'high_adv' in metrics
    awr = jax.jit(ota.total_loss, static_argnums=3)(
        state.params, state.target, batch, ota.dataclasses.replace(cfg, low_actor='awr')
    )[1]
    assert not np.isclose(awr['low_actor_loss'], expected, rtol=1e-3)  # the flag changed the loss
    with pytest.raises(SystemExit):
        ota.parse_args(['--help'])
    assert f'registered: {", ".join(ota.LOW_ACTOR_LOSSES)}' in ' '.join(capsys.readouterr().out.split())
    assert list(ota.LOW_ACTOR_LOSSES)[-1] == 'bc'
    with pytest.raises(ota.UserError, match=f"unknown --high_actor 'bc': choose {', '.join(ota.HIGH_ACTOR_LOSSES)}"):
        resolve(dict(high_actor='bc'))

    def high_bc_loss(params, target, batch, cfg, *, features):
        loss = -ota.high_log_prob(params, batch).mean()
        return loss, dict(high_actor_loss=loss)

    monkeypatch.setitem(ota.HIGH_ACTOR_LOSSES, 'bc', high_bc_loss)
    hiql = ota.dataclasses.replace(resolve(dict(agent='hiql', high_actor='bc')), batch_size=500)
    state = ota.init_state(hiql, (4,), 3)
    assert set(state.params) == {'value', 'low_actor', 'high_actor'} and ota.run_name(hiql) == 'hiql_high-bc_n1'
    batch = jax.jit(ota.sample_batch, static_argnums=2)(jax.random.PRNGKey(0), many_trajectories, hiql)
    _, metrics = jax.jit(ota.total_loss, static_argnums=3)(state.params, state.target, batch, hiql)
    close(metrics['high_actor_loss'], high_bc_loss(state.params, None, batch, hiql, features=None)[0], rtol=1e-6)


def test_an_awr_variant_reuses_the_advantage_and_the_loss_without_copying(many_trajectories, monkeypatch):
    """The README's AWR variant, advantage clipping in the low actor, in three lines of its own: low_advantage,
    low_log_prob and awr_loss as they are, the clipped advantage between them. A clip that no advantage reaches gives
    the AWR loss itself; a clip at a tenth of the largest advantage bounds every weight by exp(beta * clip)."""
    clip = {}

    def clipped_low_actor_loss(params, target, batch, cfg, *, features):
        adv, rep = ota.low_advantage(params, batch, features=features)
        loss, weight = ota.awr_loss(
            jnp.clip(adv, -clip['at'], clip['at']), cfg.beta_l, ota.low_log_prob(params, batch, rep, cfg)
        )
        return loss, dict(
            low_actor_loss=loss, low_adv=adv.mean(), low_weight=weight.mean(), low_weight_max=weight.max()
        )

    monkeypatch.setitem(ota.LOW_ACTOR_LOSSES, 'clipped', clipped_low_actor_loss)
    cfg = make_cfg(batch_size=500, low_actor='clipped')
    state = ota.init_state(cfg, (4,), 3)
    batch = jax.jit(ota.sample_batch, static_argnums=2)(jax.random.PRNGKey(0), many_trajectories, cfg)
    largest = float(jnp.abs(ota.low_advantage(state.params, batch, features=batch['observations'])[0]).max())
    cfg = ota.dataclasses.replace(cfg, beta_l=5 / largest)
    awr = ota.low_actor_loss(state.params, None, batch, cfg, features=batch['observations'])
    clip['at'] = 2 * largest
    wide = clipped_low_actor_loss(state.params, None, batch, cfg, features=batch['observations'])
    close(wide[0], awr[0], rtol=1e-6)
    clip['at'] = largest / 10
    clipped = jax.jit(ota.total_loss, static_argnums=3)(state.params, state.target, batch, cfg)[1]
    assert float(clipped['low_weight_max']) <= math.exp(0.5) * (1 + 1e-6) < 50 < float(wide[1]['low_weight_max'])
    close(clipped['low_adv'], awr[1]['low_adv'], rtol=1e-6)


def ddpgbc_critic(key, cfg, obs_shape, action_dim):
    """DDPG+BC's critic, two heads Q_i([s; a; g]) -> 1 (states), as the value's heads are stacked: with 'heads', it
    gets a Polyak target (target_part)."""
    heads = [
        ota.mlp_init(k, (2 * obs_shape[-1] + action_dim, *cfg.hidden, 1), layer_norm=True)
        for k in jax.random.split(key)
    ]
    return {'heads': jax.tree.map(lambda *h: jnp.stack(h), *heads)}


def ddpgbc_loss(params, target, batch, cfg, *, features):
    """DDPG+BC (OGBench's GCIQL form): the critic's TD loss mean_i (Q_i(s, a, g) - y)^2 on the value goals g with V's
    one-step rewards and bootstraps, y = r + b * min_i Q̄_i(s', pi(s', g), g); and the actor's
    -Q(s, pi(s, w), w) / mean|Q| + alpha ||pi(s, w) - a||^2 toward the low goal w, the critic held fixed there."""
    s, a = batch['observations'], batch['actions']
    phi = params['value']['phi']
    actor = params['low_actor']

    def policy(s, goal):
        rep = jax.lax.stop_gradient(ota.goal_rep(phi, s, goal))
        return jnp.clip(ota.mlp(actor['mlp'], jnp.concatenate([ota.encode(actor, s), rep], -1)), -1, 1)

    def q(critic, s, action, goal):
        return jax.vmap(ota.mlp, in_axes=(0, None))(critic['heads'], jnp.concatenate([s, action, goal], -1))[..., 0]

    g, s_next = batch['value_goals'], batch['value_next_observations']
    y = batch['value_rewards'] + batch['value_bootstraps'] * q(target['low_critic'], s_next, policy(s_next, g), g).min(
        0
    )
    critic_loss = ((q(params['low_critic'], s, a, g) - jax.lax.stop_gradient(y)) ** 2).mean(-1).sum()
    w = batch['low_goals']
    action = policy(s, w)
    q_pi = q(jax.lax.stop_gradient(params['low_critic']), s, action, w).min(0)
    bc = ((action - a) ** 2).sum(-1).mean()
    actor_loss = -(q_pi / jax.lax.stop_gradient(jnp.abs(q_pi).mean())).mean() + cfg.alpha * bc
    return critic_loss + actor_loss, dict(low_actor_loss=actor_loss, low_critic_loss=critic_loss, low_bc=bc)


@ota.dataclasses.dataclass(frozen=True)
class ConfigWithAlpha(ota.Config):
    """Config with DDPG+BC's one hyperparameter, as a copy of ota.py would add it: one field."""

    alpha: float = ota.flag(2.5, "DDPG+BC's BC weight", names_run=True)


def test_a_ddpgbc_low_actor_is_a_function_an_entry_a_critic_and_a_config_field(
    many_trajectories, monkeypatch, capsys, tmp_path
):
    """DDPG+BC as a low actor, the worked example of a loss that brings a network, edited in as a copy of ota.py
    would edit it: one function and one LOW_ACTOR_LOSSES entry, its critic where init_params builds the others
    (with a Polyak target that its TD target reads, as every network with heads), and its --alpha as one Config
    field, a flag that names the run where it is not the default and that a resume keeps. Nothing else changes."""
    monkeypatch.setitem(ota.LOW_ACTOR_LOSSES, 'ddpgbc', ddpgbc_loss)
    monkeypatch.setattr(ota, 'Config', ConfigWithAlpha)
    init_params = ota.init_params

    def init_params_with_critic(key, cfg, obs_shape, action_dim):
        params = init_params(key, cfg, obs_shape, action_dim)
        if cfg.low_actor == 'ddpgbc':
            params['low_critic'] = ddpgbc_critic(jax.random.fold_in(key, 1), cfg, obs_shape, action_dim)
        return params

    monkeypatch.setattr(ota, 'init_params', init_params_with_critic)
    with pytest.raises(SystemExit):
        ota.parse_args(['--help'])
    assert "--alpha ALPHA DDPG+BC's BC weight (default: 2.5)" in ' '.join(capsys.readouterr().out.split())
    cfg = resolve(ota.parse_args(['--low_actor', 'ddpgbc', '--alpha', '2', '--preset', 'cpu']))
    assert cfg.alpha == 2.0 and ota.run_name(cfg) == 'ota_low-ddpgbc_alpha2.0_n5_cpu'
    assert ota.run_name(resolve(dict(low_actor='ddpgbc', preset='cpu'))) == 'ota_low-ddpgbc_n5_cpu'
    folder = str(tmp_path / 'run')
    cfg = ota.dataclasses.replace(cfg, out=folder)
    os.makedirs(folder)
    ota.write_json(os.path.join(folder, 'config.json'), dict(ota.dataclasses.asdict(cfg), code=ota.code_version()))
    recorded = ota.read_recorded(folder)
    assert recorded == cfg and hash(recorded)
    hparams = ota.load_hparams()
    flags = dict(low_actor='ddpgbc', preset='cpu', out=folder)
    for given in ({}, dict(alpha=2.0)):
        assert ota.settings(dict(flags, **given), hparams, True, recorded=ota.read_recorded)[0].alpha == 2.0
    with pytest.raises(ota.UserError, match=r'--resume: .* was run with other settings: --alpha 3.0 \(recorded: 2.0\)'):
        ota.settings(dict(flags, alpha=3.0), hparams, True, recorded=ota.read_recorded)

    cfg = ota.dataclasses.replace(cfg, batch_size=500, hidden=(16, 16))
    state = ota.init_state(cfg, (4,), 3)
    assert set(state.params['low_critic']) == {'heads'} and set(state.target) == {'value', 'option_value', 'low_critic'}
    for a, b in zip(jax.tree.leaves(state.params['low_critic']), jax.tree.leaves(state.target['low_critic'])):
        np.testing.assert_array_equal(a, b)
    batch = jax.jit(ota.sample_batch, static_argnums=2)(jax.random.PRNGKey(0), many_trajectories, cfg)
    loss = jax.jit(ota.total_loss, static_argnums=3)
    metrics = loss(state.params, state.target, batch, cfg)[1]
    alpha_5 = loss(state.params, state.target, batch, ota.dataclasses.replace(cfg, alpha=5.0))
    close(alpha_5[1]['low_actor_loss'] - metrics['low_actor_loss'], 3.0 * metrics['low_bc'], rtol=1e-4)  # alpha read
    other_target = dict(state.target, low_critic=jax.tree.map(lambda x: x + 0.1, state.target['low_critic']))
    assert not np.isclose(
        loss(state.params, other_target, batch, cfg)[1]['low_critic_loss'], metrics['low_critic_loss']
    )
    close(
        metrics['low_critic_loss'],
        ddpgbc_loss(state.params, state.target, batch, cfg, features=None)[1]['low_critic_loss'],
    )
    after, _ = jax.jit(ota.update, static_argnums=2)(state, many_trajectories, cfg)
    polyak = jax.tree.map(
        lambda p, t: cfg.tau * p + (1 - cfg.tau) * t, state.params['low_critic'], state.target['low_critic']
    )
    for a, b in zip(jax.tree.leaves(after.target['low_critic']), jax.tree.leaves(polyak)):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    moved = [
        np.abs(a - b).max()
        for a, b in zip(*map(jax.tree.leaves, (after.params['low_critic'], state.params['low_critic'])))
    ]
    assert min(moved) > 0  # the one Adam trains the critic


def test_the_method_above_the_fence_calls_nothing_below_it_but_in_the_run_loop():
    """ota.py's shape: the method stands above the 'TRY NOT TO MODIFY' fence (Config first, the networks within about
    200 lines of the top, the losses, the sampler with the compact rule that shapes every sampled row, the update,
    the evaluation) and uses no name defined below it; train, the run loop, is where the method and the machinery
    meet. How a run is run stands below: the settings' resolution from flags and hparams.json, run names, resume,
    the chunk sizing, the file reading."""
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
    how_a_run_is_run = {'main', 'parse_args', 'chunk_steps', 'announce', 'load_dataset', 'read_config', 'Runs'}
    how_a_run_is_run |= {'settings', 'chosen', 'resumed_settings', 'run_name', 'variant', 'CHECKS', 'UserError'}
    assert how_a_run_is_run <= below
    the_method = {'Config', 'PRESETS', 'values_trained', 'TARGETS', 'LOW_ACTOR_LOSSES', 'HIGH_ACTOR_LOSSES'}
    the_method |= {'compact', 'device_dataset', 'observation_dtype', 'sample_rows', 'total_loss', 'update'}
    assert the_method | {'train_chunk', 'train'} <= {name for node in above for name in defined(node)}
    crossings = {
        name: sorted({n.id for n in ast.walk(node) if isinstance(n, ast.Name)} & below)
        for node in above
        for name in defined(node)
    }
    assert {name: used for name, used in crossings.items() if used and name != 'train'} == {}
    assert crossings['train'], 'the run loop calls the machinery'
    assert [name for node in body for name in defined(node)].index('Config') < 10
    first_network = next(node.lineno for node in body if defined(node) == ['dense_init'])
    assert first_network < 200 and 'Networks' in ''.join(source.splitlines()[first_network - 6 : first_network])


@slow
def test_the_machinery_below_the_fence_changes_no_number_of_train_csv(pointmaze_dir, tmp_path, monkeypatch, capsys):
    """What stands below the fence changes no number: a run whose chunks of updates are sized otherwise (one update
    a chunk, or as many as the next row allows), and whose start-up lines and progress bar print nothing, writes the
    train.csv of the run that the machinery left as it is, byte for byte."""
    flags = ['--dataset_dir', pointmaze_dir, '--steps', '30', '--batch_size', '16', '--hidden', '16,16']
    flags += ['--log_every', '10', '--eval_episodes', '0']

    def train_csv(name):
        out = os.path.join(tmp_path, name)
        ota.main([*flags, '--out', out])
        return open(os.path.join(out, 'train.csv'), 'rb').read()

    plain = train_csv('plain')
    with monkeypatch.context() as patch:
        patch.setattr(ota, 'chunk_steps', lambda step, cfg, chunks, most=None: 1)
        patch.setattr(ota, 'announce', lambda *args: None)
        one_update_a_chunk = train_csv('one-update-a-chunk')
    with monkeypatch.context() as patch:
        patch.setattr(ota, 'CHUNK_SECONDS', 10**9)
        patch.setattr(ota, 'progress_bar', lambda total, initial, unit='step', line=None: ota.tqdm(disable=True))
        longest_chunks = train_csv('longest-chunks')
    assert plain.count(b'\n') == 1 + 4  # the header, step 1 (an early row), then 10, 20 and 30 on the log grid
    assert one_update_a_chunk == plain and longest_chunks == plain
    capsys.readouterr()


# ---------------------------------------------------------------------------------------------- sampler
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


def test_awr_loss_weights_by_the_advantage_clipped_at_100_and_without_its_gradient():
    """eqs. 4 and 5's AWR term: -mean(min(exp(beta A), 100) log pi), by hand; the advantage gets no gradient."""
    adv = jnp.array([-1.0, 0.1, 2.0, 10.0])
    log_prob = jnp.array([-1.0, -2.0, -3.0, -4.0])
    loss, weights = ota.awr_loss(adv, 3.0, log_prob)
    expected = [math.exp(-3), math.exp(0.3), 100.0, 100.0]
    np.testing.assert_allclose(weights, expected, rtol=1e-6)
    close(loss, -np.mean(np.multiply(expected, log_prob)), rtol=1e-6)
    np.testing.assert_array_equal(jax.grad(lambda a: ota.awr_loss(a, 3.0, log_prob)[0])(adv), 0.0)
    close(jax.grad(lambda lp: ota.awr_loss(adv, 3.0, lp)[0])(log_prob), -np.array(expected) / 4, rtol=1e-6)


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


def hand_value(rng, obs_dim, rep_dim=3):
    return {'phi': {'mlp': linear(rng, 2 * obs_dim, rep_dim)}, 'heads': linear(rng, obs_dim + rep_dim, 1, heads=2)}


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
    loss, metrics = jax.jit(ota.low_actor_loss, static_argnums=3)(params, None, batch, cfg, features=s)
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
        loss, metrics = jax.jit(ota.high_actor_loss, static_argnums=3)(
            params, None, batch, make_cfg(agent=agent, beta_l=3.0, beta_h=1.0), features=s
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
    low = jax.jit(jax.grad(lambda p: ota.low_actor_loss(p, None, batch, cfg, features=s)[0]))(state.params)
    high = jax.jit(jax.grad(lambda p: ota.high_actor_loss(p, None, batch, cfg, features=s)[0]))(state.params)
    assert all(nonzero(low['low_actor'])) and all(nonzero(high['high_actor']))
    for name in ('value', 'option_value', 'high_actor'):
        assert not any(nonzero(low[name])), name  # phi gets nothing from the low actor for states
    for name in ('value', 'option_value', 'low_actor'):
        assert not any(nonzero(high[name])), name
    low_pixels = jax.jit(
        jax.grad(
            lambda p: ota.low_actor_loss(
                p, None, batch, ota.dataclasses.replace(cfg, low_actor_rep_grad=True), features=s
            )[0]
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
    read = ota.read_recorded  # what ota.py's command line passes: the run folder's config.json
    resumed = ota.settings(dict(out=out), hparams, resume=True, recorded=read)[0]
    assert resumed == recorded  # every recorded setting, dataset_dir included
    moved = ota.settings(dict(out=out, dataset_dir='/moved', eval_workers=3), hparams, resume=True, recorded=read)[0]
    assert (moved.dataset_dir, moved.eval_workers, moved.batch_size) == ('/moved', 3, 64)
    with pytest.raises(ota.UserError, match=r'--batch_size 32 \(recorded: 64\)'):
        ota.settings(dict(out=out, batch_size=32), hparams, resume=True, recorded=read)
    with pytest.raises(ota.UserError, match='pass --resume'):
        ota.settings(dict(out=out), hparams, recorded=read)
    assert ota.settings(dict(out=out), hparams)[0].batch_size != 64  # no recorded: the folder is not read


@slow
def test_list_tasks_gives_the_run_folder_names_that_ota_py_uses():
    listed = run_cli('--list_tasks', '--agent', 'hiql', '--preset', 'cpu')
    assert listed.returncode == 0, listed.stderr
    names = {line.split()[0]: line.split()[1] for line in listed.stdout.splitlines()}
    assert len(names) == 27 and names['pointmaze-medium-navigate'] == 'hiql_n1_cpu'
    files = {line.split()[0]: line.split(' ', 2)[2] for line in listed.stdout.splitlines()}
    default = os.path.expanduser(ota.Config.dataset_dir)
    assert files['antmaze-large-navigate'] == os.path.join(default, 'antmaze-large-navigate-v0.npz')
    elsewhere = run_cli('--list_tasks', '--dataset_dir', '/data/o g').stdout.splitlines()[0].split(' ', 2)[2]
    assert elsewhere == f'/data/o g/{list(ota.load_hparams())[0]}-v0.npz'  # a space kept: the rest of the line
    cfg = resolve(dict(task='humanoidmaze-giant-stitch', agent='hiql', preset='cpu'))
    assert cfg.out == os.path.join('runs', 'humanoidmaze-giant-stitch', names['humanoidmaze-giant-stitch'] + '_seed0')
    ablation = resolve(dict(agent='hiql', value_target='nstep', n=15))
    assert ablation.out.endswith('hiql_nstep_n15_seed0')
    unified = run_cli('--list_tasks', '--preset', 'unified').stdout.splitlines()
    assert len(unified) == 14 and any(line.startswith('antmaze-large-explore ota_n10_unified ') for line in unified)
    command = f'{sys.executable} {os.path.join(HERE, "ota.py")} --list_tasks | true'  # a reader that has left
    cut = subprocess.run(['bash', '-c', f'{command}; echo "${{PIPESTATUS[0]}}"'], capture_output=True, text=True)
    assert cut.stderr == '' and cut.stdout == f'{128 + signal.SIGPIPE}\n'  # no BrokenPipeError's traceback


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
        (['--value_target', 'dbl'], f"unknown --value_target 'dbl': choose {', '.join(ota.TARGETS['ota'])}"),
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


NO_NETWORK = dict(https_proxy='http://127.0.0.1:9', http_proxy='http://127.0.0.1:9')  # a proxy that refuses


@slow
def test_two_processes_never_download_one_dataset_at_once(tmp_path, pointmaze_dir):
    """ota.py --download waits while another process downloads the same dataset (holds its lock), then finds the
    files that the other one put there and downloads nothing: a download here would fail (NO_NETWORK)."""
    import fcntl

    folder = os.path.join(tmp_path, 'data')
    os.makedirs(folder)
    name = 'pointmaze-medium-navigate-v0'
    command = [sys.executable, os.path.join(HERE, 'ota.py'), '--task', name[:-3], '--download', '--dataset_dir', folder]
    with open(os.path.join(folder, f'.{name}.download.lock'), 'a+') as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        waiting = subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ, **NO_NETWORK)
        )
        assert waiting.stderr.readline() == f'waiting for another process to download {name} into {folder}\n'
        for split in ('', '-val'):  # the other process's download, done
            shutil.copy(os.path.join(pointmaze_dir, f'{name}{split}.npz'), folder)
    said, err = waiting.communicate(timeout=120)
    assert waiting.returncode == 0 and err == '', err
    assert said == f'{name[:-3]}: {folder}/{name}.npz, {folder}/{name}-val.npz\n'
    assert sorted(os.listdir(folder)) == [f'{name}-val.npz', f'{name}.npz']  # its lock gone with the need of it
    again = subprocess.run(command, capture_output=True, text=True, env=dict(os.environ, **NO_NETWORK), timeout=120)
    assert again.returncode == 0 and again.stdout == said and again.stderr == ''  # there: no lock waited for


def test_a_gpu_given_that_jax_does_not_see_is_refused_unless_the_cpu_is_allowed(monkeypatch, tmp_path):
    """A process given a GPU (CUDA_VISIBLE_DEVICES, or Slurm's variables) whose JAX finds only the CPU is refused in
    one line before anything is written; --allow_cpu or JAX_PLATFORMS=cpu let it train there."""
    if jax.default_backend() != 'cpu':
        pytest.skip('JAX sees a GPU here')
    for name in ota.GPU_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.delenv('JAX_PLATFORMS', raising=False)
    assert ota.gpus_given() is None
    for name, value, given in (
        ('CUDA_VISIBLE_DEVICES', '', None),
        ('CUDA_VISIBLE_DEVICES', '-1', None),
        ('SLURM_GPUS_ON_NODE', '0', None),
        ('SLURM_GPUS_ON_NODE', '2', 'SLURM_GPUS_ON_NODE=2'),
        ('SLURM_JOB_GPUS', '3', 'SLURM_JOB_GPUS=3'),
        ('CUDA_VISIBLE_DEVICES', '0,1', 'CUDA_VISIBLE_DEVICES=0,1'),
    ):
        monkeypatch.setenv(name, value)
        assert ota.gpus_given() == given, (name, value)
    with pytest.raises(
        ota.UserError, match=r'given a GPU \(CUDA_VISIBLE_DEVICES=0,1\), but JAX sees none .*--allow_cpu'
    ):
        ota.check_gpu_used(allow_cpu=False)
    ota.check_gpu_used(allow_cpu=True)
    monkeypatch.setenv('JAX_PLATFORMS', 'cpu')
    ota.check_gpu_used(allow_cpu=False)
    out = os.path.join(tmp_path, 'run')
    env = dict(os.environ, CUDA_VISIBLE_DEVICES='0')
    env.pop('JAX_PLATFORMS')
    refused = subprocess.run(
        [sys.executable, os.path.join(HERE, 'ota.py'), '--out', out],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert refused.returncode == 2 and len(refused.stderr.splitlines()) == 1, refused.stderr
    assert refused.stderr.startswith('ota.py: error: this process was given a GPU (CUDA_VISIBLE_DEVICES=0)')
    assert not os.path.exists(out)


def wandb_records(path):
    """The protobuf Records of an offline W&B run's .wandb file: after a 7-byte header (':W&B', a magic number and a
    version), LevelDB log blocks of 32 KiB, each record a 7-byte header (CRC-32, length, type: 1 whole, 2 first, 3
    middle, 4 last piece) and its bytes; a block's tail of under 7 bytes is padding."""
    import struct

    from wandb.proto import wandb_internal_pb2

    data = open(path, 'rb').read()
    assert data[:4] == b':W&B'
    position, pieces, records = 7, b'', []
    while position + 7 <= len(data):
        if 32768 - position % 32768 < 7:
            position += 32768 - position % 32768
            continue
        _, length, kind = struct.unpack('<IHB', data[position : position + 7])
        piece = data[position + 7 : position + 7 + length]
        position += 7 + length
        pieces = piece if kind in (1, 2) else pieces + piece
        if kind in (1, 4):
            records.append(wandb_internal_pb2.Record.FromString(pieces))
    return records


@slow
def test_wandb_offline_logs_every_row_and_the_summary_and_a_resumed_run_keeps_its_id(tmp_path, pointmaze_dir):
    """--wandb in offline mode: the W&B run holds config.json, every row of train.csv and eval.csv at its step, and
    summary.json; a resumed run (a finished one trained longer) continues the same W&B run, named as its folder and
    grouped by task and variant. Without the package, or --wandb_group alone: one line."""
    out = os.path.join(tmp_path, 'runs', 'pointmaze-medium-navigate', 'ota_n5_seed0')
    flags = ['--dataset_dir', pointmaze_dir, '--out', out, '--batch_size', '16', '--hidden', '16', '--log_every', '10']
    flags += ['--eval_every', '20', '--eval_episodes', '1', '--max_episode_steps', '5', '--eval_workers', '1']
    flags += ['--wandb', 'ota-test', '--wandb_mode', 'offline']
    for steps in ('20', '40'):
        result = run_cli(*flags, '--steps', steps, '--resume')
        assert result.returncode == 0 and 'wandb:' not in result.stdout + result.stderr, result.stdout + result.stderr
        said = next(line for line in result.stdout.splitlines() if line.startswith('W&B: '))
        assert said.startswith('W&B: pointmaze-medium-navigate/ota_n5_seed0 logged offline; `wandb sync ')
        assert os.path.isdir(said.split('`wandb sync ')[1].split('`')[0])  # what to upload
    sittings = [
        wandb_records(path) for path in sorted(glob.glob(os.path.join(out, 'wandb', 'offline-run-*', '*.wandb')))
    ]
    assert len(sittings) == 2
    runs = [r.run for records in sittings for r in records if r.WhichOneof('record_type') == 'run']
    assert {run.run_id for run in runs} == {json.load(open(os.path.join(out, 'wandb.json')))['id']}
    assert {(run.display_name, run.run_group) for run in runs} == {
        ('pointmaze-medium-navigate/ota_n5_seed0', 'pointmaze-medium-navigate/ota_n5')
    }
    config = {item.key: json.loads(item.value_json) for item in runs[-1].config.update}
    assert config['task'] == 'pointmaze-medium-navigate' and config['steps'] == 40 and config['hidden'] == [16]
    logged = {}  # step -> {key: value}
    for records in sittings:
        for r in (r for r in records if r.WhichOneof('record_type') == 'history'):
            items = {item.key or '/'.join(item.nested_key): json.loads(item.value_json) for item in r.history.item}
            logged.setdefault(r.history.step.num, {}).update(items)
    train_rows = list(csv.DictReader(open(os.path.join(out, 'train.csv'))))
    assert sorted(logged) == [int(row['step']) for row in train_rows] == [1, 10, 20, 30, 40]
    for row in train_rows:
        assert {k: logged[int(row['step'])][f'train/{k}'] for k in row if k != 'step'} == {
            k: float(v) for k, v in row.items() if k != 'step'
        }
    for row in csv.DictReader(open(os.path.join(out, 'eval.csv'))):
        assert {k: logged[int(row['step'])][f'eval/{k}'] for k in row if k != 'step'} == {
            k: float(v) for k, v in row.items() if k != 'step'
        }
    summary = {}
    for r in (r for r in sittings[-1] if r.WhichOneof('record_type') == 'summary'):
        summary.update({item.key: json.loads(item.value_json) for item in r.summary.update if item.key})
    assert {k: summary[k] for k in ('status', 'steps', 'success')} == {
        k: json.load(open(os.path.join(out, 'summary.json')))[k] for k in ('status', 'steps', 'success')
    } and summary['status'] == 'finished'
    hidden = os.path.join(tmp_path, 'no-wandb', 'wandb')
    os.makedirs(hidden)
    with open(os.path.join(hidden, '__init__.py'), 'w') as f:
        f.write("raise ImportError('no wandb here')\n")
    env = dict(os.environ, PYTHONPATH=os.path.dirname(hidden))
    for extra, message in (
        (['--wandb', 'p'], '--wandb needs the wandb package (pip install wandb)'),
        (['--wandb_group', 'g'], '--wandb_group goes with --wandb PROJECT'),
    ):
        command = [sys.executable, os.path.join(HERE, 'ota.py'), '--out', os.path.join(tmp_path, 'other'), *extra]
        refused = subprocess.run(command, capture_output=True, text=True, env=env, timeout=120)
        assert refused.returncode == 2 and refused.stderr == f'ota.py: error: {message}\n', refused.stderr
    assert not os.path.exists(os.path.join(tmp_path, 'other'))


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
@slow
@pytest.mark.parametrize('agent', ['ota', 'hiql'])
def test_end_to_end_on_the_real_environment(tiny_runs, tmp_path, agent):
    """A tiny run of each agent, trained by ota.py's command line on the real environment: its files, its rows of
    train.csv and eval.csv, its summary and final line, its recorded settings and its checkpoint."""
    out = os.path.join(tmp_path, 'run')
    stdout = tiny_runs(agent, out)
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
    done = rf'^done: \S+: success {summary["success"]:.3f} \(mean of evaluations at \[200, 300\]\)$'
    assert re.search(done, stdout, re.M), stdout[-500:]  # rounded, as every printed success
    assert summary['wall_s'] > 0 and summary['steps_per_s'] > 0
    recorded = json.load(open(os.path.join(out, 'config.json')))
    assert recorded.pop('code')['ota_sha256'] == summary['code']['ota_sha256']  # the rest is the Config
    cfg = ota.Config(**{k: tuple(v) if isinstance(v, list) else v for k, v in recorded.items()})
    state = ota.load_checkpoint(os.path.join(out, 'checkpoint.npz'), (ota.init_state(cfg, (2,), 2),), cfg)[0]
    assert int(state.step) == 300 and all(np.isfinite(x).all() for x in jax.tree.leaves(state.params))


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


def test_the_progress_line_shows_the_loss_since_the_last_line_and_an_eta_with_the_evaluations_left():
    """ProgressLine's text: the mean total_loss (over seeds) of the steps since the line was last shown, across a row
    of train.csv that zeroed the sums; the ETA of the steps left at this sitting's speed plus the evaluations left
    at their measured time (or their count before one is timed); after a resume, the last row's loss at once."""
    runs = types.SimpleNamespace(last_loss=None, last_evaluated=0, eval_seconds=[])
    cfg, chunks = make_cfg(steps=100, eval_every=50, eval_episodes=2), []
    line = ota.ProgressLine(cfg, runs, 0, dict(total_loss=jnp.zeros(2)), chunks)
    assert line.text() == 'ETA ?'  # nothing trained, no loss yet
    chunks.append((10, 1.0))
    first = dict(total_loss=jnp.array([10.0, 30.0]))  # steps 1 to 10: 1 and 3 a step
    line.trained(10, first, first)
    assert line.text() == 'ETA 00:09 + 2 evaluations, loss=2.000'
    chunks.append((10, 1.0))
    line.trained(20, dict(total_loss=jnp.array([30.0, 70.0])), dict(total_loss=jnp.zeros(2)))  # a row zeroed them
    chunks.append((10, 1.0))
    line.trained(30, *[dict(total_loss=jnp.array([5.0, 15.0]))] * 2)
    runs.eval_seconds.append(4.0)
    assert line.text() == 'ETA 00:15, loss=2.000'  # (20 + 5 + 40 + 15) / 2 over 20 steps; 7 s + 2 x 4 s
    assert line.text() == 'ETA 00:15, loss=2.000'  # no step since: the same
    runs.last_evaluated, runs.eval_seconds[:] = 50, [4.0, 6.0]
    line.trained(60, *[dict(total_loss=jnp.array([35.0, 45.0]))] * 2)
    assert line.text() == 'ETA 00:09, loss=1.000'  # 4 s of steps and the evaluation at step 100
    resumed = ota.ProgressLine(cfg, types.SimpleNamespace(**dict(vars(runs), last_loss=16.2)), 60, first, [])
    assert resumed.text() == 'ETA ?, loss=16.200'
    assert ota.evaluations_left(100, 50, cfg) == 1 and ota.evaluations_left(100, 100, cfg) == 0
    assert ota.evaluations_left(45, 0, make_cfg(steps=120, eval_every=50, eval_episodes=1)) == 3  # 50, 100, 120


@slow
def test_every_progress_line_of_a_log_shows_the_loss_of_the_steps_since_the_one_before(
    pointmaze_dir, tmp_path, monkeypatch, capsys
):
    """A run at --preset cpu with a line at every chunk: the loss changes from line to line between rows of
    train.csv, and a resumed run shows the last row's loss on its first line."""
    monkeypatch.setattr(ota, 'LINE_SECONDS', 0)
    monkeypatch.setattr(ota, 'CHUNK_SECONDS', 0.01)
    out = str(tmp_path / 'run')
    flags = ['--preset', 'cpu', '--dataset_dir', pointmaze_dir, '--out', out, '--eval_episodes', '0']
    ota.main([*flags, '--steps', '60', '--log_every', '30'])
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith('step ')]
    between = [line for line in lines if 30 < int(line.split()[1].split('/')[0]) < 60]
    losses = [line.split('loss=')[1] for line in between]
    assert len(losses) >= 3 and all(a != b for a, b in zip(losses, losses[1:])), lines
    last_row = float(ota.read_log(os.path.join(out, 'train.csv'))[-1]['total_loss'])
    ota.main([*flags, '--steps', '70', '--resume'])
    first = next(line for line in capsys.readouterr().out.splitlines() if line.startswith('step '))
    assert first == f'step 60/70 (86%), ?step/s, ETA ?, loss={last_row:.3f}', first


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


def test_a_second_signal_says_what_it_keeps(tmp_path, monkeypatch, capsys):
    """A second Ctrl-C exits at once and says what is true: before any checkpoint (the update compiling), that
    nothing trained is kept; with every seed's checkpoint, that the last one is whole; with some, which are missing."""
    monkeypatch.setattr(ota.os, '_exit', lambda code: (_ for _ in ()).throw(SystemExit(code)))
    paths = [str(tmp_path / f'seed{i}' / 'checkpoint.npz') for i in range(2)]
    for made, said in (
        ([], 'no checkpoint was written yet, so nothing trained is kept (--resume starts the run again)'),
        (paths[:1], '1 of the 2 seeds have no checkpoint yet: resume each seed alone'),
        (paths, 'the last checkpoint is whole (continue with --resume)'),
    ):
        for path in made:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            open(path, 'wb').close()
        stop = ota.StopSignals(paths)
        stop.handle(signal.SIGINT, None)
        with pytest.raises(SystemExit) as exited:
            stop.handle(signal.SIGINT, None)
        assert exited.value.code == 130
        assert capsys.readouterr().err.splitlines()[-1] == f'SIGINT again: exiting now; {said}'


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
    files = {name: open(os.path.join(out, name), 'rb').read() for name in os.listdir(out)}
    ota.main(['--out', out, '--resume'])  # a diverged run is left as it is
    assert 'is diverged (step 250' in capsys.readouterr().out
    assert files == {name: open(os.path.join(out, name), 'rb').read() for name in os.listdir(out)}


def test_a_resume_needs_the_log_rows_that_its_checkpoint_follows(tmp_path):
    """rows_followed by hand (the row that starts the checkpoint's window of sums, and the last evaluation before
    it), and check_log: a train.csv without that row (its last line cut, or emptied) is refused in one line naming
    it; with it, or with no checkpoint, it passes."""
    cfg = make_cfg(steps=100, log_every=10, eval_every=50, eval_episodes=1)
    assert ota.rows_followed(30, cfg) == {'train.csv': 30, 'eval.csv': None}
    assert ota.rows_followed(35, cfg) == {'train.csv': 30, 'eval.csv': None}  # a stop off the grid
    assert ota.rows_followed(60, cfg) == {'train.csv': 60, 'eval.csv': 50}
    assert ota.rows_followed(0, cfg) == {'train.csv': None, 'eval.csv': None}
    path = os.path.join(tmp_path, 'train.csv')
    header = ['step', 'total_loss']
    with open(path, 'w') as f:
        f.write('step,total_loss\n1,3.0\n10,2.0\n20,1.5\n')
    with pytest.raises(
        ota.UserError,
        match=r'has no row at step 30, which the checkpoint at step 30 follows \(its last row is at step 20\)',
    ):
        ota.check_log(path, header, 30, 30)
    ota.check_log(path, header, 20, 20)
    ota.check_log(path, header, 0, None)
    open(path, 'w').close()
    with pytest.raises(
        ota.UserError, match='has no row at step 20, which the checkpoint at step 20 follows \\(it has no rows\\)'
    ):
        ota.check_log(path, header, 20, 20)


def test_read_log_and_the_recorded_types_by_hand(tmp_path):
    """read_log: rows as written, a last line without its end left out, and a damaged line named; check_types and
    read_config: each field of its kind, true and false no numbers."""
    path = os.path.join(tmp_path, 'train.csv')
    open(path, 'w', newline='').write('step,loss\r\n1,0.5\r\n10,nan\r\n2')
    assert ota.read_log(path) == [dict(step='1', loss='0.5'), dict(step='10', loss='nan')]
    for text, message in (
        ('step,loss\r\n1.5,0.5\r\n', "line 2 holds '1.5'"),
        ('step,loss\r\n1,\r\n', "line 2 holds ''"),
        ('step,loss\r\n1,0.5,7\r\n', 'line 2 has 3 of its 2 cells'),
        ('loss\r\n0.5\r\n', "has no step column (its header is 'loss')"),
    ):
        open(path, 'w', newline='').write(text)
        with pytest.raises(ota.UserError, match=re.escape(message)):
            ota.read_log(path)
    assert ota.read_log(os.path.join(tmp_path, 'none.csv')) == []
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


@pytest.mark.parametrize(
    'field, value', [('value_target', 'uniform'), ('low_actor', 'ddpgbc'), ('high_actor', 'qvalue'), ('agent', 'crl')]
)
def test_a_run_of_a_target_or_loss_that_is_not_registered_is_refused_on_resume_before_the_data(
    tmp_path, capsys, field, value
):
    """A run folder recorded by a copy of ota.py with another registry entry (a variant's run, opened from main's
    checkout) is refused on --resume in one line that names the recorded choice and the registered ones, before the
    dataset is read (its folder does not exist here), and nothing is written."""
    out = str(tmp_path / 'run')
    os.makedirs(out)
    cfg = resolve(dict(preset='cpu', dataset_dir=str(tmp_path / 'no-data'), out=out))
    code = ota.code_version()
    ota.write_json(os.path.join(out, 'config.json'), dict(ota.dataclasses.asdict(cfg), code=code, **{field: value}))
    files = {name: open(os.path.join(out, name), 'rb').read() for name in os.listdir(out)}
    with pytest.raises(SystemExit) as exited:
        ota.main(['--out', out, '--resume'])
    registered = dict(value_target='option', low_actor='awr', high_actor='awr', agent="'ota' or 'hiql'")[field]
    verb = 'does not have' if field == 'agent' else 'does not register'
    assert exited.value.code == 2 and capsys.readouterr().err == (
        f'ota.py: error: {out}/config.json records --{field} {value}, which this ota.py {verb}: {registered}\n'
    )
    assert files == {name: open(os.path.join(out, name), 'rb').read() for name in os.listdir(out)}


def code_of(**fields):
    return dict(ota.code_version(), **fields)


@pytest.mark.parametrize(
    'damage, message',
    [
        (dict(code={}), 'config.json has no code.ota_sha256 (a string)'),
        (dict(code=code_of(earlier=5)), 'config.json: its code.earlier is 5, not a list'),
        (dict(code=code_of(earlier=None)), 'config.json: its code.earlier is null, not a list'),
        (dict(code=code_of(ota_sha256=None)), 'config.json: its code.ota_sha256 is null, not a string'),
        (dict(value_goal_ratio=[0.5, 0.5]), 'config.json: its value_goal_ratio has 2 entries, not 3'),
        (dict(k=None), 'config.json: its k is null, not a whole number'),
        (dict(k=ota.dataclasses.MISSING), 'config.json has no k (a whole number)'),
        (dict(n=ota.dataclasses.MISSING), 'config.json has no n (a whole number)'),
        (dict(task=None), 'config.json: its task is null, not a string'),
        (dict(agent='sac'), "config.json records --agent sac, which this ota.py does not have: 'ota' or 'hiql'"),
    ],
)
def test_resume_refuses_a_config_json_without_what_a_run_needs_in_one_line(tmp_path, capsys, damage, message):
    """A config.json whose code lacks its hash or its earlier ones, whose goal ratios are not three, or that lacks
    a setting (k, n) or has it null (task) is refused on --resume in one line naming the file and the field, before
    the dataset is read (its folder does not exist here); nothing is written."""
    out = str(tmp_path / 'run')
    os.makedirs(out)
    cfg = resolve(dict(preset='cpu', dataset_dir=str(tmp_path / 'no-data'), out=out))
    recorded = dict(ota.dataclasses.asdict(cfg), code=ota.code_version())
    recorded.update(damage)
    ota.write_json(
        os.path.join(out, 'config.json'), {k: v for k, v in recorded.items() if v is not ota.dataclasses.MISSING}
    )
    files = {name: open(os.path.join(out, name), 'rb').read() for name in os.listdir(out)}
    with pytest.raises(SystemExit) as exited:
        ota.main(['--out', out, '--resume'])
    err = capsys.readouterr().err
    assert exited.value.code == 2 and err.startswith(f'ota.py: error: {out}/{message}') and err.count('\n') == 1, err
    assert files == {name: open(os.path.join(out, name), 'rb').read() for name in os.listdir(out)}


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
        ('train.csv', 'step,a\r\n1,0.5\r\n', "train.csv is not this run's log: it lacks high_actor_loss, high_adv"),
        ('eval.csv', 'step,success\r\n10,0.0\r\n', "eval.csv is not this run's log: it lacks task1, task2, task3"),
        ('eval.csv', 'step,task1,success,task2,task3,task4,task5\r\n', 'its columns are in another order'),
        (
            'train.csv',
            lambda text: text[: text.rstrip().rindex('\n') + 1],  # the last line (the checkpoint's row) cut
            'train.csv has no row at step 20, which the checkpoint at step 20 follows (its last row is at step 10)',
        ),
        ('train.csv', '', 'train.csv has no row at step 20, which the checkpoint at step 20 follows (it has no rows)'),
        (
            'eval.csv',
            lambda text: text[: text.index('\n') + 1],  # its header alone: the rows of steps 10 and 20 lost
            'eval.csv has no row at step 10, which the checkpoint at step 20 follows (it has no rows)',
        ),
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
    elif callable(damage):
        text = open(path, newline='').read()
        open(path, 'w', newline='').write(damage(text))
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
    cut = os.path.join(tmp_path, 'cut')  # eval.csv's row at the checkpoint's step lost: that evaluation is done again
    shutil.copytree(stopped_run, cut)
    text = open(os.path.join(cut, 'eval.csv'), newline='').read()
    open(os.path.join(cut, 'eval.csv'), 'w', newline='').write(text[: text.rstrip().rindex('\n') + 1])
    resumed = run_cli('--out', cut, '--resume', *flags)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    for name in ('train.csv', 'eval.csv'):
        assert open(os.path.join(cut, name)).read() == open(os.path.join(whole, name)).read(), name


def test_the_logs_are_on_disk_before_the_checkpoint_that_follows_them(tmp_path, monkeypatch):
    """save_checkpoint syncs each log it is given (those there) before the checkpoint is renamed into place: a crash
    of the machine cannot leave a checkpoint whose logs lack its rows."""
    logs = [os.path.join(tmp_path, name) for name in ('train.csv', 'eval.csv', 'none.csv')]
    for log in logs[:2]:
        open(log, 'w').write('step\n1\n')
    done = []
    fsync, replace = os.fsync, os.replace
    monkeypatch.setattr(os, 'fsync', lambda fd: done.append(os.readlink(f'/proc/self/fd/{fd}')) or fsync(fd))
    monkeypatch.setattr(os, 'replace', lambda a, b: done.append(f'rename {os.path.basename(b)}') or replace(a, b))
    ota.save_checkpoint(os.path.join(tmp_path, 'checkpoint.npz'), dict(w=np.ones(3)), make_cfg(), logs)
    assert done[:2] == logs[:2] and done[-1] == 'rename checkpoint.npz', done


def test_a_full_disk_while_a_checkpoint_is_written_leaves_no_partial_file(tmp_path, monkeypatch):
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


def test_the_code_version_says_whether_the_work_tree_differs_from_its_commit(tmp_path, monkeypatch):
    """An ota.py in a work tree of its own (ota.py read as if it were that file): its SHA-256 and commit, and whether
    the work tree differs from the commit."""
    script = os.path.join(tmp_path, 'ota.py')
    open(script, 'w').write('print(1)\n')
    git = ['git', '-C', str(tmp_path), '-c', 'user.name=t', '-c', 'user.email=t@t']
    for command in (['init', '-q'], ['add', 'ota.py'], ['commit', '-q', '-m', 'one']):
        subprocess.run(git + command, check=True, capture_output=True)
    monkeypatch.setattr(ota, '__file__', script)
    clean = ota.code_version()
    commit = subprocess.run(git + ['rev-parse', 'HEAD'], capture_output=True, text=True).stdout.strip()
    assert clean['git_commit'] == commit and clean['git_dirty'] is False
    assert clean['ota_sha256'] == hashlib.sha256(b'print(1)\n').hexdigest()
    open(script, 'a').write('print(2)\n')
    assert ota.code_version()['git_dirty'] is True


def test_an_interrupt_before_or_after_training_gives_one_line(monkeypatch, capsys, tmp_path):
    def interrupted(cfgs, wandb=None):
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
    registered = '; '.join(f'{agent}: {", ".join(targets)}' for agent, targets in ota.TARGETS.items())
    assert f'registered: {registered}' in text and registered.endswith(', mine'), text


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
            low_actor_loss=ota.low_actor_loss(params, target, batch, cfg, features=enc['value'])[0],
            high_adv=ota.high_actor_loss(params, target, batch, cfg, features=enc['option_value'])[1]['high_adv'],
        )
        slips = [
            v_loss('option_value', 'value'),
            ota.high_actor_loss(params, target, batch, cfg, features=enc['value'])[1]['high_adv'],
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
        return ota.low_actor_loss(p, target, batch, cfg, features=ota.encode(p['value'], batch['observations']))[0]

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


@slow
def test_end_to_end_on_pixels(tiny_pixel_run, tmp_path):
    out = os.path.join(tmp_path, 'run')
    stdout, stderr = tiny_pixel_run(out)
    assert 'rows of uint8 (64, 64, 3)' in stdout and 'on cpu' in stdout
    assert 'precision lowered' not in stderr, stderr[-2000:]  # gymnasium's, filtered
    rows = np.genfromtxt(os.path.join(out, 'train.csv'), delimiter=',', names=True)
    assert rows['step'].tolist() == [1, 2] and np.isfinite(rows['total_loss']).all()
    config = json.load(open(os.path.join(out, 'config.json')))
    assert config['encoder'] == 'impala_small' and config['p_aug'] == 0.5 and config['low_actor_rep_grad']
    summary = json.load(open(os.path.join(out, 'summary.json')))
    assert summary['status'] == 'finished' and summary['steps'] == 2  # not diverged: every number finite
    assert summary['evaluated_at'] == [2] and len(summary['success_per_task']) == 5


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
        alone = [ota.run_episodes(one, ota.policy_of(params), task_id, [seed]) for seed in seeds]
        success, length = (np.concatenate(x) for x in zip(*alone))
        for workers in (1, 2):
            pool = ota.EnvPool(cfg.task, 400, len(seeds), workers)
            batched = ota.run_episodes(pool, ota.policy_of(params), task_id, seeds)
            pool.close()
            np.testing.assert_array_equal(batched[0], success)
            np.testing.assert_array_equal(batched[1], length)
        assert len(set(length)) > 1 and success.any()  # episodes differ: the comparison can fail


def test_the_evaluation_in_waves_gives_every_episode_the_outcome_of_one_lockstep(monkeypatch):
    """Two run seeds of 6 episodes per goal in waves of 1, 4, 5 and 12 environments (single episodes, whole seeds,
    shares of one seed's episodes, all at once): the same rows of eval.csv, and episodes that differ, so that the
    comparison can fail. waves covers every episode of every seed once, in waves of at most the pool's size."""
    for seeds, episodes, at_once in ((2, 6, 1), (2, 6, 4), (2, 6, 5), (3, 4, 8), (1, 50, 17)):
        covered = np.zeros((seeds, episodes), int)
        for seed_rows, episode_columns in ota.waves(seeds, episodes, at_once):
            assert covered[seed_rows, episode_columns].size <= at_once
            covered[seed_rows, episode_columns] += 1
        assert (covered == 1).all(), (seeds, episodes, at_once)
    slower = goal_seeking_params()
    slower['low_actor']['mlp'][-1]['w'] = slower['low_actor']['mlp'][-1]['w'] * 0.5  # half the speed
    params = ota.stack([goal_seeking_params(), slower])
    cfgs = [make_cfg(eval_episodes=6, seed=seed) for seed in (0, 1)]
    rows = {}
    for at_once in (1, 4, 5, 12):
        pool = ota.EnvPool(cfgs[0].task, 300, at_once, 1)
        rows[at_once] = ota.evaluate(pool, params, cfgs, 1000, ['task1', 'task2'], lambda: False)
        pool.close()
    assert rows[1] == rows[4] == rows[5] == rows[12]
    assert len({row['success'] for row in rows[12]}) > 1 and 0 < rows[12][0]['task2'] < 1, rows[12]


def test_eval_csv_and_summary_json_write_each_success_as_a_multiple_of_one_over_the_episodes(monkeypatch, tmp_path):
    """A goal's success over 20 episodes is k/20, their mean over the 5 goals k/100 and summary.json's mean of
    three evaluations a sum over 3: written to at most 6 significant digits, never with the float noise of a mean
    of 0s and 1s (np.mean gives 0.19999999999999998 for these goals, 0.10000000000000002 for three 0.1s)."""
    reached = {1: 0, 2: 0, 3: 6, 4: 7, 5: 7}  # successes of each goal's 20 episodes

    def run_episodes(pool, policy, task_id, seeds, stopping):
        return np.array([1.0] * reached[task_id] + [0.0] * (len(seeds) - reached[task_id])), None

    monkeypatch.setattr(ota, 'run_episodes', run_episodes)
    cfg = make_cfg(eval_episodes=20, eval_every=10, out=str(tmp_path))
    names = [f'task{i}' for i in reached]
    pool = types.SimpleNamespace(count=20)
    [row] = ota.evaluate(pool, dict(w=np.zeros((1, 1))), [cfg], 10, names, lambda: False)
    assert row == dict(step=10, success=0.2, task1=0.0, task2=0.0, task3=0.3, task4=0.35, task5=0.35)
    runs = ota.Runs.__new__(ota.Runs)
    runs.cfgs, runs.task_names, runs.code, runs.wandb, runs.started = [cfg], names, [{}], None, time.perf_counter()
    for successes, expected in (((0.1, 0.1, 0.1), 0.1), ((0.05, 0.1, 0.1), 0.083333)):
        runs.evaluations = [[dict(row, step=10 * (i + 1), success=x) for i, x in enumerate(successes)]]
        assert runs.summary(0, 30, 'finished')['success'] == expected
        text = open(os.path.join(tmp_path, 'summary.json')).read()
        assert json.load(open(os.path.join(tmp_path, 'summary.json')))['success_per_task']['task4'] == 0.35, text
        digits = [len(re.sub(r'^0\.0*|\.', '', x)) for x in re.findall(r'\d+\.\d+', text)]
        assert digits and max(digits) <= 6, text


def test_pixels_evaluate_two_environments_a_worker_at_once_within_half_the_available_memory(monkeypatch, capsys):
    """--eval_envs: as asked, all episodes of a goal for states, and for pixels ENVS_PER_WORKER a worker, no more than
    half the available memory holds at VISUAL_ENV_BYTES each (at least one), which the start-up says with the memory
    they take."""
    states = [make_cfg(eval_episodes=50, seed=seed, eval_workers=3) for seed in range(8)]
    assert (
        ota.environments_at_once(states) == 400
        and ota.environments_at_once([ota.dataclasses.replace(states[0], eval_envs=7)]) == 7
    )
    pixels = [ota.dataclasses.replace(cfg, encoder='impala_small') for cfg in states]
    monkeypatch.setattr(ota, 'available_memory', lambda: 20 * ota.VISUAL_ENV_BYTES)
    assert ota.environments_at_once(pixels) == 3 * ota.ENVS_PER_WORKER == 6
    monkeypatch.setattr(ota, 'available_memory', lambda: 10 * ota.VISUAL_ENV_BYTES + 1)
    assert (
        ota.environments_at_once([ota.dataclasses.replace(pixels[0], eval_workers=4, eval_episodes=7)]) == 5
    )  # the memory's
    monkeypatch.setattr(ota, 'available_memory', lambda: ota.VISUAL_ENV_BYTES)
    assert (
        ota.environments_at_once(pixels) == 1
        and ota.environments_at_once([ota.dataclasses.replace(pixels[0], eval_episodes=0)]) == 0
    )
    monkeypatch.setattr(ota, 'available_memory', lambda: 40 * 2**30)
    frames = np.zeros((2000, 1, 1, 1), np.uint8)
    ota.announce(pixels, frames, dict(valid_rows=np.zeros(1990)), ('device', 'as asked'), None, 0, 6)
    assert 'evaluation: 6 of the 400 environments of a goal at a time (the default of --eval_envs), about 2.1 GiB ' in (
        capsys.readouterr().out
    )
    assert 0 < ota.available_memory() < 2**50


def process_children(pid):
    """The PIDs of the live processes whose parent is pid (read from /proc), zombies left out."""
    children = []
    for entry in os.listdir('/proc'):
        try:
            fields = open(f'/proc/{entry}/stat').read().rsplit(')', 1)[1].split()
        except (OSError, IndexError):
            continue
        if fields[1] == str(pid) and fields[0] != 'Z':
            children.append(int(entry))
    return children


def alive(pids):
    """The pids still running (a zombie has ended)."""
    running = []
    for pid in pids:
        try:
            state = open(f'/proc/{pid}/stat').read().rsplit(')', 1)[1].split()[0]
        except OSError:
            continue
        if state != 'Z':
            running.append(pid)
    return running


@slow
@pytest.mark.parametrize('how', ['SIGKILL', 'two SIGINTs', 'make_dataset SIGKILL'])
def test_no_environment_worker_outlives_its_run(visual_dir, tmp_path, how):
    """A pixel run killed with SIGKILL while its two evaluation workers make their environments, or stopped by two
    SIGINTs then, and tools/make_dataset.py killed while its two workers make theirs: within 15 s no process of the
    run is left."""
    if how.startswith('make_dataset'):
        command = [os.path.join(HERE, 'tools', 'make_dataset.py'), 'visual-cube-double-noisy', '--episodes', '4']
        command += ['--workers', '2', '--dataset_dir', str(tmp_path / 'data')]
    else:
        command = [os.path.join(HERE, 'ota.py'), '--task', 'visual-cube-double-noisy', '--dataset_dir', visual_dir]
        command += ['--eval_workers', '2', '--eval_episodes', '20', '--steps', '2', '--eval_every', '2']
        command += ['--batch_size', '4', '--hidden', '16']  # the evaluation, with its workers, within a minute
    process = subprocess.Popen(
        [sys.executable, *command], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path
    )
    try:
        deadline = time.time() + 300
        while len(process_children(process.pid)) < 3:  # multiprocessing's resource tracker and the two workers
            assert process.poll() is None and time.time() < deadline, process.communicate()[0][-3000:]
            time.sleep(0.05)
        time.sleep(1)  # the workers import ota.py and start making the environments
        workers = process_children(process.pid)
        if how == 'two SIGINTs':
            process.send_signal(signal.SIGINT)
            time.sleep(0.5)
            process.send_signal(signal.SIGINT)
        else:
            process.kill()
        process.wait(timeout=60)
        deadline = time.time() + 15
        while alive(workers) and time.time() < deadline:
            time.sleep(0.2)
        assert not alive(workers), f'{alive(workers)} of {workers} outlived the run'
    finally:
        process.kill()
        process.wait()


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


# ---------------------------------------------------------------------------------------------- run_all.sh, --report


# ---------------------------------------------------------------------------------------------- datasets made here


# ---------------------------------------------------------------------------------------------- the tools' faults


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
