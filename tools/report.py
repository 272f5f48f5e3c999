"""Results of run folders: a Markdown table like the paper's tab:main-result, and one PNG of learning curves per task.

Runs are grouped by every setting that changes a number (ota.py's run identity, without the seed); each group is one
row with its seeds, finished seeds as mean +- std of success (%), unfinished and diverged runs counted apart, never
as zeros. A seed found in two folders of a group counts once (the first folder), with a warning naming both. A
group is labelled by its agent, its preset, its value target where that is not the agent's own, its actor losses
where they are not AWR, and every other setting in which it differs from those; a group whose runs were trained by
more than one ota.py (config.json's 'code') says so. Only a group at the paper's settings for its task and agent
stands beside the paper's figures; any other group, whose label has said how it differs, is marked "(not the
paper's settings)" and shows no paper figure. The PNG of a task plots success against the step (mean and a band of
one std over seeds, one line per group) with the paper's final OTA and HIQL figures as horizontal marks where a
group is at the paper's settings, and a second panel of train.csv's total loss.

    python tools/report.py runs [--plots DIR]
    python tools/report.py runs --at 25000,50000     # OTA and HIQL side by side per task, at these steps
    python tools/report.py runs --at 25000,50000 --tasks 'pointmaze-*,antmaze-*' --into docs/results-cpu.md

With --at, each task's OTA and HIQL groups of the same label (but the agent) share a row: success at each
of those steps (eval.csv, mean over the seeds that have it, ± its standard error: the larger of the episodes'
binomial one and, with two seeds or more, the seeds' sd / sqrt(S)), the mean r^c of tools/diagnose.py
(diagnostics.json), the wall time (summary.json), which agent is ahead at the last of those steps that both reached
('OTA' or 'HIQL' only where the difference is more than twice its standard error, else 'within noise'; and
'both below 10%' where both figures are, the rows that tools/results_cpu.sh leaves to a GPU), and the paper's
full-scale figures beside; a
second table has one row per run (status, wall time, success per goal at those steps). With --tasks, a task that
matches and has no runs gets a row that says so; without it, the tasks without runs are counted in one line. With
--into, the tables and the curves' image links replace what stands between the file's lines BEGIN and END
(below), and the prose around them is kept. A run folder whose
config.json, summary.json, diagnostics.json, eval.csv or train.csv cannot be read (cut short, a field of the wrong
type, nested ones such as code.earlier included, as ota.py checks them, a cell that is no number), whose success is
no fraction from 0 to 1 (summary.json's NaN, an infinity in eval.csv) or whose eval.csv has no success column, or
which names an unknown agent or a task that hparams.json does not have, is skipped with a one-line warning that
names it and the file, and the table is still printed. Only a log's last row may be cut short (a row being
written): it is left out. Where the curves cannot be written (a read-only runs folder, where they go by default),
the table is printed with a one-line warning; --into then refuses in one line and leaves its file as it was.
"""

import argparse
import fnmatch
import importlib.util
import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import ota  # noqa: E402
from tools import common  # noqa: E402

LOGGING = ('log_every', 'save_every')  # settings of the run's files, not of its numbers
LOW = 0.1  # a success below this for both agents marks a row as GPU work, as tools/results_cpu.sh's THRESHOLD does
BEGIN, END = (
    '<!-- made by tools/report.py: what follows up to its end line is rewritten -->',
    '<!-- end of what tools/report.py writes -->',
)


class BadRun(Exception):
    """A run folder that the report cannot read: it is skipped with a warning that names it and says why."""


def read_rows(path):
    """A CSV log's rows as floats, as ota.read_log reads them ([] where there is no file; a last row being written
    is left out); BadRun where the log is damaged."""
    try:
        return [{k: float(v) for k, v in row.items()} for row in ota.read_log(path)]
    except ota.UserError as e:
        raise BadRun(str(e).replace(os.path.dirname(path) + os.sep, '')) from None


def read_json(root, name):
    """A run file's JSON object (ota.read_summary's, nested fields included; diagnostics.json's fields and
    summary.json's success checked too), or {} where there is none; BadRun where it is damaged."""
    readers = {'diagnostics.json': common.read_diagnostics, 'summary.json': common.read_summary}
    try:
        return readers[name](root) if name in readers else ota.read_summary(root, name)
    except ota.UserError as e:
        raise BadRun(str(e).replace(os.path.join(root, ''), '')) from None


