"""Tests of tools/bench.py: what it times is what ota.py trains (its figures are printed, never asserted)."""

import dataclasses

import jax
import numpy as np

import ota
from conftest import make_cfg
from tools import bench


def trained_params(carry):
    return jax.tree.leaves(carry.state.params)


def test_bench_times_the_updates_that_train_runs_in_the_calls_that_train_makes(many_trajectories, monkeypatch):
    """ota_program's timed function runs `steps` updates of every seed, carried from one to the next, in the calls
    that ota.updates_per_call sizes: one call of all of them, or (pixels on a CPU, one_update_per_call) one call per
    update. Either way it ends where ota.train_chunk's updates of the same seeds end."""
    steps = 3
    for one_per_call in (False, True):
        cfg = make_cfg(batch_size=32 + one_per_call)  # another static key: train_chunk is traced again
        monkeypatch.setattr(ota, 'one_update_per_call', lambda cfg, flag=one_per_call: flag)
        run, _, _, flops = bench.ota_program(cfg, many_trajectories, (4,), 3, 2, steps, flops=False)
        timed = run()
        assert flops is None and np.asarray(timed.state.step).tolist() == [steps, steps], one_per_call
        carry = ota.init_carry([dataclasses.replace(cfg, seed=s) for s in range(2)], (4,), 3, many_trajectories)
        for _ in range(steps if one_per_call else 1):
            carry = ota.train_chunk(carry, many_trajectories, steps, cfg)
        assert np.asarray(carry.state.step).tolist() == [steps, steps]
        for a, b in zip(trained_params(timed), trained_params(carry)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
