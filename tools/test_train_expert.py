"""Tests of tools/train_expert.py."""

import csv
import os
import shutil
import signal
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ota
from conftest import HERE, damage_npz, files_and_times, fresh_expert, slow, wait_for_lock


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

    def __init__(self, checkpoints=()):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exception):
        pass

    @property
    def received(self):
        self.checks += 1
        return 'SIGINT' if self.checks >= 3 else None


@pytest.fixture(scope='module')
def expert_runs(tmp_path_factory):
    """A tiny SAC run trained whole, and the same run stopped at its third episode (its checkpoint at step 60)."""
    from tools import train_expert as te

    s, folder = sac_settings(), tmp_path_factory.mktemp('experts')
    for name in ('whole', 'stopped'):
        os.makedirs(folder / name)
    te.train(s, str(folder / 'whole'), resume=False)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(te.ota, 'StopSignals', StopAtThirdEpisode)
        with pytest.raises(InterruptedError):
            te.train(s, str(folder / 'stopped'), resume=False)
    return s, folder / 'whole', folder / 'stopped'


def same_run(whole, other):
    for name in ('expert.npz', 'curve.csv', 'eval.csv'):
        assert open(whole / name, 'rb').read() == open(other / name, 'rb').read(), name


def test_expert_training_stops_and_resumes_to_the_same_bytes(expert_runs, tmp_path, capsys):
    from tools import train_expert as te

    s, whole, stopped = expert_runs
    shutil.copytree(stopped, tmp_path / 'stopped')
    stopped = tmp_path / 'stopped'
    curve = list(csv.DictReader(open(stopped / 'curve.csv')))
    assert [r['step'] for r in curve] == ['30', '50', '60'] and not (stopped / 'expert.npz').exists()
    resumed = te.train(s, str(stopped), resume=True)
    assert 'going on from step 60 (2 episodes)' in capsys.readouterr().out
    same_run(whole, stopped)
    assert open(whole / 'expert.npz', 'rb').read() == open(resumed, 'rb').read()
    curve = list(csv.DictReader(open(whole / 'curve.csv')))
    assert [r['step'] for r in curve if r['return'] != 'nan'] == ['30', '60', '90', '120']
    assert [r['step'] for r in curve if r['critic_loss'] != 'nan'] == ['50', '100']  # losses from the first update on
    assert [r['step'] for r in csv.DictReader(open(whole / 'eval.csv'))] == ['100', '130']
    actor, settings = te.load_expert(str(whole / 'expert.npz'))
    assert settings == s and jax.tree.structure(actor) == jax.tree.structure(
        te.init_params(jax.random.PRNGKey(0), s, 29, 8)['actor']
    )
    for args, message in (
        ([], 'holds a run; give --resume'),
        (['--resume'], 'made with other settings'),
        (['--steps', '0', '--out', str(tmp_path / 'none')], '--steps must be at least 1'),
    ):
        with pytest.raises(SystemExit) as stop:
            te.main(['--out', str(stopped), *args])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and message in err and err.count('\n') == 1, err


LOG_DAMAGES = {  # a damage to the logs of the stopped run: curve.csv's text -> what the file holds then
    'rows after the checkpoint': lambda text: text + '70,3,1.000,10,nan,nan,nan,nan,nan\n',
    'last line cut': lambda text: text[:-7],
    'emptied': lambda text: '',
    'removed': None,
    'foreign header': lambda text: 'step,total_loss\n' + text.split('\n', 1)[1],
    'a cell': lambda text: text.replace('\n50,', '\n5x,'),
}


@pytest.mark.parametrize('damage', LOG_DAMAGES)
def test_a_resumed_expert_puts_its_logs_back_as_its_checkpoint_recorded_them(expert_runs, tmp_path, capsys, damage):
    """The checkpoint holds its logs' text: rows written after it are cut, and a curve.csv cut short, emptied,
    removed, or of another header, is written again from it (one line of warning), before anything trains; the run
    then ends in the bytes of the run never stopped. An eval.csv of no rows yet is put back as empty, too."""
    from tools import train_expert as te

    s, whole, stopped = expert_runs
    run = tmp_path / 'run'
    shutil.copytree(stopped, run)
    curve = run / 'curve.csv'
    if LOG_DAMAGES[damage] is None:
        os.remove(curve)
    else:
        text = open(curve, newline='').read()
        open(curve, 'w', newline='').write(LOG_DAMAGES[damage](text))
    open(run / 'eval.csv', 'w').write('step,success\n')  # a file of ota.py's, where no evaluation is due yet
    te.train(s, str(run), resume=True)
    err = capsys.readouterr().err
    if damage == 'rows after the checkpoint':
        assert err == ''
    else:
        assert err == (
            f'train_expert.py: warning: {curve} does not hold the rows of the checkpoint (cut short, emptied or '
            "another file's); written again from the checkpoint\n"
        ), err
    same_run(whole, run)