def log_is_cut(path):
    """Whether a CSV log ends in a line without its line end, which ota.read_log leaves out."""
    try:
        with open(path, 'rb') as f:
            f.seek(0, os.SEEK_END)
            if f.tell() == 0:
                return False
            f.seek(-1, os.SEEK_END)
            return f.read(1) != b'\n'
    except OSError:
        return False


def read_run(root, hparams):
    """The Config of the run folder root, its summary, diagnostics and logs (eval.csv, train.csv); BadRun where any of
    them is damaged (eval.csv without its success column, or with a figure that is no fraction from 0 to 1 among
    them), or where it is a run of an agent that this ota.py does not know."""
    try:
        recorded = read_json(root, 'config.json')
        if not recorded:
            raise BadRun('config.json is empty')
        if recorded.get('agent') not in ota.TARGETS:
            raise BadRun(f'config.json names an unknown agent {recorded.get("agent")!r}')
        cfg = ota.read_config(root)
    except (ota.UserError, TypeError, ValueError) as e:
        raise BadRun(str(e)) from None
    summary = read_json(root, 'summary.json')
    diagnostics = read_json(root, 'diagnostics.json')
    logs = {name: read_rows(os.path.join(root, name)) for name in ('eval.csv', 'train.csv')}
    try:  # the figures that the tables average: a missing column or an infinity would end the whole report
        common.check_rates(os.path.join(root, 'eval.csv'), logs['eval.csv'])
    except ota.UserError as e:
        raise BadRun(str(e).replace(os.path.join(root, ''), '')) from None
    return cfg, summary, diagnostics, logs


def paper_settings(cfg, hparams):
    """What a run is compared with: the paper's settings for its task and agent (with --preset unified, those of
    tab:hyper-tuning), as an identity without the seed, and the paper's figures for them; None where there are none."""
    flags = dict(task=cfg.task, agent=cfg.agent, **({'preset': 'unified'} if cfg.preset == 'unified' else {}))
    try:
        paper = ota.settings(flags, hparams)[0]
    except ota.UserError:
        return None, None
    return identity(paper), hparams[cfg.task]['unified']['paper'] if 'preset' in flags else hparams[cfg.task]['paper']


def identity(cfg):
    return {k: v for k, v in ota.run_identity(cfg).items() if k != 'seed'}


def settings_label(cfg, mine, hparams):
    """What a group is, after its agent: its preset, its value target and n where the target is not the agent's own,
    then its actor losses and its names_run settings where they are not the defaults (ota.variant), then each other
    setting in which it differs from those (e.g. 'cpu (batch_size 32)'); 'paper' for none of them. A choice that this
    ota.py does not register (a run of a copy with other entries) is named as it was recorded."""
    own = cfg.value_target == list(ota.TARGETS[cfg.agent])[0]
    registered = {
        name: getattr(cfg, name)
        for name, registry in ota.registries(cfg.agent).items()
        if getattr(cfg, name) in registry
    }
    flags = dict(
        task=cfg.task,
        agent=cfg.agent,
        **registered,
        **({'preset': cfg.preset} if cfg.preset else {}),
        **({} if own or 'value_target' not in registered else dict(n=cfg.n)),
    )
    try:
        base = identity(ota.settings(flags, hparams)[0])
    except ota.UserError:
        base = {}
    named = {
        *ota.registries(cfg.agent),
        *(f.name for f in ota.dataclasses.fields(ota.Config) if f.metadata['names_run']),
    }
    parts = [
        x for x in (cfg.preset, None if own else f'{cfg.value_target}{cfg.n}', *ota.variant(cfg)[int(not own) :]) if x
    ]
    extra = [
        f'{k} {",".join(map(str, v)) if isinstance(v, list) else v}'
        for k, v in mine.items()
        if k not in LOGGING and k not in named and not (k == 'n' and not own) and v != base.get(k)
    ]
    return ('-'.join(parts) or 'paper') + (f' ({", ".join(extra)})' if extra else '')


