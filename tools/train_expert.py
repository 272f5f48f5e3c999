"""Train the ant expert that OGBench's AntMaze recipes drive: SAC on online-ant-xy-v0, as OGBench trains it.

OGBench's data_gen_scripts/commands.sh trains its ant with `main_sac.py --env_name=online-ant-xy-v0
--train_steps=400000`, and its generate_locomaze.py drives the ant through the mazes with that policy. This tool does
the same training, in JAX and optax, in the project's style:

  The environment is ogbench's online-ant-v0 (gymnasium's Ant with restricted joints, 10 Hz, 1,000 steps, ended
      when the torso leaves 0.2..1.0 m) in ogbench's GymXYWrapper(resample_interval=100): a unit direction z, redrawn
      every 100 steps, is appended to the observation (qpos[2:], qvel, z: 29 numbers), and the reward is the torso's
      x-y displacement along z. A policy that follows z walks where it is told: the maze oracle's direction, later.
  SAC (impls/agents/sac.py): actor and two critics of 256x256 (GELU), the min of the two in both targets, discount
      0.99, Polyak tau 0.005, one Adam (lr 1e-4) over all parameters, batch 256, a tanh-squashed Gaussian with a
      state-dependent log std in [-5, 2], the actor's last layers initialised at scale 0.01, and a temperature tuned
      to a target entropy of -0.5 dim(A).
  main_sac.py: uniform random actions for the first 10K steps, then one update per environment step from the whole
      replay buffer; truncation at 1,000 steps bootstraps, falling over does not.

What differs from main_sac.py, and why: every draw has a seed (the environment's, numpy's global generator that
GymXYWrapper draws z from, the random actions and the batches), so the same --seed gives the same expert, and a
stopped run goes on to the same bytes. The evaluation runs 10 episodes (main_sac.py: 50) with the mean action.

    python tools/train_expert.py --out runs/ant-expert          # 400K steps; Ctrl-C stops, --resume goes on
    python tools/train_expert.py --out runs/ant-expert --resume

It writes, in --out: checkpoint.npz (everything, the replay buffer and the logs' text too, at an episode's end about
every 5 minutes), curve.csv (each episode's return, and the losses every 5,000 steps), eval.csv, and at the end
expert.npz: the actor as named arrays, its settings and its curve (no pickle). tools/make_dataset.py reads
expert.npz (--expert). A stop (Ctrl-C, SIGTERM), even in the last episode, exits with 128 + the signal's number, and
--resume goes on; --resume before the first checkpoint starts the run, as ota.py --resume does. On --resume the logs
are put back as the checkpoint recorded them: rows written after it are cut, and a log whose tail was cut short,
that was emptied or that holds another file is written again whole from the checkpoint, with a one-line warning, so
that the logs reach the checkpoint's step with their own header. One process at a time trains into --out (the lock
file --out/.lock), and a run or a finished expert there is trained over only with --force. A refusal leaves no
folder that it made.
"""

import contextlib
import dataclasses
import functools
import hashlib
import json
import math
import os
import signal
import sys
import time
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import ota  # noqa: E402
from tools import common  # noqa: E402

EXPERT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'experts', 'ant.npz')
CHECKPOINT_SECONDS = 300  # a checkpoint at the first episode end after this long
NOT_MEASURED = 'nan'  # curve.csv's cell of a figure not measured at its row (a number, as ota.read_log takes)
LOGS = ('curve.csv', 'eval.csv')


@dataclasses.dataclass(frozen=True)
class Settings:
    """impls/agents/sac.py's get_config and main_sac.py's flags, as commands.sh sets them for the ant."""

    env: str = 'online-ant-xy-v0'
    steps: int = 400_000  # environment steps, one update each after the seed steps
    seed_steps: int = 10_000  # uniform random actions before the first update
    episode_steps: int = 1000  # online-ant-v0's time limit
    seed: int = 0
    lr: float = 1e-4
    batch_size: int = 256
    hidden: tuple = (256, 256)
    discount: float = 0.99
    tau: float = 0.005
    target_entropy_multiplier: float = 0.5  # target entropy = -0.5 dim(A)
    actor_final_scale: float = 0.01
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    resample_interval: int = 100  # GymXYWrapper: a new direction every 100 steps
    eval_every: int = 100_000
    eval_episodes: int = 10
    log_every: int = 5_000


