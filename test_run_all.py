"""Tests of run_all.sh: concurrent runs that skip what is finished, one folder shared by two, the --slurm job array
(its script, and a real one-node Slurm that requeues and times out a run), and the sweep's commands."""

import contextlib
import csv
import glob
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest

import ota
from conftest import HERE, make_cfg, rows, run_tool, slow, write_run


@slow
def test_run_all_runs_concurrently_skips_finished_and_report_counts(pointmaze_dir, tmp_path):
    out = os.path.join(tmp_path, 'runs')
    command = [
        'bash',
        os.path.join(HERE, 'run_all.sh'),
        '--tasks',
        'pointmaze-medium-*',
        '--seeds',
        '0,1',
        '--jobs',
        '2',
        '--out',
        out,
        '--',
        '--dataset_dir',
        pointmaze_dir,
        '--steps',
        '20',
        '--batch_size',
        '16',
        '--hidden',
        '16',
        '--log_every',
        '10',
        '--eval_episodes',
        '1',
        '--max_episode_steps',
        '5',
    ]
    env = dict(os.environ, PYTHON=sys.executable)
    usage = subprocess.run(command[:2] + ['--help'], capture_output=True, text=True, env=env)
    assert usage.returncode == 0 and usage.stdout.startswith('usage: run_all.sh') and not usage.stderr
    assert '--slurm DIR writes DIR/commands.txt' in usage.stdout  # the header's explanations, as text
    assert not [line for line in usage.stdout.splitlines() if line.startswith('#')]
    dry = subprocess.run(command[:2] + ['--dry-run'] + command[2:], capture_output=True, text=True, env=env)
    assert dry.returncode == 0 and len(dry.stdout.splitlines()) == 4  # medium-navigate and -stitch, 2 seeds
    assert sorted(line.split(' --seed ')[1].split()[0] for line in dry.stdout.splitlines()) == ['0', '0', '1', '1']
    spaced = subprocess.run(
        command[:2] + ['--dry-run'] + command[2:5] + ['0 1'] + command[6:], capture_output=True, text=True, env=env
    )
    assert spaced.stdout == dry.stdout  # '0 1' as 0,1
    for bad, message in (
        (['--seeds', '0,x'], '--seeds: x is not a seed'),
        (['--jobs', '0'], '--jobs 0: give'),
        (['--agent', 'both2'], '--agent both2: choose'),
        (['--seeds'], '--seeds needs a value'),
        (['--out', ''], "--out '': give a value"),
    ):
        refused = subprocess.run(command[:2] + bad, capture_output=True, text=True, env=env)
        assert refused.returncode == 2 and refused.stderr.startswith(f'run_all.sh: error: {message}'), refused.stderr
        assert len(refused.stderr.splitlines()) == 2 and refused.stderr.splitlines()[1].startswith('usage: ')
    command[3] = 'pointmaze-medium-navigate'
    first = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    assert first.returncode == 0, first.stdout + first.stderr

    def starts(result):
        return sum(line.startswith('start ') for line in result.stdout.splitlines())

    assert starts(first) == 2 and 'done: 2 started, 0 failed' in first.stdout
    assert not first.stderr, first.stderr  # no shell noise on a fresh folder (wc of a log not yet there)
    for seed in (0, 1):
        assert os.path.exists(os.path.join(out, 'pointmaze-medium-navigate', f'ota_n5_seed{seed}', 'summary.json'))
        assert os.path.exists(os.path.join(out, 'pointmaze-medium-navigate', f'ota_n5_seed{seed}.log'))
    os.remove(os.path.join(out, 'pointmaze-medium-navigate', 'ota_n5_seed1', 'summary.json'))  # now unfinished
    table = run_tool('report.py', out, '--no_plots').stdout
    row = next(line for line in table.splitlines() if line.startswith('| pointmaze-medium-navigate | ota'))
    assert "(not the paper's settings) | 2 | 0.0 ± 0.0 (1), 1 unfinished |" in row, row  # no setting named twice
    assert row.endswith('| not comparable | not comparable |'), row
    assert '| missing |' not in table and f'{len(ota.load_hparams()) - 1} more tasks of hparams.json' in table
    listed = run_tool('report.py', out, '--no_plots', '--tasks', '*').stdout
    assert '| pointmaze-large-navigate | missing | 0 | | 85 | 58 |' in listed
    again = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    assert 'skip' in again.stdout and starts(again) == 1 and 'resume' in again.stdout
    longer = subprocess.run(command + ['--steps', '30'], capture_output=True, text=True, env=env, timeout=600)
    assert longer.returncode == 0 and starts(longer) == 2 and 'skip' not in longer.stdout, longer.stdout
    assert [
        json.load(open(os.path.join(out, 'pointmaze-medium-navigate', f'ota_n5_seed{seed}', 'summary.json')))['steps']
        for seed in (0, 1)
    ] == [30, 30]  # the finished runs trained on
    grouped = subprocess.run(
        command[:2] + ['--vmap', '--agent', 'hiql'] + command[2:], capture_output=True, text=True, env=env, timeout=600
    )  # both seeds in one process
    assert grouped.returncode == 0 and starts(grouped) == 1, grouped.stdout + grouped.stderr
    for seed in (0, 1):
        summary = json.load(open(os.path.join(out, 'pointmaze-medium-navigate', f'hiql_n1_seed{seed}', 'summary.json')))
        assert summary['status'] == 'finished' and summary['seeds_in_process'] == 2