def code_of(root):
    """The SHA-256 of every ota.py that trained the run in root (config.json's and summary.json's 'code')."""
    codes = [ota.read_summary(root, name).get('code') or {} for name in ('config.json', 'summary.json')]
    return {sha for code in codes for sha in [code.get('ota_sha256'), *code.get('earlier', [])] if sha}


def collect(folder, hparams):
    """{task: {group key: group}}, a group holding its label, whether it is at the paper's settings, and its runs."""
    tasks = {}
    for root, _, files in sorted(os.walk(folder)):
        if 'config.json' not in files:
            continue
        try:
            cfg, summary, diagnostics, logs = read_run(root, hparams)
        except BadRun as e:
            print(f'report.py: warning: skipping {root}: {e}', file=sys.stderr)
            continue
        for name in ('eval.csv', 'train.csv'):
            if log_is_cut(os.path.join(root, name)):
                print(
                    f'report.py: warning: {os.path.join(root, name)} ends in a line cut short, left out (a run that '
                    'is writing it, or a truncated file)',
                    file=sys.stderr,
                )
        if cfg.task not in hparams:
            print(
                f'report.py: warning: skipping {root}: a run of {cfg.task}, which hparams.json has no entry for',
                file=sys.stderr,
            )
            continue
        mine = identity(cfg)
        key = json.dumps(mine, sort_keys=True)
        group = tasks.setdefault(cfg.task, {}).setdefault(key, dict(runs=[], figures=None))
        if not group['runs']:  # the group's first run: what it is compared with
            paper, figures = paper_settings(cfg, hparams)
            differs = [
                f'{k} {mine[k]}' for k in mine if k not in LOGGING and (paper is None or mine[k] != paper.get(k))
            ]
            group['settings'] = settings_label(cfg, mine, hparams)
            group['paper'], group['agent'] = not differs, cfg.agent
            group['name'] = cfg.agent + ('' if group['settings'] == 'paper' else f'-{group["settings"]}').replace(
                '-paper (', ' ('
            )
            group['label'] = group['name'] + ('' if not differs else " (not the paper's settings)")
            group['figures'] = figures
        twin = next((r for r in group['runs'] if r['seed'] == cfg.seed), None)
        if twin:
            print(
                f'report.py: warning: seed {cfg.seed} of {cfg.task} {group["name"]} is in two folders, '
                f'{twin["folder"]} and {root}: counting {twin["folder"]} only',
                file=sys.stderr,
            )
            continue
        group['runs'].append(
            dict(
                seed=cfg.seed,
                folder=root,
                code=code_of(root),
                summary=summary,
                episodes=cfg.eval_episodes,
                diagnostics=diagnostics,
                evals=logs['eval.csv'],
                train=logs['train.csv'],
            )
        )
    for group in (g for groups in tasks.values() for g in groups.values()):
        versions = set().union(*(r['code'] for r in group['runs']))
        group['mixed'] = f' [{len(versions)} versions of ota.py]' if len(versions) > 1 else ''
        group['label'] += group['mixed']
    return tasks


def cell(runs):
    done = [
        100 * r['summary']['success']
        for r in runs
        if r['summary'].get('status') == 'finished' and r['summary'].get('success') is not None
    ]
    others = [
        r['summary'].get('status', 'unfinished') if r['summary'].get('status') != 'finished' else 'unevaluated'
        for r in runs
        if r['summary'].get('status') != 'finished' or r['summary'].get('success') is None
    ]
    text = f'{np.mean(done):.1f} ± {np.std(done):.1f} ({len(done)})' if done else ''
    text += ''.join(f', {others.count(s)} {s}' for s in sorted(set(others)))
    return text.strip(', ')


def table(tasks, hparams):
    lines = [
        '| task | group | seeds | success % (finished seeds) | paper OTA | paper HIQL |',
        '| --- | --- | --- | --- | --- | --- |',
    ]
    for task, entry in hparams.items():
        groups = sorted(tasks.get(task, {}).values(), key=lambda g: (not g['paper'], g['label']))
        if not groups:
            lines.append(f'| {task} | missing | 0 | | {entry["paper"]["ota"]} | {entry["paper"]["hiql"]} |')
        for g in groups:
            seeds = len({r['seed'] for r in g['runs']})
            paper = (g['figures']['ota'], g['figures']['hiql']) if g['paper'] else ('not comparable',) * 2
            lines.append(f'| {task} | {g["label"]} | {seeds} | {cell(g["runs"])} | {paper[0]} | {paper[1]} |')
    return '\n'.join(lines)


