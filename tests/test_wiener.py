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
    n = estimators.DERIVATIVE_ORDER[quantity]
    want = np.full(200, np.nan)
    for k in range(8, 200):
        want[k] = sum(w[i] * y[k - i] for i in range(9)) / H**n
    np.testing.assert_allclose(getattr(out, quantity), want, rtol=1e-12, atol=1e-9)
    other = "acceleration" if quantity == "velocity" else "velocity"
    assert np.isnan(getattr(out, other)).all()
    np.testing.assert_array_equal(out.position[8:], y[8 - lag : 200 - lag])
    assert est.delay == lag * H


def _explained(w_true, lag, n=3000, seed=5):
    """Random input and the target ``w_true`` gives exactly (m/s, at ``k - lag``)."""
    y = np.random.default_rng(seed).standard_normal(n)
    taps = len(w_true)
    v = np.full(n, np.nan)
    for k in range(taps - 1, n):
        v[k - lag] = w_true @ y[k - taps + 1 : k + 1][::-1] / H
    return y, v


@pytest.mark.parametrize("exact", [False, True])
def test_the_fit_recovers_taps_that_explain_the_target_exactly(exact):
    w_true = np.random.default_rng(6).standard_normal(30)
    if exact:  # taps exact on constants and ramps: the constraint is then no cost
        A, c = wiener.moments(30, "velocity")
        w_true -= A.T @ np.linalg.solve(A @ A.T, A @ w_true - c)
    lag = 4
    y, v = _explained(w_true, lag)
    w = wiener.fit(y, v, H, 30, lag, np.arange(40, 3000), ridge=1e-14, exact=exact)
    np.testing.assert_allclose(w, w_true, rtol=0, atol=1e-9)


@pytest.mark.parametrize("quantity", ["velocity", "acceleration"])
def test_exact_taps_give_zero_on_a_constant_and_the_derivative_of_a_polynomial(quantity):
    w = np.random.default_rng(7).standard_normal(25)
    A, c = wiener.moments(25, quantity)
    w -= A.T @ np.linalg.solve(A @ A.T, A @ w - c)
    t = np.arange(300) * H
    est = estimators.create("wiener_fir", H, weights=tuple(w), lag_samples=5, quantity=quantity)
    n = estimators.DERIVATIVE_ORDER[quantity]
    # y = 0.3 + 0.2 t (+ 0.7 t^2 for acceleration): the derivative at t - 5 h, exactly
    y = 0.3 + 0.2 * t + (0.7 * t**2 if n == 2 else 0.0)
    want = np.full(300, 0.2 if n == 1 else 1.4)
    np.testing.assert_allclose(getattr(est.update(y), quantity)[24:], want[24:], atol=1e-6)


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
    """The held-out prediction of each block is the constrained fit on the other four,
    solved here independently (the KKT system)."""
    rng = np.random.default_rng(2)
    y = rng.standard_normal(700)
    taps = 6
    rows = np.arange(taps - 1, 700)
    X = wiener.design(y, taps, rows)
    b = X @ rng.standard_normal(taps) + 0.1 * rng.standard_normal(len(rows))
    sse, ridge, pred, gram, xtb = fitted.cross_validated(y, taps, rows, b, "velocity")
    np.testing.assert_allclose(gram, X.T @ X, rtol=1e-12)
    A, c = wiener.moments(taps, "velocity")
    for f in np.array_split(np.arange(len(rows)), fitted.FOLDS):
        keep = np.setdiff1d(np.arange(len(rows)), f)
        g = X[keep].T @ X[keep]
        kkt = np.block(
            [[g + ridge * np.mean(np.diag(g)) * np.eye(taps), A.T], [A, np.zeros((2, 2))]]
        )
        w = np.linalg.solve(kkt, np.concatenate((X[keep].T @ b[keep], c)))[:taps]
        np.testing.assert_allclose(pred[f], X[f] @ w, rtol=1e-8, atol=1e-12)
    assert sse == pytest.approx(float(np.sum((pred - b) ** 2)))
    assert math.isfinite(sse)


def test_tune_leaves_the_fitted_fir_out_against_the_smoothed_reference(tmp_path, capsys):
    from service.cli import main

    argv = ["tune", "--duration", "2", "--steady-start", "1", "--reference", "smoothed"]
    argv += ["--max-delay", "0.02", "--smoothed-window", "0.02", "--out", str(tmp_path / "t.toml")]
    assert main([*argv, "--methods", "backward", "delayed"]) == 0
    out = capsys.readouterr().out
    assert "(wiener_fir left out: fitted, it needs a truth or analytic reference)" in out
    assert "kalman_smoother" in out and "\nwiener_fir " not in out
    (tmp_path / "t.toml").unlink()
    assert main([*argv, "--methods", "wiener_fir"]) == 2  # named: refused, with why
    err = capsys.readouterr().err
    assert "against the smoothed reference it would learn that filter itself" in err
    assert not (tmp_path / "t.toml").exists()


def test_taps_fitted_at_one_period_are_refused_at_another():
    t, y, v = _two_tones(n=3000)
    r = tune.tune_all(y, H, v, "velocity", t >= 1.0, ["wiener_fir"], 0.01)[0]
    assert r.settings["fit_h"] == H
    estimators.create("wiener_fir", H, **r.settings)
    with pytest.raises(ValueError, match="fit_h = 0.001 s: these taps were fitted at that"):
        estimators.create("wiener_fir", 2e-3, **r.settings)


def test_bounds_do_not_apply_to_the_fitted_fir():
    t, y, v = _two_tones(n=2000)
    with pytest.raises(ValueError, match="wiener_fir is fitted, not searched"):
        tune.tune_all(
            y, H, v, "velocity", t >= 1.0, ["wiener_fir"], 0.01, ["wiener_fir.lag_samples=0:5"]
        )
    # an unqualified bound is for the searched methods that have it
    res = tune.tune_all(
        y, H, v, "velocity", t >= 1.0, ["kalman_smoother", "wiener_fir"], 0.01, ["lag_samples=0:5"]
    )
    assert res[0].params["lag_samples"] <= 5 and res[1].settings["lag_samples"] == 10
