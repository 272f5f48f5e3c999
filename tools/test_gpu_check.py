"""Tests of tools/gpu_check.py."""

import json
import os
import shlex

import numpy as np
import pytest

from conftest import run_tool, slow

pytestmark = pytest.mark.filterwarnings('ignore:.*precision lowered by casting to float32')  # gymnasium's, on pixels


STUB_HIQL = """
import os
import re
from typing import NamedTuple
import jax
import jax.numpy as jnp


def get_config():
    return dict(batch_size=1)


class HIQLAgent(NamedTuple):      # a stand-in for OGBench's agent: its interface, one jitted update
    w: jax.Array

    @staticmethod
    def create(seed, observations, actions, config):
        return HIQLAgent(jnp.zeros(actions.shape[-1]))

    @jax.jit
    def update(self, batch):
        return HIQLAgent(self.w + batch['actions'].mean(0)), {}
"""
STUB_DATASETS = """
import os
import re
import numpy as np


class Dataset(dict):
    @classmethod
    def create(cls, **arrays):
        with open(os.environ['STUB_ROWS'], 'a') as f:
            f.write(f"{len(arrays['observations'])} {arrays['observations'].dtype}\\n")
        return cls(arrays)


class HGCDataset:
    def __init__(self, dataset, config):
        self.dataset = dataset

    def sample(self, n):
        rows = np.random.randint(len(self.dataset['observations']), size=n)
        return {k: self.dataset[k][rows] for k in ('observations', 'actions')}
"""