def mean_of(values, digits=0, scale=1):
    """'mean ± the seeds' sample sd' of the values that are not None, or the one value; '–' for none."""
    values = [scale * v for v in values if v is not None]
    text = f'{np.mean(values):.{digits}f}' if values else '–'
    return text + (f' ± {np.std(values, ddof=1):.{digits}f}' if len(values) > 1 else '')


def success_at(runs, step):
    """The success at `step` over the seeds evaluated there, as fractions: (mean, standard error, each seed's), or
    None. The standard error is the larger of two (SE_RULE):
    - the episodes': a seed's figure is its successes out of its episodes (eval_episodes per goal, five goals), a
      binomial proportion p of variance p (1 - p) / episodes, and the mean of S seeds has variance
      sum_s p_s (1 - p_s) / episodes_s / S^2;
    - the seeds' (two seeds or more): their sample standard deviation over sqrt(S), so that a lead that one seed
      carries is not taken for a lead of the method."""
    figures = [
        (e['success'], r['episodes'] * (sum(k.startswith('task') for k in e) or 5))
        for r in runs
        for e in r['evals']
        if e['step'] == step
    ]
    if not figures:
        return None
    p, episodes = np.array(figures).T
    episodes_se = math.sqrt(np.sum(p * (1 - p) / episodes)) / len(p)
    seeds_se = p.std(ddof=1) / math.sqrt(len(p)) if len(p) > 1 else 0.0
    return p.mean(), max(episodes_se, seeds_se), p


SE_RULE = (
    "the standard error of a figure is the larger of the episodes' binomial one, sqrt(sum_s p_s (1 - p_s) / "
    "n_s) / S over S seeds of n_s episodes, and, with two seeds or more, the seeds' sample sd / sqrt(S); a row "
    'is called OTA or HIQL only where the difference exceeds twice sqrt(SE_OTA^2 + SE_HIQL^2)'
)


def success_cell(figure):
    """'mean ± standard error' in %, with the seeds' sample sd (the one in the standard error) where there are
    several; '–' for None."""
    if figure is None:
        return '–'
    mean, se, seeds = figure
    return f'{100 * mean:.0f} ± {100 * se:.0f}' + (f' (sd {100 * seeds.std(ddof=1):.0f})' if len(seeds) > 1 else '')


def verdict(ota_figure, hiql_figure):
    """Who is ahead, from two success_at figures: 'OTA' or 'HIQL' where the difference is larger than twice its
    standard error sqrt(se_OTA^2 + se_HIQL^2), 'both at 0' where both are 0, otherwise 'within noise'; with the
    difference OTA - HIQL and that standard error."""
    (a, se_a, _), (b, se_b, _) = ota_figure, hiql_figure
    se = math.hypot(se_a, se_b)
    word = 'both at 0' if a == b == 0 else 'OTA' if a - b > 2 * se else 'HIQL' if b - a > 2 * se else 'within noise'
    return word, a - b, se


def seed_count(runs, step):
    """The seeds evaluated at `step`, and those not yet there (a run still to train); '–' where there are runs but
    none is evaluated there and none can be (finished runs of fewer steps, or with no evaluation at that step)."""
    done = {r['seed'] for r in runs if any(e['step'] == step for e in r['evals'])}
    rest = {r['seed'] for r in runs if r['summary'].get('status') != 'finished'} - done
    if runs and not done and not rest:
        return '–'
    return f'{len(done)}' + (f' (+{len(rest)} unfinished)' if rest else '')


def step_label(step):
    """25000 as 25K."""
    return f'{step // 1000}K' if step % 1000 == 0 else str(step)


