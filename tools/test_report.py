"""Tests of tools/report.py."""

import csv
import glob
import json
import math
import os

import numpy as np
import pytest

import ota
from conftest import HERE, resolve, write_run
from tools import report


def test_the_report_shows_a_dash_where_a_finished_run_has_no_evaluation_at_a_step(tmp_path):
    runs = os.path.join(tmp_path, 'runs')
    for agent in ('ota', 'hiql'):
        write_run(os.path.join(runs, agent), resolve(dict(agent=agent, preset='cpu')), 0.5, steps=(100,))
    row = report.report(runs, ota.load_hparams(), at=[200]).splitlines()[2].split(' | ')
    assert row[2] == '– / –' and row[3:5] == ['–', '–'], row


def test_report_groups_runs_by_settings_and_sets_only_the_papers_beside_the_paper(tmp_path, capsys):
    runs = os.path.join(tmp_path, 'runs')
    cpu = resolve(dict(preset='cpu'))
    paper = resolve(dict())
    for seed, success in ((0, 0.5), (1, 0.7)):
        write_run(os.path.join(runs, f'cpu{seed}'), ota.dataclasses.replace(cpu, seed=seed), success)
    write_run(os.path.join(runs, 'again0'), ota.dataclasses.replace(cpu, seed=0), 0.5)  # a seed twice: one seed
    write_run(os.path.join(runs, 'paper0'), paper, 0.9)
    write_run(os.path.join(runs, 'diverged'), ota.dataclasses.replace(paper, seed=1), 0.0, status='diverged')
    text = report.report(runs, ota.load_hparams(), plots=os.path.join(tmp_path, 'plots'))
    rows = [line for line in text.splitlines() if line.startswith('| pointmaze-medium-navigate |')]
    assert len(rows) == 2, text
    assert rows[0] == '| pointmaze-medium-navigate | ota | 2 | 90.0 ± 0.0 (1), 1 diverged | 86 | 79 |', rows[0]
    assert rows[1].startswith("| pointmaze-medium-navigate | ota-cpu (not the paper's settings) |"), rows[1]
    assert rows[1].endswith('| 2 | 60.0 ± 10.0 (2) | not comparable | not comparable |'), rows[1]  # seed 0 once
    warning = capsys.readouterr().err
    assert warning.count('\n') == 1 and 'seed 0 of pointmaze-medium-navigate ota-cpu is in two folders' in warning
    assert os.path.join(runs, 'again0') in warning and os.path.join(runs, 'cpu0') in warning, warning
    png = os.path.join(tmp_path, 'plots', 'curves_pointmaze-medium-navigate.png')
    assert os.path.getsize(png) > 10000 and png in text


def test_report_at_steps_sets_ota_beside_hiql_and_says_who_is_ahead(tmp_path):
    runs = os.path.join(tmp_path, 'runs')
    for task, ota_success, hiql_success in (
        ('pointmaze-medium-navigate', {100: 0.4, 200: 0.9}, {100: 0.5, 200: 0.7}),
        ('pointmaze-large-stitch', {100: 0.0, 200: 0.0}, {100: 0.0, 200: 0.0}),
    ):
        for agent, success, r_c in (('ota', ota_success, 0.9), ('hiql', hiql_success, 0.6)):
            cfg = resolve(dict(task=task, agent=agent, preset='cpu'))
            write_run(
                os.path.join(runs, task, agent), cfg, success, wall_s=1200.0 if agent == 'ota' else 600.0, r_c=r_c
            )
    write_run(
        os.path.join(runs, 'medium', 'ota1'),
        resolve(dict(agent='ota', preset='cpu', seed=1)),
        {100: 0.6, 200: 0.7},
        wall_s=1800.0,
        r_c=0.8,
    )
    write_run(
        os.path.join(runs, 'stitch', 'hiql1'),
        resolve(dict(task='pointmaze-large-stitch', agent='hiql', preset='cpu', seed=1)),
        0.0,
        steps=(100,),
        status='stopped',
    )  # not yet at step 200
    text = report.report(runs, ota.load_hparams(), at=[100, 200]).split('\n\n')[0]  # the first table
    rows = {line.split(' | ')[0][2:]: line for line in text.splitlines()[2:]}
    assert text.splitlines()[0].startswith('| task | settings | seeds OTA / HIQL | OTA 100 | OTA 200 | HIQL 100 |')
    assert rows['pointmaze-medium-navigate'] == (
        '| pointmaze-medium-navigate | cpu | 2 / 1 | 50 ± 10 (sd 14) | 80 ± 10 (sd 14) | 50 ± 5 | 70 ± 5 | '
        'within noise at 200 (+10.0 ± 11.0) | 0.85 ± 0.07 / 0.60 | 25 ± 7 / 10 | 86 / 79 |'
    ), text  # the seeds' sample sd, the one in the standard error: 0.1 sqrt(2) for two seeds 0.2 apart
    assert '| cpu | 1 / 1 (+1 unfinished) |' in rows['pointmaze-large-stitch'], rows['pointmaze-large-stitch']
    assert '| both at 0 at 200 (+0.0 ± 0.0) |' in rows['pointmaze-large-stitch'] and rows[
        'pointmaze-large-stitch'
    ].endswith('| 66 / 13 |')
    assert 'pointmaze-giant-navigate' not in rows  # no runs, no row
    assert text.splitlines()[1].count('---') == text.splitlines()[0].count('|') - 1


