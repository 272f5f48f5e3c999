"""Mutation check of the tests: plausible one-line bugs in ota.py, in the ant expert's SAC (tools/train_expert.py) and
in the results' verdict (tools/report.py), each made in a temporary copy of the repository and run through the fast
lane (python -m pytest -q -x -m "not slow", less the test of this tool, which reads their text), the tests beside
the mutated file first (test_ota.py for ota.py, tools/test_X.py for tools/X.py). A mutant is caught when the lane
fails; the tool names the first test that failed. A survivor is a bug the tests let through.

    python tools/mutants.py                          # every mutant, one at a time, then the score
    python tools/mutants.py --list                   # the mutants, without running anything
    python tools/mutants.py --only high_reads_v,option_discount_gamma_n --jobs 2 --json mutants.json
    python tools/mutants.py --only sac_log_det_sign --tests 'sac or expert'     # a narrower lane, for a quick look

Each mutant replaces one piece of text, which must occur exactly once inside the named function of its file. If
the file has moved on so that a mutant no longer applies, the tool says which one and exits 2.
"""

import argparse
import ast
import functools
import json
import os
import queue
import re
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SELF_TEST = 'tools/test_mutants.py::test_every_mutant_changes_one_place_of_ota_py_and_its_catcher_is_read_back'
LANE = [
    sys.executable,
    '-m',
    'pytest',
    '-q',
    '-x',
    '-m',
    'not slow',
    '-p',
    'no:cacheprovider',
    '--deselect',
    SELF_TEST,
]  # that test reads ota.py's text, so it would fail on any mutant
TEST_PATHS = ['test_ota.py', 'test_run_all.py', 'tools']  # every test file: pyproject.toml's testpaths


def tests_beside(path):
    """The tests of a mutated file, which its lane runs first: test_ota.py for ota.py, tools/test_X.py for
    tools/X.py. The other test files follow (pytest runs each file once, in the order given)."""
    if path == 'ota.py':
        return 'test_ota.py'
    return os.path.join(os.path.dirname(path), f'test_{os.path.basename(path)}')


class Mutant(NamedTuple):
    name: str
    function: str  # where in the file the text is replaced
    old: str
    new: str
    bug: str  # what the mutant gets wrong, in the paper's terms or OGBench's
    path: str = 'ota.py'


def sac(name, function, old, new, bug):
    return Mutant(name, function, old, new, bug, 'tools/train_expert.py')