def compare_table(tasks, hparams, at, wanted=()):
    """One row per task and setting: OTA beside HIQL at the steps `at`, with r^c, wall time and the paper's
    full-scale figures; a task of `wanted` without runs gets a row that says so."""
    head = ' | '.join(f'{agent} {step_label(step)}' for agent in ('OTA', 'HIQL') for step in at)
    lines = [
        f'| task | settings | seeds OTA / HIQL | {head} | ahead (OTA - HIQL ± SE) | mean r^c OTA / HIQL | '
        'wall min OTA / HIQL | paper OTA / HIQL (full scale) |',
        '| --- ' * (7 + 2 * len(at)) + '|',
    ]
    for task, entry in hparams.items():
        groups = {}
        for g in tasks.get(task, {}).values():
            groups.setdefault(g['settings'], {})[g['agent']] = g
        for settings, pair in sorted(groups.items(), key=lambda item: (item[0] != 'paper', item[0])):
            agents = {agent: g['runs'] for agent, g in pair.items()}
            settings += ''.join(f' ({agent.upper()}:{g["mixed"]})' for agent, g in pair.items() if g['mixed'])
            figures = {
                (agent, step): success_at(agents.get(agent, []), step) for agent in ('ota', 'hiql') for step in at
            }
            cells = [success_cell(figures[agent, step]) for agent in ('ota', 'hiql') for step in at]
            both = [step for step in at if figures['ota', step] and figures['hiql', step]]
            ahead = 'n/a'
            if both:  # at the last step that both agents reached
                last = both[-1]
                word, difference, se = verdict(figures['ota', last], figures['hiql', last])
                ahead = f'{word} at {step_label(last)} ({100 * difference:+.1f} ± {100 * se:.1f})'
                ota_success, hiql_success = figures['ota', last][0], figures['hiql', last][0]
                if word != 'both at 0' and ota_success < LOW and hiql_success < LOW:
                    ahead += f'; both below {100 * LOW:.0f}%'
            seeds = ' / '.join(seed_count(agents.get(x, []), (both or at)[-1]) for x in ('ota', 'hiql'))
            r_c = ' / '.join(
                mean_of([r['diagnostics'].get('mean_r_c') for r in agents.get(x, [])], 2) for x in ('ota', 'hiql')
            )
            wall = ' / '.join(
                mean_of([r['summary'].get('wall_s') for r in agents.get(x, [])], scale=1 / 60) for x in ('ota', 'hiql')
            )
            lines.append(
                f'| {task} | {settings} | {seeds} | {" | ".join(cells)} | {ahead} | {r_c} | '
                f'{wall} | {entry["paper"]["ota"]} / {entry["paper"]["hiql"]} |'
            )
        if not groups and task in wanted:
            lines.append(
                f'| {task} | – | 0 / 0 | {" | ".join(["–"] * (2 * len(at)))} | not run yet | – / – | – / – | '
                f'{entry["paper"]["ota"]} / {entry["paper"]["hiql"]} |'
            )
    return '\n'.join(lines)


def runs_table(tasks, at):
    """One row per run: its status, steps, wall time, training speed, success per goal (%) at the steps `at`, and
    the first 12 hex digits of the SHA-256 of the ota.py that trained it (several, where it was resumed under
    another)."""
    lines = [
        '| task | run | seed | status | steps | wall min | training steps/s | '
        + ' | '.join(f'per goal at {step_label(step)}' for step in at)
        + ' | ota.py |',
        '| --- ' * (8 + len(at)) + '|',
    ]
    for task, groups in tasks.items():
        for g in sorted(groups.values(), key=lambda g: (g['agent'] != 'ota', g['settings'] != 'paper', g['settings'])):
            for r in sorted(g['runs'], key=lambda r: r['seed']):
                s, goals = dict(r['summary']), []
                trained = max([row['step'] for row in r['train']], default=0)
                if s.get('status') is None or trained > s.get('steps', 0):  # summary.json is written when it stops
                    s.update(status='in progress', steps=int(trained), wall_s=None, steps_per_s=None)
                for step in at:
                    row = next((e for e in r['evals'] if e['step'] == step), None)
                    goals.append(
                        '–'
                        if row is None
                        else '/'.join(f'{100 * row[k]:.0f}' for k in sorted(row) if k.startswith('task'))
                    )
                wall = '–' if s.get('wall_s') is None else f'{s["wall_s"] / 60:.0f}'
                code = ', '.join(sorted(sha[:12] for sha in r['code'])) or '–'
                lines.append(
                    f'| {task} | {g["name"]} | {r["seed"]} | {s["status"]} | {s["steps"]} | '
                    f'{wall} | {s.get("steps_per_s") or "–"} | {" | ".join(goals)} | {code} |'
                )
    return '\n'.join(lines)


