"""OTA: Option-aware Temporally Abstracted value for offline goal-conditioned RL (NeurIPS 2025), in one file.

OTA is HIQL with one change. HIQL learns one goal-conditioned value V with a one-step TD target (eq. 1) and
extracts from it a high-level policy (eq. 4) and a low-level policy (eq. 5) by advantage-weighted regression.
OTA keeps that V (= V^l) for the low level and learns a second value V^h_OTA for the high level with an
option-aware target (eq. 3): the state n steps ahead, discounted once per option. The high level then sees a
horizon n times shorter, and its advantages keep their sign far from the goal. The whole change is values_trained.

    eq. 1   V, one-step target (IVL form)      value_loss, one_step_target
    eq. 3   V^h_OTA, option-aware target       value_loss, option_target             (OTA's one change)
    eq. 4   high-level policy                  high_actor_loss: awr_loss of high_advantage (V^h_OTA; V for HIQL)
    eq. 5   low-level policy                   low_actor_loss: awr_loss of low_advantage (V)
    app. B  goals, subgoals, options           sample_goals, sample_rows, compact
    tab:diff_gamma ablations                   nstep_target, gamma_target

Where the paper leaves a choice open, ota.py follows OGBench's HIQL (github.com/seohongpark/ogbench, impls/), on
which the paper was built; docs/conventions.md lists each such choice.

Read top to bottom. Above the fence is the method, which a reader studies and a new paper changes: Config, the
networks, the losses, the sampler, the update, the evaluation and the run loop. Below the fence is how a run is run:
flags and hparams.json into a Config, the command line, reading and checking the dataset file, run folders, resume,
checkpoints, signals and worker processes. For a given Config, nothing below the fence changes a number.

A new paper's change is an edit in the method's own sections: a value target is one function and one TARGETS entry;
an actor loss is one function and one LOW_ACTOR_LOSSES or HIGH_ACTOR_LOSSES entry; a network of its own (a critic) is
one line in init_params; a hyperparameter is one Config field (names_run=True puts it in the run folder's name).

    python ota.py --task pointmaze-medium-navigate --preset cpu
"""

import argparse
import concurrent.futures
import contextlib
import csv
import ctypes.util
import dataclasses
import difflib
import fcntl
import functools
import hashlib
import json
import math
import multiprocessing
import operator
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm  # comes with ogbench

# ================================================================================================================
# ALGO LOGIC: the method, which a reader studies and a new paper changes, in the paper's order: the settings, the
# networks, the losses, the sampler, the update, the evaluation and the run loop.
# ================================================================================================================

# ------------------------------------------------------------------------------------------------------------- Settings
# A field left at None takes the task's value from hparams.json (the paper's tables): below the fence, settings
# resolves the flags into one Config per seed.


def flag(default, description, parse=None, cli=True, names_run=False):
    """A setting with its --help text and the type its flag parses (default: the type of its default; a tuple's is
    comma-separated whole numbers). cli=False: not a flag; it comes from hparams.json or is common to all tasks
    (docs/conventions.md). names_run=True: a value other than the default joins the run folder's name (a new
    method's hyperparameter), as n does."""
    return field(default=default, metadata=dict(help=description, type=parse, flag=cli, names_run=names_run))


@dataclass(frozen=True)
class Config:
    task: str = flag('pointmaze-medium-navigate', 'OGBench dataset name, with or without -v0')
    agent: str = flag('ota', "'ota' (V^h_OTA drives the high level) or 'hiql' (one shared value, HIQL's settings)")
    seed: int = flag(0, 'random seed of parameters, batches and evaluation episodes')
    preset: str = flag(
        None,
        "'cpu' (batch 256, hidden 256x3, 50K steps, 20 episodes per goal) or 'unified' "
        "(HIQL's settings with tab:hyper-tuning's n, k, betas); default: the paper's",
        str,
    )
    n: int = flag(None, 'OTA abstraction factor: steps per option in the V^h_OTA target (eq. 3)', int)
    value_target: str = flag(
        None,
        'the target of the value that trains the high level (TARGETS; values_trained): with --agent ota, '
        "V^h_OTA's: 'option' (eq. 3), V keeping eq. 1's; with --agent hiql, the one V's: 'onestep' (eq. 1), "
        "or tab:diff_gamma's 'nstep' and 'gamma'",
        str,
    )
    low_actor: str = flag('awr', "the low-level policy's loss (LOW_ACTOR_LOSSES): 'awr' (eq. 5)")
    high_actor: str = flag('awr', "the high-level policy's loss (HIGH_ACTOR_LOSSES): 'awr' (eq. 4)")
    k: int = flag(None, 'subgoal steps: the high level proposes s_{t+k}', int)
    beta_h: float = flag(None, 'high-level AWR inverse temperature (eq. 4)', float)
    beta_l: float = flag(None, 'low-level AWR inverse temperature (eq. 5)', float)
    discount: float = flag(None, 'discount factor gamma', float)
    expectile: float = flag(0.7, 'expectile tau of the value losses')
    lr: float = flag(3e-4, 'Adam learning rate')
    batch_size: int = flag(None, 'batch size', int)
    hidden: tuple = flag((512, 512, 512), 'hidden sizes of every MLP, e.g. 256,256,256')
    steps: int = flag(None, 'gradient steps', int)
    log_every: int = flag(5000, 'steps between rows of train.csv (and rows at steps 1, 10, 100, 1000 below it)')
    eval_every: int = flag(None, 'steps between evaluations (one more at the end)', int)
    save_every: int = flag(None, 'steps between checkpoints (default: eval_every; one more at the end)', int)
    eval_episodes: int = flag(None, 'episodes per evaluation goal (0: no evaluation)', int)
    max_episode_steps: int = flag(None, "evaluation time limit (default: the environment's own, as the paper)", int)
    eval_workers: int = flag(
        None, 'processes stepping the evaluation environments (default: the CPUs this process may use)', int
    )
    eval_envs: int = flag(
        None,
        'evaluation environments alive at once: the episodes of a goal run in waves of at most this many, each '
        'episode with its own seed, so eval.csv is the same for any value (default: all of them for states; for '
        "pixels, as many as half the host's available memory holds)",
        int,
    )
    dataset_dir: str = flag('~/.ogbench/data', "where OGBench's .npz files are (handed to ogbench)")
    dataset_on: str = flag(
        'auto',
        "where the observations are kept: 'device' (the jitted update gathers each batch there), 'host' (each "
        "chunk's batches are gathered on the host and sent with it: data bigger than the device) or 'auto' (host "
        'where they would fill over DEVICE_SHARE of the device)',
    )
    out: str = flag(None, 'run folder (default runs/<task>/<agent>_n<n>[_<preset>]_seed<seed>; {seed}: the seed)', str)
    # Not flags: the task's goal sampling and pixel settings, and the settings common to all tasks.
    value_goal_ratio: tuple = flag((0.2, 0.5, 0.3), 'value goals: (current, same trajectory, random)', cli=False)
    actor_goal_ratio: tuple = flag((0.0, 1.0, 0.0), 'actor goals: (current, same trajectory, random)', cli=False)
    encoder: Optional[str] = flag(None, "None for states, 'impala_small' for pixels", cli=False)
    p_aug: float = flag(0.0, 'probability of random-crop augmentation of a batch (pixels)', cli=False)
    low_actor_rep_grad: bool = flag(False, 'whether the low actor loss trains phi (True for pixels)', cli=False)
    tau: float = flag(0.005, 'Polyak rate of the target values', cli=False)
    rep_dim: int = flag(10, 'size of the goal representation phi', cli=False)

    @property
    def ota(self):
        return self.agent == 'ota'


# --preset cpu: sized for two CPU cores, on top of the task's own settings (hparams.json).
PRESETS = dict(cpu=dict(batch_size=256, hidden=(256, 256, 256), steps=50_000, eval_every=25_000, eval_episodes=20))


# ---------------------------------------------------------------------------------- Networks (OGBench's, app. B.2)
# Plain functions over parameter pytrees, initialised as OGBench's flax modules.


def dense_init(key, fan_in, fan_out, scale=1.0):
    """Variance scaling (scale, fan_avg, uniform) weights and zero biases."""
    limit = math.sqrt(3.0 * scale / ((fan_in + fan_out) / 2))
    return {'w': jax.random.uniform(key, (fan_in, fan_out), minval=-limit, maxval=limit), 'b': jnp.zeros(fan_out)}


def mlp_init(key, sizes, *, layer_norm, final_scale=1.0):
    """Layers sizes[0] -> ... -> sizes[-1]; LayerNorm (scale, bias) after every hidden activation if asked."""
    keys = jax.random.split(key, len(sizes) - 1)
    layers = []
    for i, (key, fan_in, fan_out) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        last = i == len(sizes) - 2
        layer = dense_init(key, fan_in, fan_out, final_scale if last else 1.0)
        if layer_norm and not last:
            layer.update(ln_scale=jnp.ones(fan_out), ln_bias=jnp.zeros(fan_out))
        layers.append(layer)
    return layers


def mlp(layers, x):
    """Dense, GELU (and LayerNorm, eps 1e-6, where initialised) on every layer but the last."""
    for layer in layers[:-1]:
        x = jax.nn.gelu(x @ layer['w'] + layer['b'])
        if 'ln_scale' in layer:
            mean, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
            x = (x - mean) * jax.lax.rsqrt(var + 1e-6) * layer['ln_scale'] + layer['ln_bias']
    return x @ layers[-1]['w'] + layers[-1]['b']


def conv_init(key, c_in, c_out):
    """3x3 convolution, xavier-uniform weights (HWIO) and zero biases."""
    limit = math.sqrt(6.0 / (9 * c_in + 9 * c_out))
    return {'w': jax.random.uniform(key, (3, 3, c_in, c_out), minval=-limit, maxval=limit), 'b': jnp.zeros(c_out)}


def conv(layer, x):
    return (
        jax.lax.conv_general_dilated(x, layer['w'], (1, 1), 'SAME', dimension_numbers=('NHWC', 'HWIO', 'NHWC'))
        + layer['b']
    )


def impala_init(key, c_in, stacks=(16, 32, 32), features=512):
    """OGBench's Impala encoder "small": per stack a conv, a max-pool and one residual block; then Dense 512."""
    keys = jax.random.split(key, 3 * len(stacks) + 1)
    params = {'stacks': [], 'dense': dense_init(keys[-1], 8 * 8 * stacks[-1], features)}
    for i, c_out in enumerate(stacks):
        params['stacks'].append(
            {
                'conv': conv_init(keys[3 * i], c_in, c_out),
                'block': [conv_init(keys[3 * i + 1], c_out, c_out), conv_init(keys[3 * i + 2], c_out, c_out)],
            }
        )
        c_in = c_out
    return params


