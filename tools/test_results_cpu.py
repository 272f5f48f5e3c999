"""Tests of tools/results_cpu.py."""

import csv
import json
import os
import subprocess
import sys

from conftest import HERE, make_dataset, slow
from tools import report


@slow
def test_results_script_trains_both_on_where_both_fail_and_writes_the_row(tmp_path):
    """tools/results_cpu.sh at a tiny scale: both agents below 10% at the check go on to --longer with
    ota.py --resume --steps, are diagnosed on their last checkpoint, and ship into --docs with the report's row;
    a second call finds every step done and writes the same files."""
    data, runs, docs = (str(tmp_path / name) for name in ('data', 'runs', 'docs'))
    make_dataset('pointmaze-giant-navigate', '--episodes', '2', '--max_episode_steps', '101', '--dataset_dir', data)
    os.makedirs(docs)
    open(os.path.join(docs, 'results-cpu.md'), 'w').write(f'# Results\n{report.BEGIN}\n{report.END}\n')
    command = [
        'bash',
        os.path.join(HERE, 'tools', 'results_cpu.sh'),
        '--tasks',
        'pointmaze-giant-navigate',
        '--data',
        data,
        '--runs',
        runs,
        '--docs',
        docs,
        '--checked_at',
        '100',
        '--longer',
        '300',
        '--',
        '--steps',
        '200',
        '--eval_every',
        '100',
        '--log_every',
        '100',
        '--eval_episodes',
        '1',
        '--batch_size',
        '16',
        '--hidden',
        '16',
        '--max_episode_steps',
        '20',
    ]
    env = dict(os.environ, PYTHON=sys.executable)
    first = subprocess.run(command, capture_output=True, text=True, env=env, timeout=900)
    assert first.returncode == 0, (first.stdout + first.stderr)[-3000:]
    assert 'dataset: ' in first.stdout and 'on to 300' in first.stdout, first.stdout
    shipped = os.path.join(docs, 'results-cpu', 'runs', 'pointmaze-giant-navigate')
    assert sorted(os.listdir(shipped)) == ['hiql_n1_cpu_seed0', 'ota_n5_cpu_seed0']
    for name in os.listdir(shipped):
        run = os.path.join(runs, 'pointmaze-giant-navigate', name)
        summary = json.load(open(os.path.join(run, 'summary.json')))
        assert summary['status'] == 'finished' and summary['steps'] == 300
        assert json.load(open(os.path.join(run, 'config.json')))['steps'] == 300
        assert [int(r['step']) for r in csv.DictReader(open(os.path.join(run, 'eval.csv')))] == [100, 200, 300]
        assert json.load(open(os.path.join(run, 'diagnostics.json')))['checkpoint_step'] == 300
        files = sorted(os.listdir(os.path.join(shipped, name)))
        longest = max(
            json.load(open(os.path.join(run, 'diagnostics.json')))['trajectories'], key=lambda r: r['length']
        )['trajectory']
        assert files == sorted(
            [
                'config.json',
                'diagnostics.json',
                'eval.csv',
                'summary.json',
                'train.csv',
                f'diagnose_{longest}.png',
                f'value_map_{longest}.png',
            ]
        ), files
        assert open(os.path.join(shipped, name, 'eval.csv')).read() == open(os.path.join(run, 'eval.csv')).read()
    text = open(os.path.join(docs, 'results-cpu.md')).read()
    row = next(line for line in text.splitlines() if line.startswith('| pointmaze-giant-navigate | cpu ('))
    assert 'steps 300' in row and '| – | 0 ± 0 | 0 ± 0 | – | 0 ± 0 | 0 ± 0 | both at 0 at 300 (+0.0 ± 0.0) |' in row, (
        row
    )
    assert os.path.exists(os.path.join(docs, 'results-cpu', 'curves_pointmaze-giant-navigate.png'))
    again = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    assert again.returncode == 0 and 'are finished' in again.stdout and 'start ' not in again.stdout, again.stdout
    assert (
        'on to 300' in again.stdout
        and 'is finished (step 300'
        in open(os.path.join(runs, 'pointmaze-giant-navigate', 'ota_n5_cpu_seed0.log')).read()
    )  # ota.py: nothing to do
    assert open(os.path.join(docs, 'results-cpu.md')).read() == text
    refused = subprocess.run(
        command[:2] + ['--tasks', 'antmaze-huge-navigate'], capture_output=True, text=True, timeout=60
    )
    assert refused.returncode == 2 and refused.stderr.startswith('results_cpu.sh: error: --tasks: antmaze-huge')
    refused = subprocess.run(command[:2] + ['--longer', '-5'], capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and '--longer -5: give a whole number' in refused.stderr