def make_env(settings):
    """online-ant-v0 in GymXYWrapper, as online_env_utils.make_online_env makes online-ant-xy-v0."""
    ota.import_ogbench()
    import gymnasium
    import ogbench.online_locomotion  # noqa: F401   registers online-ant-v0
    from ogbench.online_locomotion.wrappers import GymXYWrapper

    return GymXYWrapper(
        gymnasium.make('online-ant-v0', max_episode_steps=settings.episode_steps),
        resample_interval=settings.resample_interval,
    )


# ---------------------------------------------------------------------------------------------------------- Networks


def init_params(key, settings, obs_dim, action_dim):
    """The actor (trunk, then a mean and a log-std layer at scale 0.01), two critics Q(s, a) stacked on a leading
    axis (independently initialised, as OGBench's ensemblize), and log alpha (alpha starts at 1)."""
    trunk, mean, log_std, *critics = jax.random.split(key, 5)
    sizes = (obs_dim + action_dim, *settings.hidden, 1)
    return dict(
        actor=dict(
            trunk=ota.mlp_init(trunk, (obs_dim, *settings.hidden), layer_norm=False),
            mean=ota.dense_init(mean, settings.hidden[-1], action_dim, settings.actor_final_scale),
            log_std=ota.dense_init(log_std, settings.hidden[-1], action_dim, settings.actor_final_scale),
        ),
        critic=ota.stack([ota.mlp_init(k, sizes, layer_norm=False) for k in critics]),
        log_alpha=jnp.zeros(()),
    )


def actor_outputs(actor, obs, settings):
    """The pre-tanh Gaussian's mean and log std (clipped to [log_std_min, log_std_max]); GELU after every layer of
    the trunk (OGBench's MLP with activate_final)."""
    features = jax.nn.gelu(ota.mlp(actor['trunk'], obs))
    log_std = features @ actor['log_std']['w'] + actor['log_std']['b']
    return (
        features @ actor['mean']['w'] + actor['mean']['b'],
        jnp.clip(log_std, settings.log_std_min, settings.log_std_max),
    )