def max_pool(x):
    """3x3 max-pool, stride 2, SAME padding, as the max of nine strided views of the -inf padded input: the same
    values as lax.reduce_window, with a gradient that XLA computes several times faster on CPU (ties split it)."""
    height, width = x.shape[-3], x.shape[-2]
    pad_h, pad_w = (height + 1) // 2 * 2 + 1 - height, (width + 1) // 2 * 2 + 1 - width
    x = jnp.pad(
        x,
        ((0, 0), (pad_h // 2, pad_h - pad_h // 2), (pad_w // 2, pad_w - pad_w // 2), (0, 0)),
        constant_values=-jnp.inf,
    )
    views = [
        x[:, dy : dy + pad_h + height - 2 : 2, dx : dx + pad_w + width - 2 : 2] for dy in range(3) for dx in range(3)
    ]
    return functools.reduce(jnp.maximum, views)


def impala(params, images):
    """uint8 images (..., 64, 64, C) -> 512 features; the conversion to float happens here, per batch."""
    x = images.astype(jnp.float32) / 255.0
    for stack in params['stacks']:
        x = conv(stack['conv'], x)
        x = max_pool(x)
        y = conv(stack['block'][1], jax.nn.relu(conv(stack['block'][0], jax.nn.relu(x))))
        x = x + y
    x = jax.nn.relu(x).reshape(*x.shape[:-3], -1)
    return jax.nn.gelu(x @ params['dense']['w'] + params['dense']['b'])


def encode(net, x):
    """A network's own image encoder for pixels; state vectors pass through unchanged."""
    return impala(net['encoder'], x) if 'encoder' in net else x


def length_normalize(x):
    """Rescale to length sqrt(dim): the goal representation lives on a sphere."""
    return x / jnp.linalg.norm(x, axis=-1, keepdims=True) * jnp.sqrt(x.shape[-1])


def goal_rep(phi, s, g):
    """phi([s; g]): the subgoal representation, shared by V^l, its target and the low actor. Images are stacked
    on channels, so [s; g] is a concatenation on the last axis for states and pixels alike."""
    return length_normalize(mlp(phi['mlp'], encode(phi, jnp.concatenate([s, g], -1))))


def value_heads(net, features, rep):
    """Both ensemble members V_i([enc(s); phi]) at once, shape (2, batch), from the state's features enc(s) (the
    state itself, or net's own encoder's output for pixels); net is a value or its target."""
    return jax.vmap(mlp, in_axes=(0, None))(net['heads'], jnp.concatenate([features, rep], -1))[..., 0]


def value(net, s, g):
    """V(s, g) = MLP_i([s; phi([s; g])]), i = 1, 2: net holds 'phi', the stacked 'heads' (and a state encoder)."""
    return value_heads(net, encode(net, s), goal_rep(net['phi'], s, g))


def gaussian_log_prob(mean, x):
    """log N(x; mean, I): both actors have a constant std of 1 (log std 0)."""
    return -0.5 * jnp.sum((x - mean) ** 2, -1) - 0.5 * mean.shape[-1] * math.log(2 * math.pi)


def init_params(key, cfg, obs_shape, action_dim):
    """All trained parameters: the values that the agent trains (values_trained: V, and V^h_OTA for OTA, each with
    its own phi) and the two actors. For pixels every network that reads an image has its own encoder: phi and the
    high actor over [s; g] stacked on channels, each value (and its target) and the low actor over s. A network of a
    new loss (a critic) is one more entry here; one with 'heads' gets a Polyak target (target_part)."""
    pixels = cfg.encoder is not None
    feature_dim, pair_dim = (512, 512) if pixels else (obs_shape[-1], 2 * obs_shape[-1])

    def net(key, layers, image_channels):
        params = {'mlp': layers}
        if pixels:
            params['encoder'] = impala_init(jax.random.fold_in(key, 1), image_channels)
        return params

    def value_net(key):
        phi_key, *head_keys = jax.random.split(key, 3)
        heads = [mlp_init(k, (feature_dim + cfg.rep_dim, *cfg.hidden, 1), layer_norm=True) for k in head_keys]
        params = {
            'phi': net(
                phi_key, mlp_init(phi_key, (pair_dim, *cfg.hidden, cfg.rep_dim), layer_norm=True), 2 * obs_shape[-1]
            ),
            'heads': jax.tree.map(lambda *h: jnp.stack(h), *heads),
        }
        if pixels:
            params['encoder'] = impala_init(jax.random.fold_in(key, 1), obs_shape[-1])
        return params

    keys = dict(zip(('value', 'low_actor', 'high_actor', 'option_value'), jax.random.split(key, 4)))
    low_layers = (feature_dim + cfg.rep_dim, *cfg.hidden, action_dim)  # [features of s; phi(s, subgoal)] -> action
    high_layers = (pair_dim, *cfg.hidden, cfg.rep_dim)  # [s; g] -> the subgoal's representation
    low_key, high_key = keys['low_actor'], keys['high_actor']
    params = {name: value_net(keys[name]) for name in values_trained(cfg).targets}
    params['low_actor'] = net(low_key, mlp_init(low_key, low_layers, layer_norm=False, final_scale=1e-2), obs_shape[-1])
    params['high_actor'] = net(
        high_key, mlp_init(high_key, high_layers, layer_norm=False, final_scale=1e-2), 2 * obs_shape[-1]
    )
    return params


def act(params, obs, goal):
    """Deterministic hierarchical action: the high actor's mean subgoal (rescaled), then the low actor's mean."""
    high = params['high_actor']
    subgoal = length_normalize(mlp(high['mlp'], encode(high, jnp.concatenate([obs, goal], -1))))
    return low_action(params, obs, subgoal)


def low_action(params, obs, subgoal):
    """The low actor's mean action toward a subgoal representation (the high actor's, or phi([s; w]) of a subgoal
    state w, as eq. 5 trains it), clipped to the action space."""
    low = params['low_actor']
    return jnp.clip(mlp(low['mlp'], jnp.concatenate([encode(low, obs), subgoal], -1)), -1, 1)


# ---------------------------------------------------------------------------------------- Losses (eqs. 1, 3, 4, 5)
# One function per paper equation, in OGBench's HIQL form. They read a batch that the sampler (below) draws, row t
# of a trajectory that ends at row end(t), with these keys:
#   observations, actions            s_t and a_t
#   next_observations                s_{t+1}, the low actor's next state (eq. 5)
#   value_goals                      g of the values' losses (eqs. 1 and 3)
#   value_next_observations          s' of V's target r + b * V̄(s', g), with value_rewards r, value_bootstraps b
#   option_value_next_observations   the same for V^h_OTA's target (OTA only): the option's end s^Ω_t (eq. 3),
#                                    with option_value_rewards and option_value_bootstraps
#   low_goals                        s_{min(t+k, end(t))}, the low level's subgoal (eq. 5)
#   high_goals, high_targets         g of the high level (eq. 4) and its subgoal target s_{t+k}, capped at g when
#                                    g is of t's trajectory, else at end(t)


class ValuesTrained(NamedTuple):
    """The values an agent trains and the one that trains its high level (values_trained)."""

    targets: dict  # {name in params: the target it learns (TARGETS)}, V ('value') first
    high: str  # the value whose advantage trains the high level (eq. 4)


def values_trained(cfg):
    """OTA's one change, in one place: the values an agent trains, each with the target it learns (TARGETS, in the
    sampler), and the value whose advantage trains the high level (eq. 4). init_params, sample_rows, total_loss and
    the targets loop over these; V ('value') is the low level's in both agents.

    OTA: V (= V^l) with eq. 1's one-step target, which the low level reads (eq. 5), and V^h_OTA ('option_value')
    with cfg.value_target (eq. 3's option target, or a registered variant), which the high level reads.
    HIQL: one V with cfg.value_target (eq. 1's one-step target, or tab:diff_gamma's), which both levels read."""
    target = TARGETS[cfg.agent][cfg.value_target]
    if cfg.ota:
        return ValuesTrained(dict(value=one_step_target, option_value=target), high='option_value')
    return ValuesTrained(dict(value=target), high='value')


def expectile_loss(adv, diff, expectile):
    """Eq. 1's L2^tau(adv, diff) = |tau - 1(adv < 0)| * diff^2: the weight from the target's advantage, as in IVL."""
    return jnp.where(adv >= 0, expectile, 1 - expectile) * diff**2


def value_loss(net, target, batch, cfg, *, features):
    """Eq. 1 (and eq. 3, given the option's end as s') in OGBench's IVL form, with target heads V̄_1, V̄_2 and
    b the discount of the bootstrap (b = gamma * m in eqs. 1 and 3, m = 0 once the goal is reached):

        q   = r + b * min(V̄_1, V̄_2)(s', g),   adv = q - mean(V̄_1, V̄_2)(s, g),
        q_i = r + b * V̄_i(s', g),             loss = sum_i mean L2^tau(adv, q_i - V_i(s, g)).

    batch is the value's sub-batch (value_batch): s, s', g, r and b. No gradient flows into the target, whose heads
    read the online phi (OGBench shares one phi between V and V̄). features = encode(net, s), computed once per
    update and shared with the actor losses. Metrics: value_loss, v_mean."""
    s = batch['observations']
    s_next = batch['next_observations']
    g = batch['goals']
    reward = batch['rewards']
    bootstrap = batch['bootstraps']
    rep = goal_rep(net['phi'], s, g)
    v = value_heads(net, features, rep)
    next_rep = goal_rep(net['phi'], s_next, g)
    v_target = jax.lax.stop_gradient(value_heads(target, encode(target, s), rep))
    next_v_target = jax.lax.stop_gradient(value_heads(target, encode(target, s_next), next_rep))
    adv = reward + bootstrap * next_v_target.min(0) - v_target.mean(0)
    q = reward + bootstrap * next_v_target
    loss = expectile_loss(adv, q - v, cfg.expectile).mean(-1).sum()
    return loss, dict(value_loss=loss, v_mean=v.mean())


def awr_loss(adv, beta, log_prob):
    """The AWR term of eqs. 4 and 5: -mean(min(exp(beta * A), 100) * log pi), the weight clipped at 100 as in
    OGBench, from an advantage that carries no gradient. Returns the loss and the weights."""
    weight = jnp.minimum(jnp.exp(beta * jax.lax.stop_gradient(adv)), 100.0)
    return -(weight * log_prob).mean(), weight


def low_advantage(params, batch, *, features):
    """Eq. 5's A^l = V^l(s_{t+1}, w) - V^l(s_t, w), w = s_{min(t+k, end(t))}, from the mean of V's two online heads;
    features = encode(V, s_t). Returns A^l and phi([s_t; w]), the low actor's input."""
    s = batch['observations']
    s_next = batch['next_observations']
    w = batch['low_goals']
    net = params['value']
    rep = goal_rep(net['phi'], s, w)
    next_rep = goal_rep(net['phi'], s_next, w)
    v = value_heads(net, features, rep).mean(0)
    next_v = value_heads(net, encode(net, s_next), next_rep).mean(0)
    return next_v - v, rep


def low_log_prob(params, batch, rep, cfg):
    """log pi^l(a_t | s_t, phi([s_t; w])). phi gets gradient from here for pixels only (low_actor_rep_grad)."""
    if not cfg.low_actor_rep_grad:
        rep = jax.lax.stop_gradient(rep)
    actor = params['low_actor']
    mean = mlp(actor['mlp'], jnp.concatenate([encode(actor, batch['observations']), rep], -1))
    return gaussian_log_prob(mean, batch['actions'])


def low_actor_loss(params, target, batch, cfg, *, features):
    """Eq. 5: -E[exp(beta_l * A^l) log pi^l(a_t | s_t, phi([s_t; w]))] (low_advantage, low_log_prob, awr_loss).
    features = encode(V^l, s_t), shared with V^l's loss. Metrics: low_actor_loss, low_adv, low_weight."""
    adv, rep = low_advantage(params, batch, features=features)
    loss, weight = awr_loss(adv, cfg.beta_l, low_log_prob(params, batch, rep, cfg))
    return loss, dict(low_actor_loss=loss, low_adv=adv.mean(), low_weight=weight.mean())


def high_advantage(params, batch, cfg, *, features):
    """Eq. 4's A^h = V^h(s_{t+k}, g) - V^h(s_t, g) from the mean of V^h's two online heads: V^h is V^h_OTA for OTA
    and the shared V for HIQL (values_trained), the one change. features = encode(V^h, s_t). phi([s_t; g]) and
    phi([s_{t+k}; g]) are one pass over both pairs (two passes round otherwise on a CPU: docs/performance.md)."""
    s, g, subgoal = batch['observations'], batch['high_goals'], batch['high_targets']
    v_high = params[values_trained(cfg).high]
    reps = goal_rep(v_high['phi'], jnp.concatenate([s, subgoal]), jnp.concatenate([g, g]))
    rep, subgoal_rep = jnp.split(reps, 2)
    v = value_heads(v_high, features, rep).mean(0)
    next_v = value_heads(v_high, encode(v_high, subgoal), subgoal_rep).mean(0)
    return next_v - v


def high_log_prob(params, batch):
    """log pi^h(z | s_t, g), z = phi([s_t; s_{t+k}]) of V's phi, without gradient."""
    s, g = batch['observations'], batch['high_goals']
    z = jax.lax.stop_gradient(goal_rep(params['value']['phi'], s, batch['high_targets']))
    actor = params['high_actor']
    return gaussian_log_prob(mlp(actor['mlp'], encode(actor, jnp.concatenate([s, g], -1))), z)


def high_actor_loss(params, target, batch, cfg, *, features):
    """Eq. 4: -E[exp(beta_h * A^h) log pi^h(z | s_t, g)] (high_advantage, high_log_prob, awr_loss).
    features = encode(V^h, s_t), shared with V^h's loss. Metrics: high_actor_loss, high_adv, high_weight."""
    adv = high_advantage(params, batch, cfg, features=features)
    loss, weight = awr_loss(adv, cfg.beta_h, high_log_prob(params, batch))
    return loss, dict(high_actor_loss=loss, high_adv=adv.mean(), high_weight=weight.mean())


# An actor loss: (params, target, batch, cfg, *, features) -> (loss, metrics), features = encode of the value it
# reads, over s_t; target: the Polyak targets. It trains params['low_actor'] or params['high_actor'], with which the
# evaluation acts. A new policy extraction is one function and one entry here, chosen by --low_actor or
# --high_actor; each registry's default first.
LOW_ACTOR_LOSSES = dict(awr=low_actor_loss)
HIGH_ACTOR_LOSSES = dict(awr=high_actor_loss)


def value_batch(batch, name):
    """The sub-batch of the value `name` ('value': V, 'option_value': V^h_OTA) that value_loss reads: s_t, its
    goal, and the value's own s', r and b, which the batch holds as NAME_next_observations, NAME_rewards and
    NAME_bootstraps."""
    return dict(
        observations=batch['observations'],
        goals=batch['value_goals'],
        next_observations=batch[f'{name}_next_observations'],
        rewards=batch[f'{name}_rewards'],
        bootstraps=batch[f'{name}_bootstraps'],
    )


def total_loss(params, target, batch, cfg):
    """V's loss (eq. 1) + low actor (eq. 5) + high actor (eq. 4) + V^h_OTA's loss (eq. 3, OTA only). Each
    value's encoder reads s_t once, and the losses that need enc(s_t) share that pass (pixels; states pass through).
    A value's metrics are value_loss's, prefixed by its name less 'value' (V^h_OTA's: option_value_loss,
    option_v_mean)."""
    values = values_trained(cfg)
    s = batch['observations']
    features = {name: encode(params[name], s) for name in values.targets}
    metrics = {}
    value_losses = []
    for name in values.targets:
        loss, value_metrics = value_loss(
            params[name], target[name], value_batch(batch, name), cfg, features=features[name]
        )
        value_losses.append(loss)
        metrics.update({name.removesuffix('value') + key: figure for key, figure in value_metrics.items()})
    low_loss, low_metrics = LOW_ACTOR_LOSSES[cfg.low_actor](params, target, batch, cfg, features=features['value'])
    high_loss, high_metrics = HIGH_ACTOR_LOSSES[cfg.high_actor](
        params, target, batch, cfg, features=features[values.high]
    )
    metrics.update(low_metrics)
    metrics.update(high_metrics)
    metrics['total_loss'] = value_losses[0] + low_loss + high_loss + sum(value_losses[1:])  # V's first, V^h_OTA's last
    return metrics['total_loss'], metrics


# ------------------------------------------------------------------------------------------------ Sampler (app. B.2)
# OGBench's HGCDataset rules, drawn with jax.random on the device inside the jitted update. Rows index the
# compact dataset; end(t) is the last valid row of t's trajectory, end(t) + 1 its final observation.


def one_step_target(key, t, end, goal, cfg):
    """HIQL's target of eq. 1: s' = s_{t+1}; success iff the goal is the current row; r = success - 1,
    b = gamma * m with m = 1 - success."""
    success = goal == t
    return t + 1, success - 1.0, cfg.discount * (1.0 - success)


def option_target(key, t, end, goal, cfg):
    """OTA's target of eq. 3. The option runs n steps from s_t, or up to the final observation if the trajectory ends
    first: option_end = min(t + n, end(t) + 1), never t itself. If the goal row lies in [t, option_end] the option
    reaches g: s^Omega = g, r = 0 and m = 0 (HIQL's mask, equal to eq. 3's gamma * V̄(g, g) at its fixed point 0).
    Otherwise s^Omega = s_{option_end}, r = -1, m = 1. b = gamma * m: one discount per option, never gamma^n."""
    option_end = jnp.minimum(t + cfg.n, end + 1)
    reached = (goal >= t) & (goal <= option_end)
    return jnp.where(reached, goal, option_end), reached - 1.0, cfg.discount * (1.0 - reached)


def nstep_target(key, t, end, goal, cfg):
    """The ablation 'n-step TD with gamma' (tab:diff_gamma), in HIQL's shared value: over m = option_end - t steps,
    r = -sum_{i<m} gamma^i and the bootstrap gamma^m V(s_{t+m}, g); if the goal row t + j lies in [t, option_end],
    the sum stops at j and nothing is bootstrapped (the paper's footnote to eq. 3), as HIQL's goal is absorbing."""
    option_end = jnp.minimum(t + cfg.n, end + 1)
    reached = (goal >= t) & (goal <= option_end)
    steps = jnp.where(reached, goal - t, option_end - t)
    discount = cfg.discount
    return option_end, -(1 - discount**steps) / (1 - discount), jnp.where(reached, 0.0, discount**steps)


def gamma_target(key, t, end, goal, cfg):
    """tab:diff_gamma's one-step TD with gamma^(1/n), "in Equation (1)" only: the goal sampler keeps gamma."""
    return one_step_target(key, t, end, goal, dataclasses.replace(cfg, discount=cfg.discount ** (1 / cfg.n)))


# A value target: (key, t, end, goal, cfg) -> per row t and goal row, the row s' of value_loss's r + b * V̄(s', g),
# r and b; key is its own PRNG key, for a target that draws random numbers (the paper's draw none). A new target is
# one function and one entry here, under the agent whose high level it trains; each agent's default first.
TARGETS = dict(
    ota=dict(option=option_target), hiql=dict(onestep=one_step_target, nstep=nstep_target, gamma=gamma_target)
)


def sample_goals(key, t, end, valid_rows, ratio, *, geometric, discount):
    """Goals with probabilities (current, same trajectory, random) = ratio. Same-trajectory goals are
    t + Geometric(1 - gamma), capped at end(t) (value goals), or uniform in [min(t+1, end(t)), end(t)], rounded
    (actor goals); random goals are uniform over valid rows. Returns the goal rows and whether each is from t's
    trajectory (the current state counts as such)."""
    p_cur, p_traj, _ = ratio
    offset_key, random_key, traj_key, cur_key = jax.random.split(key, 4)
    if geometric:
        traj_goal = jnp.minimum(t + jax.random.geometric(offset_key, 1 - discount, t.shape, jnp.int32), end)
    else:
        u = jax.random.uniform(offset_key, t.shape)
        traj_goal = jnp.round(jnp.minimum(t + 1, end) * u + end * (1 - u)).astype(jnp.int32)
    if p_cur >= 1.0:
        return t, jnp.ones(t.shape, bool)
    random_goal = valid_rows[jax.random.randint(random_key, t.shape, 0, valid_rows.shape[0])]
    from_traj = jax.random.uniform(traj_key, t.shape) < p_traj / (1.0 - p_cur)
    at_cur = jax.random.uniform(cur_key, t.shape) < p_cur
    return jnp.where(at_cur, t, jnp.where(from_traj, traj_goal, random_goal)), at_cur | from_traj


def sample_rows(key, data, cfg):
    """Every row a batch needs: t, t + 1 (the low actor's s_{t+1}, eq. 5, whatever the value's target), value goals,
    low-level goals, high-level goals and targets, and for each value that the agent trains (values_trained) the
    row s' that its target bootstraps from, with its rewards and bootstrap discounts: V's is eq. 1 for OTA (V = V^l)
    and cfg.value_target's for HIQL; V^h_OTA's (OTA only) is cfg.value_target's. What belongs to one value is named
    after it, as value_batch reads it: value_* for V and option_value_* for V^h_OTA (next_observations, rewards,
    bootstraps). Returns the rows, whose observations the batch holds, and the scalars, which it holds as they are."""
    row_key, value_key, actor_key = jax.random.split(key, 3)
    targets = values_trained(cfg).targets
    # The targets' keys come from a fold of key of their own, apart from the three keys above.
    target_keys = dict(zip(targets, jax.random.split(jax.random.fold_in(key, 1), len(targets))))
    valid_rows = data['valid_rows']
    t = valid_rows[jax.random.randint(row_key, (cfg.batch_size,), 0, valid_rows.shape[0])]
    end = data['traj_end'][t]
    value_goal, _ = sample_goals(
        value_key, t, end, valid_rows, cfg.value_goal_ratio, geometric=True, discount=cfg.discount
    )
    high_goal, from_traj = sample_goals(
        actor_key, t, end, valid_rows, cfg.actor_goal_ratio, geometric=False, discount=cfg.discount
    )
    high_target = jnp.where(from_traj, jnp.minimum(t + cfg.k, high_goal), jnp.minimum(t + cfg.k, end))
    rows = dict(
        observations=t,
        next_observations=t + 1,
        value_goals=value_goal,
        low_goals=jnp.minimum(t + cfg.k, end),
        high_goals=high_goal,
        high_targets=high_target,
    )
    scalars = {}
    for name, target in targets.items():
        rows[f'{name}_next_observations'], scalars[f'{name}_rewards'], scalars[f'{name}_bootstraps'] = target(
            target_keys[name], t, end, value_goal, cfg
        )
    return rows, scalars


def sample_batch(key, data, cfg, observations=None):
    """The batch of sample_rows' rows: their observations, the actions at t and the targets' scalars. observations
    (--dataset_on host): the rows' observations by name, gathered on the host by gather_observations from the same
    rows; None: gathered here, on the device, from data['observations']."""
    rows, scalars = sample_rows(key, data, cfg)
    if observations is None:
        observations = {name: data['observations'][r] for name, r in rows.items()}
    batch = dict(observations)
    batch['actions'] = data['actions'][rows['observations']]
    return {**batch, **scalars}


def random_crop(key, batch, p_aug):
    """With probability p_aug (one coin per batch), shift every image of a sample by one random offset: pad 3 pixels
    by edge replication and crop 64x64 back at an offset in [0, 6]^2 shared by the sample's state and goals."""
    coin_key, offset_key = jax.random.split(key)
    images = [name for name, x in batch.items() if x.ndim == 4]
    offsets = jax.random.randint(offset_key, (batch['observations'].shape[0], 2), 0, 7)

    def crop(image, offset):
        padded = jnp.pad(image, ((3, 3), (3, 3), (0, 0)), mode='edge')
        return jax.lax.dynamic_slice(padded, (offset[0], offset[1], 0), image.shape)

    def crop_all(batch):
        return {**batch, **{name: jax.vmap(crop)(batch[name], offsets) for name in images}}

    return jax.lax.cond(jax.random.uniform(coin_key) < p_aug, crop_all, lambda batch: batch, batch)


def compact(dataset):
    """OGBench's compact dataset (ogbench.utils.load_dataset, compact_dataset=True), which decides every sampled row.
    A file's terminals are 1 on each episode's last row, its final observation, which has no action to learn from:
    valids = 1 - terminals marks the rows that a batch may start at, and the row before each final observation
    becomes a terminal too, so that end(t) (device_dataset) is the last valid row of t's trajectory and end(t) + 1 its
    final observation. Changes `dataset` in place and returns it."""
    dataset['valids'] = 1.0 - dataset['terminals']
    new_terminals = np.concatenate([dataset['terminals'][1:], [1.0]])
    dataset['terminals'] = np.minimum(dataset['terminals'] + new_terminals, 1.0).astype(np.float32)
    return dataset


def observation_dtype(cfg):
    """The dtype that the observations are loaded in, as ogbench's loader is called: uint8 pixels for an image
    encoder (converted to floats in the network), float32 states otherwise."""
    return np.uint8 if cfg.encoder else np.float32


def device_dataset(dataset, observations_on_host=False):
    """What the jitted update reads of a compact OGBench dataset, on the device: the observations and actions, and,
    precomputed, end(t) (the first terminal at or after row t) and the valid rows. jax.device_put takes an array in
    64-byte-aligned memory, as load_dataset reads them, without a copy on a CPU, so there the data is held once; on
    an accelerator the host's copy goes with the caller's last reference to it. observations_on_host (--dataset_on
    host): the observations are left out, and each batch's are gathered on the host (gather_observations)."""
    terminal_rows = np.nonzero(dataset['terminals'] > 0)[0]
    rows = np.arange(len(dataset['terminals']))
    names = ('actions',) if observations_on_host else ('observations', 'actions')
    return dict(
        **{name: jax.device_put(dataset[name]) for name in names},
        traj_end=jnp.asarray(terminal_rows[np.searchsorted(terminal_rows, rows)], jnp.int32),
        valid_rows=jnp.asarray(np.nonzero(dataset['valids'] > 0)[0], jnp.int32),
    )


# --------------------------------------------------------------------------------------------------------------- Update
# One Adam over all parameters, Polyak targets, many updates of every seed per jitted call.


class TrainState(NamedTuple):
    params: dict
    target: dict  # Polyak copies of target_part(params)
    opt_state: tuple
    rng: jax.Array
    step: jax.Array


def target_part(params):
    """What the targets copy: the heads (and state encoder) of every network that has heads, the values (phi being
    shared with the online value) and any critic that a new loss adds to init_params."""
    return {
        name: {part: net[part] for part in ('heads', 'encoder') if part in net}
        for name, net in params.items()
        if 'heads' in net
    }


def optimizer(cfg):
    """One Adam over all parameters (tab:ota-hyperparams-common)."""
    return optax.adam(cfg.lr)


def init_state(cfg, obs_shape, action_dim):
    rng, init_key = jax.random.split(jax.random.PRNGKey(cfg.seed))
    params = init_params(init_key, cfg, obs_shape, action_dim)
    return TrainState(params, target_part(params), optimizer(cfg).init(params), rng, jnp.zeros((), jnp.int32))


def update_keys(rng):
    """The keys of one update, from the state's: the next state's key, the batch's and the random crop's."""
    return jax.random.split(rng, 3)


def update(state, data, cfg, observations=None):
    """One gradient step on a freshly sampled batch (observations: its observations gathered on the host, as
    sample_batch takes them). The target moves towards the parameters of before this step's gradient, target <-
    tau * params + (1 - tau) * target, as OGBench's HIQL does."""
    rng, batch_key, crop_key = update_keys(state.rng)
    batch = sample_batch(batch_key, data, cfg, observations)
    if cfg.p_aug > 0:
        batch = random_crop(crop_key, batch, cfg.p_aug)
    grads, metrics = jax.grad(total_loss, has_aux=True)(state.params, state.target, batch, cfg)
    updates, opt_state = optimizer(cfg).update(grads, state.opt_state)
    target = jax.tree.map(lambda p, t: cfg.tau * p + (1 - cfg.tau) * t, target_part(state.params), state.target)
    return TrainState(optax.apply_updates(state.params, updates), target, opt_state, rng, state.step + 1), metrics


def stack(trees):
    """Trees of the same structure -> one tree with a leading seed axis."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def unstack(tree, i):
    return jax.tree.map(lambda leaf: leaf[i], tree)


class Carry(NamedTuple):
    """What train_chunk carries from update to update, for every seed along a leading axis."""

    state: TrainState
    sums: dict  # each metric summed over the steps since the last row of train.csv
    diverged_at: jax.Array  # the first step whose metrics or parameters were not finite; 0 while all were


def one_update_per_call(cfg):
    """Whether train_chunk runs a single update: XLA:CPU runs convolutions much slower inside a loop."""
    return cfg.encoder is not None and jax.default_backend() == 'cpu'


def updates_per_call(cfg, wanted):
    """How many of `wanted` updates one call of train_chunk runs: all, or one where one_update_per_call. The run
    loop's chunks and tools/bench.py's timed calls are sized by it."""
    return 1 if one_update_per_call(cfg) else wanted


@functools.partial(jax.jit, static_argnames=('cfg', 'vmap_seeds'))
def train_chunk(carry, data, num_steps, cfg, vmap_seeds=None, observations=None):
    """num_steps updates of every seed in one call (a traced count: one compilation for any chunk). The metrics
    are summed step by step, so a run cut into other chunks, or stopped and resumed, adds the same numbers in the
    same order. Seeds are vmapped into one wider computation on an accelerator; a CPU has no idle units to fill,
    so there they take turns (lax.map) inside the same compiled step. observations (--dataset_on host): the
    batches' observations of these updates, by name, (steps, seeds, batch, ...), of a fixed number of steps of
    which the first num_steps are read; None: each update gathers its own on the device."""

    def one_seed(carry_and_observations):
        carry, observations = carry_and_observations
        state, metrics = update(carry.state, data, cfg, observations)
        finite = jnp.all(jnp.stack([jnp.isfinite(x).all() for x in jax.tree.leaves((metrics, state.params))]))
        diverged_at = jnp.where((carry.diverged_at == 0) & ~finite, state.step, carry.diverged_at)
        return Carry(state, jax.tree.map(jnp.add, carry.sums, metrics), diverged_at)

    vmap_seeds = jax.default_backend() != 'cpu' if vmap_seeds is None else vmap_seeds
    if carry.diverged_at.shape[0] == 1:

        def every_seed(carry_and_observations):
            return stack([one_seed(unstack(carry_and_observations, 0))])
    else:
        every_seed = jax.vmap(one_seed) if vmap_seeds else functools.partial(jax.lax.map, one_seed)

    def update_number(i, carry):
        return every_seed((carry, jax.tree.map(lambda x: x[i], observations)))

    if one_update_per_call(cfg):
        return update_number(0, carry)
    return jax.lax.fori_loop(0, num_steps, update_number, carry)


def compile_update(carry, data, cfg, observations=None):
    """Compile train_chunk for these arguments before the first chunk; jit keeps the compiled update for every call
    that follows, whatever its number of steps."""
    train_chunk.lower(carry, data, 1, cfg, None, observations).compile()


def init_carry(cfgs, obs_shape, action_dim, data):
    """Fresh states of the seeds of cfgs, stacked, with zero metric sums (of data, only the shapes are read)."""
    states = [init_state(cfg, obs_shape, action_dim) for cfg in cfgs]
    metrics = jax.eval_shape(functools.partial(update, cfg=cfgs[0]), states[0], data)[1]
    sums = jax.tree.map(lambda m: jnp.zeros(m.shape, m.dtype), metrics)
    return Carry(stack(states), stack([sums] * len(cfgs)), jnp.zeros(len(cfgs), jnp.int32))


# -------------------------------------------------------------------------------------------- Evaluation (sec. 6.1)
# OGBench's five task goals, deterministic actions, success at the episode's end.

jitted_act_seeds = jax.jit(jax.vmap(act))  # parameters stacked over seeds; observations (seed, episode, ...)


def import_ogbench():
    """ogbench, once MuJoCo's off-screen renderer is chosen for pixel tasks (EGL where it exists, else OSMesa):
    MuJoCo reads MUJOCO_GL when it is first imported."""
    if 'MUJOCO_GL' not in os.environ:
        os.environ['MUJOCO_GL'] = 'egl' if ctypes.util.find_library('EGL') else 'osmesa'
    warnings.filterwarnings('ignore', message='.*precision lowered by casting to float32')  # gymnasium, on pixels
    import ogbench

    return ogbench


def make_env(task, max_episode_steps=None, **env_kwargs):
    """The OGBench environment of a dataset, with its own time limit unless one is given, and one action space that
    reset_env can seed."""
    limit = {} if max_episode_steps is None else dict(max_episode_steps=max_episode_steps)
    env = import_ogbench().make_env_and_datasets(f'{task}-v0', env_only=True, **limit, **env_kwargs)
    keep_one_action_space(env.unwrapped)
    return env


def keep_one_action_space(env):
    """Give `env` one action space for good.

    OGBench's manipulation environments define `action_space` as a property that builds a new, unseeded Box at each
    access, and their reset draws its warm-up actions from it: an episode's start would depend on the operating
    system's entropy, whatever its seed. A property cannot be overridden on the instance, so the instance gets a
    subclass of its own class whose `action_space` is the Box built once; reset_env seeds that Box. Locomotion's
    action space is already an attribute, and is kept as it is.
    """
    if not isinstance(getattr(type(env), 'action_space', None), property):
        return
    action_space = env.action_space

    class WithOneActionSpace(type(env)):
        pass

    WithOneActionSpace.action_space = action_space
    WithOneActionSpace.__name__ = type(env).__name__
    env.__class__ = WithOneActionSpace


def reset_env(env, task_id, seed):
    """Start an episode toward task goal task_id, seeding numpy's global generator (the start's noise) and the action
    space (warm-up actions), which OGBench draws from: an episode's outcome depends on its seed alone."""
    np.random.seed(seed)
    env.unwrapped.action_space.seed(seed)
    obs, info = env.reset(seed=seed, options=dict(task_id=task_id))
    return obs, info['goal']


def env_step(env, action):
    obs, _, terminated, truncated, info = env.step(action)
    return obs, terminated or truncated, info['success']


def episode_seeds(cfg, step, task_id):
    return [
        int(np.random.SeedSequence([cfg.seed, step, task_id, i]).generate_state(1)[0]) for i in range(cfg.eval_episodes)
    ]


def policy_of(params):
    """The evaluation's policy: (observations, goals) of all episodes -> their actions, in one jitted call (act).
    params are stacked over S run seeds, and each seed acts in an equal share of the episodes, in order."""
    seed_count = jax.tree.leaves(params)[0].shape[0]

    def policy(obs, goals):
        actions = jitted_act_seeds(params, *(x.reshape(seed_count, -1, *x.shape[1:]) for x in (obs, goals)))
        return np.asarray(actions).reshape(len(obs), -1)

    return policy


def run_episodes(pool, policy, task_id, seeds, stopping=lambda: False, watch=None):
    """Episodes seeds[i] in the pool's first len(seeds) environments in lockstep (the others idle): one call of
    policy(obs, goals) -> actions per step for all of them (policy_of, or a tool's), finished episodes masked until
    all are done. Returns each episode's success and length.

    watch(obs, goals), if given, sees every environment's observation (left as it was once its episode has ended)
    and goal after the reset and after each step: the tools trace episodes with it."""
    idle = [None] * (pool.count - len(seeds))
    starts = pool.run('reset', [(task_id, seed) for seed in seeds] + idle)[: len(seeds)]
    obs = np.stack([start_obs for start_obs, _ in starts])
    goals = np.stack([goal for _, goal in starts])
    done = np.zeros(len(seeds), bool)
    success = np.zeros(len(seeds))
    length = np.zeros(len(seeds), int)
    if watch:
        watch(obs, goals)
    while not done.all():
        if stopping():
            raise InterruptedError('a stop was asked for')
        actions = policy(obs, goals)
        results = pool.run('step', [None if d else a for d, a in zip(done, actions)] + idle)
        for i, result in enumerate(results[: len(seeds)]):
            if result is not None:
                obs[i], done[i], success[i] = result
                length[i] += 1
        if watch:
            watch(obs, goals)
    return success, length


def waves(run_seeds, episodes, at_once):
    """The episodes of one goal in waves of at most at_once environments: (run seeds, episodes) as slices, a wave
    holding every episode of whole run seeds where at_once holds one seed's, else an equal share of one seed's."""
    if at_once >= episodes:
        per_wave = at_once // episodes
        return [(slice(i, i + per_wave), slice(0, episodes)) for i in range(0, run_seeds, per_wave)]
    ends = np.linspace(0, episodes, -(-episodes // at_once) + 1).round().astype(int).tolist()
    return [(slice(i, i + 1), slice(a, b)) for i in range(run_seeds) for a, b in zip(ends[:-1], ends[1:])]


def evaluate(pool, params, cfgs, step, task_names, stopping):
    """For each seed's cfg and stacked params, the success rate per task goal over eval_episodes episodes, and
    their mean. The episodes of a goal, of all seeds, run in lockstep in waves of as many as the pool has
    environments (waves); episode i has its seed whatever the waves. Returns one row of eval.csv per seed."""
    counts = []  # successes per seed of each goal
    for task_id in range(1, len(task_names) + 1):
        success = np.zeros((len(cfgs), cfgs[0].eval_episodes))
        goal_seeds = np.array([episode_seeds(cfg, step, task_id) for cfg in cfgs])  # (run seed, episode)
        for seed_rows, episode_columns in waves(len(cfgs), cfgs[0].eval_episodes, pool.count):
            wave_params = jax.tree.map(operator.itemgetter(seed_rows), params)
            seeds = goal_seeds[seed_rows, episode_columns].ravel().tolist()
            outcome = run_episodes(pool, policy_of(wave_params), task_id, seeds, stopping)[0]
            success[seed_rows, episode_columns] = outcome.reshape(success[seed_rows, episode_columns].shape)
        counts.append(success.sum(1))
    episodes = cfgs[0].eval_episodes
    return [
        dict(
            step=step,
            success=share(sum(count), len(count) * episodes),
            **{name: share(c, episodes) for name, c in zip(task_names, count)},
        )
        for count in zip(*counts)
    ]


def share(count, total):
    """count / total in one division, to 6 decimals: a success over E episodes is written as the multiple of 1/E
    that it is (0.33), not with the float noise of a mean of 0s and 1s (0.32999999999999996)."""
    return round(float(count) / total, 6)


# -------------------------------------------------------------------------------------------------------------- The run
# The dataset on the device, then one loop over chunks of updates, with a row of train.csv, an evaluation and
# a checkpoint whenever one is due.

EARLY_ROWS = (1, 10, 100, 1000)  # rows of train.csv before the first log_every: a loss soon after the start


def due(step, every, cfg):
    return step % every == 0 or step == cfg.steps


def logged(step, cfg):  # a row of train.csv in a run of any length (an end off this grid has one of its own)
    return step % cfg.log_every == 0 or step in EARLY_ROWS and step < cfg.log_every


def train(cfgs, wandb=None):
    """Train the seeds of cfgs (one setting) in one process: 'finished', 'diverged' (a seed's numbers turned non-finite)
    or the signal that stopped it. A run with a checkpoint goes on with the numbers of a run that never stopped.
    wandb: wandb_settings' W&B project and group, where each run's files are logged as well."""
    cfg = cfgs[0]
    env = make_env(cfg.task)  # its spaces check the data, and it names the task goals
    observations, data, place = placed_dataset(cfg, env)
    task_names = [task['task_name'] for task in env.unwrapped.task_infos]
    shapes = dict(data, observations=jax.ShapeDtypeStruct(observations.shape, observations.dtype))
    carry = init_carry(cfgs, observations.shape[1:], data['actions'].shape[-1], shapes)
    runs = Runs(cfgs, carry, task_names, wandb)
    carry = runs.carry  # fresh, or the checkpoint's
    step = runs.step
    chunks = []  # (steps, seconds) of every chunk: its speed sizes the next one
    zeros = jax.tree.map(jnp.zeros_like, carry.sums)
    batches = HostBatches(observations, data, carry.state.rng, cfg) if place[0] == 'host' else None
    at_once = environments_at_once(cfgs)
    announce(cfgs, observations, data, place, batches, step, at_once)
    pool = EvalPool(cfg, at_once)
    with StopSignals(runs.path(i, 'checkpoint.npz') for i in range(len(cfgs))) as stop:
        # compiled before the bar starts: its rate and ETA count updates only
        call_hearing_signals(compile_update, carry, data, cfg, batches and batches.shapes)
        line = ProgressLine(cfg, runs, step, carry.sums, chunks)
        bar = progress_bar(cfg.steps, step, line=line)
        try:
            if step and cfg.eval_episodes and due(step, cfg.eval_every, cfg) and runs.last_evaluated < step:
                runs.evaluate(pool, carry.state.params, step, stop, bar)  # the stop came during this evaluation
            while step < cfg.steps and not stop.received:
                start = time.perf_counter()
                # with the data on the host: this chunk's observations, gathered there while the last chunk trained
                num, gathered = batches.next(step, chunks) if batches else (chunk_steps(step, cfg, chunks), None)
                previous = carry
                carry = call_hearing_signals(train_chunk, carry, data, num, cfg, None, gathered)
                chunks.append((num, time.perf_counter() - start))
                if np.asarray(carry.diverged_at).any():  # the one value read back from every chunk
                    return runs.diverged(previous, carry, bar)
                step += num
                row_due = logged(step, cfg) or step == cfg.steps
                sums = carry.sums
                if row_due:  # an end off the grid keeps its sums: --steps may grow
                    runs.write_rows(carry.sums, step)
                    carry = carry._replace(sums=zeros) if logged(step, cfg) else carry
                line.trained(step, sums, carry.sums)  # read only when a line is shown
                shown = bar.update(num)
                if row_due and not shown:  # one line of progress at each row of train.csv, and only one
                    bar.refresh()
                if cfg.eval_episodes and due(step, cfg.eval_every, cfg):
                    runs.evaluate(pool, carry.state.params, step, stop, bar)
                if due(step, cfg.save_every, cfg):
                    runs.save(carry)
        except InterruptedError:  # run_episodes heard the stop
            pass
        finally:
            bar.close()
            pool.close()
            if batches:
                batches.close()
        if stop.received:
            return runs.stopped(carry, step, stop.received)
        return runs.finish(step, steps_per_s(chunks))  # a stop now: the end is written


# ================================================================================================================
# TRY NOT TO MODIFY: how a run is run. Flags and hparams.json into a Config, the command line, reading and checking
# the dataset file, run folders, resume, checkpoints, signals and worker processes. For a given Config nothing here
# changes a number; no function above the fence names one defined here but the run loop, train.
# ================================================================================================================

# ---------------------------------------------------------------- Settings: hparams.json, the preset and the flags


class UserError(Exception):
    """Bad input: printed as one line, exit code 2."""


SEED_LIMIT = 2**32  # a seed is a uint32, which numpy's generators and JAX's keys both take as it is


CHECKS = [  # (field, test, message): a value that cannot run is refused in one line
    *[
        (name, lambda v: v is None or v >= 1, 'must be at least 1')
        for name in (
            'n',
            'k',
            'batch_size',
            'steps',
            'log_every',
            'eval_every',
            'save_every',
            'max_episode_steps',
            'eval_workers',
            'eval_envs',
        )
    ],
    *[(name, lambda v: 0 < v < 1, 'must lie in (0, 1)') for name in ('expectile', 'discount')],
    ('lr', lambda v: v > 0, 'must be positive'),
    ('eval_episodes', lambda v: v >= 0, 'must not be negative'),
    ('seed', lambda v: 0 <= v < SEED_LIMIT, f'must be a whole number from 0 to {SEED_LIMIT - 1}'),
    ('dataset_on', lambda v: v in ('auto', 'device', 'host'), "must be 'auto', 'device' or 'host'"),
]


def load_hparams():
    with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), 'hparams.json')) as f:
        return json.load(f)