@pytest.mark.parametrize(
    'task, ota_success, hiql_success, ahead',
    [
        ('antmaze-giant-stitch', 0.01, 0.0, 'within noise at 50K (+1.0 ± 1.0); both below 10%'),  # 1 episode of 100
        ('antmaze-medium-explore', 0.06, 0.03, 'within noise at 50K (+3.0 ± 2.9); both below 10%'),
        ('antmaze-giant-navigate', 0.19, 0.15, 'within noise at 50K (+4.0 ± 5.3)'),
        ('antmaze-large-explore', 0.25, 0.1, 'OTA at 50K (+15.0 ± 5.3)'),
        ('antmaze-medium-stitch', 0.3, 0.6, 'HIQL at 50K (-30.0 ± 6.7)'),
        ('antmaze-large-navigate', 0.0, 0.0, 'both at 0 at 50K (+0.0 ± 0.0)'),
    ],
)
def test_report_says_who_is_ahead_only_beyond_twice_the_standard_error(
    tmp_path, task, ota_success, hiql_success, ahead
):
    """Success s of 100 episodes (20 per goal) has standard error sqrt(s (1 - s) / 100); a difference counts where it
    exceeds twice sqrt(se_OTA^2 + se_HIQL^2), e.g. 19 against 15: 2 sqrt(.19 x .81 / 100 + .15 x .85 / 100) = 10.6.
    The verdict stands at the last step of --at that both agents reached (here 50K of 25K, 50K, 200K); where both
    are below 10% there (but not both at 0), the row says so: 10% itself (large-explore's HIQL) is not below."""
    runs = os.path.join(tmp_path, 'runs')
    for agent, success in (('ota', ota_success), ('hiql', hiql_success)):
        cfg = resolve(dict(task=task, agent=agent, preset='cpu'))
        assert cfg.eval_episodes == 20
        write_run(os.path.join(runs, agent), cfg, {25000: 0.5, 50000: success}, steps=(25000, 50000))
    row = report.report(runs, ota.load_hparams(), at=[25000, 50000, 200000]).splitlines()[2].split(' | ')
    se = [math.sqrt(s * (1 - s) / 100) for s in (ota_success, hiql_success)]
    assert row[4:9] == [
        f'{100 * ota_success:.0f} ± {100 * se[0]:.0f}',
        '–',
        '50 ± 5',
        f'{100 * hiql_success:.0f} ± {100 * se[1]:.0f}',
        '–',
    ], row
    assert row[9] == ahead, row
    assert row[2] == '1 / 1'  # the seeds at 50K, none unfinished


