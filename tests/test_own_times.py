"""Every estimator on the samples' own times: a perfect clock gives the uniform output bit
for bit, streaming equals batch on any grid, the finite differences and the algebraic
differentiator are exact on sampled polynomials at random instants, the ODE-based
methods converge with the step, and a pause restarts a method without a spike."""

from __future__ import annotations

import numpy as np
import pytest

import estimators
from estimators.base import PAUSE_STEPS
from estimators.observers import pole_placement_gain, triple_pole_gain
from tests.test_estimators import ALL_VARIANTS, BIT_EXACT

H = 1e-3


def _free_running(n: int, jitter: float, seed: int, h: float = H, start: float = 0.0):
    """The instants of a free-running clock: steps ``h (1 + jitter u)``, u in [-1, 1]."""
    rng = np.random.default_rng(seed)
    return start + np.cumsum(h * (1.0 + jitter * rng.uniform(-1.0, 1.0, n)))


def _same(got: np.ndarray, want: np.ndarray, method: str, what: str) -> None:
    """Bit for bit for the methods whose chunking never changes a sum's order; the FIR
    ones sum long blocks another way (FFT, matrix product): equal to rounding."""
    if method in BIT_EXACT:
        np.testing.assert_array_equal(got, want, err_msg=f"{method} {what}")
    else:
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12, err_msg=f"{method} {what}")


def _signal(t: np.ndarray) -> np.ndarray:
    return 0.04 * np.sin(2 * np.pi * 0.5 * t) + 0.01 * np.sin(2 * np.pi * 3.1 * t + 0.3)


@pytest.mark.parametrize(("method", "params"), ALL_VARIANTS)
def test_a_perfect_clock_gives_the_uniform_output_bit_for_bit(method, params):
    seq0 = 123_456  # far from 0: the times carry rounding like a long run's
    n = 1500
    t = (seq0 + np.arange(n)) * H
    y = _signal(t) + 1e-6 * np.random.default_rng(3).standard_normal(n)
    uniform = estimators.create(method, H, **params).update(y)
    est = estimators.create(method, H, **params)
    parts = [est.update(y[a:b], t[a:b]) for a, b in ((0, 7), (7, 400), (400, n))]
    for q in ("position", "velocity", "acceleration"):
        got = np.concatenate([getattr(p, q) for p in parts])
        _same(got, getattr(uniform, q), method, q)
    assert est.restarts == 0
    whole = estimators.create(method, H, **params).update(y, t)  # one block: the same path
    for q in ("position", "velocity", "acceleration"):
        np.testing.assert_array_equal(getattr(whole, q), getattr(uniform, q), err_msg=q)