def tanh_gaussian_sample(key, mean, log_std):
    """a = tanh(u), u ~ N(mean, std^2), and log pi(a) = log N(u) - sum log(1 - tanh(u)^2), with
    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)) (distrax's Tanh bijector, stable for large |u|)."""
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    log_normal = -0.5 * ((u - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    log_det = 2 * (math.log(2) - u - jax.nn.softplus(-2 * u))
    return jnp.tanh(u), jnp.sum(log_normal - log_det, -1)


@functools.partial(jax.jit, static_argnames='settings')
def expert_action(actor, obs, settings):
    """The expert's action as generate_locomaze.py asks it (temperature 0): tanh of the mean."""
    return jnp.tanh(actor_outputs(actor, obs, settings)[0])


def critics(critic, obs, actions):
    """Q_1(s, a) and Q_2(s, a), shape (2, batch)."""
    x = jnp.concatenate([obs, actions], -1)
    return jax.vmap(lambda layers: ota.mlp(layers, x))(critic)[..., 0]


# ------------------------------------------------------------------------------------------------------------ Losses


def critic_loss(params, target_critic, batch, key, settings):
    """sac.py's critic loss, both critics against one target (the actor and alpha held fixed):
    y = r + gamma m (min_i Q'_i(s', a') - alpha log pi(a'|s')), a' ~ pi(.|s'); loss = mean_i,batch (Q_i(s, a) - y)^2,
    with m = 0 where the ant fell over."""
    actor, alpha = jax.lax.stop_gradient((params['actor'], jnp.exp(params['log_alpha'])))
    next_actions, next_log_probs = tanh_gaussian_sample(
        key, *actor_outputs(actor, batch['next_observations'], settings)
    )
    next_q = critics(target_critic, batch['next_observations'], next_actions).min(0)
    target = batch['rewards'] + settings.discount * batch['masks'] * (next_q - alpha * next_log_probs)
    q = critics(params['critic'], batch['observations'], batch['actions'])
    return jnp.mean((q - target) ** 2), dict(critic_loss=jnp.mean((q - target) ** 2), q_mean=q.mean())


def actor_loss(params, batch, key, settings):
    """sac.py's actor loss, through the reparameterised sample (the critics and alpha held fixed):
    mean(alpha log pi(a|s) - min_i Q_i(s, a)), a ~ pi(.|s). Returns the log-probabilities for the temperature."""
    critic, alpha = jax.lax.stop_gradient((params['critic'], jnp.exp(params['log_alpha'])))
    actions, log_probs = tanh_gaussian_sample(key, *actor_outputs(params['actor'], batch['observations'], settings))
    q = critics(critic, batch['observations'], actions).min(0)
    return jnp.mean(alpha * log_probs - q), log_probs


def temperature_loss(log_alpha, log_probs, target_entropy):
    """sac.py's alpha loss: alpha (H - H_target), H = -mean log pi(a|s) held fixed; it raises alpha while the
    policy's entropy is below the target, and lowers it above."""
    entropy = -jnp.mean(jax.lax.stop_gradient(log_probs))
    return jnp.exp(log_alpha) * (entropy - target_entropy), entropy


def total_loss(params, target_critic, batch, key, settings):
    """The three losses summed, for one gradient step of one Adam over all parameters (sac.py's total_loss)."""
    critic_key, actor_key = jax.random.split(key)
    target_entropy = -settings.target_entropy_multiplier * batch['actions'].shape[-1]
    q_loss, metrics = critic_loss(params, target_critic, batch, critic_key, settings)
    pi_loss, log_probs = actor_loss(params, batch, actor_key, settings)
    alpha_loss, entropy = temperature_loss(params['log_alpha'], log_probs, target_entropy)
    return q_loss + pi_loss + alpha_loss, dict(
        metrics, actor_loss=pi_loss, alpha=jnp.exp(params['log_alpha']), entropy=entropy
    )


# ------------------------------------------------------------------------------------------------------------ Update


def init_state(settings, obs_dim, action_dim):
    init_key, update_key, act_key = jax.random.split(jax.random.PRNGKey(settings.seed), 3)
    params = init_params(init_key, settings, obs_dim, action_dim)
    return dict(
        params=params,
        target_critic=params['critic'],
        opt_state=optax.adam(settings.lr).init(params),
        update_key=update_key,
        act_key=act_key,
    )


@functools.partial(jax.jit, static_argnames='settings')
def update(state, batch, settings):
    """One SAC step. The target critics move towards the critics before the step, target <- tau Q + (1 - tau)
    target (sac.py's target_update reads the network it was called on)."""
    update_key, key = jax.random.split(state['update_key'])
    grads, metrics = jax.grad(total_loss, has_aux=True)(state['params'], state['target_critic'], batch, key, settings)
    updates, opt_state = optax.adam(settings.lr).update(grads, state['opt_state'])
    target = jax.tree.map(
        lambda p, t: settings.tau * p + (1 - settings.tau) * t, state['params']['critic'], state['target_critic']
    )
    return dict(
        params=optax.apply_updates(state['params'], updates),
        target_critic=target,
        opt_state=opt_state,
        update_key=update_key,
        act_key=state['act_key'],
    ), metrics


@functools.partial(jax.jit, static_argnames='settings')
def explore(state, obs, settings):
    """An exploration action for obs: a sample of the policy (temperature 1), clipped to [-1, 1]."""
    act_key, key = jax.random.split(state['act_key'])
    action, _ = tanh_gaussian_sample(key, *actor_outputs(state['params']['actor'], obs, settings))
    return dict(state, act_key=act_key), jnp.clip(action, -1, 1)


@functools.partial(jax.jit, static_argnames='settings')
def update_and_explore(state, batch, obs, settings):
    """The update of this step, then the action of the next from the updated actor: one jitted call per step."""
    state, metrics = update(state, batch, settings)
    state, action = explore(state, obs, settings)
    return state, action, metrics


# --------------------------------------------------------------------------------------------------------- Training


class Buffer:
    """The replay buffer: every transition of the run (main_sac.py's holds 1M, more than 400K), float32, and a
    uniform batch over those so far."""

    KEYS = ('observations', 'actions', 'rewards', 'masks', 'next_observations')

    def __init__(self, capacity, obs_dim, action_dim):
        dims = dict(observations=(obs_dim,), actions=(action_dim,), rewards=(), masks=(), next_observations=(obs_dim,))
        self.arrays = {key: np.zeros((capacity, *dims[key]), np.float32) for key in self.KEYS}
        self.size = 0

    def add(self, **transition):
        for key, value in transition.items():
            self.arrays[key][self.size] = value
        self.size += 1

    def sample(self, rng, batch_size):
        rows = rng.integers(self.size, size=batch_size)
        return {key: array[rows] for key, array in self.arrays.items()}


def evaluate(actor, settings, episodes, seed):
    """Returns of `episodes` episodes with the mean action, on an environment of their own. GymXYWrapper draws its
    directions from numpy's global generator: its state is put back after, so training draws as it would have."""
    kept = np.random.get_state()
    env, returns = make_env(settings), []
    for episode in range(episodes):
        np.random.seed(seed + episode)
        obs, _ = env.reset(seed=seed + episode)
        done, total = False, 0.0
        while not done:
            obs, reward, terminated, truncated, _ = env.step(np.asarray(expert_action(actor, obs, settings)))
            done, total = terminated or truncated, total + reward
        returns.append(total)
    env.close()
    np.random.set_state(kept)
    return returns


def settings_json(settings):
    return json.loads(json.dumps(dataclasses.asdict(settings)))


def save(path, arrays, settings, extra=None):
    """Named arrays (no pickle) and the settings as JSON bytes, written to a temporary file and renamed."""
    try:
        with open(path + '.tmp', 'wb') as f:
            np.savez(
                f,
                settings=np.frombuffer(json.dumps(settings_json(settings)).encode(), np.uint8),
                **arrays,
                **(extra or {}),
            )
            f.flush()
            os.fsync(f.fileno())  # on disk before the rename, as ota.py's checkpoints
        os.replace(path + '.tmp', path)
    except OSError:
        ota.remove_if_there(path + '.tmp')
        raise


def flat(tree, prefix):
    return {prefix + jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def unflat(f, template, prefix):
    leaves = [
        jnp.asarray(f[prefix + jax.tree_util.keystr(p)]) for p, _ in jax.tree_util.tree_flatten_with_path(template)[0]
    ]
    return jax.tree.unflatten(jax.tree.structure(template), leaves)


def generator_states(env, batches, actions):
    """Every numpy generator the run draws from, as JSON: the environment's (starts), numpy's global (GymXYWrapper's
    directions), the batches' and the random actions'."""
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    return json.dumps(
        dict(
            env=env.unwrapped.np_random.bit_generator.state,
            batches=batches.bit_generator.state,
            actions=actions.bit_generator.state,
            numpy=[name, keys.tolist(), pos, has_gauss, gauss],
        )
    )


def restore_generators(text, env, batches, actions):
    state = json.loads(text)
    name, keys, pos, has_gauss, gauss = state['numpy']
    np.random.set_state((name, np.array(keys, np.uint32), pos, has_gauss, gauss))
    env.unwrapped.np_random.bit_generator.state = state['env']
    batches.bit_generator.state, actions.bit_generator.state = state['batches'], state['actions']


def train(settings, out, resume):
    """main_sac.py's loop. A checkpoint is written at an episode's end (the next reset is the first thing a resumed
    run does), so a stop loses nothing and the same command with --resume goes on to the same bytes. A stop heard
    in the last episode, or while expert.npz is written, still ends in InterruptedError after the checkpoint (and
    the expert): every stop exits alike, and --resume finishes the run (writing the same expert.npz again)."""
    env = make_env(settings)
    obs_dim, action_dim = env.observation_space.shape[0], env.action_space.shape[0]
    state = init_state(settings, obs_dim, action_dim)
    buffer = Buffer(settings.steps, obs_dim, action_dim)
    batches, random_actions = np.random.default_rng([settings.seed, 1]), np.random.default_rng([settings.seed, 2])
    np.random.seed(settings.seed)
    env.reset(seed=settings.seed)  # seeds the environment's generator; the run's first reset draws from it
    step, episode, checkpoint = 0, 0, os.path.join(out, 'checkpoint.npz')
    logs = dict.fromkeys(LOGS, b'')  # a run from its start: empty logs
    if resume and os.path.exists(checkpoint):
        state, step, episode, logs = load_checkpoint(checkpoint, state, settings, buffer, env, batches, random_actions)
        print(f'going on from step {step} ({episode} episodes) of {checkpoint}', flush=True)
    elif resume:
        print(f'--resume: {out} has no checkpoint yet; starting the run', flush=True)
    restore_logs(out, logs)
    curve_path, eval_path = os.path.join(out, 'curve.csv'), os.path.join(out, 'eval.csv')
    returns = [float(r['return']) for r in ota.read_log(curve_path) if r['return'] != NOT_MEASURED]
    bar, saved, metrics = ota.progress_bar(settings.steps, step), time.time(), None
    with ota.StopSignals([checkpoint]) as stop:
        obs, action, episode_return, length = None, None, 0.0, 0
        while step < settings.steps:
            if obs is None:
                if stop.received or time.time() - saved > CHECKPOINT_SECONDS:
                    save_checkpoint(
                        checkpoint,
                        state,
                        settings,
                        buffer,
                        step,
                        episode,
                        generator_states(env, batches, random_actions),
                        out,
                    )
                    saved = time.time()
                    if stop.received:
                        raise InterruptedError(stop.received)
                obs, _ = env.reset()
                episode_return, length = 0.0, 0
            step += 1
            if action is None:
                if step < settings.seed_steps:
                    action = random_actions.uniform(-1, 1, action_dim).astype(np.float32)
                else:
                    state, action = explore(state, obs, settings)
            action = np.asarray(action)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            buffer.add(
                observations=obs,
                actions=action,
                rewards=reward,
                masks=float(not terminated),
                next_observations=next_obs,
            )
            episode_return, length = episode_return + reward, length + 1
            obs, action = (None if terminated or truncated else next_obs), None
            if buffer.size >= settings.seed_steps:
                batch = buffer.sample(batches, settings.batch_size)
                if obs is None:
                    state, metrics = update(state, batch, settings)
                else:
                    state, action, metrics = update_and_explore(state, batch, obs, settings)
            if obs is None:
                episode += 1
                returns.append(episode_return)
                ota.append_row(
                    curve_path,
                    dict(
                        step=step,
                        episode=episode,
                        **{'return': f'{episode_return:.3f}'},
                        length=length,
                        **log_fields(None),
                    ),
                )
                bar.set_postfix_str(f'return {np.mean(returns[-10:]):.1f} (last 10 episodes)', refresh=False)
            if step % settings.log_every == 0 and metrics is not None:
                ota.append_row(
                    curve_path,
                    dict(
                        step=step,
                        episode=episode,
                        **{'return': NOT_MEASURED},
                        length=NOT_MEASURED,
                        **log_fields(metrics),
                    ),
                )
            if step % settings.eval_every == 0 or step == settings.steps:
                scores = evaluate(state['params']['actor'], settings, settings.eval_episodes, 10_000 + step)
                ota.append_row(
                    eval_path,
                    dict(
                        step=step,
                        return_mean=f'{np.mean(scores):.3f}',
                        return_min=f'{min(scores):.3f}',
                        return_max=f'{max(scores):.3f}',
                    ),
                )
                print(
                    f'\nstep {step}: evaluation return {np.mean(scores):.1f} (min {min(scores):.1f}, max '
                    f'{max(scores):.1f}, {settings.eval_episodes} episodes)',
                    flush=True,
                )
            bar.update(1)
        bar.close()
        save_checkpoint(
            checkpoint, state, settings, buffer, step, episode, generator_states(env, batches, random_actions), out
        )
        if stop.received:
            raise InterruptedError(stop.received)
        path = export(out, state, settings)
        if stop.received:
            raise InterruptedError(stop.received)
    return path


def log_fields(metrics):
    names = ('critic_loss', 'q_mean', 'actor_loss', 'alpha', 'entropy')
    return {name: NOT_MEASURED if metrics is None else f'{float(metrics[name]):.6g}' for name in names}


def save_checkpoint(path, state, settings, buffer, step, episode, generators, out):
    """Everything a resumed run needs, the text of its logs in `out` at this step included (restore_logs)."""
    arrays = {f'buffer/{key}': array[: buffer.size] for key, array in buffer.arrays.items()}
    logs = {f'logs/{name}': np.frombuffer(read_bytes(os.path.join(out, name)), np.uint8) for name in LOGS}
    save(
        path,
        {**flat(state, 'state'), **arrays},
        settings,
        dict(step=step, episode=episode, generators=np.array(generators), **logs),
    )


def read_bytes(path):
    """A file's bytes; b'' where there is none (no evaluation yet)."""
    try:
        with open(path, 'rb') as f:
            return f.read()
    except FileNotFoundError:
        return b''


def restore_logs(out, logs):
    """Each log in `out` as the checkpoint recorded it (b'' from the start): the rows that a run wrote after its
    checkpoint are cut, and a log whose tail was cut short, that was emptied or that holds another file is written
    again whole from the checkpoint, in one line of warning. Either way it reaches the checkpoint's step with its own
    header, before anything trains."""
    for name, text in logs.items():
        path = os.path.join(out, name)
        try:
            current = read_bytes(path)
            if text and not current.startswith(text):
                print(
                    f'train_expert.py: warning: {path} does not hold the rows of the checkpoint (cut short, emptied '
                    "or another file's); written again from the checkpoint",
                    file=sys.stderr,
                    flush=True,
                )
            if current != text:
                common.write_whole(path, lambda f, text=text: f.write(text), binary=True)
        except OSError as e:
            raise ota.UserError(f'cannot write {path} ({e.strerror}); the checkpoint is kept') from None


def load_checkpoint(path, state, settings, buffer, env, batches, random_actions):
    """The state of a stopped run, its step, its episodes and its logs' text, refused in one line if foreign, made
    with other settings, or made by an earlier train_expert.py that did not record its logs."""
    try:
        with np.load(path, allow_pickle=False) as f:
            recorded = json.loads(f['settings'].tobytes())
            given = settings_json(settings)
            if recorded != given:
                changed = [k for k in recorded if recorded[k] != given.get(k)]
                raise ota.UserError(f'{path} was made with other settings ({", ".join(changed)}); give those')
            if any(f'logs/{name}' not in f.files for name in LOGS):
                raise ota.UserError(
                    f'{path} records no logs (a checkpoint of an earlier train_expert.py): give --force to train again'
                )
            state = unflat(f, state, 'state')
            size = len(f['buffer/rewards'])
            for key in Buffer.KEYS:
                buffer.arrays[key][:size] = f[f'buffer/{key}']
            buffer.size = size
            restore_generators(str(f['generators']), env, batches, random_actions)
            logs = {name: f[f'logs/{name}'].tobytes() for name in LOGS}
            return state, int(f['step']), int(f['episode']), logs
    except (zipfile.BadZipFile, KeyError, ValueError, OSError, EOFError) as e:
        raise ota.UserError(
            f'{path} is damaged or not a checkpoint of train_expert.py ({type(e).__name__}: {e})'
        ) from None


def export(out, state, settings):
    """expert.npz: the actor's arrays, the settings and the curve (step, return of each episode; evaluation)."""
    curve = [r for r in ota.kept_rows(os.path.join(out, 'curve.csv'), settings.steps) if r['return'] != NOT_MEASURED]
    evals = ota.kept_rows(os.path.join(out, 'eval.csv'), settings.steps)
    path = os.path.join(out, 'expert.npz')
    save(
        path,
        flat(state['params']['actor'], 'actor'),
        settings,
        dict(
            curve_step=np.array([int(r['step']) for r in curve]),
            curve_return=np.array([float(r['return']) for r in curve]),
            eval_step=np.array([int(r['step']) for r in evals]),
            eval_return=np.array([float(r['return_mean']) for r in evals]),
        ),
    )
    return path


def load_expert(path):
    """The actor of an expert.npz and its Settings, refused in one line if missing or not an ant expert."""
    if not os.path.exists(path):
        raise ota.UserError(
            f'--expert {path} does not exist; train one with python tools/train_expert.py --out DIR '
            f'(DIR/expert.npz), or use the committed {os.path.relpath(EXPERT)}'
        )
    try:
        with np.load(path, allow_pickle=False) as f:
            recorded = json.loads(f['settings'].tobytes())
            settings = Settings(**{**recorded, 'hidden': tuple(recorded['hidden'])})
            template = init_params(jax.random.PRNGKey(0), settings, 29, 8)['actor']
            for p, x in jax.tree_util.tree_flatten_with_path(template)[0]:
                if f['actor' + jax.tree_util.keystr(p)].shape != x.shape:
                    raise ValueError(f'its actor{jax.tree_util.keystr(p)} is not of the ant')
            actor = unflat(f, template, 'actor')
    except (zipfile.BadZipFile, KeyError, ValueError, TypeError, OSError, EOFError) as e:
        raise ota.UserError(
            f'--expert {path} is damaged or is not an ant expert of tools/train_expert.py ({type(e).__name__}: {e})'
        ) from None
    if settings.env != 'online-ant-xy-v0':
        raise ota.UserError(f'--expert {path} was trained on {settings.env}, not online-ant-xy-v0')
    return actor, settings


def parse(argv):
    parser = ota.Parser(description="Train OGBench's ant expert (SAC on online-ant-xy-v0) for the AntMaze datasets.")
    parser.add_argument('--out', required=True, help='the run folder: checkpoint.npz, curve.csv, eval.csv, expert.npz')
    parser.add_argument('--resume', action='store_true', help="go on from --out's checkpoint")
    parser.add_argument(
        '--force',
        action='store_true',
        help='train from the start over the run or the finished expert in --out, which are deleted',
    )
    defaults = Settings()
    helps = dict(
        steps='environment steps',
        seed_steps='uniform random actions first',
        seed='the same seed trains the same expert',
        eval_every='steps between evaluations',
        eval_episodes='episodes per evaluation, with the mean action',
    )
    for name, text in helps.items():
        default = getattr(defaults, name)
        kind = common.seed_number if name == 'seed' else int
        parser.add_argument(f'--{name}', type=kind, default=default, help=f'{text} (default: {default})')
    return parser.parse_args(argv)


RUN_FILES = ('checkpoint.npz', 'expert.npz', 'curve.csv', 'eval.csv')  # what a run writes in --out


def hold_out(args, made):
    """Make --out and lock it (ota.hold_lock on --out/.lock) before anything in it is read or written: a second
    process on the same folder is refused. Then refuse a run or a finished expert in it, unless --resume goes on
    from its checkpoint (or starts the run where there is none yet) or --force deletes them to start again. Returns
    the open lock file; the folders it made are added to `made`, for a refusal to remove (remove_made)."""
    if os.path.lexists(args.out) and not os.path.isdir(args.out):
        raise ota.UserError(f'--out {args.out} is a file, not a folder; give a folder for the run')
    folder = os.path.abspath(args.out)
    while not os.path.exists(folder):  # --out and each folder above it that makedirs makes
        made.append(folder)
        folder = os.path.dirname(folder)
    try:
        os.makedirs(args.out, exist_ok=True)
    except OSError as e:
        raise ota.UserError(f'--out {args.out} cannot be made ({e.strerror})') from None
    lock = ota.hold_lock(os.path.join(args.out, '.lock'), f'--out {args.out}')
    for name in RUN_FILES:  # what a kill in mid-write left, now stale
        ota.remove_if_there(os.path.join(args.out, name + '.tmp'))
    if args.force:
        for name in RUN_FILES:
            with contextlib.suppress(FileNotFoundError):
                os.remove(os.path.join(args.out, name))
    elif not args.resume and os.path.exists(os.path.join(args.out, 'checkpoint.npz')):
        release_out(lock)
        raise ota.UserError(
            f'{args.out} holds a run; give --resume to go on, --force to train again from the start, or another --out'
        )
    elif not os.path.exists(os.path.join(args.out, 'checkpoint.npz')):
        if os.path.exists(os.path.join(args.out, 'expert.npz')):
            release_out(lock)
            raise ota.UserError(
                f'{args.out} holds a finished expert.npz (its checkpoint.npz is gone); give --force to '
                'train again over it, or another --out'
            )
    return lock


def release_out(lock):
    """Let the lock on --out go (a caller may train into it again in this process); its file stays, as ota.py's."""
    ota.release_lock(lock)


def remove_made(made):
    """A refused run leaves no folder of its own: each folder that hold_out made and that holds nothing but its lock
    file is removed, the deepest first (--out/.lock, then --out, then the folders above it)."""
    for folder in sorted(made, key=lambda path: -path.count(os.sep)):
        with contextlib.suppress(OSError):
            if os.listdir(folder) == ['.lock']:
                os.remove(os.path.join(folder, '.lock'))
            os.rmdir(folder)


def main(argv=None):
    lock, made = None, []
    try:
        args = parse(argv)
        settings = Settings(
            **{k: getattr(args, k) for k in ('steps', 'seed_steps', 'seed', 'eval_every', 'eval_episodes')}
        )
        for name in ('steps', 'seed_steps', 'eval_every', 'eval_episodes'):
            if getattr(settings, name) < 1:
                raise ota.UserError(f'--{name} must be at least 1, got {getattr(settings, name)}')
        if settings.seed_steps > settings.steps:
            raise ota.UserError(f'--seed_steps {settings.seed_steps} is more than --steps {settings.steps}')
        if args.resume and args.force:
            raise ota.UserError('give --resume (go on from the checkpoint) or --force (start again), not both')
        lock = hold_out(args, made)
        started = time.time()
        path = train(settings, args.out, args.resume)
        print(f'{time.time() - started:.0f} s')
        with open(path, 'rb') as f:
            print(f'{hashlib.sha256(f.read()).hexdigest()}  {path}')
    except ota.UserError as e:
        if lock is not None:
            release_out(lock)
            lock = None
        remove_made(made)
        print(f'train_expert.py: error: {e}', file=sys.stderr)
        sys.exit(2)
    except InterruptedError as e:
        print(f'{e}: stopped at an episode end; --resume goes on from the checkpoint', file=sys.stderr)
        sys.exit(128 + signal.Signals[str(e)])
    finally:
        if lock is not None:
            release_out(lock)


if __name__ == '__main__':
    main()
