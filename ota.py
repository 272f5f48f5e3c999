"""OTA: Option-aware Temporally Abstracted value for offline goal-conditioned RL (NeurIPS 2025), in one file.

OTA is HIQL with one change. HIQL trains one goal-conditioned value V with a one-step TD target (eq. 1) and
extracts a high-level policy (eq. 4) and a low-level policy (eq. 5) from it by advantage-weighted regression.
OTA keeps V (= V^l) for the low level and trains a second value V^h_OTA with an option-aware target (eq. 3): the
state n steps ahead, discounted once per option. The high level then sees a horizon n times shorter, and its
advantages keep their sign far from the goal.

Read top to bottom: configuration, networks, losses, sampler, training, evaluation, files, command line.
Equations are those of the paper; "SPEC" is the project's spec, which pins down what the paper leaves open by
following OGBench's HIQL implementation (github.com/seohongpark/ogbench, impls/), on which the paper was built.

    python ota.py --task pointmaze-medium-navigate --dataset_dir ~/.ogbench/data
    python ota.py --task antmaze-large-navigate --agent hiql --seed 3
"""
import argparse
import csv
import dataclasses
import difflib
import functools
import importlib.util
import json
import math
import os
import shutil
import signal
import sys
import time
import zipfile
from dataclasses import dataclass, field
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

if 'MUJOCO_GL' not in os.environ:  # pixel tasks render without a display: EGL where it exists, else OSMesa
    import ctypes.util
    os.environ['MUJOCO_GL'] = 'egl' if ctypes.util.find_library('EGL') else 'osmesa'

HPARAMS_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'hparams.json')


# ----------------------------------------------------------------------------------------------------------------
# Configuration. Flags left at None take the task's value from hparams.json (the paper's tables).
# ----------------------------------------------------------------------------------------------------------------

def flag(default, help, type=None):
    return field(default=default, metadata=dict(help=help, type=type))


def fixed(default, help):
    """A setting that is not a flag: it comes from hparams.json or is common to all tasks (SPEC 5)."""
    return field(default=default, metadata=dict(help=help, flag=False))


def parse_hidden(text):
    """'512,512,512' -> (512, 512, 512)."""
    sizes = tuple(int(s) for s in text.split(',') if s.strip().isdigit())
    if len(sizes) != len(text.split(',')) or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"malformed --hidden {text!r}: expected positive integers such as 512,512,512")
    return sizes


@dataclass(frozen=True)
class Config:
    task: str = flag('pointmaze-medium-navigate', 'OGBench dataset name, with or without -v0')
    agent: str = flag('ota', "'ota' (V^h_OTA drives the high level) or 'hiql' (one shared value, HIQL's settings)")
    seed: int = flag(0, 'random seed of parameters, batches and evaluation episodes')
    n: int = flag(None, 'OTA abstraction factor: steps per option in the V^h_OTA target (eq. 3)', int)
    value_target: str = flag(None, "target of the value behind the high level: 'option' (OTA, eq. 3; default), or "
                                   "with --agent hiql 'onestep' (eq. 1; default) and the tab:diff_gamma ablations "
                                   "'nstep' (n-step TD, gamma per step) and 'gamma' (one step, gamma^(1/n))", str)
    k: int = flag(None, 'subgoal steps: the high level proposes s_{t+k}', int)
    beta_h: float = flag(None, 'high-level AWR inverse temperature (eq. 4)', float)
    beta_l: float = flag(None, 'low-level AWR inverse temperature (eq. 5)', float)
    discount: float = flag(None, 'discount factor gamma', float)
    expectile: float = flag(0.7, 'expectile tau of the value losses')
    lr: float = flag(3e-4, 'Adam learning rate')
    batch_size: int = flag(None, 'batch size', int)
    hidden: tuple = flag((512, 512, 512), 'hidden sizes of every MLP, e.g. 256,256,256', parse_hidden)
    steps: int = flag(None, 'gradient steps', int)
    log_every: int = flag(5000, 'steps between rows of train.csv')
    eval_every: int = flag(None, 'steps between evaluations (one more at the end)', int)
    save_every: int = flag(None, 'steps between checkpoints (default: eval_every; one more at the end)', int)
    eval_episodes: int = flag(None, 'episodes per evaluation goal (0: no evaluation)', int)
    max_episode_steps: int = flag(None, "evaluation time limit (default: the environment's own, as the paper)", int)
    video: bool = flag(False, 'also save one rollout per goal as a GIF at each evaluation')
    eval_workers: int = flag(None, 'processes stepping the evaluation environments (default: the CPU count; '
                                   '1: in this process)', int)
    preset: str = flag(None, "'unified': n, k, beta_h, beta_l of tab:hyper-tuning (the tasks it lists)", str)
    wandb: str = flag(None, 'also log to this Weights & Biases project (needs the wandb package)', str)
    dataset_dir: str = flag('~/.ogbench/data', "where OGBench's .npz files are (handed to ogbench)")
    out: str = flag(None, 'run folder (default runs/<task>/<agent>_n<n>_seed<seed>)', str)
    # Not flags: the task's goal sampling and pixel settings, and the settings common to all tasks.
    value_goal_ratio: tuple = fixed((0.2, 0.5, 0.3), 'value goals: (current, same trajectory, random)')
    actor_goal_ratio: tuple = fixed((0.0, 1.0, 0.0), 'actor goals: (current, same trajectory, random)')
    encoder: Optional[str] = fixed(None, "None for states, 'impala_small' for pixels")
    p_aug: float = fixed(0.0, 'probability of random-crop augmentation of a batch (pixels)')
    low_actor_rep_grad: bool = fixed(False, 'whether the low actor loss trains phi (True for pixels)')
    tau: float = fixed(0.005, 'Polyak rate of the target values')
    rep_dim: int = fixed(10, 'size of the goal representation phi')

    @property
    def ota(self):
        return self.agent == 'ota'


class UserError(Exception):
    """Bad input: printed as one line, exit code 2."""


def load_hparams():
    with open(HPARAMS_PATH) as f:
        return json.load(f)