@pytest.mark.parametrize(
    'ota_seeds, hiql_seeds, ahead',
    [
        # the seeds agree: their sd / sqrt(3) (1.2 and 1.2) is below the episodes' SE (2.8 and 2.3), which stands
        ((0.60, 0.62, 0.58), (0.20, 0.22, 0.18), 'OTA at 50K (+40.0 ± 3.6)'),
        # one seed carries the lead: the seeds' SE, sd(0.9, 0.1, 0.1) / sqrt(3) = 26.7, is the figure's
        ((0.90, 0.10, 0.10), (0.10, 0.10, 0.10), 'within noise at 50K (+26.7 ± 26.7)'),
        # one seed each: the episodes' binomial SE alone, as before
        ((0.25,), (0.10,), 'OTA at 50K (+15.0 ± 5.3)'),
    ],
)
def test_the_verdict_counts_how_much_the_seeds_differ(tmp_path, ota_seeds, hiql_seeds, ahead):
    """Each figure's SE is the larger of the episodes' binomial SE, sqrt(sum_s p_s (1 - p_s) / 100) / S, and the
    seeds' sample sd / sqrt(S); the verdict needs a difference beyond twice sqrt(SE_OTA^2 + SE_HIQL^2)."""
    runs = os.path.join(tmp_path, 'runs')
    for agent, seeds in (('ota', ota_seeds), ('hiql', hiql_seeds)):
        for seed, success in enumerate(seeds):
            cfg = resolve(dict(task='pointmaze-large-stitch', agent=agent, preset='cpu', seed=seed))
            write_run(os.path.join(runs, f'{agent}{seed}'), cfg, {25000: 0.5, 50000: success}, steps=(25000, 50000))
    row = report.report(runs, ota.load_hparams(), at=[25000, 50000]).splitlines()[2].split(' | ')
    assert row[7] == ahead, row
    figure = report.success_at([dict(episodes=20, evals=[dict(step=1, success=p)]) for p in ota_seeds], 1)
    binomial = math.sqrt(sum(p * (1 - p) / 100 for p in ota_seeds)) / len(ota_seeds)
    spread = np.std(ota_seeds, ddof=1) / math.sqrt(len(ota_seeds)) if len(ota_seeds) > 1 else 0.0
    assert figure[1] == pytest.approx(max(binomial, spread))
    assert 'sd / sqrt' in report.SE_RULE


REPORT_DAMAGES = {  # a damage: the run file it writes, and what it writes there
    'summary list': ('summary.json', '[]'),
    'diagnostics cut': ('diagnostics.json', '{"mean_r'),
    'eval cell': ('eval.csv', 'step,success\n100,0.2\n200,abc\n'),
    'train step': ('train.csv', 'step,total_loss\nx1,0.1\n200,0.05\n'),
    'eval cut inside': ('eval.csv', 'step,success\n100\n200,0.2\n'),
    'eval header': ('eval.csv', 'stop,success\n100,0.2\n'),
    'eval inf': ('eval.csv', 'step,success\n100,0.2\n200,inf\n'),
    'eval no success': ('eval.csv', 'step,task1\n100,0.2\n200,0.3\n'),
}
JSON_DAMAGES = {  # a damage: the run file, and the fields it sets there
    'config code earlier': ('config.json', dict(code=dict(ota_sha256='a' * 64, earlier=3))),
    'summary code sha': ('summary.json', dict(code=dict(ota_sha256=['a' * 64], earlier=[]))),
    'summary code item': ('summary.json', dict(code=dict(ota_sha256='a' * 64, earlier=['b' * 64, 7]))),
    'summary nan': ('summary.json', dict(success=float('nan'))),
    'summary success': ('summary.json', dict(success='abc')),
    'summary steps': ('summary.json', dict(steps=2.5)),
}


@pytest.mark.parametrize(
    'damage, why',
    [
        ('config cut', 'config.json cannot be read (cut short, or not JSON): the file is damaged'),
        ('summary list', 'summary.json holds no JSON object but a list: the file is damaged'),
        ('diagnostics cut', 'diagnostics.json cannot be read (cut short, or not JSON): the file is damaged'),
        ('unknown agent', "config.json names an unknown agent 'crl'"),
        ('eval cell', "eval.csv line 3 holds 'abc', not a number of its log: the file is damaged"),
        ('train step', "train.csv line 2 holds 'x1', not a number of its log: the file is damaged"),
        ('eval cut inside', 'eval.csv line 2 has 1 of its 2 cells: the file is damaged'),
        ('eval header', "eval.csv has no step column (its header is 'stop,success'): the file is damaged"),
        ('summary success', 'summary.json: its success is "abc", not a number: the file is damaged'),
        ('summary steps', 'summary.json: its steps is 2.5, not a whole number: the file is damaged'),
        ('config code earlier', 'config.json: its code.earlier is 3, not a list: the file is damaged'),
        ('summary code sha', f'summary.json: its code.ota_sha256 is ["{"a" * 64}"], not a string: the file is damaged'),
        ('summary code item', 'summary.json: its code.earlier[1] is 7, not a string: the file is damaged'),
        ('summary nan', 'summary.json: its success is nan, not a fraction from 0 to 1: the file is damaged'),
        ('eval inf', 'eval.csv at step 200: its success is inf, not a fraction from 0 to 1: the file is damaged'),
        ('eval no success', "eval.csv has no success column (its header is 'step,task1'): the file is damaged"),
    ],
)
def test_the_report_skips_a_bad_run_folder_with_a_warning_and_still_prints_the_table(tmp_path, capsys, damage, why):
    runs = os.path.join(tmp_path, 'runs')
    write_run(os.path.join(runs, 'good'), resolve(dict(agent='ota', preset='cpu')), 0.5)
    bad = os.path.join(runs, 'bad')
    write_run(bad, resolve(dict(agent='hiql', preset='cpu')), 0.2, r_c=0.5)
    config = os.path.join(bad, 'config.json')
    if damage == 'config cut':
        open(config, 'w').write(open(config).read()[:40])
    elif damage in REPORT_DAMAGES:
        name, text = REPORT_DAMAGES[damage]
        open(os.path.join(bad, name), 'w').write(text)
    elif damage in JSON_DAMAGES:
        name, fields = JSON_DAMAGES[damage]
        path = os.path.join(bad, name)
        json.dump(dict(json.load(open(path)), **fields), open(path, 'w'))
    else:
        json.dump(dict(json.load(open(config)), agent='crl'), open(config, 'w'))
    text = report.report(runs, ota.load_hparams(), at=[100, 200])
    assert '| pointmaze-medium-navigate | cpu | 1 / 0 |' in text, text
    warning = capsys.readouterr().err
    assert warning == f'report.py: warning: skipping {bad}: {why}\n', warning
    table = report.report(runs, ota.load_hparams())  # the table of finished seeds: the good run alone
    assert "| pointmaze-medium-navigate | ota-cpu (not the paper's settings) | 1 | 50.0 ± 0.0 (1) |" in table, table
    assert 'hiql' not in table and 'nan' not in table and capsys.readouterr().err == warning