def registries(agent):
    """The registry of each choice of a run: its value target's (of its agent) and its actor losses'."""
    return dict(value_target=TARGETS[agent], low_actor=LOW_ACTOR_LOSSES, high_actor=HIGH_ACTOR_LOSSES)


def check_registered(cfg, where):
    """A run's agent, value target and actor losses are registered in this ota.py: a run recorded by a copy that
    has other entries is refused in one line, naming its choice and the registered ones."""
    if cfg.agent not in TARGETS:
        raise UserError(f"{where} records --agent {cfg.agent}, which this ota.py does not have: 'ota' or 'hiql'")
    for name, registry in registries(cfg.agent).items():
        if getattr(cfg, name) not in registry:
            raise UserError(
                f'{where} records --{name} {getattr(cfg, name)}, which this ota.py does not register: '
                f'{", ".join(registry)}'
            )


def chosen(flags, hparams):
    """The task, agent, preset and value target that the flags choose, each refused in one line where it is unknown
    or does not go with the others (the actor losses too)."""
    agent = flags.get('agent', 'ota')
    preset = flags.get('preset')
    task = flags.get('task', Config.task).removesuffix('-v0')
    if task not in hparams:
        close = difflib.get_close_matches(task, list(hparams), n=3, cutoff=0.5)
        raise UserError(f'unknown task {task!r}' + (f'; did you mean {", ".join(close)}?' if close else ''))
    if agent not in TARGETS:
        raise UserError(f"unknown --agent {agent!r}: choose 'ota' or 'hiql'")
    if preset not in (None, 'unified', *PRESETS):
        raise UserError(f'unknown --preset {preset!r}: choose {", ".join(PRESETS)} or unified')
    if preset == 'unified' and (agent != 'ota' or 'unified' not in hparams[task]):
        raise UserError(
            '--preset unified is for --agent ota on the tasks of tab:hyper-tuning: '
            + ', '.join(name for name, entry in hparams.items() if 'unified' in entry)
        )
    default_target = list(TARGETS[agent])[0]
    target = flags.get('value_target', default_target)
    if target not in TARGETS[agent] and any(target in TARGETS[other] for other in TARGETS):
        raise UserError(f'--value_target {target} does not go with --agent {agent}: choose {", ".join(TARGETS[agent])}')
    for name, registry in registries(agent).items():
        choice = flags.get(name, target if name == 'value_target' else getattr(Config, name))
        if choice not in registry:
            raise UserError(
                f'unknown --{name} {choice!r}: choose {", ".join(registry)}'
                + (f' (--agent {agent})' if name == 'value_target' else '')
            )
    if agent == 'hiql' and (target == default_target) == ('n' in flags):  # HIQL's n: its ablations' only
        raise UserError(
            '--n sets the OTA option length and has no effect with --agent hiql'
            if 'n' in flags
            else f'--value_target {target} needs --n (tab:diff_gamma: 15 AntMaze, 20 HumanoidMaze)'
        )
    return task, agent, preset, target


