"""What several tools need beside ota.py, and ota.py itself does not: the argparse types of their whole-number flags,
and tools/diagnose.py's diagnostics.json read back with its fields' types checked (tools/report.py, tools/sweep_n.py).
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
