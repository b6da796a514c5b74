"""The status's recent sampling steps (service/core/steps.py)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from service.core.steps import MEDIAN_EVERY, StepLog


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(1, 40), min_size=1, max_size=60), st.integers(0, 2**32 - 1))
def test_the_steps_are_those_between_the_times_kept_in_order(blocks, seed):
    """Whatever the blocks, wrapped or not: the steps are exactly those between the last
    ``capacity`` times (as a multiset), min and max of them all."""
    rng = np.random.default_rng(seed)
    log, cap = StepLog(capacity=64), 64
    t = np.cumsum(rng.uniform(1e-4, 2e-3, sum(blocks)))
    at = 0
    for n in blocks:
        log.push(t[at : at + n])
        at += n
        kept = t[max(0, at - cap) : at]
        want = np.sort(np.diff(kept))
        np.testing.assert_array_equal(np.sort(log.steps()), want)
        got = log.summary()
        if len(kept) < 2:
            assert got is None
        else:
            assert (got["min"], got["max"], got["n"]) == (want[0], want[-1], len(want))


def test_the_median_is_retaken_every_median_every_samples_and_a_pause_shows_at_once():
    log = StepLog()
    log.push(np.arange(100) * 1e-3)
    first = log.summary()["median"]
    assert abs(first - 1e-3) < 1e-12
    t = 99e-3 + np.arange(1, MEDIAN_EVERY) * 2e-3  # the step doubles
    log.push(t)
    assert log.summary()["median"] == first  # (MEDIAN_EVERY - 1 samples since)
    log.push(t[-1:] + 0.5)  # a pause: the max at once
    got = log.summary()
    assert abs(got["max"] - 0.5) < 1e-12
    assert abs(got["median"] - 2e-3) < 1e-12  # retaken: most steps are 2 ms now