def fake_slurm(tmp_path, sinfo):
    """A PATH whose sinfo prints `sinfo` (and whose scontrol finds no cluster), for run_all.sh without a Slurm."""
    fake = os.path.join(tmp_path, 'bin')
    os.makedirs(fake, exist_ok=True)
    for name, text in (('sinfo', sinfo), ('scontrol', '')):
        with open(os.path.join(fake, name), 'w') as f:
            f.write(f'#!/bin/sh\nprintf "{text}"\n' + ('exit 1\n' if name == 'scontrol' else ''))
        os.chmod(os.path.join(fake, name), 0o755)
    return fake + os.pathsep + os.environ['PATH']


def placeholder_datasets(folder, tasks):
    """Empty files under the dataset names of tasks: run_all.sh --slurm checks that they are there, not their bytes."""
    os.makedirs(folder, exist_ok=True)
    for task in tasks:
        for split in ('', '-val'):
            open(os.path.join(folder, f'{task}-v0{split}.npz'), 'w').close()
    return folder


def test_run_all_slurm_writes_the_array_its_options_and_refuses_bad_input(tmp_path):
    """run_all.sh --slurm without a Slurm: commands.txt has every run (finished or not), array.sbatch one task per
    line; --sbatch options are passed through and replace the defaults they name; --setup comes before the command;
    --gres=gpu:1 is the default only where sinfo lists GPUs; --cpus-per-task is sized by the partition's nodes;
    --vmap gives one line per task and agent; a folder of other commands is replaced only with --force; a path with
    spaces stays one path."""
    sinfo = 'gpu:a100:4(S:0-1)\\ngpu* 2\\ngpu 6\\nbig 64\\n'  # %G, then '%P %c' per node: at most 6 in gpu
    env = dict(os.environ, PYTHON=sys.executable, PATH=fake_slurm(tmp_path, sinfo))
    out = os.path.join(tmp_path, 'runs')
    finished = os.path.join(out, 'pointmaze-medium-navigate', 'ota_n5_seed1')
    write_run(finished, make_cfg(task='pointmaze-medium-navigate', seed=1), 0.5)
    data = placeholder_datasets(
        os.path.join(tmp_path, 'da ta'), ['pointmaze-medium-navigate', 'pointmaze-medium-stitch']
    )
    base = ['bash', os.path.join(HERE, 'run_all.sh'), '--tasks', 'pointmaze-medium-*', '--seeds', '0,1', '--out', out]

    def run_all(*args, after=()):
        command = base + list(args) + ['--', '--dataset_dir', data, *after]
        return subprocess.run(command, capture_output=True, text=True, env=env, timeout=120)

    array = os.path.join(tmp_path, 'the array')
    setup = 'source /opt/venv/bin/activate && module load cuda'
    written = run_all('--slurm', array, '--setup', setup, '--sbatch', '--partition=gpu --time=2-00:00:00')
    assert written.returncode == 0, written.stderr
    assert shlex.split(written.stdout.splitlines()[-1]) == ['submit', 'it:', 'sbatch', f'{array}/array.sbatch']
    assert '(--cpus-per-task=6, --gres=gpu:1: the cluster has GPUs (sinfo -o %G))' in written.stdout
    lines = open(os.path.join(array, 'commands.txt')).read().splitlines()
    assert len(lines) == 4 and f'--out {finished} --resume' in lines[1]  # the finished run keeps its line
    assert all(line.startswith(f'{sys.executable} ota.py --task pointmaze-medium-') for line in lines)
    script = open(os.path.join(array, 'array.sbatch')).read()
    options = [line.split(' ', 1)[1] for line in script.splitlines() if line.startswith('#SBATCH ')]
    assert options == [
        '--array=1-4',
        '--job-name=ota',
        '--cpus-per-task=6',
        '--gres=gpu:1',
        '--signal=B:USR1@120',
        '--requeue',
        f'--output="{array}/slurm/%A_%a.out"',
        '--open-mode=append',
        '--partition=gpu',
        '--time=2-00:00:00',
    ]
    assert script.index(setup + '\n') < script.index('"${command[@]}" >> "$log" 2>&1 &')
    assert os.path.isdir(os.path.join(array, 'slurm'))  # Slurm makes no folder for --output
    assert not glob.glob(os.path.join(array, '*.tmp'))
    other = run_all('--slurm', array, '--sbatch', '-c 2 --gpus=2 -o /tmp/o_%a.out --no-requeue', after=['--steps', '9'])
    assert other.returncode == 2 and not other.stdout, other.stdout
    assert other.stderr.startswith(f'run_all.sh: error: --slurm {array} holds an array of other commands')
    assert '--force' in other.stderr and len(other.stderr.splitlines()) == 1
    assert open(os.path.join(array, 'commands.txt')).read().splitlines() == lines  # kept
    assert open(os.path.join(array, 'array.sbatch')).read() == script
    mine = run_all(
        '--slurm', array, '--force', '--sbatch', '-c 2 --gpus=2 -o /tmp/o_%a.out --no-requeue', after=['--steps', '9']
    )
    assert mine.returncode == 0 and 'GPUs as --sbatch asks' in mine.stdout, mine.stderr
    assert mine.stdout.startswith(f'replaced {array}/commands.txt: tasks already submitted from it will read the new')
    options = [
        line.split(' ', 1)[1] for line in open(os.path.join(array, 'array.sbatch')) if line.startswith('#SBATCH')
    ]
    assert options == [
        '--array=1-4\n',
        '--job-name=ota\n',
        '--signal=B:USR1@120\n',
        '-c\n',
        '2\n',
        '--gpus=2\n',
        '-o\n',
        '/tmp/o_%a.out\n',
        '--no-requeue\n',
    ]
    again = run_all('--slurm', array, '--sbatch', '-c 2 --gpus=2 -o /tmp/o_%a.out --no-requeue', after=['--steps', '9'])
    assert again.returncode == 0 and 'replaced' not in again.stdout  # the same commands: no --force needed
    grouped = run_all('--slurm', array, '--force', '--vmap', '--agent', 'hiql', after=['--eval_workers', '2'])
    assert grouped.returncode == 0, grouped.stderr
    lines = open(os.path.join(array, 'commands.txt')).read().splitlines()
    words = [shlex.split(line) for line in lines]
    assert [w[w.index('--seeds') + 1] for w in words] == ['0,1', '0,1'] and len(lines) == 2, lines
    assert all(w[w.index('--out') + 1].endswith('/hiql_n1_seed{seed}') for w in words), lines
    assert all(w[w.index('--dataset_dir') + 1] == data for w in words), lines  # the space kept
    assert '#SBATCH --cpus-per-task=2\n' in open(os.path.join(array, 'array.sbatch')).read()
    sized = run_all('--slurm', os.path.join(tmp_path, 'sized'), '--sbatch', '-p big')
    assert '(--cpus-per-task=8, ' in sized.stdout, sized.stdout + sized.stderr  # 64 offered: at most 8
    small = run_all('--slurm', os.path.join(tmp_path, 'small'))
    assert '(--cpus-per-task=2, ' in small.stdout, small.stdout + small.stderr  # the default partition, gpu*: 2
    for args, after, message in (
        (['--sbatch', '-c 8'], [], '8 CPUs per task asked, but the nodes of the default partition offer at most 2'),
        (['--sbatch', '-pgpu'], ['--eval_workers', '7'], '7 CPUs per task asked, but the nodes of partition gpu offer'),
    ):
        refused = run_all('--slurm', os.path.join(tmp_path, 'refused'), *args, after=after)
        assert refused.returncode == 2 and refused.stderr.startswith(f'run_all.sh: error: {message}'), refused.stderr
        assert len(refused.stderr.splitlines()) == 1 and not os.path.exists(
            os.path.join(tmp_path, 'refused', 'commands.txt')
        )
    open(os.path.join(tmp_path, 'a_file'), 'w').close()
    for args, message in (
        (['--slurm', array, '--dry-run'], '--slurm writes the commands into DIR/commands.txt; leave out --dry-run'),
        (['--slurm', os.path.join(tmp_path, 'a_file')], f'--slurm {tmp_path}/a_file is a file; give a folder'),
        (['--slurm', array, '--jobs', '2'], '--jobs is for runs on this machine'),
        (['--submit'], '--submit goes with --slurm DIR'),
        (['--force'], '--force goes with --slurm DIR'),
        (['--sbatch', '-p gpu'], '--sbatch goes with --slurm DIR'),
        (['--setup', 'true'], '--setup goes with --slurm DIR'),
        (['--slurm'], '--slurm needs a value'),
        (['--slurm', ''], "--slurm '': give a value (is a variable unset?)"),
        (['--slurm', array, '--sbatch', '--time'], '--sbatch: --time needs a value'),
        (['--slurm', array, '--sbatch', '-p'], '--sbatch: -p needs a value'),
        (['--slurm', array, '--sbatch', 'partition=gpu'], "--sbatch: 'partition=gpu' is not an sbatch option"),
        (['--slurm', array, '--requeues', 'x'], '--requeues x: give a whole number'),
    ):
        refused = subprocess.run(base + args, capture_output=True, text=True, env=env, timeout=120)
        assert refused.returncode == 2 and refused.stderr.startswith(f'run_all.sh: error: {message}'), refused.stderr
        assert len(refused.stderr.splitlines()) == 2  # the line, then the usage