def frozen(value):
    """A setting as Config holds it: JSON's and hparams.json's lists (of lists) as tuples, which jit can hash."""
    return tuple(frozen(item) for item in value) if isinstance(value, list) else value


def settings(flags, hparams, resume=False, recorded=None):
    """One Config per seed, each setting the last one given by: Config's defaults, the task's hparams.json block
    ('ota'; 'hiql' for --agent hiql), --preset, the flags, and with --resume the run in --out. recorded(out) gives
    the Config that a run folder recorded, or None where it holds no run (ota.py's command line passes
    read_recorded; None: no run folder is read)."""
    flags = dict(flags)
    seeds = flags.pop('seeds', None)
    task, agent, preset, target = chosen(flags, hparams)
    values = {'n': 1, **hparams[task][agent]}  # HIQL has no options: its target is eq. 3's with n = 1
    if preset == 'unified':  # "the same hyperparameters as HIQL, except for n", with the table's n, k, betas
        values.update(hparams[task]['hiql'], **{k: hparams[task]['unified'][k] for k in ('n', 'k', 'beta_h', 'beta_l')})
    values.update(PRESETS.get(preset, {}))
    values.update(flags, task=task, value_target=target)
    values = {key: frozen(v) for key, v in values.items()}
    if seeds and 'seed' in flags:
        raise UserError('give --seed or --seeds, not both')
    if seeds and len(seeds) > 1 and '{seed}' not in values.get('out', '{seed}'):
        raise UserError(f'--out {values["out"]} is one folder for {len(seeds)} seeds: put {{seed}} in it')
    cfgs = []
    for seed in seeds or [values.get('seed', 0)]:
        cfg = Config(**dict(values, seed=seed, out=None))
        out = values.get('out') or os.path.join('runs', task, run_name(cfg) + '_seed{seed}')
        out = out.replace('{seed}', str(seed))
        save_every = cfg.save_every or cfg.eval_every
        cfg = dataclasses.replace(cfg, out=out, save_every=save_every)
        before = recorded(cfg.out) if recorded else None
        if before is not None:
            if not resume:
                raise UserError(f'{cfg.out} already holds a run; pass --resume to continue it, or another --out')
            check_registered(before, os.path.join(cfg.out, 'config.json'))
            cfg = resumed_settings(cfg, before, flags)
        for name, test, message in CHECKS:
            if not test(getattr(cfg, name)):
                raise UserError(f'--{name} {message}, got {getattr(cfg, name)}')
        mismatch = (
            changed_settings(run_identity(cfgs[0]), dataclasses.replace(cfg, seed=cfgs[0].seed)) if cfgs else None
        )
        if mismatch:  # one compiled step serves all seeds: they must share every other setting
            raise UserError(
                f'--seeds: {cfg.out} was recorded with other settings than {cfgs[0].out} '
                f'({"; ".join(mismatch)}); resume them one at a time'
            )
        cfgs.append(cfg)
    return cfgs


def variant(cfg):
    """What sets a run apart from its agent's baseline, in the order value target, low actor, high actor, then each
    names_run field (flag) of another value than its default: e.g. ['nstep', 'low-ddpgbc', 'alpha5.0']. A run of a
    new target, actor loss or hyperparameter is named and labelled by them."""
    choices = [
        (cfg.value_target, list(TARGETS[cfg.agent])[0] if cfg.agent in TARGETS else None, ''),
        (cfg.low_actor, list(LOW_ACTOR_LOSSES)[0], 'low-'),
        (cfg.high_actor, list(HIGH_ACTOR_LOSSES)[0], 'high-'),
    ]
    named = [
        f'{f.name}{flag_form(getattr(cfg, f.name))}'
        for f in dataclasses.fields(cfg)
        if f.metadata['names_run'] and getattr(cfg, f.name) != f.default
    ]
    return [prefix + choice for choice, default, prefix in choices if choice != default] + named


def run_name(cfg):
    """The default run folder's name before the seed: the agent, what sets the run apart (variant), n, and the preset
    where one is given: no variant takes the baseline's folder."""
    choices = ''.join(f'_{choice}' for choice in variant(cfg))
    return f'{cfg.agent}{choices}_n{cfg.n}' + (f'_{cfg.preset}' if cfg.preset else '')


RUN_ONLY = ('dataset_dir', 'dataset_on', 'out', 'eval_workers', 'eval_envs')  # settings that change no number


def run_identity(cfg):
    """The settings that make a run what it is (JSON types): a resumed run and its checkpoint must agree on them."""
    return json.loads(json.dumps({k: v for k, v in dataclasses.asdict(cfg).items() if k not in RUN_ONLY}))


def changed_settings(recorded, cfg):
    """'key: recorded -> new' for each setting of run_identity that differs. A setting that the record lacks (one
    added to Config since) reads as its default, as read_config reads it."""
    defaults = run_identity(Config())
    return [
        f'{k}: {recorded.get(k, defaults.get(k))} -> {v}'
        for k, v in run_identity(cfg).items()
        if recorded.get(k, defaults.get(k)) != v
    ]


def recorded_config(recorded):
    """The Config of a run's recorded settings (config.json's, as read_config checks them): a setting added to ota.py
    since takes its default, and a run recorded before --value_target trained its agent's first target."""
    fields = {f.name for f in dataclasses.fields(Config)}
    cfg = Config(**{key: frozen(v) for key, v in recorded.items() if key in fields})
    if cfg.value_target or cfg.agent not in TARGETS:
        return cfg
    return dataclasses.replace(cfg, value_target=list(TARGETS[cfg.agent])[0])


def resumed_settings(cfg, recorded, flags):
    """--resume: every setting of the recorded Config, dataset_dir included, but those of RUN_ONLY that the command
    line gives, and --steps where it is larger: the run goes on. A flag that contradicts another recorded setting is
    refused."""
    given = [k for k in (*RUN_ONLY, 'steps') if k in flags]
    if 'steps' in flags and cfg.steps < recorded.steps:
        raise UserError(f'--resume: {cfg.out} was run for {recorded.steps} steps; --steps {cfg.steps} would cut it')
    conflicts = [
        f'--{k} {getattr(cfg, k)} (recorded: {getattr(recorded, k)})'
        for k in flags
        if k not in given and getattr(cfg, k) != getattr(recorded, k)
    ]
    if conflicts:
        raise UserError(f'--resume: {cfg.out} was run with other settings: {", ".join(conflicts)}')
    save_every = recorded.save_every or recorded.eval_every  # as settings resolves it
    return dataclasses.replace(
        recorded, **dict({k: getattr(cfg, k) for k in given}, out=cfg.out, save_every=save_every)
    )


# ------------------------------------------------------------------------------------------------ Chunks of updates


CHUNK_SECONDS = 5  # a chunk of updates lasts about this long, so that a stop is acted on soon


def steps_per_s(chunks):
    """The training speed of a sitting's chunks, (steps, seconds) each, compilation left out (None: none ran)."""
    seconds = sum(duration for _, duration in chunks)
    return round(sum(num for num, _ in chunks) / seconds, 2) if seconds else None


