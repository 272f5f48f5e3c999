"""Tests of tools/quick_check.py."""

import os

import numpy as np
import ogbench
import pytest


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