def test_the_report_warns_of_a_run_of_a_task_that_hparams_json_does_not_have(tmp_path, capsys):
    runs = os.path.join(tmp_path, 'runs')
    write_run(os.path.join(runs, 'good'), resolve(dict(agent='ota', preset='cpu')), 0.5)
    other = os.path.join(runs, 'other')
    write_run(other, ota.dataclasses.replace(resolve(dict(preset='cpu')), task='pointmaze-tiny-navigate'), 0.9)
    text = report.report(runs, ota.load_hparams())
    assert text.count('| pointmaze-medium-navigate |') == 1 and 'tiny' not in text, text
    assert capsys.readouterr().err == (
        f'report.py: warning: skipping {other}: a run of pointmaze-tiny-navigate, which hparams.json has no entry for\n'
    )


def test_the_report_prints_its_table_where_the_curves_cannot_be_written(tmp_path, capsys):
    """A read-only runs folder, where the curves go by default (root writes through file modes: /sys refuses it):
    the table all the same, and one line of warning; with --into, one line of refusal and the file as it was."""
    runs = os.path.join(tmp_path, 'runs')
    write_run(os.path.join(runs, 'good'), resolve(dict(agent='ota', preset='cpu')), 0.5)
    plots = '/sys/ota-report-curves' if os.geteuid() == 0 else runs
    os.chmod(runs, 0o555)
    try:
        report.main([runs, '--plots', plots])
    finally:
        os.chmod(runs, 0o755)
    out, err = capsys.readouterr()
    assert "| pointmaze-medium-navigate | ota-cpu (not the paper's settings) | 1 | 50.0 ± 0.0 (1) |" in out, out
    assert (
        err.startswith(f'report.py: warning: the curves could not be written into {plots} (') and err.count('\n') == 1
    ), err
    page = os.path.join(tmp_path, 'results.md')
    open(page, 'w').write(f'{report.BEGIN}\nold\n{report.END}\n')
    with pytest.raises(SystemExit) as stop:
        report.main([runs, '--plots', plots, '--at', '100', '--into', page])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count('\n') == 1 and f'cannot write the curves into {plots} (' in err, err
    assert err.endswith(f'; {page} is as it was\n') and open(page).read() == f'{report.BEGIN}\nold\n{report.END}\n'


def test_the_report_says_when_a_task_has_no_curves_to_plot(tmp_path, capsys):
    run = os.path.join(tmp_path, 'runs', 'run')
    write_run(run, resolve(dict(agent='ota', preset='cpu')), 0.5)
    open(os.path.join(run, 'eval.csv'), 'w').close()  # a run of --eval_episodes 0
    text = report.report(os.path.join(tmp_path, 'runs'), ota.load_hparams(), plots=str(tmp_path), at=[100])
    assert text.endswith('\n\nno curves for pointmaze-medium-navigate: none of its runs has an evaluation (eval.csv)')
    assert not glob.glob(os.path.join(tmp_path, '*.png'))


