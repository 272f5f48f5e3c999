"""What several tools need beside ota.py, and ota.py itself does not: the argparse types of their whole-number flags,
tools/diagnose.py's diagnostics.json read back with its fields' types checked (tools/report.py, tools/sweep_n.py),
summary.json read back with its success checked as a figure of the tables, and files written whole.
"""

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import ota  # noqa: E402

DIAGNOSTICS_FIELDS = dict(mean_r_c=(int, float), checkpoint_step=(int,), k=(int,), smoothing_window=(int,))


def at_least(least):
    """The argparse type of a whole-number flag of at least `least`."""

    def whole_number(text):
        if not text.strip().lstrip('-').isdigit() or int(text) < least:
            raise argparse.ArgumentTypeError(f'{text!r}: give a whole number of at least {least}')
        return int(text)

    return whole_number


def seed_number(text):
    """The argparse type of a --seed: a whole number from 0 to ota.SEED_LIMIT - 1."""
    if not text.strip().isdigit() or int(text) >= ota.SEED_LIMIT:
        raise argparse.ArgumentTypeError(f'{text!r} is not a seed: give a whole number from 0 to {ota.SEED_LIMIT - 1}')
    return int(text)


def read_diagnostics(run_dir):
    """A run folder's diagnostics.json, as ota.read_summary reads a summary ({} where there is none; UserError where
    it is damaged), with the types of the fields that the tools read (DIAGNOSTICS_FIELDS) checked."""
    content = ota.read_summary(run_dir, 'diagnostics.json')
    ota.check_types(os.path.join(run_dir, 'diagnostics.json'), content, DIAGNOSTICS_FIELDS)
    return content


def read_summary(run_dir):
    """A run folder's summary.json as ota.read_summary reads it (types checked, nested fields included), with its
    success, where it has one, a fraction from 0 to 1: a NaN or an infinity there is no figure for a table."""
    summary = ota.read_summary(run_dir)
    success = summary.get('success')
    if success is not None and not 0 <= success <= 1:
        raise ota.UserError(
            f'{os.path.join(run_dir, "summary.json")}: its success is {success}, not a fraction from 0 to 1: the file '
            'is damaged'
        )
    return summary


def check_rates(path, rows):
    """eval.csv's rows (ota.read_log's, as floats): a success column, and every figure but the step a fraction
    from 0 to 1 (the success and each goal's); UserError naming the file, the step and the column otherwise."""
    if rows and 'success' not in rows[0]:
        raise ota.UserError(f'{path} has no success column (its header is {",".join(rows[0])!r}): the file is damaged')
    for row in rows:
        for name, value in row.items():
            if name != 'step' and not 0 <= value <= 1:
                raise ota.UserError(
                    f'{path} at step {row["step"]:.0f}: its {name} is {value}, not a fraction from 0 to 1: the file is '
                    'damaged'
                )


def write_whole(path, write, binary=False):
    """Write a file through write(f) into path + '.tmp', then rename it: the file whole, or as it was and no partial
    file beside it (a full disk, a stop). OSError is raised as it came, for the caller to word."""
    try:
        with open(path + '.tmp', 'wb' if binary else 'w') as f:
            write(f)
        os.replace(path + '.tmp', path)
    except BaseException:
        ota.remove_if_there(path + '.tmp')
        raise


def write_json(path, content, tool):
    """ota.write_json (whole, or the old file), with a full disk or a folder that cannot be written as one line."""
    try:
        ota.write_json(path, content)
    except OSError as e:
        raise ota.UserError(f'cannot write {path} ({e.strerror}); {tool}') from None


def check_writable(folder, name, why):
    """Refuse, before any work, a folder where the file `name` cannot be written (read-only, missing, full), in one
    line ending in `why`: the temporary file that the writing goes through is made and removed again."""
    probe = os.path.join(folder, name + '.tmp')
    try:
        open(probe, 'a').close()
        os.remove(probe)
    except OSError as e:
        raise ota.UserError(f'cannot write {os.path.join(folder, name)} ({e.strerror}); {why}') from None