@slow
def test_gpu_check_runs_every_part_at_tiny_sizes_and_its_bundle_commands(pointmaze_dir, tmp_path, monkeypatch):

    from tools import gpu_check

    impls, bundle = os.path.join(tmp_path, 'impls'), os.path.join(tmp_path, 'bundle')
    for path, text in (
        ('agents/hiql.py', STUB_HIQL),
        ('utils/datasets.py', STUB_DATASETS),
        ('agents/__init__.py', ''),
        ('utils/__init__.py', ''),
    ):
        os.makedirs(os.path.dirname(os.path.join(impls, path)), exist_ok=True)
        open(os.path.join(impls, path), 'w').write(text)
    wheels = sorted(
        f'{w.split("==")[0].replace("-", "_").lower()}-{w.split("==")[1]}-py3-none-any.whl' for w in gpu_check.WHEELS
    )
    os.makedirs(os.path.join(bundle, 'whl'))
    for name in wheels:  # already in the bundle: prepare downloads none of them
        open(os.path.join(bundle, 'whl', name), 'w').write('')
    monkeypatch.setenv('PIP_NO_INDEX', '1')  # and a download would fail here, not reach the network
    result = run_tool(
        'gpu_check.py',
        'prepare',
        '--bundle',
        bundle,
        '--dataset_dir',
        pointmaze_dir,
        '--ogbench',
        impls,
        '--visual_episodes',
        '2',
        '--visual_steps',
        '8',
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert sorted(os.listdir(os.path.join(bundle, 'whl'))) == wheels
    assert sorted(os.listdir(os.path.join(bundle, 'data'))) == [
        'pointmaze-medium-navigate-v0.npz',
        'visual-cube-double-play-v0-val.npz',
        'visual-cube-double-play-v0.made.json',
        'visual-cube-double-play-v0.npz',
    ]  # make_dataset's, with its record of what made them
    frames = np.load(os.path.join(bundle, 'data', 'visual-cube-double-play-v0.npz'))['observations']
    assert frames.shape == (16, 64, 64, 3) and frames.dtype == np.uint8
    assert open(os.path.join(bundle, 'impls', 'agents', 'hiql.py')).read() == STUB_HIQL
    lines = result.stdout.strip().splitlines()
    commands = gpu_check.node_commands(bundle, with_ogbench=True)
    assert len(commands) == 2 and lines[-2:] == commands, result.stdout  # the two commands, exactly, at the end
    assert any(line.startswith(f'{bundle}/: ') and 'MiB of wheels' in line for line in lines), result.stdout
    install, check = map(shlex.split, commands)
    assert install[:4] == ['python3', '-m', 'pip', 'install'] and '--no-index' in install and '--no-deps' in install
    assert install[install.index('--target') + 1] == '/tmp/site' and install[-1] == f'{bundle}/whl/*.whl'
    assert (
        check[:4] == ['PYTHONPATH=/tmp/site', 'XLA_PYTHON_CLIENT_PREALLOCATE=false', 'python3', 'tools/gpu_check.py']
        and check[4] == 'check'
    )
    options = dict(zip(check[5::2], check[6::2]))
    assert options == {'--data': f'{bundle}/data', '--ogbench': f'{bundle}/impls', '--out': 'gpu_check_out'}
    assert gpu_check.node_commands()[1].endswith('--data .gpu/data --out gpu_check_out')
    assert gpu_check.node_commands()[0].endswith(' .gpu/whl/*.whl')

    # the check, on the bundle's data and impls/ as the second command names them, at tiny sizes
    monkeypatch.setenv('STUB_ROWS', os.path.join(tmp_path, 'rows.txt'))
    out = os.path.join(tmp_path, 'out')
    result = run_tool(
        'gpu_check.py',
        'check',
        '--tiny',
        '--data',
        options['--data'],
        '--out',
        out,
        '--budget',
        '900',  # an upper bound: at --tiny sizes each part takes what it needs, and a busy machine needs more
        '--ogbench',
        options['--ogbench'],
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    figures = json.load(open(os.path.join(out, 'gpu_check.json')))
    seeds = 'ota.py --agent ota --seeds 0,...,1'
    assert list(figures['states']) == ['ota.py --agent hiql', "OGBench's HIQL", 'ota.py --agent ota', seeds]
    host = 'ota.py --agent ota --dataset_on host'
    assert list(figures['pixels']) == ['ota.py --agent ota', host, 'ota.py --agent hiql', "OGBench's HIQL"]
    for part in ('states', 'pixels'):
        for label, r in figures[part].items():
            assert 'error' not in r and r['steps_per_s'] > 0 and r['compile_s'] > 0, (label, r)
    assert figures['pixels']['ota.py --agent ota']['rows'] == 192  # 16 rendered frames, tiled 12 times
    assert figures['pixels'][host]['rows'] == 192 and figures['pixels'][host]['host_chunk_updates'] >= 1
    assert open(os.path.join(tmp_path, 'rows.txt')).read().split('\n')[1] == '192 uint8'  # OGBench's, tiled too
    evaluation = figures['evaluation']
    assert evaluation['episodes'] == 4 and 4 <= evaluation['env_steps'] <= 4 * 20, evaluation
    learning = figures['learning']
    assert learning['exit_code'] == 0 and learning['success'] is not None, learning
    assert [row['step'] for row in learning['train']][-1] == 20
    ratios = {r['ratio']: r['value'] for r in figures['ratios']}
    assert set(ratios) == {
        f"ours ({agent}) / OGBench's HIQL, {data}"
        for agent in ('--agent hiql', 'OTA')
        for data in ('states', 'visual-cube')
    } | {f'{seeds} aggregate / one seed', 'pixels, OTA: --dataset_on host / device'}
    assert ratios["ours (OTA) / OGBench's HIQL, states"] == pytest.approx(
        figures['states']['ota.py --agent ota']['steps_per_s'] / figures['states']["OGBench's HIQL"]['steps_per_s']
    )
    assert ratios['pixels, OTA: --dataset_on host / device'] == pytest.approx(
        figures['pixels'][host]['steps_per_s'] / figures['pixels']['ota.py --agent ota']['steps_per_s']
    )
    report = open(os.path.join(out, 'gpu_check.md')).read()
    assert f'| {host} |' in report and '| pixels, OTA: --dataset_on host / device |' in report
    assert f'| {seeds} |' in report and '## Learning check' in report and 'exit 0' in report
