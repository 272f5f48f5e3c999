"""Tests of tools/mutants.py."""

import os

import pytest

from conftest import HERE


def test_every_mutant_changes_one_place_of_ota_py_and_its_catcher_is_read_back():
    from tools import mutants

    names = [m.name for m in mutants.MUTANTS]
    assert len(names) == len(set(names)) >= 20
    for mutant in mutants.MUTANTS:
        source = open(os.path.join(HERE, mutant.path)).read()
        mutated = mutants.mutate(source, mutant)  # ValueError unless the text is there exactly once
        assert mutated != source, mutant.name
        compile(mutated, 'ota.py', 'exec')
        assert os.path.exists(os.path.join(HERE, mutants.tests_beside(mutant.path))), mutant.name
    assert mutants.tests_beside('ota.py') == 'test_ota.py'
    assert mutants.tests_beside('tools/report.py') == os.path.join('tools', 'test_report.py')
    folded = 'def f(x):\n    return g(\n        x,\n        2 * x,\n    )\n\n\ndef h(x):\n    return g(x, 2 * x)\n'
    mutated = mutants.mutate(folded, mutants.Mutant('folded', 'f', 'g(x, 2 * x', 'g(x, 3 * x', ''))
    assert mutated == 'def f(x):\n    return g(x, 3 * x,\n    )\n\n\ndef h(x):\n    return g(x, 2 * x)\n'
    with pytest.raises(ValueError, match='occurs 0 times'):
        mutants.mutate(
            open(os.path.join(HERE, 'ota.py')).read(), mutants.Mutant('stale', 'option_target', 'no such text', '', '')
        )
    output = (
        '..F\n=== short test summary info ===\nFAILED test_ota.py::test_value_loss_on_hand_set_heads - '
        'AssertionError: Not equal\n!!! stopping after 1 failures !!!\n1 failed, 12 passed in 9.1s\n'
    )
    assert mutants.first_failure(output) == ('test_value_loss_on_hand_set_heads', 'AssertionError: Not equal')
    assert mutants.first_failure('ERROR test_ota.py::test_x\n') == ('test_x', 'error')
    assert mutants.first_failure('12 passed in 3.0s\n') is None
    assert mutants.first_failure('FAILED test_ota.py::test_v[a-within noise (+1.0 ± 1.0)] - AssertionError: x\n') == (
        'test_v',
        'AssertionError: x',
    )  # parameters with spaces