def test_a_full_disk_under_report_into_keeps_the_file_and_leaves_no_partial_one(tmp_path, monkeypatch):
    page = os.path.join(tmp_path, 'results.md')
    open(page, 'w').write(f'prose\n{report.BEGIN}\nold\n{report.END}\nmore prose\n')
    before = open(page).read()
    monkeypatch.setattr(os, 'replace', lambda *a: (_ for _ in ()).throw(OSError(28, 'No space left on device')))
    with pytest.raises(ota.UserError, match='No space left on device; the file is as it was'):
        report.write_into(page, report.read_around(page), 'new table')
    assert os.listdir(tmp_path) == ['results.md'] and open(page).read() == before


def test_the_report_leaves_out_a_last_row_being_written_says_so_and_keeps_the_rest(tmp_path, capsys):
    run = os.path.join(tmp_path, 'runs', 'run')
    write_run(run, resolve(dict(agent='ota', preset='cpu')), 0.5)
    with open(os.path.join(run, 'eval.csv'), 'a') as f:
        f.write('300,0.')  # ota.py is writing this row, or the file was cut here
    assert report.read_rows(os.path.join(run, 'eval.csv')) == [dict(step=100, success=0.5), dict(step=200, success=0.5)]
    assert report.read_rows(os.path.join(run, 'none.csv')) == []
    text = report.report(os.path.join(tmp_path, 'runs'), ota.load_hparams(), at=[100, 200])
    assert '| pointmaze-medium-navigate | cpu | 1 / 0 |' in text, text
    warning = capsys.readouterr().err
    assert f'{run}/eval.csv ends in a line cut short, left out' in warning and warning.count('\n') == 1, warning


def test_report_into_rewrites_the_tables_between_its_lines_and_keeps_the_prose(tmp_path, capsys):
    runs, doc = os.path.join(tmp_path, 'runs'), os.path.join(tmp_path, 'docs', 'results.md')
    cfg = resolve(dict(agent='ota', preset='cpu'))
    write_run(os.path.join(runs, 'ota'), cfg, 0.5, wall_s=600.0)
    os.remove(os.path.join(runs, 'ota', 'eval.csv'))  # one with goals, as ota.py writes
    ota.append_row(
        os.path.join(runs, 'ota', 'eval.csv'),
        *[dict(step=step, success=0.6, task1=1.0, task2=0.25) for step in (100, 200, 300)],
    )
    write_run(
        os.path.join(runs, 'hiql'), resolve(dict(agent='hiql', preset='cpu')), 0.0, steps=(100,), status='stopped'
    )  # not yet at step 300
    ota.append_row(os.path.join(runs, 'hiql', 'train.csv'), dict(step=150, total_loss=1.0))  # and running again
    write_run(
        os.path.join(runs, 'large'), resolve(dict(task='pointmaze-large-navigate', preset='cpu')), 0.0, status='stopped'
    )
    os.remove(os.path.join(runs, 'large', 'eval.csv'))  # started, never evaluated
    os.makedirs(os.path.dirname(doc))
    open(doc, 'w', newline='').write(f'# Intro\r\nprose before\r\n{report.BEGIN}\r\nold\r\n{report.END}\r\nafter\r\n')
    texts = []
    for _ in range(2):  # a second pass writes the same
        assert (
            report.report(
                runs,
                ota.load_hparams(),
                plots=os.path.join(tmp_path, 'docs', 'curves'),
                at=[300],
                tasks_glob='pointmaze-medium-navigate,pointmaze-[lg]*-navigate',
                into=doc,
            )
            == f'wrote {doc}'
        )
        texts.append(open(doc, newline='').read())
    assert texts[0] == texts[1] and '\n' not in texts[0].replace('\r\n', '')  # its CRLF lines kept
    text = texts[0].replace('\r\n', '\n')
    assert text.startswith(f'# Intro\nprose before\n{report.BEGIN}\n') and text.endswith(f'{report.END}\nafter\n')
    assert 'old' not in text and text.count(report.BEGIN) == 1
    rows = [line for line in text.splitlines() if line.startswith('| pointmaze')]
    assert [row.split(' | ')[0] for row in rows] == [
        '| pointmaze-medium-navigate',
        '| pointmaze-large-navigate',
        '| pointmaze-giant-navigate',
    ] + ['| pointmaze-medium-navigate'] * 2 + ['| pointmaze-large-navigate'], rows  # hparams.json's order, OTA first
    assert rows[0].startswith('| pointmaze-medium-navigate | cpu | 1 / 0 (+1 unfinished) | 60 ± 8 | – | n/a |'), text
    assert rows[1].startswith('| pointmaze-large-navigate | cpu | 0 (+1 unfinished) / 0 |'), rows[1]
    assert rows[2].startswith('| pointmaze-giant-navigate | – | 0 / 0 | – | – | not run yet |'), rows[2]
    assert rows[3] == '| pointmaze-medium-navigate | ota-cpu | 0 | finished | 200 | 10 | – | 100/25 | – |', rows[3]
    assert rows[4] == '| pointmaze-medium-navigate | hiql-cpu | 0 | in progress | 150 | – | – | – | – |', rows[4]
    assert '![curves_pointmaze-medium-navigate.png](../docs/curves/curves_pointmaze-medium-navigate.png)' not in text
    assert '![curves_pointmaze-medium-navigate.png](curves/curves_pointmaze-medium-navigate.png)' in text
    assert 'curves_pointmaze-large' not in text and sorted(os.listdir(os.path.join(tmp_path, 'docs', 'curves'))) == [
        'curves_pointmaze-medium-navigate.png'
    ]  # no evaluation, no curve
    assert 'stitch' not in text  # --tasks keeps the others out
    for content, args, message in (
        ('# no lines to write between\n', (), 'needs one line'),
        (f'{report.END}\n{report.BEGIN}\n', (), 'needs one line'),  # in the wrong order
        (text, ('--no_plots',), '--into writes the curves too: leave out --no_plots'),
        (text, ('--tasks', 'pointmaze-huge-*'), 'no task matches'),
    ):
        open(doc, 'w').write(content)
        with pytest.raises(SystemExit) as stop:
            report.main([runs, '--at', '300', '--into', doc, *args])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and err.count('\n') == 1 and message in err, err
        assert open(doc).read() == content
    assert sorted(os.listdir(os.path.dirname(doc))) == ['curves', 'results.md']  # no .tmp left, no plot beside


