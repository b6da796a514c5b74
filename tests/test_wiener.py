"""The fitted Wiener FIR: its equation exactly, the least-squares fit exactly, the
tuner's cross-validated fit (honest against a fresh run, dead targets refused) and its
tuned config loaded back."""

from __future__ import annotations

import math

import numpy as np
import pytest

import estimators
from estimators import wiener
from service.lab import fitted, tune

H = 1e-3


def _two_tones(n=6000, sigma=0.01, seed=1):
    """A repeating motion (two tones, m) with white noise, and its velocity (m/s)."""
    t = np.arange(n) * H
    w1, w2 = 2 * np.pi * 1.0, 2 * np.pi * 1.7
    x = 0.3 * np.sin(w1 * t) + 0.2 * np.sin(w2 * t + 0.4)
    v = 0.3 * w1 * np.cos(w1 * t) + 0.2 * w2 * np.cos(w2 * t + 0.4)
    return t, x + sigma * np.random.default_rng(seed).standard_normal(n), v


@pytest.mark.parametrize(
    ("quantity", "lag"), [("velocity", 0), ("velocity", 6), ("acceleration", 3)]
)
def test_the_estimate_is_its_equation_of_the_input_that_many_samples_back(quantity, lag):
    rng = np.random.default_rng(4)
    w = rng.standard_normal(9)
    y = rng.standard_normal(200)
    est = estimators.create("wiener_fir", H, weights=tuple(w), lag_samples=lag, quantity=quantity)
    out = est.update(y)
    n = wiener.ORDER[quantity]
    want = np.full(200, np.nan)
    for k in range(8, 200):
        want[k] = sum(w[i] * y[k - i] for i in range(9)) / H**n
    np.testing.assert_allclose(getattr(out, quantity), want, rtol=1e-12, atol=1e-9)
    other = "acceleration" if quantity == "velocity" else "velocity"
    assert np.isnan(getattr(out, other)).all()
    np.testing.assert_array_equal(out.position[8:], y[8 - lag : 200 - lag])
    assert est.delay == lag * H


def test_the_fit_recovers_taps_that_explain_the_target_exactly():
    rng = np.random.default_rng(5)
    w_true = rng.standard_normal(30)
    y = rng.standard_normal(3000)
    lag = 4
    v = np.full(3000, np.nan)  # the target at k - lag, given the window ending at k
    for k in range(29, 3000):
        v[k - lag] = w_true @ y[k : k - 30 : -1] / H if k >= 30 else w_true @ y[k::-1] / H
    rows = np.arange(40, 3000)
    w = wiener.fit(y, v, H, 30, lag, rows, ridge=1e-14)
    np.testing.assert_allclose(w, w_true, rtol=0, atol=1e-9)


def test_on_a_repeating_motion_the_fit_beats_the_smoothers_and_holds_on_the_next_run():
    t, y, v = _two_tones()
    _, y_next, _ = _two_tones(seed=2)
    sel = t >= 1.0
    res = {
        r.method: r
        for r in tune.tune_all(y, H, v, "velocity", sel, ["kalman_smoother", "wiener_fir"], 0.05)
    }
    fir, smoother = res["wiener_fir"], res["kalman_smoother"]
    assert fir.found and fir.delay_s == pytest.approx(0.05)
    assert fir.mse < 0.25 * smoother.mse, (fir.mse, smoother.mse)
    # the reported (cross-validated) MSE is what a fresh run of the motion gets
    obj = tune.Objective(y_next, H, v, "velocity", sel, "wiener_fir", max_lag=50)
    next_run = obj(fir.params)
    assert 0.5 * fir.mse < next_run < 1.5 * fir.mse, (fir.mse, next_run)
    assert any("cross-validated" in e for e in fir.edges)
    estimators.create("wiener_fir", H, **fir.settings)  # a setting the estimator accepts


def test_a_target_the_input_does_not_explain_is_never_fitted():
    t, y, _ = _two_tones(n=3000)
    unrelated = np.random.default_rng(9).standard_normal(3000)
    r = tune.tune_all(y, H, unrelated, "velocity", t >= 1.0, ["wiener_fir"], 0.02)[0]
    assert not r.found and r.dead > 0


def test_the_windows_tried_are_log_spaced_up_to_the_history():
    ws = fitted.pasts(1000)
    assert ws[0] == fitted.MIN_PAST and ws[-1] == 1000 and len(ws) == fitted.PASTS
    step = (1000 / fitted.MIN_PAST) ** (1 / (fitted.PASTS - 1))  # 1.71
    ratios = np.array(ws[1:]) / np.array(ws[:-1])
    assert np.all(np.abs(ratios / step - 1) < 0.1), ratios
    assert fitted.pasts(3) == [3]


def test_cross_validation_holds_out_blocks_of_time():
    """The held-out prediction of each block uses the fit on the other four, exactly."""
    rng = np.random.default_rng(2)
    X = rng.standard_normal((500, 6))
    b = X @ rng.standard_normal(6) + 0.1 * rng.standard_normal(500)
    sse, ridge, pred = fitted.cross_validated(X, b)
    folds = np.array_split(np.arange(500), fitted.FOLDS)
    for f in folds:
        keep = np.setdiff1d(np.arange(500), f)
        g = X[keep].T @ X[keep]
        w = np.linalg.solve(g + ridge * np.mean(np.diag(g)) * np.eye(6), X[keep].T @ b[keep])
        np.testing.assert_allclose(pred[f], X[f] @ w, rtol=1e-9)
    assert sse == pytest.approx(float(np.sum((pred - b) ** 2)))
    assert math.isfinite(sse)