def read_around(path):
    """The text of the Markdown file at path before and after its lines BEGIN and END, and its line ending."""
    try:
        with open(path, newline='', encoding='utf-8') as f:
            lines = f.read().splitlines(keepends=True)
    except OSError as e:
        raise ota.UserError(f'{path}: {e.strerror}') from None
    marks = [line.rstrip('\r\n') for line in lines]
    if marks.count(BEGIN) != 1 or marks.count(END) != 1 or marks.index(BEGIN) > marks.index(END):
        raise ota.UserError(f'{path}: needs one line {BEGIN} and, after it, one line {END}')
    ending = '\r\n' if lines[0].endswith('\r\n') else '\n'
    return ''.join(lines[: marks.index(BEGIN) + 1]), ''.join(lines[marks.index(END) :]), ending


def write_into(path, around, block):
    """Write block between the lines BEGIN and END of the file at path (around: read_around's answer)."""
    head, tail, ending = around
    try:
        with open(path + '.tmp', 'w', newline='', encoding='utf-8') as f:
            f.write(head + block.replace('\n', ending) + ending + tail)
        os.replace(path + '.tmp', path)
    except OSError as e:
        ota.remove_if_there(path + '.tmp')  # a full disk: the file as it was, and no partial one beside it
        raise ota.UserError(f'{path}: {e.strerror}; the file is as it was') from None


def curve(runs, rows, column):
    """Steps and the mean and std over seeds of `column`, at the steps that every seed has."""
    series = [{row['step']: row[column] for row in r[rows] if column in row} for r in runs]
    series = [s for s in series if s]
    if not series:
        return None
    steps = sorted(set.intersection(*(set(s) for s in series)))
    values = np.array([[s[step] for step in steps] for s in series])
    return np.array(steps), values.mean(0), values.std(0)


