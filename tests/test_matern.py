"""The Matérn fixed-lag smoother bank: its prior (sampled exactly, the stated stationary
velocity variance), its limits (one level; alpha -> 0 is the constant-acceleration
smoother), the bank against an independent computation, streaming, restarts, refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are, solve_discrete_lyapunov

import estimators
from estimators import matern
from service.lab import tune

H = 1e-3


def _signal(n=3000, sigma=0.01, seed=4):
    t = np.arange(n) * H
    clean = 1.0 - np.exp(-3 * t) + 0.2 * np.sin(5 * t)  # a move that settles, and a wobble
    return clean + sigma * np.random.default_rng(seed).standard_normal(n)


@pytest.mark.parametrize("order", [1, 2, 3, 4])
@pytest.mark.parametrize("alpha", [0.5, 7.0, 60.0])
def test_sigma_is_the_velocity_stationary_std(order, alpha):
    """The sampled velocity block (states 1..k) has the stationary covariance whose
    [0, 0] entry is sigma^2: ``P = F P F^T + Q`` (discrete Lyapunov)."""
    sigma = 0.3
    q = matern.white_noise_density(sigma, alpha, order)
    F, Q = matern.sampled_model(H, alpha, order, q)
    P = solve_discrete_lyapunov(F[1:, 1:], Q[1:, 1:])
    assert P[0, 0] == pytest.approx(sigma**2, rel=1e-6)


def test_order_one_is_the_integrated_ornstein_uhlenbeck_model_in_closed_form():
    alpha, q, h = 4.0, 2.5, 0.01
    F, Q = matern.sampled_model(h, alpha, 1, q)
    e1, e2 = math.exp(-alpha * h), math.exp(-2 * alpha * h)
    np.testing.assert_allclose(F, [[1.0, (1 - e1) / alpha], [0.0, e1]], rtol=1e-12)
    qvv = q * (1 - e2) / (2 * alpha)
    qpv = q / alpha * ((1 - e1) / alpha - (1 - e2) / (2 * alpha))
    qpp = q / alpha**2 * (h - 2 * (1 - e1) / alpha + (1 - e2) / (2 * alpha))
    np.testing.assert_allclose(Q, [[qpp, qpv], [qpv, qvv]], rtol=1e-8)


def test_order_two_as_alpha_vanishes_is_the_constant_acceleration_smoother():
    """``(d/dt + alpha)^2 v = w`` tends to ``v'' = w`` (white jerk of density ``q``):
    one level with ``alpha = 1e-3`` 1/s (its lower limit) gives ``kalman_smoother``'s
    estimate to 1e-4 of its scale (the prior's pull over the filter's memory)."""
    y = _signal(sigma=1e-3)
    q, r, alpha = 1e3, 1e-6, 1e-3
    sigma = math.sqrt(q / matern.white_noise_density(1.0, alpha, 2))
    want = estimators.differentiate(y, H, "kalman_smoother", q=q, r=r, lag_samples=15)
    got = estimators.differentiate(
        y, H, "matern_smoother", order=2, alpha=alpha, sigma=sigma, r=r, lag_samples=15, levels=1
    )
    for name in estimators.QUANTITIES:
        a, b = getattr(got, name), getattr(want, name)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        ok = np.isfinite(b)
        np.testing.assert_allclose(a[ok], b[ok], rtol=0, atol=1e-4 * np.abs(b[ok]).max())


def _reference(y, h, order, alpha, sigma, r, lag, levels, window):
    """The bank as the module's docstring writes it, with numpy and scipy only: each level's
    steady-state filter (gain from the DARE), its smoothed state ``x(k-L|k)`` from RTS
    backward passes over the lag, the evidence as a cumulative sum."""
    n = len(y)
    V = np.full((levels, n), np.nan)
    LL = np.zeros((levels, n))
    for j in range(levels):
        s_j = sigma * 10 ** (-j / 2)
        F, Q = matern.sampled_model(h, alpha, order, matern.white_noise_density(s_j, alpha, order))
        d = F.shape[0]
        C = np.zeros((1, d))
        C[0, 0] = 1
        Pm = solve_discrete_are(F.T, C.T, Q, np.array([[r]]))
        S = Pm[0, 0] + r
        K = Pm[:, 0] / S
        P = Pm - np.outer(K, Pm[0])
        J = P @ F.T @ np.linalg.inv(Pm)  # the RTS smoother gain
        X = np.zeros((n, d))
        x = np.zeros(d)
        x[0] = y[0]
        X[0] = x
        for k in range(1, n):
            xp = F @ x
            e = y[k] - xp[0]
            x = xp + K * e
            X[k] = x
            LL[j, k] = -0.5 * (math.log(S) + min(e * e / S, 1e4))
        for k in range(lag, n):
            xs = X[k].copy()
            for i in range(k - 1, k - lag - 1, -1):
                xs = X[i] + J @ (xs - F @ X[i])
            V[j, k] = xs[1]
    cs = np.cumsum(LL, axis=1)
    out = np.full(n, np.nan)
    for k in range(lag, n):
        lam = cs[:, k] - (cs[:, k - window] if k >= window else 0.0)
        w = np.exp(lam - lam.max())
        out[k] = (w / w.sum()) @ V[:, k]
    return out


@pytest.mark.parametrize(
    ("order", "alpha", "sigma", "r", "lag", "levels", "window", "rtol"),
    [
        (1, 6.0, 0.2, 1e-4, 0, 3, 40, 1e-7),
        (3, 6.0, 0.2, 1e-4, 12, 4, 25, 1e-7),
        # where the unbalanced DARE gave a wrong solution (gains ~1e-17); the reference's
        # RTS gain inverts an ill-conditioned P^- there (1e-4: not a gain of ~0)
        (2, 0.05, 1e-3, 1e-6, 5, 6, 50, 1e-4),
    ],
)
def test_the_bank_equals_the_docstring_computed_independently(
    order, alpha, sigma, r, lag, levels, window, rtol
):
    y = _signal(n=600)
    y[300] += 50.0  # an outlier: its weight in the evidence is capped (100 sd)
    kw = dict(order=order, alpha=alpha, sigma=sigma, r=r, lag_samples=lag)
    got = estimators.differentiate(
        y, H, "matern_smoother", **kw, levels=levels, window_samples=window
    )
    want = _reference(y, H, order, alpha, sigma, r, lag, levels, window)
    np.testing.assert_array_equal(np.isnan(got.velocity), np.isnan(want))
    ok = np.isfinite(want)
    np.testing.assert_allclose(got.velocity[ok], want[ok], rtol=rtol, atol=1e-9)


def test_levels_adapt_to_a_move_then_a_rest():
    """A move that stops: the bank's weights follow it, so it beats its own top level
    alone (busy-level noise at rest) and its bottom level alone (lagging the move)."""
    t = np.arange(6000) * H
    v = np.where(t < 1.5, np.sin(np.pi * t / 1.5) ** 2, 0.0)  # m/s: one move, then rest
    pos = np.cumsum(v) * H
    y = pos + 1e-3 * np.random.default_rng(1).standard_normal(len(t))
    kw = dict(order=2, alpha=3.0, sigma=1.0, r=1e-6, lag_samples=20)
    lag = 20

    def mse(**extra):
        est = estimators.differentiate(y, H, "matern_smoother", **{**kw, **extra}).velocity
        return np.mean((est[1000 + lag :] - v[1000 : len(t) - lag]) ** 2)

    bank = mse(levels=6)
    top = mse(levels=1)
    bottom = mse(levels=1, sigma=1.0 * 10 ** (-5 / 2))
    assert bank < 0.7 * min(top, bottom), (bank, top, bottom)


def test_streams_like_batch_restarts_after_a_gap_and_states_its_delay():
    y = _signal(n=1500)
    y[700] = np.nan
    kw = dict(order=3, alpha=5.0, sigma=0.3, r=1e-4, lag_samples=30, window_samples=100)
    batch = estimators.differentiate(y, H, "matern_smoother", **kw)
    est = estimators.create("matern_smoother", H, **kw)
    assert est.delay == pytest.approx(30 * H)
    cuts = np.sort(np.random.default_rng(2).choice(np.arange(1, 1500), 60, replace=False))
    parts = [est.update(p) for p in np.split(y, cuts)]
    for name in estimators.QUANTITIES:
        got = np.concatenate([getattr(p, name) for p in parts])
        np.testing.assert_array_equal(got, getattr(batch, name))
    v = batch.velocity
    assert np.isnan(v[:30]).all() and np.isfinite(v[30:700]).all()
    assert np.isnan(v[700:731]).all() and np.isfinite(v[731:]).all()
    fresh = estimators.differentiate(y[701:], H, "matern_smoother", **kw).velocity
    np.testing.assert_array_equal(v[701:], fresh)  # after the gap: as from a fresh start


def test_every_level_has_the_stabilising_steady_state_gain():
    """Each level's gain makes ``F (I - K C)`` stable and is the balanced DARE's (a
    finite solver output is not always the solution: a gain of ~1e-17 ignored the data)."""
    e = estimators.create("matern_smoother", H, order=2, alpha=0.05, sigma=1e-3, r=1e-6)
    F = e.transition
    for j, K in enumerate(e.filter_gains):
        s_j = 1e-3 * 10 ** (-j / 2)
        Q = matern.sampled_model(H, 0.05, 2, matern.white_noise_density(s_j, 0.05, 2))[1]
        C = np.array([[1.0, 0.0, 0.0]])
        Pm = solve_discrete_are(F.T, C.T, Q, np.array([[1e-6]]), balanced=True)
        np.testing.assert_allclose(K, Pm[:, 0] / (Pm[0, 0] + 1e-6), rtol=1e-6)
        assert np.abs(np.linalg.eigvals(F - np.outer(F @ K, C[0]))).max() < 1.0


def test_order_one_acceleration_is_the_prior_mean():
    y = _signal(n=800)
    e = estimators.differentiate(y, H, "matern_smoother", order=1, alpha=4.0, lag_samples=5)
    ok = np.isfinite(e.velocity)
    np.testing.assert_allclose(e.acceleration[ok], -4.0 * e.velocity[ok], rtol=1e-12)


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"order": 0}, "order out of range"),
        ({"alpha": 0.0}, "alpha out of range"),
        ({"levels": 13}, "levels out of range"),
        ({"window_samples": 0}, "window_samples out of range"),
        ({"order": 6, "alpha": 1e5, "sigma": 1e6, "r": 1e-20}, "badly scaled"),
    ],
)
def test_bad_settings_are_refused_by_name(params, message):
    with pytest.raises(ValueError, match=message):
        estimators.create("matern_smoother", H, **params)


def test_the_bank_size_is_not_searched_but_the_prior_is():
    names = {b.name for b in tune.search_bounds("matern_smoother", H, 4000, 1000, 0.05)}
    assert names == {"lag_samples", "order", "alpha", "sigma", "r", "window_samples"}
