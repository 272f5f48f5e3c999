"""Tests of tools/video.py."""

import os
import re

import pytest

import ota
from conftest import make_cfg, run_tool, slow


def test_video_stops_on_ctrl_c_in_one_line(tmp_path, capsys, monkeypatch):
    from tools import video

    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(video, 'record', interrupted)
    with pytest.raises(SystemExit) as stop:
        video.main([str(tmp_path)])
    assert stop.value.code == 130
    assert capsys.readouterr().err == 'video.py: interrupted (SIGINT); the GIFs written so far are kept\n'


def test_video_refuses_a_goal_that_the_task_does_not_have(tmp_path, capsys):
    from tools import video

    os.makedirs(tmp_path / 'run')
    ota.write_json(str(tmp_path / 'run' / 'config.json'), ota.dataclasses.asdict(make_cfg()))
    for goal in (9, 0):
        with pytest.raises(SystemExit) as stop:
            video.main([str(tmp_path / 'run'), '--goals', f'1,{goal}'])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and err.count('\n') == 1, err
        assert f'pointmaze-medium-navigate has no goal {goal}; its evaluation goals are 1 to 5' in err, err
    assert os.listdir(tmp_path / 'run') == ['config.json']


@slow
def test_video_writes_one_gif_per_goal_of_a_run(tiny_runs, tmp_path):
    import imageio

    out = os.path.join(tmp_path, 'run')
    tiny_runs('ota', out)
    video = run_tool('video.py', out, '--goals', '1,2', '--size', '64', '--max_episode_steps', '60', '--frames', '10')
    assert video.returncode == 0 and 'task1: rolling out one episode ...\n' in video.stdout, video.stderr[-3000:]
    gifs = sorted(name for name in os.listdir(out) if name.endswith('.gif'))
    assert gifs == ['video_300_task1.gif', 'video_300_task2.gif']
    frames = imageio.mimread(os.path.join(out, gifs[0]))
    assert '10 frames of 64x64' in video.stdout and 1 <= len(frames) <= 10 and frames[0].shape == (64, 64, 3)


def test_video_help_shows_its_defaults_and_names_a_bad_goal_list():
    shown = run_tool('video.py', '--help').stdout
    assert '(default: 128)' in shown and '(default: 24)' in shown and '(default: all)' in shown, shown
    refused = run_tool('video.py', 'no_run', '--goals', '1,a')
    assert refused.returncode == 2 and "malformed --goals '1,a'" in refused.stderr, refused.stderr


@slow
def test_video_says_what_it_does_from_its_start_and_how_far_a_pixel_episode_is(tmp_path, monkeypatch, capsys):
    """On pixels (an untrained run: no dataset is read), a line before the environment is made and one before the
    checkpoint is loaded, then the episode's progress (its steps of the time limit, their speed and the time to the
    limit) at every PROGRESS_SECONDS, here 0: at each step."""
    from tools import video

    out = str(tmp_path / 'run')
    os.makedirs(out)
    cfg = ota.settings(dict(task='visual-cube-double-noisy', hidden=(16,), out=out), ota.load_hparams())[0]
    ota.write_json(os.path.join(out, 'config.json'), dict(ota.dataclasses.asdict(cfg), code=ota.code_version()))
    ota.save_checkpoint(os.path.join(out, 'checkpoint.npz'), (ota.init_state(cfg, (64, 64, 3), 5),), cfg)
    made = []
    pool = ota.EnvPool

    def env_pool(*args, **kwargs):
        made.append(capsys.readouterr().out)  # what was said before the environment was made
        return pool(*args, **kwargs)

    monkeypatch.setattr(ota, 'EnvPool', env_pool)
    monkeypatch.setattr(video, 'PROGRESS_SECONDS', 0)
    video.main([out, '--goals', '1', '--max_episode_steps', '3'])
    assert made == [f'{out}: making the visual-cube-double-noisy environment ...\n'], made
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f'{out}: loading checkpoint.npz ...', lines
    steps = [line for line in lines if line.startswith('task1_single_pnp: step ')]
    assert [line.split(',')[0] for line in steps] == [f'task1_single_pnp: step {i} of at most 3' for i in (1, 2, 3)]
    assert all(re.search(r', \d+\.\d\d steps/s, about \d+ min to its time limit$', line) for line in steps), steps
    assert lines[-1].startswith('task1_single_pnp: 3 steps, '), lines