def chunk_steps(step, cfg, chunks, most=None):
    """Steps up to the next row, evaluation, checkpoint or the end, and no more than about CHUNK_SECONDS at the
    speed of the last of chunks [(steps, seconds), ...], nor than `most`. The first chunk, with no speed to go by,
    is one step."""
    by_time = max(1, int(CHUNK_SECONDS * chunks[-1][0] / chunks[-1][1])) if chunks else 1
    by_time = min(by_time, most or by_time)
    ends = [
        cfg.steps,
        *[(step // every + 1) * every for every in (cfg.log_every, cfg.eval_every, cfg.save_every)],
        *[row for row in EARLY_ROWS if row > step],
    ]
    return updates_per_call(cfg, min(by_time, *(end - step for end in ends)))


# ----------------------------------------------------------------------------------------------------- The command line
def parse_seeds(text):
    seeds = tuple(int(s) for s in text.split(',') if s.strip().isdigit() and int(s) < SEED_LIMIT)
    if len(seeds) != len(text.split(',')) or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(
            f'malformed --seeds {text!r}: expected distinct whole numbers from 0 to {SEED_LIMIT - 1}, such as 0,1,2'
        )
    return seeds


class Parser(argparse.ArgumentParser):
    def error(self, message):
        unknown = message.split('unrecognized arguments: ')[-1].split()[0] if 'unrecognized' in message else ''
        close = difflib.get_close_matches(unknown, [o for a in self._actions for o in a.option_strings], n=1)
        several = any('--seeds' in action.option_strings for action in self._actions)
        hint = '; for several seeds give --seeds 0,1' if several and message.startswith('argument --seed:') else ''
        raise UserError(message + (f'; did you mean {close[0]}?' if close else '') + hint)


def parse_hidden(text):
    """--hidden's sizes (the one tuple flag): positive whole numbers, comma-separated."""
    sizes = tuple(int(s) for s in text.split(',') if s.strip().isdigit())
    if len(sizes) != len(text.split(',')) or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f'malformed --hidden {text!r}: expected positive integers such as 512,512,512')
    return sizes


def flag_form(value):
    """A default as its flag is written: 512,512,512 for a tuple."""
    return ','.join(map(str, value)) if isinstance(value, tuple) else value


def parse_args(argv=None):
    """The flags given on the command line only (settings fills in the rest), and the actions."""
    parser = Parser(description='Train and evaluate OTA (or HIQL) on an OGBench dataset.')
    from_table = {key for entry in load_hparams().values() for key in entry['ota']}
    for f in [f for f in dataclasses.fields(Config) if f.metadata['flag']]:
        default = (
            ' (default: from hparams.json)'
            if f.name in from_table
            else ('' if f.default is None or 'default' in f.metadata['help'] else f' (default: {flag_form(f.default)})')
        )
        registered = ''  # the names of a registry, which a new target or actor loss joins with its entry
        if f.name == 'value_target':
            registered = '; registered: ' + '; '.join(f'{agent}: {", ".join(TARGETS[agent])}' for agent in TARGETS)
        if f.name in ('low_actor', 'high_actor'):
            registry = LOW_ACTOR_LOSSES if f.name == 'low_actor' else HIGH_ACTOR_LOSSES
            registered = '; registered: ' + ', '.join(registry)
        parser.add_argument(
            f'--{f.name}',
            default=argparse.SUPPRESS,
            help=f.metadata['help'] + registered + default,
            type=f.metadata['type'] or (parse_hidden if f.type is tuple else type(f.default)),
        )
    parser.add_argument(
        '--seeds',
        type=parse_seeds,
        default=argparse.SUPPRESS,
        metavar='S,S,...',
        help='train these seeds in one process, each into its own run folder',
    )
    for name, description in (
        (
            'resume',
            'continue the run in --out from its checkpoint, with its recorded settings (start '
            'it if there is none); with a larger --steps, train a finished run longer',
        ),
        ('list_tasks', "print each task with its run folder's name and its dataset file under these flags, and exit"),
        ('download', "download --task's two dataset files into --dataset_dir where they are missing, and exit"),
        ('allow_cpu', 'train on the CPU even where this process was given a GPU that JAX does not see'),
    ):
        parser.add_argument(f'--{name}', action='store_true', default=argparse.SUPPRESS, help=description)
    for name, description in WANDB_FLAGS.items():
        parser.add_argument(
            f'--{name}', default=argparse.SUPPRESS, metavar=name.split('_')[-1].upper(), help=description
        )
    return vars(parser.parse_args(argv))


WANDB_FLAGS = {  # the W&B run's settings, as wandb.init takes them: they change no number, and no run folder's name
    'wandb': 'log config.json, every row of train.csv and eval.csv, and summary.json to this W&B project',
    'wandb_entity': "the W&B entity (user or team) of --wandb (default: W&B's own)",
    'wandb_group': "the W&B group (default: TASK/the run folder's name before _seed)",
    'wandb_mode': "'online', 'offline' (wandb sync later) or 'disabled' (default: WANDB_MODE, else online)",
}


def main(argv=None):
    """Bad input: one line and exit code 2. Otherwise train's status: 0 finished, 1 a seed diverged, 128 + the
    signal's number when a signal stopped the run."""
    try:
        flags = parse_args(argv)
        hparams = load_hparams()
        resume = flags.pop('resume', False)
        list_tasks = flags.pop('list_tasks', False)
        download = flags.pop('download', False)
        allow_cpu = flags.pop('allow_cpu', False)
        wandb = wandb_settings({name: flags.pop(name) for name in WANDB_FLAGS if name in flags})
        if list_tasks:
            return print_tasks(flags, hparams)
        cfgs = settings(flags, hparams, resume, recorded=read_recorded)
        if download:
            return print(f'{cfgs[0].task}: ' + ', '.join(fetch_dataset(cfgs[0])))
        check_gpu_used(allow_cpu)
        hold_run_folders(cfgs)
        cfgs = still_to_train(cfgs)
        status = train(cfgs, wandb) if cfgs else 'finished'
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # all is written: a stop now would only change the exit status
    except UserError as e:
        release_made_folders()
        print(f'ota.py: error: {e}', file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:  # before the run's own signal handling, or after it: nothing half-written is kept
        release_made_folders()
        print('ota.py: interrupted (SIGINT); what was written is whole, continue with --resume', file=sys.stderr)
        sys.exit(128 + signal.SIGINT)
    except BrokenPipeError:  # the reader of stdout has gone (ota.py --list_tasks | head): nothing more to tell it
        release_made_folders()
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # Python's own flush at exit stays quiet
        sys.exit(128 + signal.SIGPIPE)
    if status != 'finished':
        sys.exit(1 if status == 'diverged' else 128 + signal.Signals[status])


# ------------------------------------------------------- The dataset: loaded by ogbench, checked before anything trains


def load_dataset(cfg, split='', env=None, check_spaces=True):
    """The compact training dataset (split '-val': the validation set) through ogbench's own loader, checked
    against the task's environment `env` (made here if None) before anything trains. check_spaces=False leaves out
    the check of the shapes against the environment's spaces, and the environment (a benchmark of the update
    alone); the rows and the finite check stay."""
    import_ogbench()
    name = f'{cfg.task}-v0'
    folder = os.path.expanduser(cfg.dataset_dir)
    path = os.path.join(folder, f'{name}{split}.npz')
    if not os.path.isdir(folder) and cfg.dataset_dir != Config.dataset_dir:  # OGBench's own folder it may create
        raise UserError(f'--dataset_dir {cfg.dataset_dir} does not exist')
    if os.path.isdir(folder) and not os.access(folder, os.R_OK | os.X_OK):  # its files would seem missing
        raise UserError(f'--dataset_dir {cfg.dataset_dir} cannot be read (permission denied)')
    if not os.path.exists(path):
        fetch_dataset(cfg)
    headers = array_headers(path)
    if check_spaces:
        check_dataset_layout(path, headers, env or make_env(cfg.task), cfg)
    elif len({headers[name][0][:1] for name in DATASET_ARRAYS}) > 1:
        raise UserError(f'{path}: its arrays have different numbers of rows')
    try:
        dataset = read_compact_dataset(path, ob_dtype=observation_dtype(cfg))
    except (zipfile.BadZipFile, zlib.error, ValueError, EOFError, KeyError, OSError, TypeError) as e:
        raise UserError(
            f'{path} is not an OGBench dataset (its arrays cannot be read: {type(e).__name__}: {e})'
        ) from None
    check_finite(path, dataset)
    return dataset


def fetch_dataset(cfg):
    """The task's two OGBench files (NAME.npz and NAME-val.npz) in --dataset_dir, downloaded by ogbench where
    missing, or a UserError that says how to make them. One process downloads a dataset at a time: ogbench writes
    each file to NAME.npz.tmp, which two runs starting together (a job array) would write at once. A process that
    finds the download under way waits for it, then finds the files there and downloads nothing."""
    name = f'{cfg.task}-v0'
    folder = os.path.expanduser(cfg.dataset_dir)
    files = [os.path.join(folder, f'{name}{split}.npz') for split in ('', '-val')]
    try:
        os.makedirs(folder, exist_ok=True)
        with open(os.path.join(folder, f'.{name}.download.lock'), 'a+') as lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                print(f'waiting for another process to download {name} into {folder}', file=sys.stderr, flush=True)
                fcntl.flock(lock, fcntl.LOCK_EX)
            if not all(os.path.exists(path) for path in files):
                import_ogbench().download_datasets([name], folder)
            remove_if_there(lock.name)  # the files are there: no process needs the lock again
    except OSError as e:
        raise UserError(
            f'{name}.npz is not in {folder} and could not be downloaded ({getattr(e, "reason", e)}); '
            f'make it here: `python tools/make_dataset.py {cfg.task} --dataset_dir {cfg.dataset_dir}` (its --list '
            'says how long each dataset takes, and where that is hours it starts by naming a small set of minutes), '
            f"or copy in the files of ogbench.download_datasets(['{name}'])"
        ) from None
    return files


DATASET_ARRAYS = ('observations', 'actions', 'terminals')  # what ogbench's loader reads from a dataset file
PIECE_BYTES = 64 * 2**20  # the dataset is read, and checked, this much of an array at a time


def read_compact_dataset(path, ob_dtype):
    """ogbench.utils.load_dataset(path, ob_dtype, compact_dataset=True): the same arrays, of the same dtypes
    (test_the_loader_gives_ogbenchs_arrays), read with the memory of the arrays alone. ogbench's loader reads each
    array whole and casts it; here each is read a piece at a time into its own 64-byte-aligned array, which
    jax.device_put takes without a copy on a CPU. Then ogbench's compact rule (compact)."""
    with zipfile.ZipFile(path) as archive:
        dtypes = dict(observations=ob_dtype, actions=np.float32, terminals=np.float32)
        dataset = {name: read_array(archive, name, dtype) for name, dtype in dtypes.items()}
    check_episodes(path, dataset['terminals'])
    return compact(dataset)


def check_episodes(path, terminals):
    """The rows are a set of episodes, as OGBench writes them: each terminal is 0 or 1, 1 on an episode's last row,
    the last row ends an episode, and some episode has two rows or more (a row whose next row is in its episode,
    which the sampler draws). Data that breaks one of these still loads in ogbench's loader, and trains into numbers
    of no meaning (terminals of 0.5, or one trajectory made of many episodes): it is refused, naming the first bad
    row."""
    bad = np.flatnonzero((terminals != 0) & (terminals != 1))
    if len(bad):
        raise UserError(
            f'{path}: terminals holds {terminals[bad[0]]:g} at row {bad[0]}; a terminal is 1 on the last row of an '
            'episode and 0 on every other row'
        )
    if len(terminals) < 2:
        raise UserError(
            f'{path}: it has {len(terminals)} row{"s" * (len(terminals) != 1)}; a dataset needs two or more'
        )
    if terminals[-1] != 1:
        ends = np.flatnonzero(terminals)
        said = f'the last terminal is at row {ends[-1]}' if len(ends) else 'no row has a terminal'
        raise UserError(
            f'{path}: its last row {len(terminals) - 1} ends no episode (terminals 0; {said}): each episode ends '
            'with a terminal 1, or its rows run into the next'
        )
    if terminals.all():
        raise UserError(f'{path}: every episode is one row long (every terminal is 1); the sampler needs two rows')


def aligned_empty(shape, dtype):
    """An uninitialised array whose data starts on a 64-byte boundary, as XLA's CPU buffers do: jax.device_put then
    takes it without a copy (an array of numpy's own 16-byte alignment it copies)."""
    size = math.prod(shape) * np.dtype(dtype).itemsize
    raw = np.empty(size + 64, np.uint8)
    start = -raw.ctypes.data % 64
    return raw[start : start + size].view(dtype).reshape(shape)


def read_npy_header(f):
    """(shape, fortran_order, dtype) from the header of an .npy file open at its start; f is left at the data."""
    version = np.lib.format.read_magic(f)
    read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    return read_header(f)


def read_array(archive, name, dtype):
    """Array `name` of an open .npz archive as `dtype`, in aligned_empty memory, read PIECE_BYTES at a time: a
    piece of the file is converted into its place, so that no second copy of the array is ever held."""
    with archive.open(f'{name}.npy') as f:
        shape, fortran_order, stored = read_npy_header(f)
        if stored.hasobject:
            raise ValueError(f'{name} holds Python objects')
        if not shape:
            raise ValueError(f'{name} has no rows')
        out = aligned_empty(shape, dtype)
        for start, piece in array_pieces(f, name, shape, fortran_order, stored):
            out[start : start + len(piece)] = piece
    return out


def array_pieces(f, name, shape, fortran_order, stored):
    """(first row, rows) pieces of an .npy array from f, open at its data, PIECE_BYTES of the file at a time, in
    the stored dtype. An array written column by column comes whole (OGBench's files are written row by row)."""
    row_bytes = math.prod(shape[1:]) * stored.itemsize
    if fortran_order:
        yield 0, np.frombuffer(f.read(shape[0] * row_bytes), stored).reshape(shape[::-1]).T
        return
    rows = max(1, PIECE_BYTES // max(1, row_bytes))
    for start in range(0, shape[0], rows):
        count = min(rows, shape[0] - start)
        piece = f.read(count * row_bytes)
        if len(piece) < count * row_bytes:
            raise EOFError(f'{name} ends before its {shape[0]} rows')
        yield start, np.frombuffer(piece, stored).reshape(count, *shape[1:])


PIXEL_STEPS_PER_S = 0.08  # OTA's update on pixels at --preset cpu, two cores: performance.md


def ogbench_episodes(task):
    """The episodes and rows per episode of OGBench's dataset of `task` (its commands.sh, as tools/make_dataset.py
    makes it), and its family; None for a task that the tool does not make. The start-up line says where a dataset
    is smaller."""
    robot, rest = task.split('-', 1)
    if robot in ('pointmaze', 'antmaze'):
        if rest.endswith('-stitch'):
            return robot, 5000, 201
        if rest.endswith('-explore'):
            return robot, 10000, 501
        return (robot, 500, 2001) if rest.startswith('giant') else (robot, 1000, 1001)
    environment = re.sub(r'^visual-|-(play|noisy)$', '', task)
    sizes = {'cube-triple': 3000, 'cube-quadruple': 5000, 'puzzle-4x5': 3000, 'puzzle-4x6': 5000}
    if environment.startswith(('cube-', 'scene', 'puzzle-')):
        family = 'visual' if task.startswith('visual-') else 'manipulation'
        return family, sizes.get(environment, 1000), 1001
    return None


def array_headers(path):
    """{name: (shape, dtype)} of the arrays of an .npz file, read from each array's header only (no data)."""
    try:
        with zipfile.ZipFile(path) as archive:
            headers = {}
            for entry in archive.namelist():
                if not entry.endswith('.npy'):
                    continue
                with archive.open(entry) as f:
                    shape, _, dtype = read_npy_header(f)
                headers[entry.removesuffix('.npy')] = (shape, dtype)
    except zipfile.BadZipFile:
        raise UserError(
            f'{path} is not an OGBench dataset (not a .npz archive of arrays; truncated or damaged)'
        ) from None
    except (ValueError, EOFError, OSError) as e:
        raise UserError(f'{path} is not an OGBench dataset (an array header cannot be read: {e})') from None
    missing = [name for name in DATASET_ARRAYS if name not in headers]
    if missing:
        raise UserError(f'{path} is not an OGBench dataset (it has no {missing[0]!r} array)')
    return headers


def check_dataset_layout(path, headers, env, cfg):
    """Every array has one row per step, observations have the environment's shape (and uint8 pixels for an
    encoder), and actions the action space's width: data of the wrong shape is refused before anything trains."""
    rows = {name: shape[0] if shape else 0 for name, (shape, _) in headers.items()}
    if len(set(rows[name] for name in DATASET_ARRAYS)) > 1:
        counts = ', '.join(f'{name} {rows[name]}' for name in DATASET_ARRAYS)
        raise UserError(f'{path}: its arrays have different numbers of rows ({counts})')
    obs_shape, obs_dtype = headers['observations']
    expected = tuple(env.observation_space.shape)
    if tuple(obs_shape[1:]) != expected:
        raise UserError(
            f'{path}: observations have shape {tuple(obs_shape[1:])} per row; {cfg.task} observes {expected}'
        )
    if cfg.encoder and obs_dtype != np.uint8:
        raise UserError(f'{path}: observations are {obs_dtype}; the pixels of {cfg.task} are uint8')
    action_shape, action_dtype = headers['actions']
    if tuple(action_shape[1:]) != tuple(env.action_space.shape):
        raise UserError(
            f'{path}: actions have shape {tuple(action_shape[1:])} per row; {cfg.task} acts with '
            f'{tuple(env.action_space.shape)}'
        )
    if action_dtype.kind != 'f':
        raise UserError(f'{path}: actions are {action_dtype}; {cfg.task} takes continuous (float) actions')


def check_finite(path, dataset):
    """Every float of the loaded dataset is finite; the error names the array and its first bad row. Each array is
    checked PIECE_BYTES at a time, so that the check holds no array of the dataset's size."""
    for name, array in dataset.items():
        if array.dtype.kind != 'f':
            continue
        rows = max(1, PIECE_BYTES // max(1, array[:1].nbytes))
        for start in range(0, len(array), rows):
            finite = np.isfinite(array[start : start + rows]).reshape(-1, math.prod(array.shape[1:])).all(1)
            if not finite.all():
                raise UserError(f'{path}: {name} holds a non-finite value at row {start + int(np.argmin(finite))}')


# --------------------------------------------------------------------------------------- What a run prints at its start


DEVICE_SHARE = 0.5  # --dataset_on auto: observations over this share of the device's memory stay on the host


def dataset_place(cfg, observations):
    """Where the observations are kept, 'device' or 'host', and why. --dataset_on auto: on a CPU, the device, whose
    memory is the host's, so that the data is held once (device_dataset); on an accelerator, the host where the
    observations would take more than DEVICE_SHARE of the memory that the device gives JAX. The rest of that memory
    goes to the update: the parameters, Adam's moments, a batch's activations (a pixel batch's encoders are the
    largest) and XLA's scratch space, which JAX's default of 75% of a GPU's memory must hold beside the data."""
    if cfg.dataset_on != 'auto':
        return cfg.dataset_on, 'as asked'
    device = jax.devices()[0]
    if device.platform == 'cpu':
        return 'device', "on a CPU the device's memory is the host's"
    limit = (device.memory_stats() or {}).get('bytes_limit')
    if not limit:
        return 'device', f'{device.platform} gives no memory figure'
    share = observations.nbytes / limit
    word = 'over' if share > DEVICE_SHARE else 'within'
    return 'host' if share > DEVICE_SHARE else 'device', (
        f"{share:.0%} of {device.platform}'s {limit / 2**30:.1f} GiB, {word} DEVICE_SHARE {DEVICE_SHARE:.0%}"
    )


def placed_dataset(cfg, env):
    """The dataset read and checked, and placed as --dataset_on says (dataset_place): the observations (on the
    device, or in host memory), what the jitted update reads (device_dataset) and (place, why)."""
    dataset = load_dataset(cfg, env=env)
    place = dataset_place(cfg, dataset['observations'])
    data = device_dataset(dataset, observations_on_host=place[0] == 'host')
    observations = data['observations'] if place[0] == 'device' else dataset['observations']
    return observations, data, place  # on an accelerator, the host's copy of the device's goes with `dataset`


def announce(cfgs, obs, data, place, batches, step, at_once=None):
    """The data (its bytes and where they are kept: --dataset_on and why, and its episodes where they are well
    below OGBench's), the settings, and the scale, with a word on a run of more work (batch x width^2 x steps) than
    --preset cpu's on a CPU, and on pixels, which are GPU work at every preset: their speed on this CPU, from the
    one measured at --preset cpu (PIXEL_STEPS_PER_S) scaled by the batch, whose images the encoders read, and the
    time that the run's steps take at that speed. For pixels, or where --eval_envs is given, the evaluation's
    environments alive at once (at_once, environments_at_once) and, for pixels, the memory they take."""
    cfg = cfgs[0]
    episodes = obs.shape[0] - data['valid_rows'].shape[0]  # a row per episode is its final one, no valid row
    size = ogbench_episodes(cfg.task)
    fewer = (
        f", {episodes} of OGBench's {size[1]:,} episodes: a smaller set than the paper's"
        if size and episodes < 0.9 * size[1]
        else ''
    )

    def work(settings):
        return settings['batch_size'] * max(settings['hidden']) ** 2 * settings['steps']

    where, why = place
    held = (
        f'{obs.nbytes / 2**20:.0f} MiB on the host, gathered there up to {batches.capacity} update(s) at a time'
        if batches
        else f'{obs.nbytes / 2**20:.0f} MiB on {jax.devices()[0].platform}'
    )
    print(
        f'{cfg.task}: {obs.shape[0]} rows of {obs.dtype} {obs.shape[1:]}{fewer}, {held} '
        f'(--dataset_on {cfg.dataset_on}: '
        f'{where}, {why}); {cfg.agent} n={cfg.n} k={cfg.k} '
        f'beta_h={cfg.beta_h} beta_l={cfg.beta_l} gamma={cfg.discount} -> {", ".join(c.out for c in cfgs)}'
        + (f' (resumed at step {step})' if step else '')
    )
    cpus = os.cpu_count() or 1
    if cfg.encoder and jax.default_backend() == 'cpu':
        rate = PIXEL_STEPS_PER_S * cpus / 2 * PRESETS['cpu']['batch_size'] / cfg.batch_size
        note = (
            f'; GPU work at every preset: an image encoder trains at about {rate:.2g} steps/s on {cpus} CPUs, '
            f'{duration(cfg.steps / rate)} for {cfg.steps} steps (docs/performance.md)'
        )
    elif work(dataclasses.asdict(cfg)) > work(PRESETS['cpu']) and jax.default_backend() == 'cpu':
        note = '; a GPU-scale run on a CPU (--preset cpu fits one)'
    else:
        note = ''
    episodes = len(cfgs) * cfg.eval_episodes
    if at_once and (cfg.encoder or at_once < episodes):
        memory = ''
        if cfg.encoder:
            available = available_memory()
            free = f' of the {available / 2**30:.1f} GiB available' if available else ''
            memory = f', about {at_once * VISUAL_ENV_BYTES / 2**30:.1f} GiB{free} (VISUAL_ENV_BYTES each)'
        asked = '--eval_envs' if cfg.eval_envs else 'the default of --eval_envs'
        print(f'evaluation: {at_once} of the {episodes} environments of a goal at a time ({asked}){memory}')
    preset = f', {cfg.preset} preset' if cfg.preset else ''
    print(
        f'scale: {cfg.steps} steps, batch {cfg.batch_size}, hidden {"x".join(map(str, cfg.hidden))}'
        f'{preset}{note}; compiling the update ...'
    )


def duration(seconds):
    """A time as a person reads it: minutes, hours or days."""
    if seconds >= 2 * 86400:
        return f'about {seconds / 86400:.2g} days'
    return f'about {seconds / 3600:.2g} h' if seconds >= 3600 else f'about {max(1, round(seconds / 60))} min'


# ---------------------------------------------------------------------------- Run folders, resume, checkpoints and logs


def read_config(run_dir):
    """The Config that a run folder recorded in config.json, its types checked (recorded_config fills what it lacks)."""
    if not os.path.isdir(run_dir):
        raise UserError(
            f'{run_dir} ' + ('is a file, not a run folder' if os.path.exists(run_dir) else 'does not exist')
        )
    recorded = read_summary(run_dir, 'config.json')
    if not recorded:
        raise UserError(f'{run_dir} is not a run folder: it has no readable config.json')
    fields = {f.name: f for f in dataclasses.fields(Config)}
    path = os.path.join(run_dir, 'config.json')
    kinds = {name: RECORDED_KINDS[str(f.type)] for name, f in fields.items()}
    for name, f in fields.items():  # a setting that a run cannot go without; a missing one with a default takes it
        if name not in MAY_BE_NULL and (name in recorded or f.default is None):
            kinds[name] = Needed(kinds[name])
    check_types(path, recorded, kinds)
    for name in (name for name, f in fields.items() if f.type is tuple and recorded.get(name) is not None):
        check_types(path, dict(enumerate(recorded[name])), dict.fromkeys(range(len(recorded[name])), (int, float)))
        if name in TUPLE_LENGTHS and len(recorded[name]) != TUPLE_LENGTHS[name]:
            raise UserError(
                f'{path}: its {name} has {len(recorded[name])} entries, not {TUPLE_LENGTHS[name]} (current, same '
                'trajectory, random): the file is damaged'
            )
    return recorded_config(recorded)


def read_recorded(out):
    """settings' `recorded`: the Config recorded in the run folder out, or None where out holds no run."""
    return read_config(out) if os.path.exists(os.path.join(out, 'config.json')) else None


def read_summary(run_dir, name='summary.json'):
    """A run folder's summary.json (or another of its JSON files), or {} where there is none yet; UserError where it
    cannot be read, is cut short or holds no JSON object, or a field of RECORDED_FIELDS is of another type. ota.py
    writes each file whole (write_json), so a file cut short is a damaged one."""
    path = os.path.join(run_dir, name)
    try:
        with open(path) as f:
            content = json.load(f)
    except FileNotFoundError:
        return {}
    except OSError as e:
        raise UserError(f'{path} cannot be read ({e.strerror})') from None
    except ValueError:
        raise UserError(f'{path} cannot be read (cut short, or not JSON): the file is damaged') from None
    if not isinstance(content, dict):
        raise UserError(f'{path} holds no JSON object but a {type(content).__name__}: the file is damaged')
    check_types(path, content, RECORDED_FIELDS.get(name, {}))
    return content


class Needed:
    """check_types: a field that must be there and not null, of `kinds` (as check_types takes them)."""

    def __init__(self, kinds):
        self.kinds = kinds


CODE_FIELDS = dict(ota_sha256=(str,), git_commit=(str,), git_dirty=(bool,), earlier=[(str,)])  # code_version's
RECORDED_FIELDS = {  # what ota.py reads back of a run's JSON files, with their types: an object's fields as a dict,
    # a list's items as [kinds]
    'summary.json': dict(status=(str,), steps=(int,), success=(int, float), wall_s=(int, float), code=CODE_FIELDS),
    # and Config's fields: read_config. A resume goes on from code's hash and its earlier ones (Runs)
    'config.json': dict(code=dict(CODE_FIELDS, ota_sha256=Needed((str,)), earlier=Needed([(str,)]))),
}
MAY_BE_NULL = (
    'preset',
    'value_target',
    'save_every',
    'max_episode_steps',
    'eval_workers',
    'eval_envs',
    'out',
    'encoder',
)
TUPLE_LENGTHS = dict(value_goal_ratio=3, actor_goal_ratio=3)  # (current, same trajectory, random)
RECORDED_KINDS = {  # Config's field types as JSON holds them
    "<class 'int'>": (int,),
    "<class 'float'>": (int, float),
    "<class 'str'>": (str,),
    "<class 'bool'>": (bool,),
    "<class 'tuple'>": (list,),
    'typing.Optional[str]': (str,),
}
KIND_NAMES = {int: 'a whole number', float: 'a number', str: 'a string', bool: 'true or false', list: 'a list'}


def check_types(path, content, kinds, within=''):
    """Each field of `content` named in `kinds` is None or of its kinds (true and false are no numbers), and the
    fields of an object and the items of a list are checked as kinds nests them (a dict of fields, a [kinds] of
    items): the readers index and iterate them. A Needed field is there and not None. UserError naming the file,
    the field and its value otherwise."""
    for name, allowed in kinds.items():
        value, field = content.get(name), f'{within}{name}'
        needed = isinstance(allowed, Needed)
        allowed = allowed.kinds if needed else allowed
        shape = (dict,) if isinstance(allowed, dict) else (list,) if isinstance(allowed, list) else allowed
        kind = 'an object' if shape == (dict,) else KIND_NAMES[shape[-1]]
        if needed and name not in content:
            raise UserError(f'{path} has no {field} ({kind}): the file is damaged')
        if needed and value is None:
            raise UserError(f'{path}: its {field} is null, not {kind}: the file is damaged')
        if value is not None and (not isinstance(value, shape) or isinstance(value, bool) and bool not in shape):
            raise UserError(f'{path}: its {field} is {json.dumps(value)}, not {kind}: the file is damaged')
        if isinstance(allowed, dict) and value is not None:
            check_types(path, value, allowed, f'{field}.')
        elif isinstance(allowed, list) and value is not None:
            items = {f'[{i}]': item for i, item in enumerate(value)}
            check_types(path, items, dict.fromkeys(items, allowed[0]), field)


def read_log(path, wanted=None):
    """The rows of a run's CSV log (train.csv, eval.csv) as ota.py wrote them, each a dict of its cells' text; []
    where there is none. A last line without its line end (a stop while it was written) is left out. UserError,
    naming the line, for a header without 'step', a row of the wrong length, a cell that is no number, or a step that
    is no whole number; and, given the header that the run writes (its columns in order), for another header: rows
    appended under it would be read as other figures."""
    try:
        with open(path, newline='') as f:
            text = f.read()
    except FileNotFoundError:
        return []
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f'{path} cannot be read ({e})') from None
    lines = list(csv.reader(text.splitlines(keepends=True)))
    if lines and not text.endswith('\n'):
        lines.pop()
    if not lines:
        return []
    header = lines[0]
    rows = []
    if 'step' not in header:
        raise UserError(f'{path} has no step column (its header is {",".join(header)!r}): the file is damaged')
    for number, cells in enumerate(lines[1:], 2):
        if len(cells) != len(header):
            raise UserError(f'{path} line {number} has {len(cells)} of its {len(header)} cells: the file is damaged')
        row = dict(zip(header, cells))
        bad = next((cell for cell in cells if not is_number(cell)), None)
        if bad is None and not row['step'].isdigit():
            bad = row['step']
        if bad is not None:
            raise UserError(f'{path} line {number} holds {bad!r}, not a number of its log: the file is damaged')
        rows.append(row)
    if wanted is not None and header != list(wanted):
        missing, foreign = [c for c in wanted if c not in header], [c for c in header if c not in wanted]
        what = '; '.join(
            [f'it lacks {", ".join(missing)}'] * bool(missing) + [f'it has {", ".join(foreign)}'] * bool(foreign)
        )
        raise UserError(
            f"{path} is not this run's log: {what or 'its columns are in another order'} (its header is "
            f'{",".join(header)!r}): put back the log that this run wrote, or train in another --out'
        )
    return rows


def is_number(text):
    try:
        float(text)
    except ValueError:
        return False
    return True


def rounded(success):
    """A success as printed: three decimals (a mean of episodes' 0 and 1 holds float noise such as
    0.44000000000000006)."""
    return 'none' if success is None else f'{success:.3f}'


def still_to_train(cfgs):
    """The runs still to train: a diverged one, or one finished at --steps, says so and is left untouched."""
    remaining = []
    for cfg in cfgs:
        summary = read_summary(cfg.out)
        diverged = summary.get('status') == 'diverged'
        finished = summary.get('status') == 'finished' and summary.get('steps', 0) >= cfg.steps
        if diverged or finished:
            print(
                f'{cfg.out} is {summary["status"]} (step {summary.get("steps")}, success '
                f'{rounded(summary.get("success"))}); '
                'nothing to do'
            )
        else:
            remaining.append(cfg)
    return remaining


HELD_LOCKS = {}  # the open lock files of this process, by path: each lock lasts as long as the process
MADE_FOLDERS = []  # the run folders that this process made


def hold_lock(path, what):
    """One writer per folder: take an exclusive OS lock (flock) on the file `path`, made if missing, for the rest of
    this process's life. The kernel drops it when the process ends, however it ends (SIGKILL included), so no stale
    lock is ever left. Held by another process: a UserError naming `what` and the holder's PID, and nothing written.
    A lock that this process holds already is kept (a second run in one process, as the tests make)."""
    key = os.path.realpath(path)
    if key in HELD_LOCKS:
        return HELD_LOCKS[key]
    try:
        handle = open(path, 'a+')
    except OSError as e:
        raise UserError(f'cannot write to {what}: {e.strerror}') from None
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        handle.seek(0)
        holder = handle.read().strip()
        handle.close()
        by = f'process {holder}' if holder.isdigit() else 'another process'
        raise UserError(f'{what} is in use by {by}; wait for it to end, or choose another folder') from None
    handle.seek(0)
    handle.truncate()
    handle.write(str(os.getpid()))
    handle.flush()
    HELD_LOCKS[key] = handle
    return handle


def release_lock(handle):
    """Give back a lock of hold_lock before the process ends (a tool that is done with a folder)."""
    HELD_LOCKS.pop(next((key for key, held in HELD_LOCKS.items() if held is handle), None), None)
    fcntl.flock(handle, fcntl.LOCK_UN)
    handle.close()


def hold_run_folders(cfgs):
    """Lock the run folder of every seed, or of none: a second process on any of them is refused before it writes,
    and the folders that this call made for a refused set are removed again."""
    for cfg in cfgs:
        if not os.path.isdir(cfg.out):
            missing = [os.path.abspath(cfg.out)]  # the run folder and each folder above it that makedirs makes
            while not os.path.exists(os.path.dirname(missing[-1])):
                missing.append(os.path.dirname(missing[-1]))
            try:
                os.makedirs(cfg.out)
            except OSError as e:
                raise UserError(f'cannot write to --out {cfg.out}: {e.strerror}') from None
            MADE_FOLDERS.extend(missing)
        hold_lock(os.path.join(cfg.out, '.lock'), f'--out {cfg.out}')
        for name in ('checkpoint.npz', 'config.json', 'summary.json'):  # what a kill in mid-write left, now stale
            remove_if_there(os.path.join(cfg.out, name + '.tmp'))


def release_made_folders():
    """A run refused before it wrote anything (bad data, a folder in use) leaves no folder of its own behind: each
    folder that this process made and that holds nothing but its lock is removed, then each folder above it that
    this process made and that is left empty (runs/<task>/), deepest first."""
    for folder in sorted(set(MADE_FOLDERS), key=lambda path: -path.count(os.sep)):
        if os.path.isdir(folder) and os.listdir(folder) in ([], ['.lock']):
            shutil.rmtree(folder, ignore_errors=True)


GPU_VARIABLES = ('CUDA_VISIBLE_DEVICES', 'SLURM_STEP_GPUS', 'SLURM_JOB_GPUS', 'SLURM_GPUS_ON_NODE')


def gpus_given():
    """'NAME=value' of the first variable that gives this process a GPU (CUDA's, or Slurm's for a task given one),
    or None."""
    for name in GPU_VARIABLES:
        value = os.environ.get(name, '').strip()
        if value not in ('', '-1', 'NoDevFiles') and not (name == 'SLURM_GPUS_ON_NODE' and value == '0'):
            return f'{name}={value}'
    return None


def check_gpu_used(allow_cpu):
    """A GPU given is a GPU used: a process given one (gpus_given) whose JAX sees none would train on the CPU, for
    days at the paper's settings. Refused, unless --allow_cpu, or JAX_PLATFORMS=cpu, says so."""
    given = gpus_given()
    if given is None or allow_cpu or os.environ.get('JAX_PLATFORMS', '').strip().lower() == 'cpu':
        return
    if jax.default_backend() == 'cpu':
        raise UserError(
            f'this process was given a GPU ({given}), but JAX sees none (jax {jax.__version__} finds only the CPU): '
            f'install its CUDA build (pip install "jax[cuda12]=={jax.__version__}"), or give --allow_cpu to train '
            'on the CPU anyway'
        )


def print_tasks(flags, hparams):
    """--list_tasks: 'task run_name dataset_file' for each task that these flags can run (run_all.sh reads it)."""
    lines = []
    error = None
    for task in hparams:
        try:
            cfg = settings(dict(flags, task=task), hparams)[0]
            dataset = os.path.join(os.path.expanduser(cfg.dataset_dir), f'{task}-v0.npz')
            lines.append(f'{task} {run_name(cfg)} {dataset}')
        except UserError as e:
            error = e
    if not lines:
        raise error
    print('\n'.join(lines))


def code_version():
    """A run's 'code': the SHA-256 of this ota.py, the commit of its git work tree (or None), whether that work tree
    differs from its commit (git_dirty; None without git), and 'earlier', the hashes of the run's earlier sittings."""
    here = os.path.abspath(__file__)
    folder = os.path.dirname(here)
    commit = None
    dirty = None
    if shutil.which('git'):
        commit = (
            subprocess.run(
                ['git', '-C', folder, 'rev-parse', '-q', 'HEAD'], capture_output=True, text=True
            ).stdout.strip()
            or None
        )
    if commit:
        changes = subprocess.run(
            ['git', '-C', folder, 'status', '--porcelain', '--untracked-files=no'], capture_output=True, text=True
        ).stdout
        dirty = bool(changes.strip())
    with open(here, 'rb') as f:
        return dict(ota_sha256=hashlib.sha256(f.read()).hexdigest(), git_commit=commit, git_dirty=dirty, earlier=[])


def save_checkpoint(path, tree, cfg, follows=()):
    """A pytree as named arrays, with the run's identity as JSON bytes, written to a temporary file and renamed:
    the previous checkpoint stays whole until the new one is, whenever the process is killed. follows: the logs
    whose rows the checkpoint follows (train.csv, eval.csv), put on disk before it is, so that a crash of the machine
    leaves no checkpoint ahead of its logs."""
    arrays = {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}
    try:
        for log in (log for log in follows if os.path.exists(log)):
            descriptor = os.open(log, os.O_RDONLY)
            try:
                os.fsync(descriptor)
            finally:
                os.close(descriptor)
        with open(path + '.tmp', 'wb') as f:
            np.savez(f, config=np.frombuffer(json.dumps(run_identity(cfg)).encode(), np.uint8), **arrays)
            f.flush()
            os.fsync(f.fileno())  # on disk before the rename: whole after a crash of the machine too
        os.replace(path + '.tmp', path)
    except OSError as e:
        remove_if_there(path + '.tmp')  # a full disk leaves no partial file
        raise UserError(
            f'cannot write checkpoint {path}: {e.strerror}; the previous checkpoint (if any) is kept'
        ) from None


def load_checkpoint(path, template, cfg):
    """Fill the template's leaves from a checkpoint (no pickle, no code): the run's identity, every name and shape
    must match, and a truncated or foreign file is refused."""
    try:
        with np.load(path, allow_pickle=False) as f:
            if 'config' not in f.files:
                raise UserError(f'{path} is not a checkpoint of ota.py (it records no configuration)')
            recorded = json.loads(f['config'].tobytes())  # a run of fewer steps may go on to more
            mismatch = changed_settings(
                recorded, dataclasses.replace(cfg, steps=min(cfg.steps, recorded.get('steps', 0)))
            )
            if mismatch:
                raise UserError(f'{path} was written by another configuration ({"; ".join(mismatch)})')
            leaves = []
            for p, x in jax.tree_util.tree_flatten_with_path(template)[0]:
                name = jax.tree_util.keystr(p)
                if name not in f.files or f[name].shape != x.shape:
                    raise UserError(f'{path} does not match this configuration (at {name})')
                leaves.append(jnp.asarray(f[name], x.dtype))
    except (zipfile.BadZipFile, ValueError, EOFError, OSError) as e:
        raise UserError(f'{path} is truncated or not a checkpoint ({type(e).__name__}: {e})') from None
    return jax.tree.unflatten(jax.tree.structure(template), leaves)


def last_logged(step, cfg):
    """The last step up to `step` that has a row of train.csv (logged), 0 for none."""
    return max(
        [step // cfg.log_every * cfg.log_every, *(row for row in EARLY_ROWS if row <= step and logged(row, cfg))]
    )


def rows_followed(step, cfg):
    """The row of each log that a checkpoint at `step` follows, by file (None: none). train.csv's starts the window
    of the checkpoint's sums (the last row on the log grid; at the run's end, the end's own row), and its rows after
    it are the means over that window: without it they would be written over another window. eval.csv's is the
    last evaluation before `step` on its grid (one at `step` that a stop cut short is done again)."""
    if not step:  # no checkpoint: the run starts again, its logs emptied
        return {'train.csv': None, 'eval.csv': None}
    train = step if logged(step, cfg) or step == cfg.steps else last_logged(step, cfg)
    evaluation = (step - 1) // cfg.eval_every * cfg.eval_every if cfg.eval_episodes else 0
    return {'train.csv': train or None, 'eval.csv': evaluation or None}


def check_log(path, header, step, row):
    """A run's log before it is resumed from a checkpoint at `step`: read_log's checks, its own header, and the row
    `row` that the checkpoint follows (rows_followed). A log that lacks it was cut short or emptied (by hand, or by a
    crash of an older ota.py, which did not sync the logs with the checkpoint): UserError naming the file and row."""
    rows = read_log(path, header)
    if row and not any(int(r['step']) == row for r in rows):
        before = [r['step'] for r in rows if int(r['step']) <= step]
        has = f'its last row is at step {before[-1]}' if before else 'it has no rows'
        raise UserError(
            f'{path} has no row at step {row}, which the checkpoint at step {step} follows ({has}): the file was '
            'cut short; put it back, or train the run again in another --out'
        )


def kept_rows(path, step):
    """The rows of a CSV log up to `step` (read_log's), the file cut back to them (a run killed after a checkpoint
    wrote more)."""
    rows = [row for row in read_log(path) if int(row['step']) <= step]
    with open(path, 'w', newline=''):  # emptied, then written again with its header
        pass
    return append_row(path, *rows)


def write_json(path, content):
    """A JSON file written to a temporary file and renamed: whole, or the old one (and no partial file)."""
    try:
        with open(path + '.tmp', 'w') as f:
            json.dump(content, f, indent=2)
        os.replace(path + '.tmp', path)
    except OSError:
        remove_if_there(path + '.tmp')
        raise


def remove_if_there(path):
    try:
        os.remove(path)
    except FileNotFoundError:
        pass


def append_row(path, *rows):
    """Append rows to a CSV log, with a header if the file is empty, and return them."""
    with open(path, 'a', newline='') as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else [])
        if rows and f.tell() == 0:
            writer.writeheader()
        writer.writerows(rows)
    return list(rows)


class Runs:
    """The run folders of seeds trained together, each as a run of that seed alone: config.json, train.csv, eval.csv,
    checkpoint.npz, summary.json. A folder's checkpoint gives its state and sums, and its logs are cut back to it."""

    def __init__(self, cfgs, carry, task_names, wandb=None):
        self.cfgs = cfgs
        seeds = [unstack(carry, i) for i in range(len(cfgs))]
        self.evaluations = []
        self.eval_seconds = []  # of this sitting's evaluations
        self.code = []
        now = code_version()
        for i, cfg in enumerate(cfgs):
            old = read_summary(cfg.out, 'config.json').get('code') or now  # none: recorded before ota.py kept it
            changed = [old['ota_sha256']] if old['ota_sha256'] != now['ota_sha256'] else []
            self.code.append(dict(now, earlier=old['earlier'] + changed))
            if changed:  # whether the numbers stay exact is the user's affair; the change is said
                print(
                    f'warning: {cfg.out} was trained by ota.py sha256 {old["ota_sha256"]} and goes on under '
                    f'sha256 {now["ota_sha256"]}',
                    file=sys.stderr,
                )
            if os.path.exists(self.path(i, 'checkpoint.npz')):
                state, sums = load_checkpoint(self.path(i, 'checkpoint.npz'), (seeds[i].state, seeds[i].sums), cfg)
                seeds[i] = seeds[i]._replace(state=state, sums=sums)
        steps = [int(seed.state.step) for seed in seeds]
        if len(set(steps)) > 1:
            raise UserError(
                '--resume: the seeds stand at different steps ('
                + ', '.join(f'{c.seed}: {s}' for c, s in zip(cfgs, steps))
                + '); resume them one at a time'
            )
        headers = {'train.csv': ['step', *seeds[0].sums], 'eval.csv': ['step', 'success', *task_names]}
        followed = [rows_followed(steps[0], cfg) for cfg in cfgs]
        for i in range(len(cfgs)):  # written only once every checkpoint and log is accepted: a refusal changes nothing
            for name, header in headers.items():
                check_log(self.path(i, name), header, steps[0], followed[i][name])
        configs = [dict(dataclasses.asdict(cfg), code=self.code[i]) for i, cfg in enumerate(cfgs)]
        for i, cfg in enumerate(cfgs):
            try:
                write_json(self.path(i, 'config.json'), configs[i])
            except OSError as e:
                raise UserError(f'cannot write to --out {cfg.out}: {e.strerror}') from None
        self.carry = stack(seeds)
        self.step = steps[0]
        losses = []  # each seed's at its last row
        for i, cfg in enumerate(cfgs):  # an earlier end off the log grid loses its row: the longer run writes its own
            end_off_the_grid = steps[0] < cfg.steps and not logged(steps[0], cfg)
            rows = kept_rows(self.path(i, 'train.csv'), steps[0] - 1 if end_off_the_grid else steps[0])
            self.last_row = followed[i]['train.csv'] or 0  # where the checkpoint's sums start
            losses.append(float(rows[-1]['total_loss']) if rows else None)
            rows = kept_rows(self.path(i, 'eval.csv'), self.step)
            self.evaluations.append([{k: int(v) if k == 'step' else float(v) for k, v in row.items()} for row in rows])
        self.last_evaluated = self.evaluations[0][-1]['step'] if self.evaluations[0] else 0
        self.last_loss = None if None in losses else float(np.mean(losses))  # the progress line's after a resume
        self.task_names = task_names
        self.started = time.perf_counter() - read_summary(cfgs[0].out).get('wall_s', 0.0)  # earlier sittings' too
        self.wandb = WandbRuns(cfgs, configs, wandb) if wandb else None

    def stopped(self, carry, step, signal):
        """A stop heard (its signal's name): the checkpoint, each seed's summary 'stopped', and how to go on."""
        self.save(carry)
        for i in range(len(self.cfgs)):
            self.summary(i, step, 'stopped')
        self.end_wandb(0)
        how = 'a Slurm task goes on from them when it is requeued' if 'SLURM_JOB_ID' in os.environ else 'continue'
        print(
            f'{signal}: stopped at step {step}; checkpoints and logs are in '
            f'{", ".join(c.out for c in self.cfgs)} ({how} with --resume)',
            file=sys.stderr,
        )
        return signal

    def path(self, i, name):
        return os.path.join(self.cfgs[i].out, name)

    def save(self, carry):
        for i, cfg in enumerate(self.cfgs):
            logs = [self.path(i, name) for name in ('train.csv', 'eval.csv')]
            save_checkpoint(
                self.path(i, 'checkpoint.npz'), (unstack(carry.state, i), unstack(carry.sums, i)), cfg, logs
            )

    def diverged(self, previous, carry, bar):
        """A seed diverged in this chunk: every seed keeps its checkpoint from before it; that seed's summary.json
        says 'diverged', the others' 'stopped' (--resume continues them)."""
        step = int(previous.state.step[0])
        diverged_at = np.asarray(carry.diverged_at)
        self.save(previous)
        for i, cfg in enumerate(self.cfgs):
            if not diverged_at[i]:
                self.summary(i, step, 'stopped')
                continue
            self.summary(i, step, 'diverged', diverged_at=int(diverged_at[i]))
            bad = [name for name, total in carry.sums.items() if not np.isfinite(np.asarray(total[i]))]
            bar.write(
                f'diverged at step {diverged_at[i]}: non-finite {", ".join(bad)}; the last good checkpoint '
                f'(step {step}) and the logs are in {cfg.out}',
                file=sys.stderr,
            )
        self.end_wandb(1)
        return 'diverged'

    def write_rows(self, sums, step):
        """One row of train.csv per seed: each metric's mean over the steps since the last row."""
        window = step - self.last_row
        sums = jax.device_get(sums)
        for i in range(len(self.cfgs)):
            row = dict(step=step, **{k: float(v[i]) / window for k, v in sums.items()})
            append_row(self.path(i, 'train.csv'), row)
            if self.wandb:
                self.wandb.log(i, 'train', row)
        self.last_row = step

    def evaluate(self, pool, params, step, stop, bar):
        start = time.perf_counter()
        with pool.environments() as envs:
            rows = evaluate(envs, params, self.cfgs, step, self.task_names, lambda: stop.received)
        self.eval_seconds.append(time.perf_counter() - start)  # the progress line's ETA counts the ones to come
        for i, row in enumerate(rows):
            self.evaluations[i] += append_row(self.path(i, 'eval.csv'), row)
            if self.wandb:
                self.wandb.log(i, 'eval', row)
        self.last_evaluated = step
        bar.write(f'step {step}: success ' + ', '.join(f'{e[-1]["success"]:.3f}' for e in self.evaluations))

    def summary(self, i, step, status, **extra):
        """summary.json: success is the mean of the last three evaluations (the paper's figure), overall and per
        goal; wall_s, the seconds the run has taken so far, over all its sittings."""
        cfg = self.cfgs[i]  # an evaluation at an earlier end off the eval_every grid does not count
        last = [e for e in self.evaluations[i] if due(e['step'], cfg.eval_every, cfg)][-3:]
        per_goal = (
            {name: share(math.fsum(e[name] for e in last), len(last)) for name in self.task_names} if last else {}
        )
        summary = dict(
            task=cfg.task,
            agent=cfg.agent,
            seed=cfg.seed,
            steps=step,
            status=status,
            success=share(math.fsum(e['success'] for e in last), len(last)) if last else None,
            success_per_task=per_goal,
            evaluated_at=[e['step'] for e in last],
            wall_s=round(time.perf_counter() - self.started, 1),
            code=self.code[i],
            **extra,
        )
        write_json(self.path(i, 'summary.json'), summary)
        if self.wandb:
            self.wandb.summary(i, summary)
        return summary

    def end_wandb(self, exit_code):
        if self.wandb:
            self.wandb.finish(exit_code)

    def finish(self, step, speed):
        for i, cfg in enumerate(self.cfgs):
            summary = self.summary(i, step, 'finished', steps_per_s=speed, seeds_in_process=len(self.cfgs))
            if summary['success'] is None:
                print(f'done: {cfg.out} (no evaluation: --eval_episodes 0)')
            else:
                print(
                    f'done: {cfg.out}: success {rounded(summary["success"])} (mean of evaluations at '
                    f'{summary["evaluated_at"]})'
                )
        self.end_wandb(0)
        return 'finished'


def wandb_settings(given):
    """The --wandb flags as wandb.init's project, entity, group and mode, or None without --wandb. wandb is imported
    only here, with the flag: a missing package is one line before anything loads."""
    if 'wandb' not in given:
        if given:
            raise UserError(f'--{next(iter(given))} goes with --wandb PROJECT')
        return None
    if not given['wandb'].strip():
        raise UserError('--wandb: give the W&B project (e.g. --wandb ota)')
    mode = given.get('wandb_mode')
    if mode not in (None, 'online', 'offline', 'disabled'):
        raise UserError(f"--wandb_mode {mode}: choose 'online', 'offline' or 'disabled'")
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise UserError('--wandb needs the wandb package (pip install wandb)') from None
    return dict(project=given['wandb'], entity=given.get('wandb_entity'), group=given.get('wandb_group'), mode=mode)


class WandbRuns:
    """--wandb: each seed's run folder logged to a W&B run of its own, named as the folder (TASK/NAME_seedS) and
    grouped by task and variant (TASK/NAME). Its id is kept in the folder's wandb.json, so that --resume continues the
    same W&B run; W&B's files go into the run folder (wandb/), unless WANDB_DIR says otherwise. A resumed run logs
    again the rows after its checkpoint, which a killed sitting had logged: W&B keeps the first of a step."""

    def __init__(self, cfgs, configs, settings):
        import wandb

        self.runs = []
        for cfg, config in zip(cfgs, configs):
            name = os.path.join(cfg.task, os.path.basename(os.path.normpath(cfg.out)))
            run_id = read_summary(cfg.out, 'wandb.json').get('id') or os.urandom(6).hex()
            try:
                write_json(os.path.join(cfg.out, 'wandb.json'), dict(id=run_id, name=name))
                self.runs.append(
                    wandb.init(
                        project=settings['project'],
                        entity=settings['entity'],
                        group=settings['group'] or re.sub(r'_seed\d+$', '', name),
                        job_type=cfg.agent,
                        name=name,
                        id=run_id,
                        resume='allow',
                        mode=settings['mode'],
                        dir=None if os.environ.get('WANDB_DIR') else cfg.out,
                        config=config,
                        reinit='create_new',
                        settings=wandb.Settings(console='off', silent=True),
                    )
                )
            except Exception as e:  # W&B's own errors (no login, no network) are of many types
                self.finish(1)
                raise UserError(
                    f'--wandb: W&B did not start the run of {cfg.out} ({type(e).__name__}: {e}); log in (wandb '
                    'login), or log without a network (--wandb_mode offline, then wandb sync)'
                ) from None
            run = self.runs[-1]
            if run.settings.mode == 'offline':
                print(f'W&B: {name} logged offline; `wandb sync {run.settings.sync_dir}` uploads it', flush=True)
            elif run.settings.mode != 'disabled':
                print(f'W&B: {name} at {run.url}', flush=True)

    def log(self, i, part, row):
        """A row of train.csv or eval.csv (part 'train' or 'eval') at its step."""
        self.runs[i].log({f'{part}/{k}': v for k, v in row.items() if k != 'step'}, step=row['step'])

    def summary(self, i, summary):
        self.runs[i].summary.update(summary)

    def finish(self, exit_code):
        """Every W&B run ended: 0 when finished or stopped (summary.json's status says which), 1 when diverged."""
        for run in self.runs:
            run.finish(exit_code=exit_code)
        self.runs = []


class LogLines:
    """The file of a progress bar in a log: each state of the bar as a plain line, and one line per count (the bar
    shows its last count again when it closes)."""

    def __init__(self):
        self.last_count = None

    def write(self, text):
        text = text.strip()
        count = text.split(',')[0]  # 'step 300/300 (100%)'
        if text and count != self.last_count:
            print(text, flush=True)
            self.last_count = count

    def flush(self):
        pass


LINE_SECONDS = 30  # in a log, a progress line at most this often


def progress_bar(total, initial, unit='step', line=None):
    """tqdm's bar on a terminal; in a log (stdout not a terminal), a line of steps, steps/s, ETA and loss every
    LINE_SECONDS. line: a ProgressLine, whose text (the ETA and the loss) the bar shows at each drawing; without
    one, tqdm's own ETA."""
    if sys.stdout.isatty():
        shape = '{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}, {rate_fmt}{postfix}]' if line else None
        return Bar(
            total=total, initial=initial, smoothing=0, dynamic_ncols=True, unit=unit, bar_format=shape, line=line
        )
    shape = '{unit} {n}/{total} ({percentage:.0f}%), {rate_fmt}' + (
        '{postfix}' if line else ', ETA {remaining}{postfix}'
    )
    return Bar(
        total=total,
        initial=initial,
        smoothing=0,
        unit=unit,
        file=LogLines(),
        mininterval=LINE_SECONDS,
        bar_format=shape,
        line=line,
    )


class Bar(tqdm):
    """tqdm, with a ProgressLine's text asked for at each drawing: the carry is read for a line shown, not for a
    chunk."""

    def __init__(self, *args, line=None, **kwargs):
        self.line = line  # before tqdm's own __init__, which draws the first line
        super().__init__(*args, **kwargs)

    def display(self, msg=None, pos=None):
        if self.line and msg is None:
            self.set_postfix_str(self.line.text(), refresh=False)
        return super().display(msg, pos)


class ProgressLine:
    """What the progress line of a run shows after its steps and rate: the ETA, the evaluations still to come
    counted (at the speed of this sitting's chunks and evaluations), and the loss, the mean total_loss over the
    steps since the line last showed one (the last row's of train.csv after a resume, before a step is trained).

    The carry's sums stay on the device until a line is shown, which reads them in one small transfer: a run that
    reads them at every chunk would wait on the device once more per chunk. The sums that a row of train.csv zeroes
    are kept (by reference) until then."""

    def __init__(self, cfg, runs, step, sums, chunks):
        self.cfg, self.runs, self.chunks = cfg, runs, chunks
        self.step = self.shown_step = step
        self.current, self.zeroed = sums['total_loss'], []
        self.shown_sum = np.asarray(self.current, np.float64)  # each seed's sum at the last line shown
        self.loss = runs.last_loss

    def trained(self, step, before, after):
        """The carry's sums after a chunk that ends at `step`: `before` the row's reset, and `after` it (the same
        where no row zeroed them)."""
        if after is not before:
            self.zeroed.append(before['total_loss'])
        self.step, self.current = step, after['total_loss']

    def text(self):
        if self.step > self.shown_step:
            sums = jax.device_get([*self.zeroed, self.current])
            total = np.sum(np.asarray(sums, np.float64), 0)
            self.loss = float(np.mean(total - self.shown_sum)) / (self.step - self.shown_step)
            self.zeroed, self.shown_sum, self.shown_step = [], np.asarray(sums[-1], np.float64), self.step
        loss = '' if self.loss is None else f', loss={self.loss:.3f}'
        return self.eta() + loss

    def eta(self):
        """'ETA <time>' of the training and the evaluations left; '+ N evaluations' where none was timed yet."""
        cfg = self.cfg
        trained, seconds = sum(n for n, _ in self.chunks), sum(s for _, s in self.chunks)
        evaluations = evaluations_left(self.step, self.runs.last_evaluated, cfg)
        if not trained and self.step < cfg.steps:
            return 'ETA ?'
        left = (cfg.steps - self.step) * seconds / trained if trained else 0.0
        timed = self.runs.eval_seconds
        if evaluations and not timed:
            return f'ETA {tqdm.format_interval(left)} + {evaluations} evaluation' + ('s' if evaluations > 1 else '')
        return f'ETA {tqdm.format_interval(left + evaluations * (np.mean(timed) if timed else 0.0))}'


def evaluations_left(step, last_evaluated, cfg):
    """The evaluations due from `step` (its own, where it is not done yet) to the end."""
    if not cfg.eval_episodes:
        return 0
    after = max(step - 1, last_evaluated)
    return (
        cfg.steps // cfg.eval_every - after // cfg.eval_every + (cfg.steps % cfg.eval_every != 0 and cfg.steps > after)
    )


class StopSignals:
    """While a run trains, the first SIGINT or SIGTERM asks it to stop after this chunk (or this step of an evaluation)
    and says so; a second one exits at once, saying what it keeps: the last checkpoint, written aside and renamed,
    stays whole, but before the first one (the update compiling, the first chunk) nothing trained is kept.
    checkpoints: the paths of the run's checkpoints (one per seed)."""

    received = None

    def __init__(self, checkpoints=()):
        self.checkpoints = list(checkpoints)

    def kept(self):
        """What a second signal leaves, as its line says it."""
        missing = [path for path in self.checkpoints if not os.path.exists(path)]
        if not missing:
            return 'the last checkpoint is whole (continue with --resume)'
        if len(missing) == len(self.checkpoints):
            return 'no checkpoint was written yet, so nothing trained is kept (--resume starts the run again)'
        return f'{len(missing)} of the {len(self.checkpoints)} seeds have no checkpoint yet: resume each seed alone'

    def __enter__(self):
        self.previous = {signum: signal.signal(signum, self.handle) for signum in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exception):
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)

    def handle(self, signum, frame):
        name = signal.Signals(signum).name
        if self.received:
            print(f'\n{name} again: exiting now; {self.kept()}', file=sys.stderr, flush=True)
            os._exit(128 + signum)
        self.received = name
        print(f'\n{name}: stopping after this chunk (send it again to exit at once)', file=sys.stderr, flush=True)


def call_hearing_signals(function, *args):
    """function(*args), computed to the end in a thread while this one waits in short sleeps: Python runs signal
    handlers in the main thread only, and not while that thread is blocked in a jitted call."""
    result = []
    thread = threading.Thread(target=lambda: result.append(jax.block_until_ready(function(*args))), daemon=True)
    thread.start()
    while thread.is_alive():
        time.sleep(0.005)
    if not result:
        raise RuntimeError(f'{function.__name__} failed; its traceback is above')
    return result[0]


@functools.partial(jax.jit, static_argnames=('num_steps', 'cfg'))
def chunk_rows(rngs, data, num_steps, cfg):
    """--dataset_on host: the rows of sample_rows for each of the next num_steps updates of every seed, drawn from the
    seeds' state keys rngs exactly as update draws them, and each seed's key after each update. The rows depend on
    the keys alone, not on the parameters, so they can be drawn ahead of the updates. Both (steps, seeds, ...)."""

    def one_seed(rng):
        def one_update(rng, _):
            rng, batch_key, _ = update_keys(rng)
            return rng, (rng, sample_rows(batch_key, data, cfg)[0])

        return jax.lax.scan(one_update, rng, length=num_steps)[1]

    keys, rows = jax.vmap(one_seed)(rngs)
    return keys.swapaxes(0, 1), jax.tree.map(lambda r: r.swapaxes(0, 1), rows)


def gather_observations(observations, rows, out):
    """The host's half of sample_batch under --dataset_on host: out[name][:len(r)] = observations[r] for each named
    array of rows r (steps, seeds, batch), numpy's gather, one thread per name (numpy copies without the GIL)."""
    with concurrent.futures.ThreadPoolExecutor(len(rows)) as threads:
        gathers = [
            threads.submit(np.take, observations, r, axis=0, out=out[name][: len(r)], mode='clip')  # 'raise' copies
            for name, r in rows.items()
        ]
    for gathered in gathers:
        gathered.result()  # an error of a gather is raised here
    return out


HOST_CHUNK_BYTES = 256 * 2**20  # --dataset_on host: the observations that one chunk gathers (at least one update's)


class HostBatches:
    """--dataset_on host: each chunk's batch observations, gathered on the host from the rows that chunk_rows draws
    ahead of the updates, and put on the device for train_chunk. The next chunk is gathered in a thread while the
    device trains on this one, so that two chunks are held at a time. A chunk has room for `capacity` updates, as
    many as fit in HOST_CHUNK_BYTES (one where train_chunk runs one update per call): train_chunk is compiled for
    that room alone, and the steps of a shorter chunk past its last are left unread."""

    def __init__(self, observations, data, rngs, cfg):
        self.observations = observations
        self.data = data
        self.cfg = cfg
        self.last_key = rngs
        self.keys = []  # the seeds' keys so far
        self.rows = {}  # the rows drawn, not handed out
        seeds = rngs.shape[0]
        names = jax.eval_shape(functools.partial(chunk_rows, num_steps=1, cfg=cfg), rngs, data)[1]
        per_update = len(names) * seeds * cfg.batch_size * observations[:1].nbytes
        self.capacity = updates_per_call(cfg, max(1, HOST_CHUNK_BYTES // per_update))
        shape = (self.capacity, seeds, cfg.batch_size, *observations.shape[1:])
        self.shapes = {name: jax.ShapeDtypeStruct(shape, observations.dtype) for name in names}
        self.thread = concurrent.futures.ThreadPoolExecutor(1)
        self.pending = None  # the future of the next chunk's (steps, observations on the device)

    def gather(self, num_steps):
        """The next num_steps updates' observations on the device, or as many as the rows drawn so far hold: the
        rows are drawn `capacity` updates at a time, and handed out chunk by chunk."""
        if not len(self.keys):
            keys, rows = chunk_rows(self.last_key, self.data, self.capacity, self.cfg)
            self.keys = np.asarray(keys)
            self.rows = {name: np.asarray(r) for name, r in rows.items()}
        num_steps = min(num_steps, len(self.keys))
        rows = {name: r[:num_steps] for name, r in self.rows.items()}
        self.last_key = self.keys[num_steps - 1]
        self.keys = self.keys[num_steps:]
        self.rows = {name: r[num_steps:] for name, r in self.rows.items()}
        out = {name: aligned_empty(s.shape, s.dtype) for name, s in self.shapes.items()}
        return num_steps, jax.device_put(gather_observations(self.observations, rows, out))

    def next(self, step, chunks):
        """(steps, observations) of the chunk that starts at `step`, as chunk_steps sizes it (within capacity), and
        the gathering of the chunk after it begun."""
        if self.pending is None:
            self.pending = self.thread.submit(self.gather, chunk_steps(step, self.cfg, chunks, self.capacity))
        num_steps, observations = self.pending.result()
        following = step + num_steps
        self.pending = None
        if following < self.cfg.steps:
            self.pending = self.thread.submit(self.gather, chunk_steps(following, self.cfg, chunks, self.capacity))
        return num_steps, observations

    def close(self):
        self.thread.shutdown(cancel_futures=True)


VISUAL_ENV_BYTES = 350 * 2**20  # one visual environment with its renderer, in a worker: performance.md
EVAL_MEMORY_SHARE = 0.5  # pixels: the evaluation's environments take at most this share of the available memory
ENVS_PER_WORKER = 2  # pixels: the environments that each evaluation worker steps side by side, at most


def available_memory():
    """The bytes of memory still free to this process: the host's MemAvailable and, under a cgroup's limit (Slurm,
    a container), what is left of that limit; None where the OS says neither."""
    free = []
    try:
        with open('/proc/meminfo') as f:
            free += [int(line.split()[1]) * 1024 for line in f if line.startswith('MemAvailable:')]
    except OSError:
        pass
    try:
        with open('/sys/fs/cgroup/memory.max') as f, open('/sys/fs/cgroup/memory.current') as g:
            limit, used = f.read().strip(), int(g.read())
        free += [int(limit) - used] if limit.isdigit() else []
    except (OSError, ValueError):
        pass
    return min(free) if free else None


def environments_at_once(cfgs):
    """The evaluation's environments alive at once: --eval_envs, else every episode of a goal for all seeds (states,
    whose environments are small), or for pixels ENVS_PER_WORKER for each evaluation worker (waves of them step as
    fast as all at once: a worker steps its environments one after another), and no more than EVAL_MEMORY_SHARE of
    the available memory holds at VISUAL_ENV_BYTES each (at least one); 0 without an evaluation."""
    cfg = cfgs[0]
    episodes = len(cfgs) * cfg.eval_episodes
    if cfg.eval_envs or not cfg.encoder or not episodes:
        return min(cfg.eval_envs or episodes, episodes)
    at_once = min(episodes, ENVS_PER_WORKER * (cfg.eval_workers or usable_cpus()))
    available = available_memory()
    return at_once if available is None else max(1, min(at_once, int(EVAL_MEMORY_SHARE * available / VISUAL_ENV_BYTES)))


class EvalPool:
    """The evaluation's environments, at_once of them (environments_at_once): for states, one EnvPool made at the
    start and kept for the run; for pixels, an EnvPool made for each evaluation and closed after it, so that the
    environments, large with their renderers, are not held beside the update's memory while it trains."""

    def __init__(self, cfg, at_once):
        self.make = functools.partial(EnvPool, cfg.task, cfg.max_episode_steps, at_once, cfg.eval_workers)
        self.kept = None if cfg.encoder else self.make()

    @contextlib.contextmanager
    def environments(self):
        pool = self.kept or self.make()
        try:
            yield pool
        finally:
            if pool is not self.kept:
                pool.close()

    def close(self):
        if self.kept:
            self.kept.close()


def env_command(envs, command, args):
    """'reset' with (task_id, seed) per environment, or 'step' with an action, per environment (None: leave it)."""
    if command == 'reset':
        return [None if a is None else reset_env(env, *a) for env, a in zip(envs, args)]
    return [None if action is None else env_step(env, action) for env, action in zip(envs, args)]


PR_SET_PDEATHSIG = 1  # Linux's prctl option: a signal that the kernel sends a process when its parent ends


def end_with_parent(parent_pid):
    """This process ends when its parent does, however the parent ends (SIGKILL, os._exit or a crash included): on
    Linux the kernel sends it SIGKILL then (the parent-death signal, armed for the thread that started it, which for
    EnvPool is the caller's); elsewhere a thread looks at the parent once a second. A parent that is already gone
    ends it at once."""
    libc = ctypes.CDLL(None, use_errno=True) if sys.platform.startswith('linux') else None
    if libc is None or libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:

        def watch():
            while os.getppid() == parent_pid:
                time.sleep(1)
            os._exit(1)

        threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != parent_pid:
        os._exit(1)


def env_worker(conn, make, count, commands, parent_pid):
    """A process that owns `count` environments. It ignores SIGINT and SIGTERM, which a terminal or a scheduler
    sends to the whole process group: the main process decides. It ends when the main process closes the pipe, and
    with the main process, whenever that ends (end_with_parent), even while it is still making the environments."""
    end_with_parent(parent_pid)
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)
    envs = [make() for _ in range(count)]
    try:
        for command, args in iter(conn.recv, None):
            conn.send(commands(envs, command, args))
    except (EOFError, OSError):  # the main process closed the pipe, or is gone
        pass


def usable_cpus():
    """The CPUs this process may run on (its affinity, which Slurm and taskset set), or the machine's where the OS
    does not say."""
    return len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count() or 1


class EnvPool:
    """`count` environments make_env(task, max_episode_steps, **env_kwargs), in this process (workers 1) or over worker
    processes (default: one per CPU that this process may use: a scheduler's share of a node, not all of its CPUs),
    which end with this process (env_worker); run(command, args) -> commands(envs, command, args), one entry per
    environment."""

    def __init__(self, task, max_episode_steps, count, workers=None, commands=env_command, **env_kwargs):
        make = functools.partial(make_env, task, max_episode_steps, **env_kwargs)
        self.count = count
        self.parts = np.array_split(np.arange(count), max(1, min(workers or usable_cpus(), count)))
        self.envs = [make() for _ in range(count)] if len(self.parts) == 1 else []
        self.conns = []
        self.workers = []
        self.commands = commands  # commands: a module-level function, env_command for evaluation
        context = multiprocessing.get_context('spawn')  # JAX's threads do not survive a fork
        for part in self.parts if len(self.parts) > 1 else []:
            parent, child = context.Pipe()
            worker = context.Process(
                target=env_worker, args=(child, make, len(part), commands, os.getpid()), daemon=True
            )
            worker.start()
            self.workers.append(worker)
            self.conns.append(parent)

    def run(self, command, args):
        if not self.conns:
            return self.commands(self.envs, command, args)
        for conn, part in zip(self.conns, self.parts):
            conn.send((command, [args[i] for i in part]))
        return [result for conn in self.conns for result in conn.recv()]

    def close(self):
        """Close the pipes, and wait for the workers to end, and their environments' memory with them."""
        for conn in self.conns:
            conn.close()  # the worker's recv ends, and so does the worker
        for worker in self.workers:
            worker.join(timeout=30)


if __name__ == '__main__':
    main()