@pytest.mark.parametrize(("method", "params"), ALL_VARIANTS)
def test_streaming_equals_batch_on_a_free_running_clock(method, params):
    n = 1200
    t = _free_running(n, 0.5, seed=4)
    t[600:] += 0.05  # a pause of 50 h: every method restarts there
    y = np.column_stack([_signal(t), _signal(t + 0.3)])
    batch = estimators.create(method, H, **params).update(y, t)
    est = estimators.create(method, H, **params)
    cuts = np.sort(np.random.default_rng(5).choice(np.arange(1, n), 40, replace=False))
    parts = [est.update(y[a:b], t[a:b]) for a, b in zip([0, *cuts], [*cuts, n], strict=True)]
    for q in ("position", "velocity", "acceleration"):
        got = np.concatenate([getattr(p, q) for p in parts])
        _same(got, getattr(batch, q), method, q)
    assert est.restarts >= 1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_backward_difference_is_exact_on_a_line_at_random_instants(seed):
    t = _free_running(800, 0.8, seed)
    out = estimators.create("backward", H, H_samples=7).update(0.2 - 1.5 * t, t)
    v = out.velocity[7:]
    np.testing.assert_allclose(v, -1.5, rtol=1e-9)
    np.testing.assert_allclose(out.acceleration[14:], 0.0, atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_three_point_formula_is_exact_on_a_parabola_at_random_instants(seed):
    t = _free_running(800, 0.8, seed)
    y = 0.1 + 0.7 * t - 2.5 * t**2
    out = estimators.create("three_point", H, H_samples=5).update(y, t)
    np.testing.assert_allclose(out.velocity[10:], 0.7 - 5.0 * t[10:], rtol=1e-8, atol=1e-9)
    # the acceleration differentiates the (exact, linear) velocity: exact too
    np.testing.assert_allclose(out.acceleration[20:], -5.0, rtol=1e-6)


@pytest.mark.parametrize(
    ("N", "alpha", "beta", "theta"), [(2, 0, 0, 1), (3, 1, 2, 1), (4, 0.5, 0, 1)]
)
def test_the_exact_algebraic_window_is_exact_on_polynomials_of_its_order(N, alpha, beta, theta):
    t = _free_running(1500, 0.6, seed=N)
    c = np.random.default_rng(N).uniform(-1, 1, N + 1)
    P = np.polynomial.Polynomial(c)
    y = P(t)
    est = estimators.create(
        "algebraic", H, T_samples=150, N=N, kernel="exact", alpha=alpha, beta=beta, theta=theta
    )
    out = est.update(y, t)
    ok = np.isfinite(out.velocity)
    assert ok.sum() > 1000
    np.testing.assert_allclose(out.position[ok], y[ok], atol=1e-11)
    np.testing.assert_allclose(out.velocity[ok], P.deriv(1)(t[ok]), atol=1e-8)
    np.testing.assert_allclose(out.acceleration[ok], P.deriv(2)(t[ok]), atol=1e-5)


def test_the_midpoint_algebraic_window_is_of_order_one_in_the_step():
    """The study's rule on the cells of a free-running clock: its error against the
    window integral itself (Gauss-Legendre, exact to rounding here) halves with the step."""
    T = 0.2
    K1 = np.polynomial.Polynomial([36.0, -192.0, 180.0])  # velocity kernel times T^2, s = tau/T
    x, wq = np.polynomial.legendre.leggauss(60)
    tau = 0.5 * T * (x + 1.0)
    errors = []
    for h in (2e-3, 1e-3, 5e-4):
        t = _free_running(int(1.0 / h), 0.5, seed=7, h=h)
        y = np.sin(2 * np.pi * t)
        out = estimators.create("algebraic", h, T=T).update(y, t)
        k = np.flatnonzero(np.isfinite(out.velocity))[::25]
        exact = [
            0.5 * T * np.sum(wq * K1(tau / T) / T**2 * np.sin(2 * np.pi * (t[i] - tau))) for i in k
        ]
        errors.append(np.abs(out.velocity[k] - exact).max())
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert ((orders > 0.7) & (orders < 1.4)).all(), (errors, orders)


def test_the_window_on_own_times_is_the_uniform_window_on_a_perfect_clock():
    """Forced onto the own-times path by one early off-grid step, the window computes the
    same taps as the uniform kernels once that step has left it."""
    n = 900
    t = np.arange(n) * H
    t[1:] += 1e-4 * H  # one step 1.0001 h at the start, then steps of h
    y = _signal(t)
    for kernel in ("midpoint", "exact"):
        got = estimators.create("algebraic", H, T_samples=100, kernel=kernel).update(y, t)
        ref = estimators.create("algebraic", H, T_samples=100, kernel=kernel).update(y)
        np.testing.assert_allclose(got.velocity[200:], ref.velocity[200:], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(
            got.acceleration[200:], ref.acceleration[200:], rtol=1e-7, atol=1e-9
        )


@pytest.mark.parametrize(
    ("method", "params"),
    [
        ("kalman", {"q": 1e3}),
        ("high_gain_observer", {"omega0": 80.0}),
    ],
)
def test_the_observers_are_exact_on_a_parabola_at_random_instants(method, params):
    t = _free_running(3000, 0.8, seed=11)
    y = 0.02 + 0.3 * t - 0.9 * t**2
    out = estimators.create(method, H, **params).update(y, t)
    np.testing.assert_allclose(out.velocity[-500:], 0.3 - 1.8 * t[-500:], atol=1e-7)
    np.testing.assert_allclose(out.acceleration[-500:], -1.8, atol=1e-4)


def test_the_high_gain_observers_gain_in_closed_form_is_the_pole_placement():
    for h, w in ((1e-3, 50.0), (3.7e-3, 200.0), (1e-4, 5.0)):
        pole = np.exp(-w * h)
        np.testing.assert_allclose(
            triple_pole_gain(h, pole), pole_placement_gain(h, pole), rtol=1e-9
        )


@pytest.mark.parametrize(
    ("method", "params"),
    [
        ("sliding_mode", {}),
        ("sliding_mode", {"discretization": "taylor"}),
        ("sliding_mode", {"discretization": "implicit"}),
        ("filtering_differentiator", {}),
        ("filtering_differentiator", {"discretization": "implicit"}),
        ("tracking_differentiator", {"r": 20.0, "h0_samples": 1}),
    ],
)
def test_the_ode_based_methods_converge_with_the_step_on_a_free_running_clock(method, params):
    """On a noise-free sine sampled by a free-running clock the steady error shrinks with
    the mean step, and at each step it is near the same method's on the uniform grid.
    (The observers' discretisation is exact: they are exact on the parabola instead.)"""
    errs, uniform_errs = [], []
    for h in (4e-3, 1e-3, 2.5e-4):
        n = int(6.0 / h)
        for jitter, out_list in ((0.5, errs), (0.0, uniform_errs)):
            t = _free_running(n, jitter, seed=2, h=h)
            y = 0.04 * np.sin(2 * np.pi * 0.5 * t)
            if method == "tracking_differentiator":
                p = {"r": params["r"], "h0": 10 * h}
            else:
                p = params
            out = estimators.create(method, h, **p).update(y, t)
            late = t > 3.0
            v = 0.04 * np.pi * np.cos(np.pi * t)
            out_list.append(np.abs(out.velocity[late] - v[late]).max())
    assert errs[0] > errs[1] > errs[2], errs
    assert errs[2] < 0.5 * errs[0], errs
    for e, u in zip(errs, uniform_errs, strict=True):
        assert e < 3.0 * u + 1e-9, (errs, uniform_errs)


@pytest.mark.parametrize(("method", "params"), ALL_VARIANTS)
def test_a_pause_restarts_each_method_and_nothing_spikes(method, params):
    t = _free_running(4000, 0.3, seed=9)
    t[2000:] += 0.3  # a 0.3 s stall of the clock
    t[3000:] += 0.3  # another, at the start of a block
    y = 0.04 * np.sin(2 * np.pi * 0.5 * t)
    est = estimators.create(method, H, **params)
    out = est.update(y[:3000], t[:3000])
    assert est.restarts >= 1
    if not est.uniform_steps:
        assert est.restarts == 1 and est.last_restart == t[2000]
    late = est.update(y[3000:], t[3000:])
    if not est.uniform_steps:
        assert est.restarts == 2 and est.last_restart == t[3000]
    out = estimators.Estimate(
        *(
            np.concatenate((getattr(out, q), getattr(late, q)))
            for q in ("position", "velocity", "acceleration")
        )
    )
    # after each restart no estimate goes beyond what the stream's own start gave (the
    # same fresh state), nor the velocity beyond the signal's
    v_max = 0.04 * np.pi
    for q in ("velocity", "acceleration"):
        x = getattr(out, q)
        start = x[:2000][np.isfinite(x[:2000])]
        after = x[2000:][np.isfinite(x[2000:])]
        if len(after):
            assert np.abs(after).max() <= 1.5 * np.abs(start).max(), q
        if q == "velocity" and len(after):
            assert np.abs(after).max() < 1.5 * v_max


@pytest.mark.parametrize("method", ["kalman_smoother", "matern_smoother", "wiener_fir"])
def test_a_method_that_needs_uniform_steps_restarts_at_every_other_step(method):
    t = np.arange(600) * H
    t[300:] += 0.5 * H  # one step of 1.5 h
    est = estimators.create(method, H)
    out = est.update(_signal(t), t)
    assert est.restarts == 1 and est.last_restart == t[300]
    assert np.isnan(out.velocity[300]) or np.isnan(out.acceleration[300])
    kalman = estimators.create("kalman", H, form="alpha_beta_gamma")
    kalman.update(_signal(t), t)
    assert kalman.restarts == 1


def test_a_step_up_to_the_pause_limit_is_stepped_over():
    t = np.arange(1000) * H
    t[500:] += (PAUSE_STEPS - 1.5) * H
    for method in ("backward", "algebraic", "sliding_mode", "kalman"):
        est = estimators.create(method, H)
        est.update(_signal(t), t)
        assert est.restarts == 0, method


@pytest.mark.parametrize(
    ("t", "match"),
    [
        (np.array([0.0, 0.001, 0.001]), r"t\[2\] = 0.001 s is not finite or not after t\[1\]"),
        (np.array([0.0, 0.002, 0.001]), r"t\[2\]"),
        (np.array([0.0, np.nan, 0.002]), r"t\[1\] = nan"),
        (np.array([0.0, 0.001]), r"shape \(3,\)"),
    ],
)
def test_sample_times_must_be_finite_and_increasing(t, match):
    with pytest.raises(ValueError, match=match):
        estimators.create("backward", H).update(np.zeros(3), t)


def test_times_must_continue_after_the_last_sample():
    est = estimators.create("kalman", H)
    est.update(np.zeros(3), np.array([0.0, 0.001, 0.002]))
    with pytest.raises(ValueError, match="not after the last sample's time"):
        est.update(np.zeros(1), np.array([0.002]))