def test_report_rows_name_every_setting_that_differs_and_mark_mixed_code(tmp_path):
    """Two OTA groups at --preset cpu, one of them at batch 32: two rows in both modes, each labelled by what it
    is; OTA and HIQL pair only where their labels agree. A group trained by two ota.py says so."""
    runs = os.path.join(tmp_path, 'runs')
    cpu, hiql = resolve(dict(preset='cpu')), resolve(dict(preset='cpu', agent='hiql'))

    def code(sha, *earlier):
        return dict(ota_sha256=sha * 64, git_commit=None, earlier=[e * 64 for e in earlier])

    write_run(os.path.join(runs, 'b256'), cpu, {100: 0.2, 200: 0.4}, code=code('a'))
    write_run(
        os.path.join(runs, 'b256s1'), ota.dataclasses.replace(cpu, seed=1), {100: 0.2, 200: 0.6}, code=code('b', 'a')
    )  # resumed under another ota.py
    write_run(
        os.path.join(runs, 'b32'), ota.dataclasses.replace(cpu, batch_size=32), {100: 0.1, 200: 0.3}, code=code('a')
    )
    write_run(os.path.join(runs, 'hiql'), hiql, {100: 0.0, 200: 0.1}, code=code('a'))
    write_run(os.path.join(runs, 'nstep'), resolve(dict(agent='hiql', value_target='nstep', n=15, preset='cpu')), 0.0)
    first, second = report.report(runs, ota.load_hparams(), at=[100, 200]).split('\n\n')
    rows = [line.split(' | ')[:3] + [line.split(' | ')[4]] for line in first.splitlines()[2:]]
    assert rows == [
        ['| pointmaze-medium-navigate', 'cpu (OTA: [2 versions of ota.py])', '2 / 1', '50 ± 10 (sd 14)'],
        ['| pointmaze-medium-navigate', 'cpu (batch_size 32)', '1 / 0', '30 ± 5'],
        ['| pointmaze-medium-navigate', 'cpu-nstep15', '0 / 1', '–'],
    ], first
    names = [(line.split(' | ')[1], line.split(' | ')[2], line.split(' | ')[-1]) for line in second.splitlines()[2:]]
    assert names == [
        ('ota-cpu', '0', 'aaaaaaaaaaaa |'),
        ('ota-cpu', '1', 'aaaaaaaaaaaa, bbbbbbbbbbbb |'),
        ('ota-cpu (batch_size 32)', '0', 'aaaaaaaaaaaa |'),
        ('hiql-cpu', '0', 'aaaaaaaaaaaa |'),
        ('hiql-cpu-nstep15', '0', '– |'),
    ], second
    default = [
        line.split(' | ')[1]
        for line in report.report(runs, ota.load_hparams(), plots=None).splitlines()
        if line.startswith('| pointmaze-medium-navigate |')
    ]
    assert len(default) == 4
    assert sum(label.startswith('ota-cpu (batch_size 32) (not the paper') for label in default) == 1, default
    assert (
        sum(
            label.startswith('ota-cpu (not the paper') and label.endswith('[2 versions of ota.py]') for label in default
        )
        == 1
    ), default