def resolve_config(flags, hparams):
    """Flags override the task's block of hparams.json ('ota' or 'hiql'); check every value."""
    flags = {f.name: flags.get(f.name, f.default) for f in dataclasses.fields(Config) if f.metadata.get('flag', True)}
    task = flags['task'][:-3] if flags['task'].endswith('-v0') else flags['task']
    if task not in hparams:
        close = difflib.get_close_matches(task, list(hparams), n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else '; see hparams.json for the known tasks'
        raise UserError(f'unknown task {task!r}{hint}')
    if flags['agent'] not in ('ota', 'hiql'):
        raise UserError(f"unknown --agent {flags['agent']!r}: choose 'ota' or 'hiql'")
    targets = dict(ota=('option',), hiql=('onestep', 'nstep', 'gamma'))[flags['agent']]
    flags['value_target'] = flags['value_target'] or targets[0]
    if flags['value_target'] not in targets:
        raise UserError(f"--value_target {flags['value_target']} does not go with --agent {flags['agent']}: "
                        f"choose {', '.join(targets)}")
    if flags['value_target'] == 'onestep' and flags['n'] is not None:
        raise UserError('--n sets the OTA option length and has no effect with --agent hiql')
    if flags['value_target'] in ('nstep', 'gamma') and flags['n'] is None:
        raise UserError(f"--value_target {flags['value_target']} needs --n (tab:diff_gamma: 15 AntMaze, 20 HumanoidMaze)")
    block = dict(hparams[task][flags['agent']])
    if flags['preset'] is not None:
        unified = [name for name, entry in hparams.items() if 'unified' in entry]
        if flags['preset'] != 'unified' or flags['agent'] != 'ota' or task not in unified:
            raise UserError(f"--preset unified is for --agent ota on the tasks of tab:hyper-tuning: {', '.join(unified)}")
        # tab:hyper-tuning: "the same hyperparameters as HIQL, except for n", with the table's n, k and betas.
        row = {key: hparams[task]['unified'][key] for key in ('n', 'k', 'beta_h', 'beta_l')}
        block = dict(hparams[task]['hiql'], **row)
    block.setdefault('n', 1)  # HIQL has no options; its one-step target is OTA's with n = 1 (SPEC 2).
    values = {key: value for key, value in flags.items() if value is not None}
    for key, value in block.items():
        values.setdefault(key, tuple(value) if isinstance(value, list) else value)
    values['task'] = task
    cfg = Config(**values)
    if cfg.save_every is None:
        cfg = dataclasses.replace(cfg, save_every=cfg.eval_every)
    for name in ('n', 'k', 'batch_size', 'steps', 'log_every', 'eval_every', 'save_every'):
        if getattr(cfg, name) < 1:
            raise UserError(f'--{name} must be at least 1, got {getattr(cfg, name)}')
    for name in ('expectile', 'discount'):
        if not 0 < getattr(cfg, name) < 1:
            raise UserError(f'--{name} must lie in (0, 1), got {getattr(cfg, name)}')
    if cfg.max_episode_steps is not None and cfg.max_episode_steps < 1:
        raise UserError(f'--max_episode_steps must be at least 1, got {cfg.max_episode_steps}')
    if cfg.lr <= 0 or cfg.eval_episodes < 0:
        raise UserError('--lr must be positive and --eval_episodes non-negative')
    if cfg.eval_workers is None:  # even PointMaze's lockstep runs 1.3x faster on two cores with two workers
        cfg = dataclasses.replace(cfg, eval_workers=min(os.cpu_count() or 1, max(cfg.eval_episodes, 1)))
    if cfg.out is None:
        cfg = dataclasses.replace(cfg, out=os.path.join('runs', task, f'{cfg.agent}_n{cfg.n}_seed{cfg.seed}'))
    return cfg


# ----------------------------------------------------------------------------------------------------------------
# Networks (SPEC 3): plain functions over parameter pytrees, initialised as OGBench's flax modules.
# ----------------------------------------------------------------------------------------------------------------

def dense_init(key, fan_in, fan_out, scale=1.0):
    """Variance scaling (scale, fan_avg, uniform) weights and zero biases."""
    limit = math.sqrt(3.0 * scale / ((fan_in + fan_out) / 2))
    return {'w': jax.random.uniform(key, (fan_in, fan_out), minval=-limit, maxval=limit), 'b': jnp.zeros(fan_out)}


def mlp_init(key, sizes, layer_norm, final_scale=1.0):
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
    return jax.lax.conv_general_dilated(x, layer['w'], (1, 1), 'SAME',
                                        dimension_numbers=('NHWC', 'HWIO', 'NHWC')) + layer['b']


def impala_init(key, c_in, stacks=(16, 32, 32), features=512):
    """OGBench's Impala encoder "small": per stack a conv, a max-pool and one residual block; then Dense 512."""
    keys = jax.random.split(key, 3 * len(stacks) + 1)
    params = {'stacks': [], 'dense': dense_init(keys[-1], 8 * 8 * stacks[-1], features)}
    for i, c_out in enumerate(stacks):
        params['stacks'].append({'conv': conv_init(keys[3 * i], c_in, c_out),
                                 'block': [conv_init(keys[3 * i + 1], c_out, c_out),
                                           conv_init(keys[3 * i + 2], c_out, c_out)]})
        c_in = c_out
    return params


def max_pool(x):
    """3x3 max-pool, stride 2, SAME padding, as the max of nine strided views of the -inf padded input: the same
    values as lax.reduce_window, with a gradient that XLA computes several times faster on CPU (ties split it)."""
    height, width = x.shape[-3], x.shape[-2]
    pad_h, pad_w = (height + 1) // 2 * 2 + 1 - height, (width + 1) // 2 * 2 + 1 - width
    x = jnp.pad(x, ((0, 0), (pad_h // 2, pad_h - pad_h // 2), (pad_w // 2, pad_w - pad_w // 2), (0, 0)),
                constant_values=-jnp.inf)
    views = [x[:, dy:dy + pad_h + height - 2:2, dx:dx + pad_w + width - 2:2] for dy in range(3) for dx in range(3)]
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
    """All trained parameters; 'option_value' (V^h_OTA, with its own phi) exists for OTA only. For pixels every
    network that reads an image has its own encoder: phi and the high actor over [s; g] stacked on channels,
    each value (and its target) and the low actor over s."""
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
        params = {'phi': net(phi_key, mlp_init(phi_key, (pair_dim, *cfg.hidden, cfg.rep_dim), True), 2 * obs_shape[-1]),
                  'heads': jax.tree.map(lambda *h: jnp.stack(h), *heads)}
        if pixels:
            params['encoder'] = impala_init(jax.random.fold_in(key, 1), obs_shape[-1])
        return params

    keys = jax.random.split(key, 4)
    params = {
        'value': value_net(keys[0]),
        'low_actor': net(keys[1], mlp_init(keys[1], (feature_dim + cfg.rep_dim, *cfg.hidden, action_dim), False,
                                           final_scale=1e-2), obs_shape[-1]),
        'high_actor': net(keys[2], mlp_init(keys[2], (pair_dim, *cfg.hidden, cfg.rep_dim), False, final_scale=1e-2),
                          2 * obs_shape[-1]),
    }
    if cfg.ota:
        params['option_value'] = value_net(keys[3])
    return params


def act(params, obs, goal):
    """Deterministic hierarchical action: the high actor's mean subgoal (rescaled), then the low actor's mean."""
    high, low = params['high_actor'], params['low_actor']
    subgoal = length_normalize(mlp(high['mlp'], encode(high, jnp.concatenate([obs, goal], -1))))
    return jnp.clip(mlp(low['mlp'], jnp.concatenate([encode(low, obs), subgoal], -1)), -1, 1)


# ----------------------------------------------------------------------------------------------------------------
# Losses (SPEC 2): one function per paper equation, in OGBench's HIQL form.
# ----------------------------------------------------------------------------------------------------------------

def expectile_loss(adv, diff, expectile):
    """L2^tau(adv, diff) = |tau - 1(adv < 0)| * diff^2: the weight from the target's advantage, as in IVL."""
    return jnp.where(adv >= 0, expectile, 1 - expectile) * diff ** 2


def value_loss(net, target, s, s_next, g, reward, bootstrap, cfg, features):
    """Eq. 1 (and eq. 3, given the option's end as s_next) in OGBench's IVL form, with target heads V̄_1, V̄_2
    and b = gamma * m the discount of the bootstrap (m = 0 once the goal is reached):

        q   = r + b * min(V̄_1, V̄_2)(s', g),   adv = q - mean(V̄_1, V̄_2)(s, g),
        q_i = r + b * V̄_i(s', g),             loss = sum_i mean L2^tau(adv, q_i - V_i(s, g)).

    No gradient flows into the target, whose heads read the online phi (OGBench shares one phi between V and V̄).
    features = encode(net, s), computed once per update and shared with the actor losses.
    """
    rep = goal_rep(net['phi'], s, g)
    v = value_heads(net, features, rep)
    next_rep = goal_rep(net['phi'], s_next, g)
    pair = jnp.concatenate([s, s_next])                                                  # one pass, 2 x batch
    both = jax.lax.stop_gradient(value_heads(target, encode(target, pair), jnp.concatenate([rep, next_rep])))
    v_target, next_v_target = jnp.split(both, 2, axis=-1)
    adv = reward + bootstrap * next_v_target.min(0) - v_target.mean(0)
    q = reward + bootstrap * next_v_target
    loss = expectile_loss(adv, q - v, cfg.expectile).mean(-1).sum()
    return loss, v.mean()


def awr_weight(adv, beta):
    """exp(beta * A), clipped at 100 as in OGBench, from an advantage that carries no gradient."""
    return jnp.minimum(jnp.exp(beta * jax.lax.stop_gradient(adv)), 100.0)


def low_actor_loss(params, batch, cfg, features):
    """Eq. 5: -E[exp(beta_l * A^l) log pi^l(a_t | s_t, phi([s_t; w]))],  A^l = V^l(s_{t+1}, w) - V^l(s_t, w),
    with w = s_{min(t+k, end(t))}. phi gets gradient from here for pixels only (low_actor_rep_grad).
    features = encode(V^l, s_t), shared with V^l's loss."""
    s, s_next, w, net, actor = (batch['observations'], batch['next_observations'], batch['low_goals'],
                                params['value'], params['low_actor'])
    rep = goal_rep(net['phi'], s, w)
    next_rep = goal_rep(net['phi'], s_next, w)
    v, next_v = jnp.split(value_heads(net, jnp.concatenate([features, encode(net, s_next)]),      # one pass
                                      jnp.concatenate([rep, next_rep])).mean(0), 2)
    adv = next_v - v
    if not cfg.low_actor_rep_grad:
        rep = jax.lax.stop_gradient(rep)
    weight = awr_weight(adv, cfg.beta_l)
    log_prob = gaussian_log_prob(mlp(actor['mlp'], jnp.concatenate([encode(actor, s), rep], -1)), batch['actions'])
    return -(weight * log_prob).mean(), adv.mean(), weight.mean()


def high_actor_loss(params, batch, cfg, features):
    """Eq. 4: -E[exp(beta_h * A^h) log pi^h(z | s_t, g)],  A^h = V^h(s_{t+k}, g) - V^h(s_t, g),
    z = phi([s_t; s_{t+k}]) without gradient. V^h is V^h_OTA for OTA and the shared V for HIQL: the one change.
    features = encode(V^h, s_t), shared with V^h's loss."""
    s, g, subgoal = batch['observations'], batch['high_goals'], batch['high_targets']
    v_high = params['option_value'] if cfg.ota else params['value']
    reps = goal_rep(v_high['phi'], jnp.concatenate([s, subgoal]), jnp.concatenate([g, g]))
    v, next_v = jnp.split(value_heads(v_high, jnp.concatenate([features, encode(v_high, subgoal)]), reps).mean(0), 2)
    adv = next_v - v
    weight = awr_weight(adv, cfg.beta_h)
    z = jax.lax.stop_gradient(goal_rep(params['value']['phi'], s, subgoal))
    actor = params['high_actor']
    log_prob = gaussian_log_prob(mlp(actor['mlp'], encode(actor, jnp.concatenate([s, g], -1))), z)
    return -(weight * log_prob).mean(), adv.mean(), weight.mean()


def total_loss(params, target, batch, cfg):
    """V loss (eq. 1) + V^h_OTA loss (eq. 3, OTA only) + low actor (eq. 5) + high actor (eq. 4). Each value's
    encoder reads s_t once, and the three losses that need enc(s_t) share that pass (pixels; states pass through)."""
    s, g = batch['observations'], batch['value_goals']
    features = {name: encode(params[name], s) for name in ('value', 'option_value') if name in params}
    v_loss, v_mean = value_loss(params['value'], target['value'], s, batch['value_next_observations'], g,
                                batch['rewards'], batch['bootstraps'], cfg, features['value'])
    low_loss, low_adv, low_weight = low_actor_loss(params, batch, cfg, features['value'])
    high_loss, high_adv, high_weight = high_actor_loss(params, batch, cfg,
                                                       features['option_value' if cfg.ota else 'value'])
    metrics = dict(value_loss=v_loss, v_mean=v_mean, low_actor_loss=low_loss, low_adv=low_adv,
                   low_weight=low_weight, high_actor_loss=high_loss, high_adv=high_adv, high_weight=high_weight)
    loss = v_loss + low_loss + high_loss
    if cfg.ota:
        o_loss, o_mean = value_loss(params['option_value'], target['option_value'], s, batch['option_ends'], g,
                                    batch['option_rewards'], batch['option_bootstraps'], cfg,
                                    features['option_value'])
        metrics.update(option_value_loss=o_loss, option_v_mean=o_mean)
        loss = loss + o_loss
    metrics['total_loss'] = loss
    return loss, metrics


# ----------------------------------------------------------------------------------------------------------------
# Sampler (SPEC 4): OGBench's HGCDataset rules, drawn with jax.random on the device inside the jitted update.
# Rows index the compact dataset; end(t) is the last valid row of t's trajectory, end(t) + 1 its final observation.
# ----------------------------------------------------------------------------------------------------------------

def one_step_target(t, goal):
    """HIQL's target of eq. 1: s' = s_{t+1}; success iff the goal is the current row; r = success - 1, m = 1 - success."""
    success = goal == t
    return t + 1, success - 1.0, 1.0 - success


def option_target(t, end, goal, n):
    """OTA's target of eq. 3. The option runs n steps from s_t, or up to the final observation if the trajectory ends
    first: option_end = min(t + n, end(t) + 1), never t itself. If the goal row lies in [t, option_end] the option
    reaches g: s^Omega = g, r = 0 and m = 0 (HIQL's mask, equal to eq. 3's gamma * V̄(g, g) at its fixed point 0).
    Otherwise s^Omega = s_{option_end}, r = -1, m = 1. The discount is applied once per option, never gamma^n."""
    option_end = jnp.minimum(t + n, end + 1)
    reached = (goal >= t) & (goal <= option_end)
    return jnp.where(reached, goal, option_end), reached - 1.0, 1.0 - reached


def nstep_target(t, end, goal, n, discount):
    """The ablation 'n-step TD with gamma' (tab:diff_gamma), in HIQL's shared value: over m = option_end - t
    steps, r = -sum_{i<m} gamma^i and the bootstrap gamma^m V(s_{t+m}, g); if the goal row t + j lies in
    [t, option_end], the sum stops at j and nothing is bootstrapped (the paper's footnote to eq. 3), as HIQL's
    goal is absorbing."""
    option_end = jnp.minimum(t + n, end + 1)
    reached = (goal >= t) & (goal <= option_end)
    steps = jnp.where(reached, goal - t, option_end - t)
    return option_end, -(1 - discount ** steps) / (1 - discount), jnp.where(reached, 0.0, discount ** steps)


def sample_goals(key, t, end, valid_rows, ratio, geometric, discount):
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
    """Every row a batch needs: t, t + 1 (the low actor's s_{t+1}, eq. 5, whatever the value's target), the row
    that V's target bootstraps from, value goals, option ends (OTA), low-level goals, high-level goals and
    targets, with the rewards and bootstrap discounts of the value targets. The 'gamma' ablation raises only the TD
    discount to gamma^(1/n) ("in Equation (1)"); the geometric goal sampler keeps gamma."""
    row_key, value_key, actor_key = jax.random.split(key, 3)
    valid_rows = data['valid_rows']
    t = valid_rows[jax.random.randint(row_key, (cfg.batch_size,), 0, valid_rows.shape[0])]
    end = data['traj_end'][t]
    value_goal, _ = sample_goals(value_key, t, end, valid_rows, cfg.value_goal_ratio, True, cfg.discount)
    if cfg.value_target == 'nstep':
        next_row, reward, bootstrap = nstep_target(t, end, value_goal, cfg.n, cfg.discount)
    else:
        next_row, reward, mask = one_step_target(t, value_goal)
        bootstrap = (cfg.discount ** (1 / cfg.n) if cfg.value_target == 'gamma' else cfg.discount) * mask
    option_end, option_reward, option_mask = option_target(t, end, value_goal, cfg.n)
    high_goal, from_traj = sample_goals(actor_key, t, end, valid_rows, cfg.actor_goal_ratio, False, cfg.discount)
    high_target = jnp.where(from_traj, jnp.minimum(t + cfg.k, high_goal), jnp.minimum(t + cfg.k, end))
    rows = dict(observations=t, next_observations=t + 1, value_next_observations=next_row, value_goals=value_goal,
                low_goals=jnp.minimum(t + cfg.k, end), high_goals=high_goal, high_targets=high_target)
    scalars = dict(rewards=reward, bootstraps=bootstrap)
    if cfg.ota:
        rows['option_ends'] = option_end
        scalars.update(option_rewards=option_reward, option_bootstraps=cfg.discount * option_mask)
    return rows, scalars


def sample_batch(key, data, cfg):
    rows, scalars = sample_rows(key, data, cfg)
    batch = {name: data['observations'][r] for name, r in rows.items()}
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


def device_dataset(dataset):
    """Move a compact OGBench dataset to the device, with end(t) and the valid rows precomputed."""
    terminal_rows = np.nonzero(dataset['terminals'] > 0)[0]
    rows = np.arange(len(dataset['terminals']))
    return dict(observations=jnp.asarray(dataset['observations']), actions=jnp.asarray(dataset['actions']),
                traj_end=jnp.asarray(terminal_rows[np.searchsorted(terminal_rows, rows)], jnp.int32),
                valid_rows=jnp.asarray(np.nonzero(dataset['valids'] > 0)[0], jnp.int32))


# ----------------------------------------------------------------------------------------------------------------
# Training: one Adam over all parameters, Polyak targets, many updates per jitted call.
# ----------------------------------------------------------------------------------------------------------------

class TrainState(NamedTuple):
    params: dict
    target: dict    # Polyak copies of target_part(params)
    opt_state: tuple
    rng: jax.Array
    step: jax.Array


def target_part(params):
    """What the targets copy: each value's heads (and state encoder); phi is shared with the online value."""
    return {name: {part: params[name][part] for part in ('heads', 'encoder') if part in params[name]}
            for name in ('value', 'option_value') if name in params}


def optimizer(cfg):
    """One Adam over all parameters (tab:ota-hyperparams-common)."""
    return optax.adam(cfg.lr)


def init_state(cfg, obs_shape, action_dim):
    rng, init_key = jax.random.split(jax.random.PRNGKey(cfg.seed))
    params = init_params(init_key, cfg, obs_shape, action_dim)
    return TrainState(params, target_part(params), optimizer(cfg).init(params), rng, jnp.zeros((), jnp.int32))


def update(state, data, cfg):
    """One gradient step on a freshly sampled batch. The target moves towards the parameters before the step,
    target <- tau * params + (1 - tau) * target, as OGBench's HIQL does."""
    rng, batch_key, crop_key = jax.random.split(state.rng, 3)
    batch = sample_batch(batch_key, data, cfg)
    if cfg.p_aug > 0:
        batch = random_crop(crop_key, batch, cfg.p_aug)
    grads, metrics = jax.grad(total_loss, has_aux=True)(state.params, state.target, batch, cfg)
    updates, opt_state = optimizer(cfg).update(grads, state.opt_state)
    target = jax.tree.map(lambda p, t: cfg.tau * p + (1 - cfg.tau) * t, target_part(state.params), state.target)
    return TrainState(optax.apply_updates(state.params, updates), target, opt_state, rng, state.step + 1), metrics


def zero_metrics(state, data, cfg):
    """Running sums of the update's metrics, all zero (the start of a train.csv window)."""
    return jax.tree.map(lambda m: jnp.zeros(m.shape, m.dtype),
                        jax.eval_shape(functools.partial(update, cfg=cfg), state, data)[1])


def update_and_sum(carry, data, cfg):
    """One update on carry = (state, metric sums, first step whose metrics or parameters are not finite, or -1);
    the sums grow step by step, so a run cut into other chunks (or stopped and resumed) adds the same numbers in
    the same order."""
    state, sums, first_bad = carry
    state, metrics = update(state, data, cfg)
    finite = jnp.all(jnp.stack([jnp.isfinite(x).all() for x in [*metrics.values(), *jax.tree.leaves(state.params)]]))
    first_bad = jnp.where((first_bad < 0) & ~finite, state.step, first_bad)
    return state, jax.tree.map(jnp.add, sums, metrics), first_bad


VMAP_SEEDS = jax.default_backend() != 'cpu'


def update_seeds(carry, data, cfg):
    """update_and_sum for every seed: the carry is stacked along a leading seed axis, the dataset shared. On a GPU
    the seeds are vmapped into one wider computation that fills the device. A CPU has no idle units to fill and
    runs XLA's batched matmuls slower than plain ones (8 HIQL seeds: 0.75x the seed-steps/s of one), so there the
    seeds take turns (lax.map: 0.91x) inside the same compiled step; one seed is a plain update everywhere."""
    step = functools.partial(update_and_sum, data=data, cfg=cfg)
    if carry[2].shape[0] == 1:
        return stack([step(unstack(carry, 0))])
    return jax.vmap(step)(carry) if VMAP_SEEDS else jax.lax.map(step, carry)


@functools.partial(jax.jit, static_argnames='cfg')
def train_steps(carry, data, num_steps, cfg):
    """num_steps updates of every seed in one call (a traced count: one compilation for any chunk)."""
    return jax.lax.fori_loop(0, num_steps, lambda _, carry: update_seeds(carry, data, cfg), carry)


jitted_update_seeds = jax.jit(update_seeds, static_argnames='cfg')


def stack(trees):
    """Trees of the same structure -> one tree with a leading seed axis."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def unstack(tree, i):
    return jax.tree.map(lambda leaf: leaf[i], tree)


def run_updates(carry, data, num_steps, cfg):
    """num_steps updates in one jitted loop; but XLA runs convolutions several times slower inside a loop on CPU,
    so image encoders on CPU take one jitted update per call (the batch is still drawn on the device)."""
    if cfg.encoder is None or jax.default_backend() != 'cpu':
        return train_steps(carry, data, num_steps, cfg)
    for _ in range(num_steps):
        carry = jitted_update_seeds(carry, data, cfg)
    return carry


# ----------------------------------------------------------------------------------------------------------------
# Evaluation (SPEC 5): OGBench's five task goals, deterministic actions, success at the episode's end.
# ----------------------------------------------------------------------------------------------------------------

jitted_act = jax.jit(act)
jitted_act_seeds = jax.jit(jax.vmap(act))   # parameters stacked over seeds; observations (seed, episode, ...)


def make_env(task, max_episode_steps=None):
    """The OGBench environment of a dataset, with its own time limit unless one is given."""
    import ogbench
    limit = {} if max_episode_steps is None else dict(max_episode_steps=max_episode_steps)
    return ogbench.make_env_and_datasets(f'{task}-v0', env_only=True, **limit)


def reset_env(env, task_id, seed):
    """Start an episode toward task goal task_id. OGBench draws the start's noise from numpy's global generator
    and warm-up actions from the action space, so both are seeded too: an episode's outcome depends on its seed
    only, not on which episodes run beside it."""
    np.random.seed(seed)
    env.unwrapped.action_space.seed(seed)
    obs, info = env.reset(seed=seed, options=dict(task_id=task_id))
    return obs, info['goal']


def env_command(envs, command, args):
    """'reset' with (task_id, seed) per environment, or 'step' with an action (None: leave it) per environment."""
    if command == 'reset':
        return [reset_env(env, *a) for env, a in zip(envs, args)]
    return [None if action is None else env_step(env, action) for env, action in zip(envs, args)]


def env_step(env, action):
    obs, _, terminated, truncated, info = env.step(action)
    return obs, terminated or truncated, info['success']


def env_worker(conn, task, max_episode_steps, count):
    """A worker process that owns `count` environments and runs EnvPool's commands on them. It ignores SIGINT and
    SIGTERM, which a terminal or a scheduler sends to the whole process group: the main process decides."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)
    envs = [make_env(task, max_episode_steps) for _ in range(count)]
    for command, args in iter(conn.recv, None):
        conn.send(env_command(envs, command, args))


class EnvPool:
    """`count` copies of the environment, in this process (workers <= 1) or split over worker processes for
    expensive simulators; reset and step take and return one entry per environment."""

    def __init__(self, task, max_episode_steps, count, workers):
        self.envs, self.conns, self.sizes = [], [], []
        if workers <= 1:
            self.envs = [make_env(task, max_episode_steps) for _ in range(count)]
            return
        import multiprocessing
        context = multiprocessing.get_context('spawn')   # JAX's threads do not survive a fork
        for part in np.array_split(np.arange(count), min(workers, count)):
            parent, child = context.Pipe()
            context.Process(target=env_worker, args=(child, task, max_episode_steps, len(part)), daemon=True).start()
            self.conns.append(parent), self.sizes.append(len(part))

    def run(self, command, args):
        if not self.conns:
            return env_command(self.envs, command, args)
        bounds = np.cumsum([0] + self.sizes)
        for conn, lo, hi in zip(self.conns, bounds[:-1], bounds[1:]):
            conn.send((command, args[lo:hi]))
        return [result for conn in self.conns for result in conn.recv()]

    def close(self):
        for conn in self.conns:
            try:
                conn.send(None)
            except OSError:   # the worker is gone already
                pass


STOP = []   # signals received (SIGINT, SIGTERM): the run stops at the next safe point, between chunks or env steps


class Stopped(Exception):
    """Raised at a safe point once a stop was requested."""


def run_episodes(pool, params, task_id, seeds, skip=None):
    """Episodes seeds[i] in the pool's environments in lockstep: one jitted policy call per step for all of them,
    finished (and skipped) episodes masked until all are done. params are stacked over S run seeds, and each holds
    an equal share of the episodes, in order. Returns each episode's success and length."""
    obs, goals = (np.stack(x) for x in zip(*pool.run('reset', [(task_id, seed) for seed in seeds])))
    done = np.zeros(len(seeds), bool) if skip is None else np.array(skip, bool)
    success, length, per_seed = np.zeros(len(seeds)), np.zeros(len(seeds), int), jax.tree.leaves(params)[0].shape[0]
    while not done.all():
        if STOP:
            raise Stopped
        actions = jitted_act_seeds(params, *(x.reshape(per_seed, -1, *x.shape[1:]) for x in (obs, goals)))
        actions = np.asarray(actions).reshape(len(seeds), -1)
        results = pool.run('step', [None if d else a for d, a in zip(done, actions)])
        for i, result in enumerate(results):
            if result is not None:
                obs[i], done[i], success[i] = result
                length[i] += 1
    return success, length


def episode_seeds(cfg, step, task_id):
    return [int(np.random.SeedSequence([cfg.seed, step, task_id, i]).generate_state(1)[0])
            for i in range(cfg.eval_episodes)]


def evaluate(pool, params, cfgs, step, task_names, skip):
    """Success rate per task goal over eval_episodes episodes, for each seed's cfg and stacked params (those marked
    in skip excepted): all episodes of a goal, for all seeds, in lockstep. Returns one {goal: rate} per seed."""
    results = [{} for _ in cfgs]
    for task_id, name in enumerate(task_names, start=1):
        seeds = [seed for cfg in cfgs for seed in episode_seeds(cfg, step, task_id)]
        success, _ = run_episodes(pool, params, task_id, seeds, np.repeat(skip, cfgs[0].eval_episodes))
        for result, rate in zip(results, success.reshape(len(cfgs), -1).mean(1)):
            result[name] = float(rate)
    return results


def record_videos(params, cfg, step, task_names, frame_skip=3):
    """One extra rollout per task goal as an animated GIF (imageio, which comes with ogbench): the rendered scene
    for states, the goal image beside the observation for pixels. Not part of the success figures."""
    import imageio
    env = make_env(cfg.task, cfg.max_episode_steps)
    for task_id, name in enumerate(task_names, start=1):
        obs, goal = reset_env(env, task_id, episode_seeds(cfg, step, task_id)[0])
        frames, done = [], False
        while not done:
            obs, done, _ = env_step(env, np.asarray(jitted_act(params, obs[None], goal[None])[0]))
            frames.append(np.concatenate([goal, obs], 1) if cfg.encoder else env.render())
        imageio.mimsave(os.path.join(cfg.out, f'video_{step}_{name}.gif'), frames[::frame_skip] + frames[-1:],
                        duration=1000 * frame_skip / 30, loop=0)
    env.close()


# ----------------------------------------------------------------------------------------------------------------
# Diagnostics (sec. 3.2, 5.2, app. C.3): is the high-level value ordered along an expert path toward a fixed goal?
# ----------------------------------------------------------------------------------------------------------------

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
    obs, goal = reset_env(env, task_id, seed)
    observations, done, success = [obs], False, False
    while not done:
        maze = env.unwrapped
        direction = maze.get_oracle_subgoal(maze.get_xy(), maze.cur_goal_xy)[0] - maze.get_xy()
        obs, done, success = env_step(env, direction / (np.linalg.norm(direction) + 1e-6))
        observations.append(obs)
    return np.stack(observations), goal, bool(success)


def validation_trajectories(cfg, k, count=5):
    """The proxy where no oracle is at hand: the last 5k steps of `count` validation trajectories spread over the
    set, each toward its own last state (which a behaviour policy, unlike the oracle, need not reach by a shortest
    path; a short segment keeps "steps left" close to a distance)."""
    dataset = load_dataset(cfg, split='-val')
    finals = np.nonzero(dataset['valids'] == 0)[0]
    starts = np.maximum(np.concatenate([[0], finals[:-1] + 1]), finals - 5 * k)
    picks = np.unique(np.linspace(0, len(finals) - 1, count).round().astype(int))
    return [(f'val{i}', dataset['observations'][starts[i]:finals[i] + 1], dataset['observations'][finals[i]], True)
            for i in picks]


@jax.jit
def mean_value(net, s, g):
    return value(net, s, g).mean(0)


def plot_trajectory(path, title, v, d, optimal_v, optimal_d):
    """V and d beside V* and d*, each min-max normalised as in fig:main-qualitative, against the step."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    norm = lambda x: (x - x.min()) / max(x.max() - x.min(), 1e-12)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for ax, learned, optimal, name in ((axes[0], v, optimal_v, 'V'), (axes[1], d, optimal_d, 'd')):
        ax.plot(norm(optimal), 'k--', label=f'{name}* (expert path)')
        ax.plot(norm(learned), color='tab:blue' if name == 'V' else 'tab:red', label=f'{name} (learned)')
        ax.set_xlabel('step t along the trajectory'), ax.set_ylabel(f'normalised {name}'), ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def diagnose(run_dir, window=1):
    """r^c of a run's high-level value (V^h_OTA for OTA, V for HIQL) on expert PointMaze paths from each evaluation
    task's start to its goal, or the validation proxy elsewhere; writes diagnostics.json and, with matplotlib, one
    PNG per trajectory (V, d against V* = -(1 - gamma^d*)/(1 - gamma), d* = steps left). k is the task's HIQL k
    for both agents, so that their r^c compare: 25 on AntMaze and 100 on HumanoidMaze, as in sec. 5.2."""
    cfg = load_run_config(run_dir)
    k = load_hparams()[cfg.task]['hiql']['k']
    env = make_env(cfg.task)
    template = init_state(cfg, env.observation_space.shape, env.action_space.shape[0])
    path = os.path.join(run_dir, 'checkpoint.npz')
    if not os.path.exists(path):
        raise UserError(f'{run_dir} has no checkpoint.npz to diagnose')
    state = load_checkpoint(path, (template,), cfg)[0]   # the state; the metric sums are not needed
    params = state.params
    if cfg.task.startswith('pointmaze'):
        source = 'expert paths of the oracle (get_oracle_subgoal, no noise), one per evaluation goal'
        trajectories = [(f'task{i}', *oracle_trajectory(env, i)) for i in range(1, len(env.unwrapped.task_infos) + 1)]
    else:
        source = 'PROXY: validation trajectories toward their own last state (no oracle here for this environment)'
        trajectories = validation_trajectories(cfg, k)
    net = params['option_value'] if cfg.ota else params['value']
    plots = importlib.util.find_spec('matplotlib') is not None
    results = []
    for name, observations, goal, reached in trajectories:
        v = np.concatenate([mean_value(net, chunk, np.broadcast_to(goal, chunk.shape))
                            for chunk in np.array_split(observations, -(-len(observations) // 256))])
        v = moving_average(v, window)
        optimal_d = np.arange(len(v))[::-1].astype(np.float64)
        optimal_v = -(1 - cfg.discount ** optimal_d) / (1 - cfg.discount)
        r_c = order_consistency(v, k)
        result = dict(trajectory=name, length=len(v) - 1, reached_goal=reached, r_c=r_c, plot=None)
        if plots:
            result['plot'] = os.path.join(run_dir, f'diagnose_{name}.png')
            r_text = 'n/a (shorter than k)' if r_c is None else f'{r_c:.3f}'
            title = f'{cfg.task} {cfg.agent} {name}: r^c = {r_text} (k {k}, window {window})'
            plot_trajectory(result['plot'], title, v, temporal_distance(v, cfg.discount), optimal_v, optimal_d)
        results.append(result)
    scores = [r['r_c'] for r in results if r['r_c'] is not None]
    diagnostics = dict(run=run_dir, checkpoint_step=int(state.step), task=cfg.task, agent=cfg.agent, n=cfg.n, k=k,
                  discount=cfg.discount,
                  value='V^h_OTA (option_value)' if cfg.ota else 'V (value)', smoothing_window=window,
                  trajectories_from=source, mean_r_c=float(np.mean(scores)) if scores else None, trajectories=results)
    with open(os.path.join(run_dir, 'diagnostics.json'), 'w') as f:
        json.dump(diagnostics, f, indent=2)
    print(f"{cfg.task} {cfg.agent} at step {diagnostics['checkpoint_step']}: r^c of {diagnostics['value']}, k = {k}, "
          f'smoothing window {window}; {source}')
    for r in results:
        print(f"  {r['trajectory']}: {r['length']} steps, goal {'reached' if r['reached_goal'] else 'NOT reached'}, "
              f"r^c = {r['r_c'] if r['r_c'] is None else round(r['r_c'], 3)}")
    print(f"mean r^c = {diagnostics['mean_r_c']}; " + ('plots: diagnose_*.png' if plots else
          'plots skipped: matplotlib is not installed (pip install matplotlib)') + f'; diagnostics.json in {run_dir}')
    return diagnostics


# ----------------------------------------------------------------------------------------------------------------
# Files: dataset, run folder, checkpoints (.npz of named arrays, loaded without pickle).
# ----------------------------------------------------------------------------------------------------------------

def load_dataset(cfg, split=''):
    """The compact training dataset (split '-val': the validation set) through ogbench's own loader, clear errors."""
    import ogbench
    name = f'{cfg.task}-v0'
    folder = os.path.expanduser(cfg.dataset_dir)
    path = os.path.join(folder, f'{name}{split}.npz')
    if not os.path.exists(path):
        try:
            ogbench.download_datasets([name], folder)
        except OSError as e:
            raise UserError(
                f'{name}.npz is not in {folder} and could not be downloaded ({getattr(e, "reason", e)}); on a machine '
                f"with internet run: python -c \"import ogbench; ogbench.download_datasets(['{name}'])\" and copy "
                f'~/.ogbench/data/{name}.npz and {name}-val.npz here, or point --dataset_dir at them')
    try:
        dataset = ogbench.utils.load_dataset(path, ob_dtype=np.uint8 if cfg.encoder else np.float32,
                                             compact_dataset=True)
    except (zipfile.BadZipFile, ValueError, EOFError, KeyError, OSError) as e:
        raise UserError(f'{path} is not a readable OGBench dataset ({type(e).__name__}: {e})')
    return dataset


RUN_ONLY = ('dataset_dir', 'out', 'eval_workers', 'video', 'wandb')   # settings that do not change a run's numbers


def run_identity(cfg):
    """The settings that make a run what it is (JSON types): a resumed run and its checkpoint must agree on them."""
    return json.loads(json.dumps({k: v for k, v in dataclasses.asdict(cfg).items() if k not in RUN_ONLY}))


def differing(recorded, cfg):
    """'key: recorded -> new' for each setting of run_identity that differs."""
    new = run_identity(cfg)
    return [f'{k}: {recorded.get(k)} -> {new[k]}' for k in new if recorded.get(k) != new[k]]


def load_run_config(run_dir):
    """The Config that a run folder recorded in config.json; settings added to ota.py since take their defaults."""
    try:
        with open(os.path.join(run_dir, 'config.json')) as f:
            recorded = json.load(f)
    except (OSError, ValueError) as e:
        raise UserError(f'{run_dir} is not a run folder: cannot read its config.json ({e})')
    names = {f.name for f in dataclasses.fields(Config)}
    cfg = Config(**{key: tuple(v) if isinstance(v, list) else v for key, v in recorded.items() if key in names})
    return cfg if cfg.value_target else dataclasses.replace(cfg, value_target='option' if cfg.ota else 'onestep')


def save_checkpoint(path, tree, cfg):
    """A pytree as named arrays, with the run's identity as JSON bytes, written to a temporary file and renamed:
    the previous checkpoint stays whole until the new one is."""
    arrays = {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}
    arrays['config'] = np.frombuffer(json.dumps(run_identity(cfg)).encode(), np.uint8)
    try:
        with open(path + '.tmp', 'wb') as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())      # on disk before the rename: whole after a crash of the machine too
        os.replace(path + '.tmp', path)
    except OSError as e:
        if os.path.exists(path + '.tmp'):
            os.remove(path + '.tmp')
        raise UserError(f'cannot write checkpoint {path}: {e.strerror}; the previous checkpoint (if any) is kept')


def load_checkpoint(path, template, cfg):
    """Fill the template's leaves from a checkpoint (no pickle, no code): the run's identity, every name and shape
    must match, and a truncated or foreign file is refused."""
    try:
        with np.load(path, allow_pickle=False) as f:
            if 'config' not in f.files:
                raise UserError(f'{path} is not a checkpoint of ota.py (it records no configuration)')
            mismatch = differing(json.loads(f['config'].tobytes()), cfg)
            if mismatch:
                raise UserError(f"{path} was written by another configuration ({'; '.join(mismatch)})")
            leaves = []
            for p, x in jax.tree_util.tree_flatten_with_path(template)[0]:
                name = jax.tree_util.keystr(p)
                if name not in f.files or f[name].shape != x.shape:
                    raise UserError(f'{path} does not match this configuration (at {name})')
                leaves.append(jnp.asarray(f[name], x.dtype))
    except (zipfile.BadZipFile, ValueError, EOFError, OSError) as e:
        raise UserError(f'{path} is truncated or not a checkpoint ({type(e).__name__}: {e})')
    return jax.tree.unflatten(jax.tree.structure(template), leaves)


class CsvLog:
    """Rows of a CSV file, flushed as they come; the header is taken from the first row. Resuming at a step keeps
    the rows up to it (a run killed after its last checkpoint wrote some that will be written again)."""

    def __init__(self, path, resume_step=0):
        self.kept, lines = [], []
        if resume_step > 0 and os.path.exists(path):
            with open(path, newline='') as f:
                lines = f.readlines()
            self.kept = [row for row in csv.DictReader(lines) if int(row['step']) <= resume_step]
            lines = lines[:1 + len(self.kept)]
            with open(path + '.tmp', 'w', newline='') as f:
                f.writelines(lines)
            os.replace(path + '.tmp', path)
        self.file = open(path, 'a' if lines else 'w', newline='')
        self.writer = csv.DictWriter(self.file, fieldnames=next(csv.reader(lines[:1]))) if lines else None

    def write(self, row):
        if self.writer is None:
            self.writer = csv.DictWriter(self.file, fieldnames=list(row))
            self.writer.writeheader()
        self.writer.writerow(row)
        self.file.flush()


# ----------------------------------------------------------------------------------------------------------------
# The run: arguments -> dataset on device -> training with evaluations -> summary and checkpoint.
# ----------------------------------------------------------------------------------------------------------------

def write_summary(cfg, evaluations, step, status, **extra):
    """summary.json: success is the mean of the last three evaluations (the paper's figure), overall and per goal."""
    last = evaluations[-3:]
    tasks = [name for name in last[0] if name not in ('step', 'success')] if last else []
    summary = dict(task=cfg.task, agent=cfg.agent, seed=cfg.seed, steps=step, status=status,
                   success=float(np.mean([e['success'] for e in last])) if last else None,
                   success_per_task={name: float(np.mean([e[name] for e in last])) for name in tasks},
                   evaluated_at=[e['step'] for e in last], **extra)
    path = os.path.join(cfg.out, 'summary.json')
    with open(path + '.tmp', 'w') as f:
        json.dump(summary, f, indent=2)
    os.replace(path + '.tmp', path)
    return summary


def open_run_folder(cfg, checkpoint_size):
    """Create (or reopen, for --resume: run_configs has refused a run folder without it) cfg.out and write
    config.json; refuse an unwritable folder or a disk without room for a checkpoint before any training. Returns
    whether a run was already there."""
    config = os.path.join(cfg.out, 'config.json')
    existing, created = os.path.exists(config), not os.path.exists(cfg.out)
    try:
        os.makedirs(cfg.out, exist_ok=True)
        with open(config + '.tmp', 'w') as f:
            json.dump(dataclasses.asdict(cfg), f, indent=2)
    except OSError as e:
        raise UserError(f'cannot write to --out {cfg.out}: {e.strerror}')
    free, needed = shutil.disk_usage(cfg.out).free, checkpoint_size + 2**24   # the checkpoint, and room for logs
    if free < needed:
        os.remove(config + '.tmp')
        if created:
            os.rmdir(cfg.out)
        raise UserError(f'{cfg.out} has {free / 2**20:.1f} MiB free; a checkpoint of this run needs '
                        f'{needed / 2**20:.1f} MiB')
    os.replace(config + '.tmp', config)
    return existing


class Run:
    """One seed's run folder, written exactly as a run of that seed alone would write it: settings, logs,
    evaluations, checkpoint and summary. A folder with a checkpoint gives its state and metric sums (--resume)."""

    def __init__(self, cfg, state, sums):
        self.cfg, self.checkpoint, self.alive = cfg, os.path.join(cfg.out, 'checkpoint.npz'), True
        size = sum(x.nbytes for x in jax.tree.leaves((state, sums)))
        if open_run_folder(cfg, size) and os.path.exists(self.checkpoint):
            state, sums = load_checkpoint(self.checkpoint, (state, sums), cfg)
        self.state, self.sums, self.step = state, sums, int(state.step)
        self.train_log, self.eval_log = (CsvLog(os.path.join(cfg.out, name), self.step)
                                         for name in ('train.csv', 'eval.csv'))
        self.evaluations = [{k: int(v) if k == 'step' else float(v) for k, v in row.items()}
                            for row in self.eval_log.kept]

    def save(self, state, sums):
        save_checkpoint(self.checkpoint, (state, sums), self.cfg)

    def summary(self, step, status, **extra):
        return write_summary(self.cfg, self.evaluations, step, status, **extra)


def train(cfgs):
    """Train one run per cfg (seeds of the same settings) in one process, their states stacked on a seed axis and
    updated by one compiled step (update_seeds), the dataset shared; evaluations every eval_every steps,
    checkpoints every save_every. SIGINT and SIGTERM save and exit 130 / 143; a seed whose metrics turn non-finite
    keeps its last good checkpoint and stops while the others go on (exit 1 at the end). Runs with a checkpoint
    (--resume) continue from it: the same numbers, step for step, as runs that never stopped."""
    cfg = cfgs[0]   # every setting but seed and out is shared
    wandb = None
    if cfg.wandb:
        if len(cfgs) > 1:
            raise UserError('--wandb logs one run per process: drop it or train the seeds one at a time')
        try:
            import wandb  # before any file is written
        except ImportError:
            raise UserError('--wandb needs the wandb package: pip install wandb')
    dataset = load_dataset(cfg)
    data = device_dataset(dataset)
    states = [init_state(c, dataset['observations'].shape[1:], dataset['actions'].shape[-1]) for c in cfgs]
    zeros = zero_metrics(states[0], data, cfg)
    runs = [Run(c, state, zeros) for c, state in zip(cfgs, states)]
    if len({run.step for run in runs}) > 1:
        raise UserError('--resume: the seeds stand at different steps ('
                        + ', '.join(f'{run.cfg.seed}: {run.step}' for run in runs) + '); resume them one at a time')
    step, state, sums = runs[0].step, stack([run.state for run in runs]), stack([run.sums for run in runs])
    zeros = stack([zeros] * len(runs))

    from tqdm import tqdm
    if wandb:
        wandb.init(project=cfg.wandb, name=os.path.relpath(cfg.out, 'runs'), config=dataclasses.asdict(cfg),
                   resume='allow', id=f'{cfg.task}-{cfg.agent}-n{cfg.n}-seed{cfg.seed}')
    task_names = [task['task_name'] for task in make_env(cfg.task).unwrapped.task_infos]
    pool = (EnvPool(cfg.task, cfg.max_episode_steps, len(runs) * cfg.eval_episodes, cfg.eval_workers)
            if cfg.eval_episodes else None)
    host_bytes = sum(x.nbytes for x in dataset.values())
    device_bytes = sum(x.nbytes for x in data.values())
    print(f"{cfg.task}: {dataset['observations'].shape[0]} rows of {dataset['observations'].dtype} "
          f"{dataset['observations'].shape[1:]}; dataset bytes on host {host_bytes / 2**20:.1f} MiB, "
          f"on {jax.devices()[0].platform} {device_bytes / 2**20:.1f} MiB")
    print(f"{cfg.agent} n={cfg.n} k={cfg.k} beta_h={cfg.beta_h} beta_l={cfg.beta_l} gamma={cfg.discount}, seeds "
          f"{', '.join(str(c.seed) for c in cfgs)} -> {', '.join(c.out for c in cfgs)}"
          + (f' (resumed at step {step})' if step else ''))

    due = lambda every: step % every == 0 or step == cfg.steps
    alive = lambda: [i for i, run in enumerate(runs) if run.alive]
    chunk = math.gcd(cfg.log_every, cfg.eval_every, cfg.save_every, 250)
    train_time, trained = 0.0, 0
    bar = tqdm(total=cfg.steps, initial=step, smoothing=0.1, dynamic_ncols=True)

    def evaluate_now():
        skip = np.array([not run.alive for run in runs])
        results = evaluate(pool, state.params, cfgs, step, task_names, skip)
        for i in alive():
            run, per_task = runs[i], results[i]
            run.evaluations.append(dict(step=step, success=float(np.mean(list(per_task.values()))), **per_task))
            run.eval_log.write(run.evaluations[-1])
            if wandb:
                wandb.log({f'eval/{name}': value for name, value in run.evaluations[-1].items()}, step=step)
            if cfg.video:
                record_videos(unstack(state.params, i), run.cfg, step, task_names)
        bar.write(f'step {step}: success ' + ', '.join(f"{runs[i].evaluations[-1]['success']:.3f}" for i in alive()))

    handlers = {signum: signal.signal(signum, lambda signum, _: STOP.append(signum))
                for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        if step and cfg.eval_episodes and due(cfg.eval_every) and (
                not runs[0].evaluations or runs[0].evaluations[-1]['step'] < step):
            evaluate_now()   # the stop came during this evaluation
        while step < cfg.steps and alive():
            if STOP:
                raise Stopped
            num = min(chunk, cfg.steps - step)
            start = time.perf_counter()
            carry = (state, sums, jnp.full(len(runs), -1, jnp.int32))
            new_state, new_sums, first_bad = run_updates(carry, data, num, cfg)
            first_bad = np.asarray(first_bad)      # the one value that comes back to the host every chunk
            for i in alive():
                if first_bad[i] >= 0:
                    runs[i].save(unstack(state, i), unstack(sums, i))
                    runs[i].summary(step, 'diverged', diverged_at=int(first_bad[i]))
                    runs[i].alive = False
                    bad = [name for name, total in new_sums.items() if not np.isfinite(np.asarray(total[i]))]
                    bar.write(f"diverged at step {first_bad[i]}: non-finite {', '.join(bad)}; the last good "
                              f'checkpoint (step {step}) and the logs are in {runs[i].cfg.out}', file=sys.stderr)
            state, sums, step = new_state, new_sums, step + num
            train_time, trained = train_time + time.perf_counter() - start, trained + num
            bar.update(num)
            if due(cfg.log_every):
                window = step - (step - 1) // cfg.log_every * cfg.log_every   # steps since the last row
                sums = jax.device_get(sums)
                for i in alive():
                    row = {name: float(total[i]) / window for name, total in sums.items()}
                    runs[i].train_log.write(dict(step=step, **row))
                    if wandb:
                        wandb.log({f'train/{name}': value for name, value in row.items()}
                                  | {'train/steps_per_s': trained / train_time}, step=step)
                if alive():
                    bar.set_postfix(loss=f"{np.mean(sums['total_loss'][alive()]) / window:.3f}")
                sums = zeros
            if STOP:
                raise Stopped
            if cfg.eval_episodes > 0 and due(cfg.eval_every) and alive():
                evaluate_now()
            if due(cfg.save_every):       # always at the last step, too
                for i in alive():
                    runs[i].save(unstack(state, i), unstack(sums, i))
        speed = round(trained / train_time, 2) if trained else None
        summaries = [runs[i].summary(step, 'finished', steps_per_s=speed, seeds_in_process=len(runs))
                     for i in alive()]
    except Stopped:
        for i in alive():
            runs[i].save(unstack(state, i), unstack(sums, i))
            runs[i].summary(step, 'stopped')
        print(f'\n{signal.Signals(STOP[0]).name}: stopped at step {step}; checkpoints and logs are in '
              f"{', '.join(c.out for c in cfgs)} (continue with --resume)", file=sys.stderr)
        sys.exit(128 + STOP[0])
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
        STOP.clear()
        bar.close()
        if pool is not None:
            pool.close()
    for summary, i in zip(summaries, alive()):
        print(f"done: {runs[i].cfg.out}: success {summary['success']} "
              f"(mean of evaluations at {summary['evaluated_at']})")
    if len(summaries) < len(runs):
        sys.exit(1)
    return summaries


class Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UserError(message)


def parse_seeds(text):
    """'0,1,2' -> (0, 1, 2)."""
    seeds = tuple(int(s) for s in text.split(',') if s.strip().isdigit())
    if len(seeds) != len(text.split(',')) or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f'malformed --seeds {text!r}: expected distinct integers such as 0,1,2')
    return seeds


def parse_args(argv=None):
    """The flags given on the command line only (resolve_config fills in the rest), and the actions."""
    parser = Parser(description='Train and evaluate OTA (or HIQL) on an OGBench dataset.')
    from_table = {key for entry in load_hparams().values() for key in entry['ota']}
    for f in dataclasses.fields(Config):
        if f.metadata.get('flag', True):
            default = ' (default: from hparams.json)' if f.name in from_table else (
                '' if f.default is None or 'default' in f.metadata['help'] else f' (default: {f.default})')
            kind = dict(action='store_true') if f.default is False else dict(type=f.metadata['type'] or type(f.default))
            parser.add_argument(f'--{f.name}', default=argparse.SUPPRESS, help=f"{f.metadata['help']}{default}",
                                **kind)
    parser.add_argument('--seeds', type=parse_seeds, metavar='S,S,...', help='train these seeds in one process '
                        '(vmapped on a GPU), each into its own run folder (--out, if given, must contain {seed})')
    parser.add_argument('--resume', action='store_true', help="continue the run in --out from its checkpoint, with "
                        'its recorded settings (start it if there is none)')
    parser.add_argument('--list_tasks', action='store_true', help='print the tasks of hparams.json and exit')
    parser.add_argument('--report', metavar='RUNS', help='print a results table of the runs under RUNS and exit')
    parser.add_argument('--diagnose', metavar='RUN_DIR', help="write r^c and value plots of a finished run's "
                        'high-level value along expert trajectories into RUN_DIR, and exit')
    parser.add_argument('--smooth', type=int, default=1, metavar='W', help='--diagnose: moving-average window '
                        'over the values, in steps (default: 1, no smoothing)')
    return vars(parser.parse_args(argv))


def report(folder, hparams):
    """A Markdown table like the paper's tab:main-result from every run folder under `folder`: success (%) as mean
    +- std over finished seeds, with unfinished and diverged runs counted apart, never as zeros."""
    runs = {}
    for root, _, files in sorted(os.walk(folder)):
        if 'config.json' not in files:
            continue
        with open(os.path.join(root, 'config.json')) as f:
            config = json.load(f)
        summary = {}
        try:
            with open(os.path.join(root, 'summary.json')) as f:
                summary = json.load(f)
        except (OSError, ValueError):   # none yet, or cut short: the run counts as unfinished
            pass
        variant = config['agent'] + ''.join(f'-{x}' for x in (config.get('preset'),) if x)
        if config.get('value_target') not in (None, 'option', 'onestep'):
            variant += f"-{config['value_target']}{config['n']}"
        runs.setdefault((config['task'], variant), []).append(
            (summary.get('status', 'unfinished'), summary.get('success')))
    variants = ['ota', 'hiql'] + sorted({v for _, v in runs} - {'ota', 'hiql'})

    def cell(results):
        done = [100 * success for status, success in results if status == 'finished' and success is not None]
        others = [status if status != 'finished' else 'unevaluated' for status, success in results
                  if status != 'finished' or success is None]
        text = f'{np.mean(done):.1f} ± {np.std(done):.1f} ({len(done)})' if done else ''
        text += ''.join(f', {others.count(s)} {s}' for s in sorted(set(others)))
        return text.strip(', ') or 'missing'

    lines = ['| task | ' + ' | '.join(f'{v} (seeds)' for v in variants) + ' | paper OTA | paper HIQL |',
             '|' + ' --- |' * (len(variants) + 3)]
    for task, entry in hparams.items():
        cells = [cell(runs.get((task, v), [])) for v in variants]
        lines.append(f"| {task} | {' | '.join(cells)} | {entry['paper']['ota']} | {entry['paper']['hiql']} |")
    unknown = sorted({task for task, _ in runs} - set(hparams))
    return '\n'.join(lines + [f'(runs of unknown tasks ignored: {", ".join(unknown)})'] * bool(unknown))


def resumed_config(cfg, flags):
    """--resume: the run's recorded settings, where no flag on the command line contradicts them; the settings that
    do not change its numbers (RUN_ONLY: where the data is, workers, video, wandb) are this command's."""
    recorded = load_run_config(cfg.out)
    conflicts = [f'--{k} {getattr(cfg, k)} (recorded: {getattr(recorded, k)})' for k in flags
                 if k not in RUN_ONLY and getattr(cfg, k) != getattr(recorded, k)]
    if conflicts:
        raise UserError(f"--resume: {cfg.out} was run with other settings: {', '.join(conflicts)}")
    return dataclasses.replace(recorded, **{k: getattr(cfg, k) for k in RUN_ONLY})


def run_configs(flags, seeds, resume, hparams):
    """One Config per seed of --seeds (or the one of --seed), each with its own run folder."""
    if seeds is not None and 'seed' in flags:
        raise UserError('give --seed or --seeds, not both')
    if seeds is not None and len(seeds) > 1 and 'out' in flags and '{seed}' not in flags['out']:
        raise UserError(f"--out {flags['out']} is one folder for {len(seeds)} seeds: put {{seed}} in it")
    cfgs = []
    for seed in seeds or [flags.get('seed', 0)]:
        seed_flags = dict(flags, seed=seed) if seeds else dict(flags)   # --resume --out RUN: RUN's own seed
        if 'out' in flags:
            seed_flags['out'] = flags['out'].replace('{seed}', str(seed))
        cfg = resolve_config(seed_flags, hparams)
        if os.path.exists(os.path.join(cfg.out, 'config.json')):
            if not resume:
                raise UserError(f'{cfg.out} already holds a run; pass --resume to continue it, or another --out')
            cfg = resumed_config(cfg, seed_flags)
        cfgs.append(cfg)
    for cfg in cfgs[1:]:   # one compiled step serves all seeds: they must share every other setting
        mismatch = differing(run_identity(cfgs[0]), dataclasses.replace(cfg, seed=cfgs[0].seed))
        if mismatch:
            raise UserError(f"--seeds: {cfg.out} was recorded with other settings than {cfgs[0].out} "
                            f"({'; '.join(mismatch)}); resume them one at a time")
    return cfgs


def main(argv=None):
    try:
        flags = parse_args(argv)
        hparams = load_hparams()
        list_tasks, runs, run_dir, window, resume, seeds = (flags.pop(name) for name in (
            'list_tasks', 'report', 'diagnose', 'smooth', 'resume', 'seeds'))
        if list_tasks:
            print('\n'.join(hparams))
        elif runs is not None:
            if not os.path.isdir(runs):
                raise UserError(f'--report {runs}: no such folder')
            print(report(runs, hparams))
        elif run_dir is not None:
            if window < 1:
                raise UserError(f'--smooth must be at least 1, got {window}')
            diagnose(run_dir, window)
        else:
            train(run_configs(flags, seeds, resume, hparams))
    except UserError as e:
        print(f'ota.py: error: {e}', file=sys.stderr)
        sys.exit(2)


if __name__ == '__main__':
    main()
