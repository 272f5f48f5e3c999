"""A results table of run folders, like the paper's tab:main-result: success (%) as mean +- std over finished
seeds, with unfinished and diverged runs counted apart, never as zeros.

    python tools/report.py runs
"""
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import ota  # noqa: E402


def report(folder, hparams):
    """A Markdown table like the paper's tab:main-result from every run folder under `folder`: success (%) as mean
    +- std over finished seeds, with unfinished and diverged runs counted apart, never as zeros."""
    runs = {}
    for root, _, files in sorted(os.walk(folder)):
        if 'config.json' not in files:
            continue
        with open(os.path.join(root, 'config.json')) as f:
            config = json.load(f)
        summary = {}
        try:
            with open(os.path.join(root, 'summary.json')) as f:
                summary = json.load(f)
        except (OSError, ValueError):   # none yet, or cut short: the run counts as unfinished
            pass
        variant = config['agent'] + ''.join(f'-{x}' for x in (config.get('preset'),) if x)
        if config.get('value_target') not in (None, 'option', 'onestep'):
            variant += f"-{config['value_target']}{config['n']}"
        runs.setdefault((config['task'], variant), []).append(
            (summary.get('status', 'unfinished'), summary.get('success')))
    variants = ['ota', 'hiql'] + sorted({v for _, v in runs} - {'ota', 'hiql'})

    def cell(results):
        done = [100 * success for status, success in results if status == 'finished' and success is not None]
        others = [status if status != 'finished' else 'unevaluated' for status, success in results
                  if status != 'finished' or success is None]
        text = f'{np.mean(done):.1f} ± {np.std(done):.1f} ({len(done)})' if done else ''
        text += ''.join(f', {others.count(s)} {s}' for s in sorted(set(others)))
        return text.strip(', ') or 'missing'

    lines = ['| task | ' + ' | '.join(f'{v} (seeds)' for v in variants) + ' | paper OTA | paper HIQL |',
             '|' + ' --- |' * (len(variants) + 3)]
    for task, entry in hparams.items():
        cells = [cell(runs.get((task, v), [])) for v in variants]
        lines.append(f"| {task} | {' | '.join(cells)} | {entry['paper']['ota']} | {entry['paper']['hiql']} |")
    unknown = sorted({task for task, _ in runs} - set(hparams))
    return '\n'.join(lines + [f'(runs of unknown tasks ignored: {", ".join(unknown)})'] * bool(unknown))


def main(argv=None):
    parser = ota.Parser(description='Print a Markdown results table of the runs under a folder.')
    parser.add_argument('runs', help='a folder that holds run folders (at any depth)')
    try:
        args = parser.parse_args(argv)
        if not os.path.isdir(args.runs):
            raise ota.UserError(f'{args.runs}: no such folder')
        print(report(args.runs, ota.load_hparams()))
    except ota.UserError as e:
        print(f'report.py: error: {e}', file=sys.stderr)
        sys.exit(2)


if __name__ == '__main__':
    main()