def test_the_shipped_runs_remake_the_tables_of_results_cpu(tmp_path):
    """docs/results-cpu.md's tables, written again by tools/report.py --into from the run files that ship beside it
    (as its commands write them), are the ones it holds; and their figures are those of the runs' eval.csv, with
    each figure's standard error the larger of the episodes' and (two seeds or more) the seeds'."""
    runs, shipped = os.path.join(HERE, 'docs', 'results-cpu', 'runs'), os.path.join(HERE, 'docs', 'results-cpu.md')
    folders = sorted(
        os.path.dirname(os.path.relpath(path, runs)) for path in glob.glob(os.path.join(runs, '*', '*', 'config.json'))
    )
    tasks, n = sorted(os.listdir(runs)), ota.load_hparams()
    assert 'pointmaze-medium-navigate' in tasks

    def seeds_of(task, agent):
        prefix = 'hiql_n1_cpu_seed' if agent == 'hiql' else f'ota_n{n[task]["ota"]["n"]}_cpu_seed'
        return sorted(int(f.split('_seed')[1]) for f in folders if f.startswith(f'{task}/{prefix}'))

    for task in tasks:  # both agents, the same seeds, and nothing else
        assert seeds_of(task, 'ota') == seeds_of(task, 'hiql') and seeds_of(task, 'ota'), (task, folders)
        assert len([f for f in folders if f.startswith(f'{task}/')]) == 2 * len(seeds_of(task, 'ota')), folders
    for folder in folders:
        names = set(os.listdir(os.path.join(runs, folder)))
        assert {'config.json', 'train.csv', 'eval.csv', 'summary.json', 'diagnostics.json'} <= names, names
        assert (
            'checkpoint.npz' not in names
            and json.load(open(os.path.join(runs, folder, 'summary.json')))['status'] == 'finished'
        )
    doc = os.path.join(tmp_path, 'docs', 'results-cpu.md')
    os.makedirs(os.path.dirname(doc))
    open(doc, 'w').write(open(shipped).read())
    at = (25000, 50000)
    written = report.report(
        runs,
        ota.load_hparams(),
        plots=os.path.join(tmp_path, 'docs', 'results-cpu'),
        at=list(at),
        tasks_glob=','.join(tasks),
        into=doc,
    )
    assert written == f'wrote {doc}'
    assert open(doc).read() == open(shipped).read()
    for task in tasks:  # every figure and verdict, from eval.csv again
        row = next(line for line in open(shipped) if line.startswith(f'| {task} | cpu')).split(' | ')
        evals = {}
        for agent in ('ota', 'hiql'):
            name = 'hiql_n1' if agent == 'hiql' else f'ota_n{n[task]["ota"]["n"]}'
            evals[agent] = [
                {
                    int(r['step']): float(r['success'])
                    for r in csv.DictReader(open(os.path.join(runs, task, f'{name}_cpu_seed{seed}', 'eval.csv')))
                }
                for seed in seeds_of(task, agent)
            ]

        def figure(agent, step, evals=evals):  # mean and standard error over the seeds, 20 episodes x 5 goals each
            p = np.array([e[step] for e in evals[agent]])
            episodes = math.sqrt(np.sum(p * (1 - p) / 100)) / len(p)
            spread = p.std(ddof=1) / math.sqrt(len(p)) if len(p) > 1 else 0.0
            return p.mean(), max(episodes, spread), p

        def cell(agent, step, evals=evals):
            if not all(step in e for e in evals[agent]):
                return '–'
            mean, se, p = figure(agent, step)
            return f'{100 * mean:.0f} ± {100 * se:.0f}' + (f' (sd {100 * p.std(ddof=1):.0f})' if len(p) > 1 else '')

        assert row[3:7] == [cell(a, step) for a in ('ota', 'hiql') for step in at], (row, evals)
        step = max(s for s in at if all(s in e for a in evals for e in evals[a]))
        (a, se_a, _), (b, se_b, _) = figure('ota', step), figure('hiql', step)
        se = math.hypot(se_a, se_b)
        word = 'both at 0' if a == b == 0 else 'OTA' if a - b > 2 * se else 'HIQL' if b - a > 2 * se else 'within noise'
        low = '; both below 10%' if word != 'both at 0' and a < 0.1 and b < 0.1 else ''
        assert row[7] == f'{word} at {step // 1000}K ({100 * (a - b):+.1f} ± {100 * se:.1f}){low}', row