MUTANTS = [
    # Targets (eq. 1, eq. 3, the tab:diff_gamma ablations)
    Mutant(
        'option_end_no_min',
        'option_target',
        'option_end = jnp.minimum(t + cfg.n, end + 1)',
        'option_end = t + cfg.n',
        "eq. 3: an option that runs past its trajectory's final observation",
    ),
    Mutant(
        'option_goal_strict',
        'option_target',
        '(goal <= option_end)',
        '(goal < option_end)',
        "eq. 3: a goal on the option's last step is not counted as reached",
    ),
    Mutant(
        'option_reward_always_minus_one',
        'option_target',
        'reached - 1.0, cfg.discount',
        '0.0 * reached - 1.0, cfg.discount',
        'eq. 3: r(s^Omega, g) = -1 even when the option reaches g',
    ),
    Mutant(
        'option_discount_gamma_n',
        'option_target',
        'cfg.discount * (1.0 - reached)',
        'cfg.discount ** cfg.n * (1.0 - reached)',
        'eq. 3: gamma^n per option instead of gamma',
    ),
    Mutant(
        'option_no_discount',
        'option_target',
        'cfg.discount * (1.0 - reached)',
        '(1.0 - reached)',
        'eq. 3: no discount at all per option',
    ),
    Mutant(
        'onestep_goal_off_by_one',
        'one_step_target',
        'success = goal == t',
        'success = goal == t + 1',
        'eq. 1: success when the next state is the goal, not the current one',
    ),
    Mutant(
        'onestep_goal_not_absorbing',
        'one_step_target',
        'cfg.discount * (1.0 - success)',
        'cfg.discount * jnp.ones(t.shape)',
        "eq. 1: HIQL's mask m = 0 at the goal dropped",
    ),
    Mutant(
        'nstep_bootstrap_gamma_n',
        'nstep_target',
        'jnp.where(reached, 0.0, discount ** steps)',
        'jnp.where(reached, 0.0, discount ** cfg.n)',
        'n-step ablation: gamma^n even when the trajectory ends first',
    ),
    Mutant(
        'gamma_ablation_power',
        'gamma_target',
        'cfg.discount ** (1 / cfg.n)',
        'cfg.discount ** cfg.n',
        'gamma ablation: gamma^n instead of gamma^(1/n)',
    ),
    # The sampler (app. B.2)
    Mutant(
        'geometric_from_zero',
        'sample_goals',
        'jax.random.geometric(offset_key, 1 - discount, t.shape, jnp.int32)',
        'jax.random.geometric(offset_key, 1 - discount, t.shape, jnp.int32) - 1',
        'value goals: the geometric offset starts at 0',
    ),
    Mutant(
        'geometric_uncapped',
        'sample_goals',
        'jnp.minimum(t + jax.random.geometric(offset_key, 1 - discount, t.shape, jnp.int32), end)',
        't + jax.random.geometric(offset_key, 1 - discount, t.shape, jnp.int32)',
        'value goals: not capped at end(t), so they cross into the next trajectory',
    ),
    Mutant(
        'uniform_goal_includes_t',
        'sample_goals',
        'jnp.minimum(t + 1, end) * u',
        't * u',
        'actor goals: uniform from t instead of from t + 1',
    ),
    Mutant(
        'uniform_goal_floored',
        'sample_goals',
        'jnp.round(',
        'jnp.floor(',
        "actor goals: floored, not rounded as OGBench's np.round, so end(t) is all but never drawn",
    ),
    Mutant(
        'traj_ratio_unnormalized',
        'sample_goals',
        'p_traj / (1.0 - p_cur)',
        'p_traj',
        'goal mixture: p_traj not renormalised after the current-state draw',
    ),
    Mutant(
        'random_goal_any_row',
        'sample_goals',
        'valid_rows[jax.random.randint(random_key, t.shape, 0, valid_rows.shape[0])]',
        'jax.random.randint(random_key, t.shape, 0, valid_rows.shape[0])',
        'random goals: any row, final observations included, instead of valid rows',
    ),
    Mutant(
        'high_target_ignores_goal',
        'sample_rows',
        'jnp.minimum(t + cfg.k, high_goal)',
        'jnp.minimum(t + cfg.k, end)',
        'high-level target: s_{t+k} past a goal nearer than k',
    ),
    Mutant(
        'low_goal_final_observation',
        'sample_rows',
        'low_goals=jnp.minimum(t + cfg.k, end)',
        'low_goals=jnp.minimum(t + cfg.k, end + 1)',
        'low-level goal: the final observation, which no action leaves',
    ),
    Mutant(
        'low_goal_uncapped',
        'sample_rows',
        'low_goals=jnp.minimum(t + cfg.k, end)',
        'low_goals=t + cfg.k',
        "low-level goal: s_{t+k} past the trajectory's end",
    ),
    Mutant(
        'actions_of_next_row',
        'sample_batch',
        "data['actions'][rows['observations']]",
        "data['actions'][rows['next_observations']]",
        'eq. 5: the low actor regresses a_{t+1} at s_t',
    ),
    Mutant('crop_offsets_0_5', 'random_crop', '0, 7)', '0, 6)', 'random crop: offsets in [0, 5] instead of [0, 6]'),
    Mutant(
        'crop_zero_padding',
        'random_crop',
        "mode='edge'",
        "mode='constant'",
        'random crop: zero padding instead of edge replication',
    ),
    Mutant(
        'traj_end_side',
        'device_dataset',
        'np.searchsorted(terminal_rows, rows)',
        "np.searchsorted(terminal_rows, rows, side='right')",
        "end(t): the next trajectory's end on terminal rows",
    ),
    # The losses (eq. 1, 3, 4, 5)
    Mutant(
        'expectile_swapped',
        'expectile_loss',
        'expectile, 1 - expectile',
        '1 - expectile, expectile',
        'L2^tau: tau and 1 - tau swapped',
    ),
    Mutant(
        'expectile_from_own_diff',
        'expectile_loss',
        'jnp.where(adv >= 0',
        'jnp.where(diff >= 0',
        "L2^tau: each head weighted by its own error (IQL's form), not by the target's advantage (IVL's)",
    ),
    Mutant(
        'next_rep_from_s',
        'value_loss',
        "next_rep = goal_rep(net['phi'], s_next, g)",
        "next_rep = goal_rep(net['phi'], s, g)",
        "eq. 1: V̄(s', g) read with phi([s; g]) instead of phi([s'; g])",
    ),
    Mutant(
        'value_loss_mean_of_heads',
        'value_loss',
        '.mean(-1).sum()',
        '.mean()',
        "IVL: the mean over the two heads' losses instead of their sum",
    ),
    Mutant(
        'adv_mean_of_heads',
        'value_loss',
        'next_v_target.min(0)',
        'next_v_target.mean(0)',
        'IVL: the advantage from the mean of the target heads instead of their min',
    ),
    Mutant(
        'q_from_min_of_heads',
        'value_loss',
        'q = reward + bootstrap * next_v_target',
        'q = reward + bootstrap * next_v_target.min(0)',
        'IVL: every head regresses on the min, not its own q_i',
    ),
    Mutant(
        'adv_baseline_online',
        'value_loss',
        '- v_target.mean(0)',
        '- v.mean(0)',
        'IVL: the advantage baseline from the online heads instead of the target heads',
    ),
    Mutant(
        'value_ignores_mask',
        'value_loss',
        'q = reward + bootstrap * next_v_target',
        'q = reward + cfg.discount * next_v_target',
        'eq. 1/3: bootstraps past the goal (the mask m ignored)',
    ),
    Mutant(
        'high_reads_v',
        'high_advantage',
        'v_high = params[values_trained(cfg).high]',
        "v_high = params['value']",
        "eq. 4: OTA's high level reads V, not V^h_OTA (OTA's one change undone)",
    ),
    Mutant(
        'values_trained_high_reads_v',
        'values_trained',
        "return ValuesTrained(dict(value=one_step_target, option_value=target), high='option_value')",
        "return ValuesTrained(dict(value=one_step_target, option_value=target), high='value')",
        "OTA's one change undone where it is decided: V^h_OTA is trained, and the high level reads V",
    ),
    Mutant(
        'values_trained_v_learns_option_target',
        'values_trained',
        'ValuesTrained(dict(value=one_step_target, option_value=target)',
        'ValuesTrained(dict(value=target, option_value=target)',
        "eq. 1: OTA's V (= V^l, which the low level reads) learns the option target too",
    ),
    Mutant(
        'high_adv_reversed',
        'high_advantage',
        'return next_v - v',
        'return v - next_v',
        'eq. 4: A^h = V^h(s_t) - V^h(s_{t+k})',
    ),
    Mutant(
        'high_z_toward_goal',
        'high_log_prob',
        "goal_rep(params['value']['phi'], s, batch['high_targets'])",
        "goal_rep(params['value']['phi'], s, g)",
        'eq. 4: the high actor regresses on phi([s; g]), not phi([s; s_{t+k}])',
    ),
    Mutant(
        'high_z_from_option_phi',
        'high_log_prob',
        "goal_rep(params['value']['phi'], s, batch['high_targets'])",
        "goal_rep(params.get('option_value', params['value'])['phi'], s, batch['high_targets'])",
        "eq. 4: z from V^h_OTA's phi, which the low actor never reads",
    ),
    Mutant(
        'low_adv_reversed',
        'low_advantage',
        'return next_v - v, rep',
        'return v - next_v, rep',
        'eq. 5: A^l = V(s_t) - V(s_{t+1})',
    ),
    Mutant(
        'low_reads_option_value',
        'low_advantage',
        "net = params['value']",
        "net = params.get('option_value', params['value'])",
        "eq. 5: OTA's low level reads V^h_OTA, not V (= V^l)",
    ),
    Mutant(
        'low_rep_grad_inverted',
        'low_log_prob',
        'if not cfg.low_actor_rep_grad:',
        'if cfg.low_actor_rep_grad:',
        'eq. 5: the low actor trains phi for states and not for pixels',
    ),
    Mutant(
        'awr_no_stop_gradient',
        'awr_loss',
        'jnp.exp(beta * jax.lax.stop_gradient(adv))',
        'jnp.exp(beta * adv)',
        'AWR: the weight sends gradient into the values',
    ),
    Mutant(
        'awr_no_clip',
        'awr_loss',
        'jnp.minimum(jnp.exp(beta * jax.lax.stop_gradient(adv)), 100.0)',
        'jnp.exp(beta * jax.lax.stop_gradient(adv))',
        'AWR: the weight not clipped at 100',
    ),
    Mutant(
        'log_prob_constant',
        'gaussian_log_prob',
        '0.5 * mean.shape[-1] * math.log(2 * math.pi)',
        '0.5 * math.log(2 * math.pi)',
        'log N(x; mean, I): the normalising constant of one dimension only',
    ),
    Mutant(
        'option_loss_dropped',
        'total_loss',
        'value_losses[0] + low_loss + high_loss + sum(value_losses[1:])',
        'value_losses[0] + low_loss + high_loss',
        'eq. 3: V^h_OTA never trained',
    ),
    Mutant(
        'option_value_one_step',
        'value_batch',
        "next_observations=batch[f'{name}_next_observations']",
        "next_observations=batch['value_next_observations']",
        "eq. 3: V^h_OTA bootstraps from s_{t+1} instead of the option's end",
    ),
    Mutant(
        'high_features_from_v',
        'total_loss',
        'features=features[values.high]',
        "features=features['value']",
        "eq. 4 (pixels): V^h_OTA's heads read V's image encoder",
    ),
    Mutant(
        'encode_stop_gradient',
        'total_loss',
        'features = {name: encode(params[name], s) for name',
        'features = {name: jax.lax.stop_gradient(encode(params[name], s)) for name',
        "pixels: the values' encoders of s_t get no gradient from the losses",
    ),
    Mutant(
        'low_actor_reads_v_features',
        'low_log_prob',
        "encode(actor, batch['observations'])",
        "encode(params['value'], batch['observations'])",
        "eq. 5 (pixels): the low actor reads V's image encoder of s_t, not its own",
    ),
    Mutant(
        'target_reads_online_encoder',
        'value_loss',
        'encode(target, s_next)',
        'encode(net, s_next)',
        "eq. 1 (pixels): the target heads read the online encoder, not the target's",
    ),
    Mutant(
        'semi_gradient_on_parameters',
        'value_loss',
        'jax.lax.stop_gradient(value_heads(target, encode(target, s_next), next_rep))',
        'value_heads(jax.lax.stop_gradient(target), encode(target, s_next), next_rep)',
        "eq. 1: the target's parameters held instead of its output, so phi gets gradient through the target",
    ),
    Mutant(
        'crop_key_is_batch_key',
        'update_keys',
        'return jax.random.split(rng, 3)',
        'return jax.random.split(rng, 3)[jnp.array([0, 1, 1])]',
        "keys: the crop offsets drawn with the batch's key",
    ),
    Mutant(
        'host_rows_from_the_state_key',
        'chunk_rows',
        'return rng, (rng, sample_rows(batch_key, data, cfg)[0])',
        'return rng, (rng, sample_rows(rng, data, cfg)[0])',
        "--dataset_on host: the rows drawn ahead with the next state's key, not the update's batch key",
    ),
    Mutant(
        'host_chunk_reads_its_first_batch',
        'train_chunk',
        'return every_seed((carry, jax.tree.map(lambda x: x[i], observations)))',
        'return every_seed((carry, jax.tree.map(lambda x: x[0], observations)))',
        "--dataset_on host: every update of a chunk trains on the chunk's first batch",
    ),
    Mutant(
        'actor_key_is_value_key',
        'sample_rows',
        'row_key, value_key, actor_key = jax.random.split(key, 3)',
        'row_key, value_key, actor_key = jax.random.split(key, 3)[jnp.array([0, 1, 1])]',
        "keys: the actor goals drawn with the value goals' key",
    ),
    Mutant(
        'init_key_is_run_key',
        'init_state',
        'rng, init_key = jax.random.split(jax.random.PRNGKey(cfg.seed))',
        'rng, init_key = jax.random.split(jax.random.PRNGKey(cfg.seed))[jnp.array([0, 0])]',
        'keys: the parameters drawn with the key that training goes on with',
    ),
    Mutant(
        'high_weight_metric',
        'high_actor_loss',
        'high_weight=weight.mean()',
        'high_weight=adv.mean()',
        "eq. 4's metric: high_weight logs the advantage, not the AWR weight",
    ),
    Mutant(
        'low_actor_flag_ignored',
        'total_loss',
        'LOW_ACTOR_LOSSES[cfg.low_actor]',
        "LOW_ACTOR_LOSSES['awr']",
        '--low_actor: the registered policy extraction is never called (AWR always)',
    ),
    Mutant(
        'run_name_drops_named_settings',
        'variant',
        "if f.metadata['names_run'] and getattr(cfg, f.name) != f.default",
        'if False',
        "a new hyperparameter (DDPG+BC's --alpha) of another value than its default does not name its run",
    ),
    Mutant(
        'critic_no_target',
        'target_part',
        "if 'heads' in net",
        "if name in ('value', 'option_value')",
        "a network that a new loss adds (DDPG+BC's critic) has no Polyak target for its TD target",
    ),
    Mutant(
        'resume_of_unregistered_choice',
        'check_registered',
        'if getattr(cfg, name) not in registry:',
        'if False:',
        'resume: a target or actor loss that this ota.py does not register runs on to a KeyError past the data',
    ),
    Mutant(
        'option_metrics_unprefixed',
        'total_loss',
        "metrics.update({name.removesuffix('value') + key: figure for key, figure in value_metrics.items()})",
        'metrics.update(value_metrics)',
        "V^h_OTA's loss logged over V's (value_loss, v_mean), and not as its own",
    ),
    Mutant(
        'run_name_drops_actors',
        'variant',
        "(cfg.low_actor, list(LOW_ACTOR_LOSSES)[0], 'low-'),",
        '',
        "run names: a run of another low actor takes the baseline's folder",
    ),
    Mutant(
        'compact_final_observations_valid',
        'compact',
        "dataset['valids'] = 1.0 - dataset['terminals']",
        "dataset['valids'] = np.ones_like(dataset['terminals'])",
        "the compact rule: a batch starts at a trajectory's final observation, which has no action",
    ),
    # The networks (OGBench's, app. B.2)
    Mutant(
        'gelu_dropped',
        'mlp',
        "x = jax.nn.gelu(x @ layer['w'] + layer['b'])",
        "x = x @ layer['w'] + layer['b']",
        'MLP: no GELU',
    ),
    Mutant('layer_norm_eps', 'mlp', 'var + 1e-6', 'var + 1e-5', "LayerNorm: PyTorch's eps 1e-5, not flax's 1e-6"),
    Mutant(
        'length_normalize_unit',
        'length_normalize',
        ' * jnp.sqrt(x.shape[-1])',
        '',
        'phi on the unit sphere instead of radius sqrt(dim)',
    ),
    Mutant(
        'goal_rep_order',
        'goal_rep',
        'jnp.concatenate([s, g], -1)',
        'jnp.concatenate([g, s], -1)',
        'phi([g; s]) instead of phi([s; g])',
    ),
    Mutant(
        'value_heads_order',
        'value_heads',
        'jnp.concatenate([features, rep], -1)',
        'jnp.concatenate([rep, features], -1)',
        'V_i([phi; s]) instead of V_i([s; phi])',
    ),
    Mutant(
        'dense_init_fan_in',
        'dense_init',
        '(fan_in + fan_out) / 2',
        'fan_in',
        'variance scaling by fan_in instead of fan_avg',
    ),
    Mutant(
        'max_pool_zero_padding',
        'max_pool',
        'constant_values=-jnp.inf',
        'constant_values=0.0',
        'max-pool: padded with 0, not -inf',
    ),
    Mutant('impala_no_residual', 'impala', 'x = x + y', 'x = y', 'Impala: the residual connection dropped'),
    Mutant(
        'impala_no_rescale',
        'impala',
        'images.astype(jnp.float32) / 255.0',
        'images.astype(jnp.float32)',
        'Impala: pixels not rescaled to [0, 1]',
    ),
    Mutant(
        'high_actor_scale_1',
        'init_params',
        'mlp_init(high_key, high_layers, layer_norm=False, final_scale=1e-2)',
        'mlp_init(high_key, high_layers, layer_norm=False, final_scale=1.0)',
        "the high actor's mean layer at scale 1, not OGBench's 1e-2",
    ),
    Mutant(
        'option_value_same_init',
        'init_params',
        'value_net(keys[name])',
        "value_net(keys['value'])",
        'V^h_OTA initialised as a copy of V',
    ),
    # The update and the policy
    Mutant('optimizer_sgd', 'optimizer', 'optax.adam(cfg.lr)', 'optax.sgd(cfg.lr)', 'SGD instead of Adam'),
    Mutant(
        'rng_not_advanced',
        'update',
        'opt_state, rng, state.step + 1)',
        'opt_state, state.rng, state.step + 1)',
        'the same batch at every update: the key is not carried forward',
    ),
    Mutant(
        'polyak_swapped',
        'update',
        'cfg.tau * p + (1 - cfg.tau) * t',
        '(1 - cfg.tau) * p + cfg.tau * t',
        'Polyak: the target moves by 1 - tau',
    ),
    Mutant(
        'polyak_after_step',
        'update',
        'target_part(state.params)',
        'target_part(optax.apply_updates(state.params, updates))',
        "Polyak: the target moves toward the parameters after the step, not before (OGBench's order)",
    ),
    Mutant(
        'act_subgoal_not_normalized',
        'act',
        'subgoal = length_normalize(',
        'subgoal = (',
        "act: the high actor's subgoal not rescaled to length sqrt(dim)",
    ),
    Mutant(
        'act_no_clip', 'low_action', '-1)), -1, 1)', '-1)), -jnp.inf, jnp.inf)', 'act: actions not clipped to [-1, 1]'
    ),
    # The ant expert's SAC (impls/agents/sac.py)
    sac(
        'sac_no_entropy_in_target',
        'critic_loss',
        '(next_q - alpha * next_log_probs)',
        'next_q',
        "SAC's critic target without the entropy term",
    ),
    sac(
        'sac_target_mean_of_critics',
        'critic_loss',
        '.min(0)',
        '.mean(0)',
        "SAC's critic target from the mean of the target critics, not their min",
    ),
    sac(
        'sac_target_ignores_mask',
        'critic_loss',
        "settings.discount * batch['masks'] *",
        'settings.discount *',
        'SAC bootstraps after the ant fell over',
    ),
    sac(
        'sac_log_det_sign',
        'tanh_gaussian_sample',
        'jnp.sum(log_normal - log_det, -1)',
        'jnp.sum(log_normal + log_det, -1)',
        "tanh-Gaussian: the squash's log-determinant added, not subtracted",
    ),
    sac(
        'sac_actor_trains_critic',
        'actor_loss',
        "jax.lax.stop_gradient((params['critic'], jnp.exp(params['log_alpha'])))",
        "(params['critic'], jax.lax.stop_gradient(jnp.exp(params['log_alpha'])))",
        "SAC's actor loss sends gradient into the critics",
    ),
    sac(
        'sac_temperature_sign',
        'temperature_loss',
        '(entropy - target_entropy)',
        '(target_entropy - entropy)',
        'the temperature rises when the entropy is above its target',
    ),
    sac(
        'sac_target_entropy_full_dim',
        'total_loss',
        '-settings.target_entropy_multiplier *',
        '-1.0 *',
        'target entropy -dim(A), not -0.5 dim(A)',
    ),
    sac(
        'sac_polyak_after_step',
        'update',
        "(1 - settings.tau) * t, state['params']['critic'],",
        "(1 - settings.tau) * t, optax.apply_updates(state['params'], updates)['critic'],",
        "Polyak: the target critics move toward the critics after the step, not before (sac.py's order)",
    ),
    # The results' verdict (tools/report.py)
    Mutant(
        'verdict_one_se',
        'verdict',
        "if a - b > 2 * se else 'HIQL' if b - a > 2 * se",
        "if a - b > se else 'HIQL' if b - a > se",
        'a difference of more than one standard error called a lead',
        'tools/report.py',
    ),
    Mutant(
        'se_of_mean_over_root_seeds',
        'success_at',
        '/ len(p)',
        '/ math.sqrt(len(p))',
        'the standard error of a mean over S seeds divided by sqrt(S), not S',
        'tools/report.py',
    ),
    Mutant(
        'seeds_spread_ignored',
        'success_at',
        'max(episodes_se, seeds_se)',
        'episodes_se',
        "the seeds' spread left out of a figure's standard error: one lucky seed makes a lead",
        'tools/report.py',
    ),
    Mutant(
        'seeds_sd_population',
        'success_at',
        'p.std(ddof=1)',
        'p.std()',
        "the seeds' population sd, not the sample sd, in their standard error",
        'tools/report.py',
    ),
    # The faults that end in one line: data that is no set of episodes, run files of the wrong type
    Mutant(
        'episodes_any_terminal_value',
        'check_episodes',
        'bad = np.flatnonzero((terminals != 0) & (terminals != 1))',
        'bad = np.flatnonzero(np.isnan(terminals))',
        'terminals of 0.5 or 7.5 load, and train into numbers of no meaning',
    ),
    Mutant(
        'episodes_open_last_row',
        'check_episodes',
        'if terminals[-1] != 1:',
        'if False:',
        'a dataset without a terminal at all loads as one trajectory of all its episodes',
    ),
    Mutant(
        'log_step_any_number',
        'read_log',
        "if bad is None and not row['step'].isdigit():",
        'if False:',
        'a log whose step is no whole number is read back, and --resume crashes on it',
    ),
    Mutant(
        'recorded_bool_is_a_number',
        'check_types',
        'or isinstance(value, bool) and bool not in shape',
        '',
        'a recorded true or false read as a number (JSON has no such number)',
    ),
    Mutant(
        'resume_log_row_unchecked',
        'check_log',
        "if row and not any(int(r['step']) == row for r in rows):",
        'if False:',
        "--resume after train.csv lost the checkpoint's row writes the next row's means over the wrong window",
    ),
    Mutant(
        'gpu_minus_one_given',
        'gpus_given',
        "value not in ('', '-1', 'NoDevFiles')",
        "value not in ('', 'NoDevFiles')",
        'CUDA_VISIBLE_DEVICES=-1 (no GPU) read as a GPU given: a CPU run refused',
    ),
    Mutant(
        'gpu_allow_cpu_ignored',
        'check_gpu_used',
        'if given is None or allow_cpu or',
        'if given is None or',
        '--allow_cpu does not let a run given a GPU that JAX does not see train on the CPU',
    ),
    Mutant(
        'made_record_ignored',
        'make',
        'and made_with(record, paths) == settings:',
        'and False:',
        "make_dataset.py stopped in its last clean-up: the same command says 'exists; give --force'",
        'tools/make_dataset.py',
    ),
]


