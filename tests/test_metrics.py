"""Rolling and steady-state error metrics against brute force."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.core.metrics import FIRST_ROWS, RollingMoments, SteadyMoments, rolling_recompute


def _brute(e):
    ok = np.isfinite(e)
    x = e[ok]
    if x.size == 0:
        return np.nan, np.nan
    return np.mean(x**2), np.sqrt(np.mean((x - x.mean()) ** 2))


@pytest.mark.parametrize("chunk", [1, 7, 64, 500])
def test_rolling_matches_brute_force_with_nans(chunk):
    rng = np.random.default_rng(1)
    n, w = 3000, 250
    e = 0.3 + rng.standard_normal((n, 3))
    e[100:400, 1] = np.nan
    e[::17, 2] = np.nan
    r = RollingMoments(w, 3)
    for i in range(0, n, chunk):
        r.update(e[i : i + chunk])
        end = min(i + chunk, n)
        mse, std, cnt = r.mse_std()
        for j in range(3):
            bm, bs = _brute(e[max(0, end - w) : end, j])
            np.testing.assert_allclose([mse[j], std[j]], [bm, bs], rtol=1e-10, equal_nan=True)


@settings(max_examples=60, deadline=None)
@given(
    window=st.sampled_from([FIRST_ROWS + 1, 600, 5000]),
    chunks=st.lists(
        st.one_of(st.integers(1, 40), st.sampled_from([FIRST_ROWS, 2 * FIRST_ROWS, 970])),
        min_size=1,
        max_size=30,
    ),
)
def test_rolling_is_the_last_window_whatever_the_chunks(window, chunks):
    """While its ring grows to the window (from FIRST_ROWS rows), a chunk that ends on
    the ring's last row must not wrap it: the window would be the ring's size."""
    rng = np.random.default_rng(len(chunks))
    e = rng.standard_normal((sum(chunks), 2))
    e[::13, 1] = np.nan
    r = RollingMoments(window, 2)
    end = 0
    for n in chunks:
        r.update(e[end : end + n])
        end += n
        mse, std, cnt = r.mse_std()
        for j in range(2):
            part = e[max(0, end - window) : end, j]
            assert cnt[j] == np.isfinite(part).sum()
            np.testing.assert_allclose([mse[j], std[j]], _brute(part), rtol=1e-9, equal_nan=True)


def test_rolling_window_of_nans_is_nan():
    r = RollingMoments(10, 1)
    r.update(np.full((20, 1), np.nan))
    mse, std, cnt = r.mse_std()
    assert np.isnan(mse[0]) and np.isnan(std[0]) and cnt[0] == 0


def test_steady_state_is_the_study_formula():
    rng = np.random.default_rng(2)
    t = np.arange(20000) * 1e-3
    e = 0.05 + 0.2 * rng.standard_normal((t.size, 2))
    e[:300, 0] = np.nan  # warm-up
    s = SteadyMoments(5.0, 2)
    for i in range(0, t.size, 333):
        s.update(t[i : i + 333], e[i : i + 333])
    mse, std, n = s.mse_std()
    sel = e[t >= 5.0]
    np.testing.assert_allclose(mse, np.mean(sel**2, axis=0), rtol=1e-12)
    np.testing.assert_allclose(std, np.std(sel, axis=0), rtol=1e-10)
    assert list(n) == [15000, 15000]


def test_steady_state_before_start_is_nan():
    s = SteadyMoments(5.0, 1)
    s.update(np.arange(10) * 1e-3, np.ones((10, 1)))
    mse, std, n = s.mse_std()
    assert np.isnan(mse[0]) and n[0] == 0


def test_a_gap_in_the_loop_keeps_its_steady_figures_and_restarts_its_filter():
    from service.core.metrics import LoopMetrics

    h = 1e-3
    t = np.arange(4000) * h
    e = 1e-3 * np.sin(2 * np.pi * 20 * t)
    u = np.cos(2 * np.pi * 3 * t)
    parts = LoopMetrics(h, 500, 1.0)
    parts.update(t[:2000], u[:2000], e[:2000])
    parts.reset()  # a gap: the second half as a fresh stream of the same loop
    parts.update(t[2000:], u[2000:], e[2000:])
    fresh = LoopMetrics(h, 500, 1.0)
    fresh.update(t[2000:], u[2000:], e[2000:])
    # the rolling figures (and the filter) are the fresh stream's; the steady ones cover
    # both halves from steady_start on
    got, new = parts.figures(), fresh.figures()
    assert got["rms_chattering"]["rolling"] == new["rms_chattering"]["rolling"]
    assert got["valve_tv"]["rolling"] == new["valve_tv"]["rolling"]
    assert parts.steady.mse_std()[2][0] == 3000 == 1000 + fresh.steady.mse_std()[2][0]
    want = np.sqrt(np.mean(e[t >= 1.0] ** 2))
    assert got["rms_tracking"]["steady"] == pytest.approx(want, rel=1e-9)


def test_the_exact_recompute_is_the_shifted_sums_of_the_finite_values():
    ring = np.random.default_rng(3).normal(2.0, 0.1, (1000, 4))
    ring[::3, 1] = np.nan
    ring[:, 2] = np.nan  # a channel with nothing in its window: shift 0, sums 0
    ring[5, 3] = np.inf
    shift, s1, s2, count = (np.full(4, 7.0) for _ in range(4))
    rolling_recompute(ring, shift, s1, s2, count)
    finite = np.isfinite(ring)
    want_count = finite.sum(axis=0)
    np.testing.assert_array_equal(count, want_count)
    x = np.where(finite, ring, 0.0)
    with np.errstate(invalid="ignore"):
        want_shift = np.where(want_count > 0, x.sum(axis=0) / want_count, 0.0)
    d = np.where(finite, ring - want_shift, 0.0)
    np.testing.assert_allclose(shift, want_shift, rtol=1e-13)
    np.testing.assert_allclose(s1, d.sum(axis=0), atol=1e-11)
    np.testing.assert_allclose(s2, (d * d).sum(axis=0), rtol=1e-12)
    assert shift[2] == s1[2] == s2[2] == count[2] == 0.0