def test_resume_before_the_first_checkpoint_starts_the_run(expert_runs, tmp_path, capsys):
    """As ota.py --resume: a run stopped (killed) before its first checkpoint, here with a row of its curve, starts
    from step 0 and ends in the bytes of a run never stopped."""
    from tools import train_expert as te

    s, whole, _ = expert_runs
    run = tmp_path / 'run'
    os.makedirs(run)
    open(run / 'curve.csv', 'w').write(open(whole / 'curve.csv').read().split('\n', 2)[0] + '\n')
    te.train(s, str(run), resume=True)
    assert f'--resume: {run} has no checkpoint yet; starting the run' in capsys.readouterr().out
    same_run(whole, run)


def test_a_refused_train_expert_leaves_no_folder_that_it_made(tmp_path, monkeypatch, capsys):
    """--out n1/n2/n3 made for a run that is then refused: no n1/n2/n3/.lock, and no n1, is left behind."""
    from tools import train_expert as te

    def refused(settings, out, resume):
        assert os.listdir(out) == ['.lock']
        raise ota.UserError('refused')

    monkeypatch.setattr(te, 'train', refused)
    with pytest.raises(SystemExit) as stop:
        te.main(['--out', str(tmp_path / 'n1' / 'n2' / 'n3'), '--resume', '--steps', '130', '--seed_steps', '40'])
    assert stop.value.code == 2 and capsys.readouterr().err == 'train_expert.py: error: refused\n'
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    'case, message',
    [
        ('out is a file', 'is a file, not a folder'),
        ('finished expert', 'holds a finished expert.npz (its checkpoint.npz is gone); give --force'),
        ('truncated checkpoint', 'checkpoint.npz is damaged or not a checkpoint of train_expert.py (BadZipFile: '),
        ('crc checkpoint', "(BadZipFile: Bad CRC-32 for file 'settings.npy')"),
        ('resume and force', 'give --resume (go on from the checkpoint) or --force (start again), not both'),
        ('resume over an expert', 'holds a finished expert.npz (its checkpoint.npz is gone); give --force'),
        ('checkpoint without logs', 'records no logs (a checkpoint of an earlier train_expert.py): give --force'),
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
    if case in ('finished expert', 'resume over an expert'):
        fresh_expert(out / 'expert.npz')
        for name in ('curve.csv', 'eval.csv'):
            open(out / name, 'w').write('step,return\n100,1.0\n')
    if case.endswith('checkpoint') or case == 'checkpoint without logs':
        te.save(str(out / 'checkpoint.npz'), dict(step=np.array(60)), te.Settings(steps=130, seed_steps=40))
        if case != 'checkpoint without logs':
            damage_npz(out / 'checkpoint.npz', case.split()[0])
    if case.endswith('checkpoint') or case.startswith(('resume over', 'checkpoint without')):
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


def test_a_full_disk_while_an_expert_is_written_leaves_no_partial_file_and_a_whole_one_is_synced(tmp_path, monkeypatch):
    from tools import train_expert

    def full(f, **arrays):
        f.write(b'part of it')
        raise OSError(28, 'No space left on device')

    monkeypatch.setattr(np, 'savez', full)
    with pytest.raises(OSError):
        train_expert.save(os.path.join(tmp_path, 'expert.npz'), dict(w=np.zeros(3)), train_expert.Settings())
    assert os.listdir(tmp_path) == []
    monkeypatch.undo()
    synced = []
    monkeypatch.setattr(os, 'fsync', lambda fd: synced.append(fd))
    train_expert.save(os.path.join(tmp_path, 'expert.npz'), dict(w=np.zeros(3)), train_expert.Settings())
    assert len(synced) == 1 and os.listdir(tmp_path) == ['expert.npz']  # on disk before the rename, as checkpoints
