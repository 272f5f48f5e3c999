"""Tests of tools/video.py."""

import os

import pytest

import ota
from conftest import run_tool, slow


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
    ota.write_json(str(tmp_path / 'run' / 'config.json'), dict(task='pointmaze-medium-navigate', agent='ota'))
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