def plot(task, groups, path):
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, (success, loss) = plt.subplots(1, 2, figsize=(12, 4.2))
    for i, g in enumerate(groups):
        color = f'C{i}'
        seeds = len({r['seed'] for r in g['runs']})
        label = (
            g['name']
            + ('' if g['paper'] else " (not the paper's settings)")
            + g['mixed']
            + f', {seeds} seed{"s" * (seeds > 1)}'
        )
        for ax, rows, column, scale in ((success, 'evals', 'success', 100), (loss, 'train', 'total_loss', 1)):
            c = curve(g['runs'], rows, column)
            if c is not None:
                steps, mean, std = c
                ax.plot(
                    steps,
                    scale * mean,
                    color=color,
                    marker='o' if rows == 'evals' else None,
                    label=label if rows == 'evals' else None,
                )
                ax.fill_between(steps, scale * (mean - std), scale * (mean + std), color=color, alpha=0.2)
        if g['paper']:
            for agent, style in (('ota', '--'), ('hiql', ':')):
                success.axhline(
                    g['figures'][agent],
                    color=color,
                    linestyle=style,
                    linewidth=1,
                    label=f'paper {agent.upper()} ({g["figures"][agent]}%, full scale)',
                )
    success.set(xlabel='step', ylabel='success (%)', ylim=(-2, 102), xlim=(0, None), title=f'{task}: evaluation')
    loss.set(xlabel='step', ylabel='total loss (train.csv)', title='training loss', yscale='log', xlim=(0, None))
    fig.legend(*success.get_legend_handles_labels(), loc='lower center', ncol=2, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06 + 0.04 * ((len(success.get_legend_handles_labels()[1]) + 1) // 2), 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_tasks(tasks, folder):
    """One PNG of learning curves per task that has an evaluation, in folder; their paths, and the tasks left
    without one."""
    os.makedirs(folder, exist_ok=True)
    written, skipped = [], []
    for task, groups in tasks.items():
        if any(r['evals'] for g in groups.values() for r in g['runs']):
            written.append(os.path.join(folder, f'curves_{task}.png'))
            plot(task, sorted(groups.values(), key=lambda g: g['label']), written[-1])
        else:
            skipped.append(task)
    return written, skipped


def report(folder, hparams, plots=None, at=None, tasks_glob=None, into=None):
    """The Markdown table of the runs under folder (with at, a list of steps: the OTA-beside-HIQL table and the
    table of runs); with plots (a folder), one PNG per task there; with into (a file), all that written into it."""
    wanted = [task for task in hparams if any(fnmatch.fnmatch(task, g) for g in (tasks_glob or '*').split(','))]
    if not wanted:
        raise ota.UserError(f'--tasks {tasks_glob}: no task matches (python ota.py --list_tasks)')
    matplotlib = importlib.util.find_spec('matplotlib') is not None
    can_plot = plots is not None and matplotlib
    if into is not None and plots is None:
        raise ota.UserError(
            '--into writes the curves too: leave out --no_plots (they go to --plots DIR, by default the runs folder)'
        )
    if into is not None and not matplotlib:
        raise ota.UserError('--into writes the curves too, which needs matplotlib (pip install matplotlib)')
    around = read_around(into) if into is not None else None
    found = collect(folder, hparams)
    tasks = {task: found[task] for task in wanted if task in found}  # in the order of hparams.json
    if at:
        text = compare_table(tasks, hparams, at, wanted if tasks_glob else ()) + '\n\n' + runs_table(tasks, at)
    elif tasks_glob:
        text = table(tasks, {task: hparams[task] for task in wanted})
    else:
        text = table(tasks, {task: hparams[task] for task in tasks})
        without = len(wanted) - len(tasks)
        if without:
            text += f"\n\n{without} more tasks of hparams.json have no runs here (--tasks '*' lists them)"
    if plots is not None and not can_plot:
        return text + '\n\nplots skipped: matplotlib is not installed (pip install matplotlib)'
    try:
        written, skipped = plot_tasks(tasks, plots) if can_plot else ([], [])
    except OSError as e:  # a read-only runs folder, where the plots go by default: the table all the same
        if into is not None:
            raise ota.UserError(f'cannot write the curves into {plots} ({e.strerror}); {into} is as it was') from None
        print(
            f'report.py: warning: the curves could not be written into {plots} ({e.strerror}); give --plots DIR '
            'elsewhere, or --no_plots',
            file=sys.stderr,
        )
        return text
    unplotted = f'\n\nno curves for {", ".join(skipped)}: none of its runs has an evaluation (eval.csv)' * bool(skipped)
    if into is not None:
        links = [
            f'![{os.path.basename(path)}]({os.path.relpath(path, os.path.dirname(os.path.abspath(into)))})'
            for path in written
        ]
        write_into(into, around, '\n\n'.join([text] + links))
        return f'wrote {into}'
    return text + ('\n\nlearning curves: ' + ', '.join(written) if written else '') + unplotted


def steps(text):
    """'25000,50000' as [25000, 50000], for --at."""
    try:
        return [int(x) for x in text.split(',')]
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r}: give steps as whole numbers, e.g. 25000,50000') from None


def main(argv=None):
    parser = ota.Parser(
        description='Print a Markdown results table of the runs under a folder, and plot them.',
        epilog=f'With --at: {SE_RULE}. A run folder that cannot be read is skipped with a warning.',
    )
    parser.add_argument('runs', help='a folder that holds run folders (at any depth)')
    parser.add_argument('--plots', metavar='DIR', help='where the PNGs go (default: the runs folder)')
    parser.add_argument('--no_plots', action='store_true', help='the table only')
    parser.add_argument(
        '--at',
        type=steps,
        metavar='STEP,STEP,...',
        help='OTA beside HIQL per task: success at these steps, r^c, wall time',
    )
    parser.add_argument(
        '--tasks',
        metavar='GLOB[,GLOB...]',
        help="only these tasks (e.g. 'pointmaze-*,antmaze-medium-*'), each with a row",
    )
    parser.add_argument('--into', metavar='FILE.md', help='write the tables and curves into this Markdown file')
    try:
        args = parser.parse_args(argv)
        if not os.path.isdir(args.runs):
            raise ota.UserError(f'{args.runs}: no such folder')
        print(
            report(
                args.runs,
                ota.load_hparams(),
                None if args.no_plots else args.plots or args.runs,
                args.at,
                args.tasks,
                args.into,
            )
        )
    except ota.UserError as e:
        print(f'report.py: error: {e}', file=sys.stderr)
        sys.exit(2)


if __name__ == '__main__':
    main()