def test_a_registry_entry_gets_a_report_label_of_its_own(monkeypatch):
    """A value target or an actor loss added to its registry labels its rows in the report, as it names its run."""

    def option_gamma_n_target(key, t, end, goal, cfg):
        row, reward, bootstrap = ota.option_target(key, t, end, goal, cfg)
        return row, reward, bootstrap * cfg.discount ** (cfg.n - 1)

    monkeypatch.setitem(ota.TARGETS, 'ota', dict(ota.TARGETS['ota'], option_gamma_n=option_gamma_n_target))
    monkeypatch.setitem(ota.LOW_ACTOR_LOSSES, 'bc', ota.LOW_ACTOR_LOSSES['awr'])
    hparams = ota.load_hparams()
    target = ota.dataclasses.replace(resolve(dict(value_target='option_gamma_n', preset='cpu')), batch_size=2000)
    assert report.settings_label(target, report.identity(target), hparams) == 'cpu-option_gamma_n5 (batch_size 2000)'
    actor = resolve(dict(low_actor='bc', preset='cpu'))
    assert report.settings_label(actor, report.identity(actor), hparams) == 'cpu-low-bc'
    monkeypatch.setitem(ota.LOW_ACTOR_LOSSES, 'weighted', ota.low_actor_loss)

    @ota.dataclasses.dataclass(frozen=True)
    class ConfigWithAlpha(ota.Config):
        alpha: float = ota.flag(2.5, 'a weight', names_run=True)

    monkeypatch.setattr(ota, 'Config', ConfigWithAlpha)
    for alpha, label in ((2.5, 'cpu-low-weighted'), (2.0, 'cpu-low-weighted-alpha2.0')):
        actor = resolve(dict(low_actor='weighted', preset='cpu', alpha=alpha))
        assert report.settings_label(actor, report.identity(actor), hparams) == label  # its own setting, by name


def test_a_run_of_choices_that_this_ota_py_does_not_register_is_labelled_by_them():
    """A run recorded by a copy of ota.py with other registry entries (a variant's run, read from main's checkout)
    is labelled by its recorded choices, as its run was named, not by a dump of all its settings."""
    hparams = ota.load_hparams()
    cfg = ota.dataclasses.replace(resolve(dict(preset='cpu')), value_target='uniform', low_actor='ddpgbc')
    assert report.settings_label(cfg, report.identity(cfg), hparams) == 'cpu-uniform5-low-ddpgbc'
    hiql = ota.dataclasses.replace(resolve(dict(agent='hiql', preset='cpu')), high_actor='qvalue', batch_size=32)
    assert report.settings_label(hiql, report.identity(hiql), hparams) == 'cpu-high-qvalue (batch_size 32)'


def test_the_code_of_a_run_is_every_ota_py_that_trained_it(tmp_path):
    """A run resumed under an edited ota.py records both SHA-256 (config.json's and summary.json's 'code')."""
    folder = os.path.join(tmp_path, 'run')
    write_run(folder, resolve(dict(preset='cpu')), 0.5, code=dict(ota_sha256='new', earlier=['old']))
    assert report.code_of(folder) == {'new', 'old'}


def test_report_into_says_what_it_lacks_to_write_the_curves(tmp_path, monkeypatch):
    """--into writes the curves: --no_plots is refused as such, and a missing matplotlib as such, each alone."""
    page = os.path.join(tmp_path, 'results.md')
    with pytest.raises(ota.UserError, match='leave out --no_plots') as refused:
        report.report(str(tmp_path), ota.load_hparams(), plots=None, into=page)
    assert 'matplotlib' not in str(refused.value)
    real = report.importlib.util.find_spec
    monkeypatch.setattr(report.importlib.util, 'find_spec', lambda name: None if name == 'matplotlib' else real(name))
    with pytest.raises(ota.UserError, match=r'needs matplotlib \(pip install matplotlib\)') as refused:
        report.report(str(tmp_path), ota.load_hparams(), plots=str(tmp_path), into=page)
    assert '--plots' not in str(refused.value)