@functools.lru_cache(maxsize=4)
def function_spans(source):
    """{name: (start, end)}: the character offsets of each top-level function of source."""
    offsets = [0]
    for line in source.splitlines(keepends=True):
        offsets.append(offsets[-1] + len(line))
    return {
        node.name: (offsets[node.lineno - 1], offsets[node.end_lineno])
        for node in ast.parse(source).body
        if isinstance(node, ast.FunctionDef)
    }


def squashed(text):
    """text without its whitespace, and the offset in text of each character that is left."""
    kept = [(offset, char) for offset, char in enumerate(text) if not char.isspace()]
    return ''.join(char for _, char in kept), [offset for offset, _ in kept]


def mutate(source, mutant):
    """The source of the mutant's file with its one replacement, or ValueError if its text is not there exactly once.
    The text is found whatever the whitespace in and around it (line breaks and indentation included), so that a
    mutant outlives a reformatting of its file: its piece of code is compared with the spaces taken out of both."""
    if mutant.function not in function_spans(source):
        raise ValueError(f'{mutant.name}: {mutant.path} has no function {mutant.function}; update the mutant')
    start, end = function_spans(source)[mutant.function]
    body = source[start:end]
    flat, offsets = squashed(body)
    needle, _ = squashed(mutant.old)
    if flat.count(needle) != 1:
        raise ValueError(
            f'{mutant.name}: {mutant.old!r} occurs {flat.count(needle)} times in {mutant.function}, '
            f'not once; {mutant.path} has changed, so update the mutant'
        )
    at = flat.index(needle)
    first, last = offsets[at], offsets[at + len(needle) - 1] + 1
    return source[:start] + body[:first] + mutant.new + body[last:] + source[end:]


