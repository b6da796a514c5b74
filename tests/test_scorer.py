"""The scorer's one-call path (:func:`service.core.scorer._score_block`) gives bit for
bit what its two-step path gives (errors, rolling and steady moments, the smoothed
reference's pairs), whatever the blocks, gaps, missing references and NaNs."""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from plant.sources import SimulatedRig
from service.core.config import ServiceConfig
from service.core.pipeline import RigPipeline
from service.core.scorer import Scorer

CFG = ServiceConfig(steady_start=0.3, metrics_window=0.4)
SRC = SimulatedRig(duration=1.5, seed=3)
(WHOLE,) = SRC.read(SRC.total)


def _blocks(whole, cuts: list[int]):
    """``whole`` in blocks of ``cuts`` samples, the rest in one."""
    i = 0
    for k in [*cuts, len(whole)]:
        if i >= len(whole):
            return
        yield dataclasses.replace(
            whole,
            seq=whole.seq + i,
            t=whole.t[i : i + k],
            y=whole.y[i : i + k],
            analytic=_cut(whole.analytic, i, k),
            truth=_cut(whole.truth, i, k),
        )
        i += k


def _cut(sig, i, k):
    if sig is None:
        return None
    return dataclasses.replace(sig, y=sig.y[i : i + k], v=sig.v[i : i + k], a=sig.a[i : i + k])


def _figures(scorer: Scorer) -> list[np.ndarray]:
    m = scorer.moments()
    return [a for figs in (m.rolling, m.steady, m.rolling_s, m.steady_s) for a in figs]


@settings(max_examples=40, deadline=None)
@given(
    cuts=st.lists(st.integers(1, 700), min_size=1, max_size=60),
    no_truth=st.booleans(),
    nan_at=st.lists(st.integers(0, 1499), max_size=4),
    resets=st.sets(st.integers(0, 59), max_size=3),
)
def test_one_call_scoring_is_bit_for_bit_the_two_step_scoring(cuts, no_truth, nan_at, resets):
    pipe = RigPipeline("rig0", CFG)  # estimates from the real estimators
    one, two = Scorer(CFG, pipe.bank.names), Scorer(CFG, pipe.bank.names)
    two._one_call = lambda n: False  # the two-step path only
    pipe.bank.start(WHOLE.h)
    for s in (one, two):
        s.start(WHOLE.h, ())
    y = WHOLE.y.copy()
    y[nan_at] = np.nan  # a NaN travels through every estimate, fit and window
    whole = dataclasses.replace(WHOLE, y=y, truth=None if no_truth else WHOLE.truth)
    for k, b in enumerate(_blocks(whole, cuts)):
        if k in resets:  # a gap: windows, fit and delay lines afresh
            for s in (one, two):
                s.reset()
            pipe.bank.reset()
        est = pipe.bank.estimate(b.y, b.t)
        e1 = one.score(b, est, "analytic")
        e2 = two.score(b, est, "analytic")
        np.testing.assert_array_equal(e1, e2)
        for a, c in zip(_figures(one), _figures(two), strict=True):
            np.testing.assert_array_equal(a, c)
    assert np.isfinite(one.moments().steady_s[0]).any()  # the smoothed pairs were scored