def test_run_all_slurm_fetches_missing_datasets_once_or_refuses_in_one_line_writing_nothing(tmp_path):
    """A task's dataset missing from --dataset_dir: run_all.sh --slurm downloads it here, before any array task could
    (ota.py --download), and where that fails (no internet: a proxy that refuses), one line names the missing files and
    the commands that fetch or make them, and nothing is written."""
    env = dict(os.environ, PYTHON=sys.executable, PATH=fake_slurm(tmp_path, ''), https_proxy='http://127.0.0.1:9')
    env['http_proxy'] = env['https_proxy']
    data = placeholder_datasets(os.path.join(tmp_path, 'data'), ['pointmaze-medium-navigate'])
    array = os.path.join(tmp_path, 'array')
    command = ['bash', os.path.join(HERE, 'run_all.sh'), '--tasks', 'pointmaze-medium-*', '--seeds', '0']
    command += ['--slurm', array, '--', '--dataset_dir', data]
    refused = subprocess.run(command, capture_output=True, text=True, env=env, timeout=120)
    assert refused.returncode == 2, refused.stdout + refused.stderr
    (line,) = refused.stderr.splitlines()
    assert line.startswith(f'run_all.sh: error: 2 dataset files are not in {data} and could not be downloaded'), line
    assert 'pointmaze-medium-stitch-v0.npz, pointmaze-medium-stitch-v0-val.npz; ' in line, line
    assert f'python ota.py --task pointmaze-medium-stitch --download --dataset_dir {data}' in line
    assert f'python tools/make_dataset.py pointmaze-medium-stitch --dataset_dir {data}' in line
    assert 'navigate' not in line and line.endswith('no array was written')
    assert not os.path.exists(array) and not glob.glob(os.path.join(data, '*.tmp'))  # not even the folder