def project_files():
    """{path: bytes} of the files a fresh clone would have, with the working tree's uncommitted and untracked ones,
    read once: edits made while the mutants run do not reach them."""
    listed = subprocess.run(['git', 'ls-files', '-co', '--exclude-standard'], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode:
        paths = [
            os.path.relpath(os.path.join(folder, name), ROOT)
            for folder, _, names in os.walk(ROOT)
            for name in names
            if '.git' not in folder and '__pycache__' not in folder
        ]
    else:
        paths = [path for path in listed.stdout.splitlines() if os.path.isfile(os.path.join(ROOT, path))]
    files = {}
    for path in paths:
        with open(os.path.join(ROOT, path), 'rb') as f:
            files[path] = f.read()
    return files


def first_failure(output):
    """The first test that pytest -q reports as failed or erroring, with the reason it gives, or None."""
    for line in output.splitlines():
        match = re.match(r'(FAILED|ERROR) ([^\s\[]+)(\[.*?\])?(?: - (.*))?$', line)  # parameters may hold spaces
        if match:
            return match.group(2).split('::')[-1], (match.group(4) or match.group(1).lower())[:100]
    return None


def run_lane(files, mutant, folder, cache, timeout, lane=LANE):
    """Write the project's files into folder, apply the mutant (None: none) and run the fast lane there; returns
    (caught, by, reason, seconds). The lanes share JAX's compilation cache: a program that the mutant leaves
    unchanged is compiled once, and one that it changes has another key (its HLO differs), so it is compiled anew."""
    start = time.perf_counter()
    shutil.rmtree(folder, ignore_errors=True)
    for path, content in files.items():
        os.makedirs(os.path.join(folder, os.path.dirname(path)), exist_ok=True)
        if mutant and path == mutant.path:
            content = mutate(content.decode(), mutant).encode()
        with open(os.path.join(folder, path), 'wb') as f:
            f.write(content)
    env = dict(
        os.environ,
        JAX_COMPILATION_CACHE_DIR=cache,
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS='0',
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES='0',
    )
    try:
        paths = [tests_beside(mutant.path)] if mutant else []
        result = subprocess.run(
            [*lane, *paths, *TEST_PATHS], cwd=folder, capture_output=True, text=True, timeout=timeout, env=env
        )
    except subprocess.TimeoutExpired:
        return True, '(timed out)', f'the lane ran past {timeout} s', time.perf_counter() - start
    seconds = time.perf_counter() - start
    if result.returncode == 0:
        return False, None, None, seconds
    failure = first_failure(result.stdout)
    if failure is None:  # collection failed, or pytest itself did
        tail = (result.stdout + result.stderr).strip().splitlines()
        return True, '(the lane did not run)', tail[-1][:100] if tail else f'exit {result.returncode}', seconds
    return True, failure[0], failure[1], seconds


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__.split('\n\n')[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument('--only', default=None, help='comma-separated mutant names (default: all)')
    parser.add_argument('--list', action='store_true', help='list the mutants and exit')
    parser.add_argument('--jobs', type=int, default=1, help='mutants run at once (each lane uses every core)')
    parser.add_argument('--timeout', type=int, default=900, help='seconds one lane may take')
    parser.add_argument(
        '--tests',
        default=None,
        help="only the lane's tests that pytest -k TESTS selects, for a quick look (default: all)",
    )
    parser.add_argument('--json', default=None, help='also write the results to this file')
    parser.add_argument('--markdown', default=None, help='also write the table and the score to this Markdown file')
    args = parser.parse_args(argv)
    files = project_files()
    mutants = MUTANTS
    if args.only:
        names = args.only.split(',')
        unknown = sorted(set(names) - {m.name for m in MUTANTS})
        if unknown:
            parser.exit(2, f'mutants.py: error: unknown mutant {", ".join(unknown)}; see --list\n')
        mutants = [m for m in MUTANTS if m.name in names]
    if args.jobs < 1:
        parser.exit(2, 'mutants.py: error: --jobs must be at least 1\n')
    try:
        for mutant in mutants:
            mutate(files[mutant.path].decode(), mutant)
    except ValueError as e:
        parser.exit(2, f'mutants.py: error: {e}\n')
    if args.list:
        for m in mutants:
            print(f'{m.name:32s} {m.function:18s} {m.bug}')
        return 0

    work = tempfile.mkdtemp(prefix='mutants-')
    folders, slots = [os.path.join(work, f'lane{slot}') for slot in range(args.jobs)], queue.Queue()
    for folder in folders:  # one folder per lane running at once, reused: the same paths every time
        slots.put(folder)
    try:
        return run_all(parser, args, files, mutants, folders[0], slots, os.path.join(work, 'jax-cache'))
    finally:
        shutil.rmtree(work, ignore_errors=True)


def markdown(results):
    """The results as a Markdown table, then the score."""
    rows = []
    for r in results:
        caught_by = f'`{r["by"]}`' if r['caught'] else '**not caught**'
        rows.append(f'| `{r["mutant"]}` | `{r["function"]}` | {r["bug"]} | {caught_by} |')
    return '\n'.join(
        [
            '| mutant | in | bug | caught by |',
            '| --- | --- | --- | --- |',
            *rows,
            '',
            f'{sum(r["caught"] for r in results)} of {len(results)} mutants caught',
            '',
        ]
    )


def run_all(parser, args, files, mutants, first_folder, slots, cache):
    """The unmutated lane first (it must pass, and it fills the cache), then every mutant."""
    lane = LANE + (['-k', args.tests] if args.tests else [])
    print(f'the fast lane on the unmutated code: {" ".join([*lane[1:], *TEST_PATHS])}', flush=True)
    caught, by, reason, seconds = run_lane(files, None, first_folder, cache, args.timeout, lane)
    if caught:
        parser.exit(2, f'mutants.py: error: the fast lane fails without any mutant ({by}: {reason}); fix it first\n')
    print(f'passes in {seconds:.0f} s; now {len(mutants)} mutants, {args.jobs} at a time', flush=True)
    finished, started = [], time.perf_counter()

    def one(mutant):
        folder = slots.get()
        try:
            caught, by, reason, seconds = run_lane(files, mutant, folder, cache, args.timeout, lane)
        finally:
            slots.put(folder)
        finished.append(mutant.name)
        done, elapsed = len(finished), time.perf_counter() - started
        eta = elapsed / done * (len(mutants) - done)
        verdict = f'caught by {by}' if caught else 'NOT CAUGHT'
        print(
            f'[{done}/{len(mutants)}, {elapsed / 60:.0f} min, ETA {eta / 60:.0f} min] {mutant.name}: {verdict} '
            f'({seconds:.0f} s)',
            flush=True,
        )
        return dict(
            mutant=mutant.name,
            function=mutant.function,
            bug=mutant.bug,
            caught=caught,
            by=by,
            reason=reason,
            seconds=round(seconds, 1),
        )

    with ThreadPoolExecutor(args.jobs) as pool:
        results = list(pool.map(one, mutants))  # in the order of MUTANTS
    table = markdown(results)
    print('\n' + table)
    if args.markdown:
        with open(args.markdown, 'w') as f:
            f.write(
                '# The mutation check\n\nWritten by `python tools/mutants.py --markdown docs/mutants.md`: each '
                'plausible one-line bug in `ota.py`, and the first test of the fast lane that fails on it.\n\n' + table
            )
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(results, f, indent=2)
    return 0 if all(r['caught'] for r in results) else 1


if __name__ == '__main__':
    sys.exit(main())
