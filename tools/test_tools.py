"""Tests of what every tool in tools/ shares: seeds, numeric flags and their refusals."""

import os

import pytest

import ota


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
        ota.settings(
            ota.parse_args(['--seed', seed, '--out', os.path.join(tmp_path, 'run')]),
            ota.load_hparams(),
            recorded=ota.read_recorded,
        )
    with pytest.raises(ota.UserError, match=f'expected distinct whole numbers from 0 to {2**32 - 1}'):
        ota.parse_args(['--seeds', f'2,{seed}' if ',' not in seed else '1,1'])
    assert not os.listdir(tmp_path)
    assert ota.parse_seeds(f'0,{2**32 - 1}') == (0, 2**32 - 1)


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