@contextlib.contextmanager
def small_disk(folder, kib):
    """A tmpfs of `kib` KiB mounted at folder (a disk that fills, or is made read-only), or a skip without root."""
    os.makedirs(folder)
    mounted = subprocess.run(['mount', '-t', 'tmpfs', '-o', f'size={kib}k', 'tmpfs', folder], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip('a small disk takes mount (root): ' + mounted.stderr.decode().strip())
    try:
        yield folder
    finally:
        subprocess.run(['umount', '-l', folder], check=True)


def test_run_all_slurm_keeps_the_old_files_whole_on_a_full_or_read_only_disk_and_submits_nothing(tmp_path):
    """run_all.sh --slurm writes both files whole or neither: a full disk, then a read-only one, each refuse in one
    line and leave the array written before as it was; --submit then submits nothing (sbatch is a fake that says
    so)."""
    env = dict(os.environ, PYTHON=sys.executable, PATH=fake_slurm(tmp_path, ''))
    with open(os.path.join(tmp_path, 'bin', 'sbatch'), 'w') as f:
        f.write('#!/bin/sh\necho submitted "$@"\n')
    os.chmod(os.path.join(tmp_path, 'bin', 'sbatch'), 0o755)
    data = placeholder_datasets(os.path.join(tmp_path, 'data'), ota.load_hparams())
    with small_disk(os.path.join(tmp_path, 'disk'), 64) as disk:
        array = os.path.join(disk, 'array')
        command = ['bash', os.path.join(HERE, 'run_all.sh'), '--tasks', 'pointmaze-*', '--slurm', array]
        first = subprocess.run(
            command + ['--seeds', '0', '--', '--dataset_dir', data], capture_output=True, text=True, env=env
        )
        assert first.returncode == 0, first.stderr
        before = {name: open(os.path.join(array, name)).read() for name in ('commands.txt', 'array.sbatch')}
        with open(os.path.join(disk, 'filler'), 'wb') as f:  # the disk is full up to a few bytes
            with contextlib.suppress(OSError):
                f.write(b'x' * 64 * 1024)
        bigger = command + ['--seeds', '0,1,2,3,4,5,6,7', '--agent', 'both', '--force', '--submit', '--']
        bigger += ['--dataset_dir', data]
        for case in ('full', 'read-only'):
            if case == 'read-only':
                os.remove(os.path.join(disk, 'filler'))
                subprocess.run(['mount', '-o', 'remount,ro', disk], check=True)
            refused = subprocess.run(bigger, capture_output=True, text=True, env=env)
            assert refused.returncode == 2 and 'submitted' not in refused.stdout, (case, refused.stdout)
            (line,) = refused.stderr.splitlines()
            assert line.startswith(f'run_all.sh: error: --slurm {array}: cannot write {array}/'), (case, line)
            assert line.endswith('the files there are as they were'), line
            assert {name: open(os.path.join(array, name)).read() for name in before} == before, case
            assert not glob.glob(os.path.join(array, '*.tmp')), case


class SlurmCluster:
    """A one-node Slurm of Debian's slurm-wlm and munge, for the tests: munged, slurmctld and slurmd in the
    foreground as children of the test (their PIDs are the Popen objects'), on free ports of their own, with their
    key, sockets, logs and state in one temporary folder. `run` calls a client (sbatch, scontrol, squeue) with
    SLURM_CONF pointing at it. The node says it has 4 CPUs (config_overrides), so that four one-CPU tasks run at once
    whatever this machine has."""

    DAEMONS = ('munged', 'slurmctld', 'slurmd')

    def __init__(self, folder):
        self.folder = folder
        self.env = dict(os.environ, SLURM_CONF=os.path.join(folder, 'slurm.conf'))
        self.processes = []
        key = os.path.join(folder, 'munge.key')
        with open(os.open(key, os.O_WRONLY | os.O_CREAT, 0o600), 'wb') as f:
            f.write(os.urandom(1024))
        socket_path = os.path.join(folder, 'munge.socket')
        node = subprocess.run(['hostname', '-s'], capture_output=True, text=True, check=True).stdout.strip()
        controller_port, node_port = free_ports(2)
        for name in ('state', 'spool'):
            os.makedirs(os.path.join(folder, name))
        settings = dict(
            ClusterName='otatest',
            SlurmctldHost=node,
            SlurmctldPort=controller_port,
            SlurmdPort=node_port,
            SlurmUser='root',
            SlurmdUser='root',
            AuthType='auth/munge',
            AuthInfo=f'socket={socket_path}',
            StateSaveLocation=os.path.join(folder, 'state'),
            SlurmdSpoolDir=os.path.join(folder, 'spool'),
            SlurmctldPidFile=os.path.join(folder, 'slurmctld.pid'),
            SlurmdPidFile=os.path.join(folder, 'slurmd.pid'),
            SlurmctldLogFile=os.path.join(folder, 'slurmctld.log'),
            SlurmdLogFile=os.path.join(folder, 'slurmd.log'),
            ProctrackType='proctrack/linuxproc',
            TaskPlugin='task/none',
            SelectType='select/cons_tres',
            SelectTypeParameters='CR_CPU',
            SchedulerType='sched/builtin',
            JobAcctGatherType='jobacct_gather/none',
            AccountingStorageType='accounting_storage/none',
            MpiDefault='none',
            ReturnToService=2,
            SlurmdParameters='config_overrides',
        )
        lines = [f'{k}={v}' for k, v in settings.items()]
        lines.append(f'NodeName={node} CPUs=4 RealMemory=1000 State=UNKNOWN')
        lines.append('PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP')
        with open(self.env['SLURM_CONF'], 'w') as f:
            f.write('\n'.join(lines) + '\n')
        munge_flags = [f'--socket={socket_path}', f'--key-file={key}', f'--seed-file={folder}/munged.seed']
        munge_flags += [f'--pid-file={folder}/munged.pid', f'--log-file={folder}/munged.log']
        self.start(['munged', '-F', '-f', *munge_flags], socket_path)
        self.start(['slurmctld', '-D', '-i', '-f', self.env['SLURM_CONF']])
        self.start(['slurmd', '-D', '-f', self.env['SLURM_CONF']])
        self.until(lambda: self.run('sinfo', '-h', '-o', '%T').stdout.strip() == 'idle', 60, 'the node to be idle')

    def start(self, command, ready_path=None):
        log = open(os.path.join(self.folder, command[0] + '.out'), 'w')
        self.processes.append(subprocess.Popen(command, env=self.env, stdout=log, stderr=subprocess.STDOUT))
        if ready_path:
            self.until(lambda: os.path.exists(ready_path), 30, f'{command[0]} to listen')

    def run(self, *command, check=False):
        return subprocess.run(command, capture_output=True, text=True, env=self.env, timeout=60, check=check)

    def until(self, condition, seconds, what):
        deadline = time.monotonic() + seconds
        while not condition():
            for process in self.processes:
                assert process.poll() is None, f'{process.args[0]} ended: {self.logs()}'
            assert time.monotonic() < deadline, f'waited {seconds} s for {what}: {self.logs()}'
            time.sleep(0.5)

    def logs(self):
        tails = []
        for name in ('slurmctld.log', 'slurmd.log', 'munged.out'):
            path = os.path.join(self.folder, name)
            if os.path.exists(path):
                tails.append(f'{name}: ' + ''.join(open(path).readlines()[-5:]))
        return '\n'.join(tails)

    def jobs(self, job):
        """The array tasks of job still in the queue: {task id: state}, as squeue gives them."""
        listed = self.run('squeue', '-h', '-r', '-j', job, '-o', '%K %T').stdout.split()
        return dict(zip(listed[::2], listed[1::2]))

    def wait_gone(self, job, seconds=600):
        self.until(lambda: not self.jobs(job), seconds, f'job {job} to end')

    def stop(self):
        self.run('scancel', '--full', '-u', 'root')
        if any(process.poll() is None for process in self.processes):
            self.until(lambda: not self.run('squeue', '-h').stdout.strip(), 60, 'the queue to empty')
        for process in reversed(self.processes):
            process.terminate()
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def free_ports(count):
    """Ports that no process listens on now (the OS picks them)."""
    import socket

    sockets = [socket.socket() for _ in range(count)]
    for s in sockets:
        s.bind(('127.0.0.1', 0))
    ports = [s.getsockname()[1] for s in sockets]
    for s in sockets:
        s.close()
    return ports


@pytest.fixture(scope='module')
def slurm(tmp_path_factory):
    """A running one-node Slurm, or a skip that says in one line why there cannot be one here."""
    missing = [name for name in ('munged', 'slurmctld', 'slurmd', 'sbatch') if shutil.which(name) is None]
    if missing:
        pytest.skip(f'no Slurm here: {", ".join(missing)} not on PATH (apt-get install slurm-wlm munge)')
    if os.geteuid() != 0:
        pytest.skip('no Slurm here: starting munged, slurmctld and slurmd takes root')
    cluster = SlurmCluster(str(tmp_path_factory.mktemp('slurm')))
    yield cluster
    cluster.stop()


def submitted(result):
    """The job id that `sbatch` printed ('Submitted batch job 12')."""
    assert result.returncode == 0, result.stdout + result.stderr
    return re.search(r'Submitted batch job (\d+)', result.stdout).group(1)


def uninterrupted(commands, into):
    """Each line of a commands.txt run outside Slurm, in one process each, its --out moved under `into`."""
    folders = []
    for line in open(commands).read().splitlines():
        command = shlex.split(line)
        at = command.index('--out') + 1
        folders.append((command[at], os.path.join(into, os.path.basename(command[at]))))
        command[at] = folders[-1][1]
        result = subprocess.run(command, capture_output=True, text=True, cwd=HERE, timeout=600)
        assert result.returncode == 0, result.stderr[-3000:]
    return folders


def same_logs(run, alone):
    for name in ('train.csv', 'eval.csv'):
        assert open(os.path.join(run, name)).read() == open(os.path.join(alone, name)).read(), (run, name)


@slow
def test_a_slurm_array_trains_every_run_through_a_requeue_and_a_time_limit_as_if_uninterrupted(
    slurm, pointmaze_dir, tmp_path
):
    """run_all.sh --slurm on a real one-node Slurm. Array A, four short runs (both agents, seeds 0 and 1): one task is
    requeued while it trains (Slurm's SIGTERM: it saves and starts again from its checkpoint, and does not requeue
    itself as well), all four finish with the train.csv and eval.csv of the same runs trained without a stop, a
    second submission changes nothing, and report.py reads them. Array B, one run longer than its two-minute time
    limit: the limit's SIGUSR1 (--signal=B:USR1@60, so 30 to 60 s into each start; the run is held with SIGSTOP
    until it has come, so that a fast CPU does not finish first) stops it with its checkpoint, and
    the task requeues itself until the run has finished, in one submission, as if uninterrupted. Slurm holds a
    requeued task for two minutes (BeginTime); the test lets it start at once."""
    env = dict(slurm.env, PYTHON=sys.executable)  # the commands' interpreter
    out = os.path.join(tmp_path, 'runs')
    flags = ['--dataset_dir', pointmaze_dir, '--batch_size', '16', '--hidden', '16', '--eval_episodes', '1']
    flags += ['--max_episode_steps', '5', '--eval_workers', '1']
    array = os.path.join(tmp_path, 'array')
    command = ['bash', os.path.join(HERE, 'run_all.sh'), '--tasks', 'pointmaze-medium-navigate', '--out', out]
    # the dry run first: once the array has started a run, a dry run leaves that one out
    dry = subprocess.run(
        command + ['--agent', 'both', '--seeds', '0,1', '--dry-run', '--'] + flags
        + ['--steps', '30000', '--log_every', '1000', '--eval_every', '15000'],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    written = subprocess.run(
        command + ['--agent', 'both', '--seeds', '0,1', '--slurm', array, '--submit', '--'] + flags
        + ['--steps', '30000', '--log_every', '1000', '--eval_every', '15000'],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    job = submitted(written)
    assert (
        f'wrote {array}/commands.txt (4 runs) and {array}/array.sbatch (--cpus-per-task=1, no GPU asked'
        in written.stdout
    )
    script = open(os.path.join(array, 'array.sbatch')).read()
    for line in (
        '#SBATCH --array=1-4',
        '#SBATCH --cpus-per-task=1',
        '#SBATCH --signal=B:USR1@120',
        '#SBATCH --requeue',
    ):
        assert line + '\n' in script, script
    lines = open(os.path.join(array, 'commands.txt')).read().splitlines()
    assert [line.strip() for line in lines] == [line.strip() for line in dry.stdout.splitlines()]  # as --dry-run's
    runs = [os.path.join(out, 'pointmaze-medium-navigate', name) for name in ('ota_n5_seed0', 'ota_n5_seed1')]
    runs += [os.path.join(out, 'pointmaze-medium-navigate', name) for name in ('hiql_n1_seed0', 'hiql_n1_seed1')]
    requeued = runs[1]
    slurm.until(lambda: rows(os.path.join(requeued, 'train.csv')) >= 3, 300, 'task 2 to train')
    slurm.run('scontrol', 'requeue', f'{job}_2', check=True)
    slurm.until(lambda: slurm.jobs(job).get('2') == 'PENDING', 60, 'task 2 to be pending again')
    slurm.run('scontrol', 'update', f'JobId={job}_2', 'StartTime=now', check=True)
    slurm.wait_gone(job)
    log = open(requeued + '.log').read()
    assert f'slurm: job {job}_2 on ' in log and ', start 1: ' in log and ', start 2: ' in log, log
    assert 'SIGTERM: stopped at step' in log and '\r' not in log, log
    for run in runs:
        assert json.load(open(os.path.join(run, 'summary.json')))['status'] == 'finished'
    references = uninterrupted(os.path.join(array, 'commands.txt'), os.path.join(tmp_path, 'alone'))
    assert [run for run, _ in references] == runs
    for run, alone in references:
        same_logs(run, alone)
    before = {run: os.stat(os.path.join(run, 'checkpoint.npz')).st_mtime_ns for run in runs}
    slurm.wait_gone(submitted(slurm.run('sbatch', os.path.join(array, 'array.sbatch'))))
    assert {run: os.stat(os.path.join(run, 'checkpoint.npz')).st_mtime_ns for run in runs} == before
    for run, alone in references:
        same_logs(run, alone)
        assert 'is finished (step 30000' in open(run + '.log').read()  # ota.py: nothing to do
    table = run_tool('report.py', out, '--no_plots').stdout
    for agent in ('ota', 'hiql'):
        row = next(line for line in table.splitlines() if line.startswith(f'| pointmaze-medium-navigate | {agent}'))
        assert '| 2 | ' in row and 'unfinished' not in row, row

    log = open(requeued + '.log').read()
    assert log.count(f'slurm: job {job}_2 on ') == 2 and 'requeued, to go on' not in log, log  # Slurm's, alone

    limited_array = os.path.join(tmp_path, 'limited')
    written = subprocess.run(
        command + ['--agent', 'ota', '--seeds', '2', '--slurm', limited_array, '--submit', '--requeues', '6']
        + ['--sbatch', '--time=2 --signal=B:USR1@60', '--'] + flags
        + ['--steps', '100000', '--log_every', '1000', '--eval_every', '50000'],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    job = submitted(written)
    alone = []  # the same run without a stop, trained meanwhile
    reference = threading.Thread(
        target=lambda: alone.extend(
            uninterrupted(os.path.join(limited_array, 'commands.txt'), os.path.join(tmp_path, 'alone'))
        )
    )
    reference.start()
    limited = os.path.join(out, 'pointmaze-medium-navigate', 'ota_n5_seed2')

    def gone_or_nudged():
        """Whether the task has left the queue; a requeued one waits two minutes (BeginTime): it starts now."""
        state = slurm.jobs(job)
        if state.get('1') == 'PENDING' and 'BeginTime' in slurm.run('squeue', '-h', '-j', job, '-o', '%r').stdout:
            slurm.run('scontrol', 'update', f'JobId={job}_1', 'StartTime=now')
        return not state

    slurm.until(lambda: rows(os.path.join(limited, 'train.csv')) >= 2, 300, 'the run to train')
    trainer = int(open(os.path.join(limited, '.lock')).read())
    os.kill(trainer, signal.SIGSTOP)  # held, at no CPU cost, until the limit's SIGUSR1 has come: a fast CPU
    try:  # would otherwise finish the run before it
        slurm.until(lambda: 'the time limit is near (SIGUSR1)' in open(limited + '.log').read(), 120, 'SIGUSR1')
    finally:
        os.kill(trainer, signal.SIGCONT)
    slurm.until(gone_or_nudged, 600, 'the time-limited run to finish')
    reference.join()
    log = open(limited + '.log').read()
    starts = log.count('slurm: job ')
    assert starts >= 2 and log.count('requeued, to go on from the checkpoint') == starts - 1, log
    assert log.count('the time limit is near (SIGUSR1)') >= starts - 1, log
    assert 'SIGTERM: stopped at step' in log and re.search(r': 1 CPUs \(\d+ usable\), GPUs none\n', log), log
    assert json.load(open(os.path.join(limited, 'summary.json')))['status'] == 'finished'
    ((_, alone),) = alone
    same_logs(limited, alone)
    print('the task at its time limit printed:', log[log.index('slurm: job') :], sep='\n')


@slow
def test_run_all_twice_over_one_folder_trains_each_run_once(pointmaze_dir, tmp_path):
    out = os.path.join(tmp_path, 'runs')
    command = [
        'bash',
        os.path.join(HERE, 'run_all.sh'),
        '--tasks',
        'pointmaze-medium-navigate',
        '--seeds',
        '0',
        '--out',
        out,
        '--',
        '--dataset_dir',
        pointmaze_dir,
        '--steps',
        '1500',
        '--batch_size',
        '32',
        '--hidden',
        '16',
        '--log_every',
        '100',
        '--eval_every',
        '500',
        '--eval_episodes',
        '1',
        '--max_episode_steps',
        '20',
        '--eval_workers',
        '1',
    ]
    env = dict(os.environ, PYTHON=sys.executable)
    first = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    run = os.path.join(out, 'pointmaze-medium-navigate', 'ota_n5_seed0')
    while first.poll() is None and not os.path.exists(os.path.join(run, 'train.csv')):
        time.sleep(0.05)
    holder = int(open(os.path.join(run, '.lock')).read())  # the first's ota.py, paused while the second runs:
    os.kill(holder, signal.SIGSTOP)  # however fast the first would end, the second meets it at work
    try:
        second = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    finally:
        os.kill(holder, signal.SIGCONT)
    first_out, first_err = first.communicate(timeout=600)
    assert first.returncode == 0, first_out + first_err
    assert second.returncode == 0 and f'skip {run} (in use by process' in second.stdout, second.stdout + second.stderr
    assert 'done: 1 started, 0 failed' in second.stdout
    steps = [int(row['step']) for row in csv.DictReader(open(os.path.join(run, 'train.csv')))]
    assert steps == sorted(set(steps)) and steps[-1] == 1500
    evaluated = [int(row['step']) for row in csv.DictReader(open(os.path.join(run, 'eval.csv')))]
    assert evaluated == [500, 1000, 1500]
