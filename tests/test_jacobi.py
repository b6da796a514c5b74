"""The Jacobi family of algebraic differentiators: AlgDiff, Savitzky-Golay, the study."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.signal as ss
from numpy.polynomial import legendre

import estimators
from estimators import jacobi
from estimators.algebraic import (
    JacobiPoint,
    continuous_kernels,
    midpoint_kernels,
    moment_exact_kernels,
)

H_S = 1e-3
POINTS = [
    (0.0, 0.0, 2, 1.0),
    (1.0, 2.0, 3, 1.0),
    (0.5, 0.5, 4, 0.5),
    (2.0, 1.0, 2, 0.0),
    (3.0, 3.0, 5, 0.8),
]


def _algdiff(alpha, beta, N, theta, n, T):
    from AlgDiff.algebraicDifferentiator import AlgebraicDifferentiator

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ad = AlgebraicDifferentiator(
            ts=H_S, alpha=alpha + n, beta=beta + n, N=N - n, T=T, display=False, corr=False
        )
        if N - n >= 1:
            ad.set_theta(theta, False)
    return ad


@pytest.mark.parametrize(("alpha", "beta", "N", "theta"), POINTS)
@pytest.mark.parametrize("n", [0, 1, 2])
def test_kernels_match_algdiff(alpha, beta, N, theta, n):
    T = 200 * H_S
    ad = _algdiff(alpha, beta, N, theta, n, T)
    tau = np.linspace(0.01 * T, 0.99 * T, 57)
    ref = ad.evalKernelDer(tau, n)
    ours = jacobi.continuous_kernel(n, alpha, beta, N, theta, T, tau)
    np.testing.assert_allclose(ours, ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
    taps = midpoint_kernels(N, 200, H_S, JacobiPoint(alpha, beta, N, theta))[n]
    ref_taps = ad.discretize(n, "mid-point")[n]["mid-point"]
    np.testing.assert_allclose(taps, ref_taps, rtol=1e-10, atol=1e-12 * np.abs(ref_taps).max())


@pytest.mark.parametrize("N", [2, 3, 4])
def test_the_study_estimator_is_the_point_0_0_N_1(N):
    T, tau = 0.2, (np.arange(200) + 0.5) * H_S
    mjf = continuous_kernels(N, T, tau)  # the method notes' P~, Q construction
    for n in range(3):
        ours = jacobi.continuous_kernel(n, 0.0, 0.0, N, 1.0, T, tau)
        np.testing.assert_allclose(ours, mjf[n], rtol=1e-9, atol=1e-12 * np.abs(mjf[n]).max())


@pytest.mark.parametrize(("n_taps", "N"), [(21, 2), (31, 3), (41, 4)])
def test_least_squares_case_is_savitzky_golay(n_taps, N):
    w = moment_exact_kernels(N, n_taps, H_S, JacobiPoint(0.0, 0.0, N, 1.0))
    for n in range(3):
        sg = ss.savgol_coeffs(n_taps, N, deriv=n, delta=H_S, pos=n_taps - 1, use="dot")
        # (savgol_coeffs solves a raw Vandermonde system: ~1e-10 of its own rounding here)
        np.testing.assert_allclose(w[n][::-1], sg, rtol=0, atol=1e-8 * np.abs(sg).max())


def test_least_squares_case_on_a_long_window_against_a_legendre_fit():
    # savgol_coeffs' Vandermonde system is ill-conditioned at this size: fit in Legendre
    n_taps, N = 400, 6
    T = n_taps * H_S
    w = moment_exact_kernels(N, n_taps, H_S, JacobiPoint(0.0, 0.0, N, 1.0))
    V = legendre.legvander(2 * np.arange(n_taps) / n_taps - 1, N)
    pinv = np.linalg.pinv(V)
    for n in range(3):
        d = [legendre.legval(-1.0, legendre.legder(np.eye(N + 1)[i], n)) for i in range(N + 1)]
        ref = (np.array(d) * 2**n * (-1 / T) ** n) @ pinv
        np.testing.assert_allclose(w[n], ref, rtol=0, atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("theta", [0.0, 0.5])
def test_delayed_estimate_is_exact_at_its_delay(theta):
    n_taps = 100
    T = n_taps * H_S
    d = jacobi.delay(theta, T)
    t = np.arange(600) * H_S
    y = 0.3 - 0.7 * t + 1.9 * t**2
    out = estimators.differentiate(
        y, H_S, "algebraic", T_samples=n_taps, theta=theta, alpha=1.0, beta=1.0, kernel="exact"
    )
    s = slice(n_taps, None)
    td = t[s] - d
    np.testing.assert_allclose(out.position[s], 0.3 - 0.7 * td + 1.9 * td**2, atol=1e-9)
    np.testing.assert_allclose(out.velocity[s], -0.7 + 3.8 * td, atol=1e-7)
    np.testing.assert_allclose(out.acceleration[s], 3.8, atol=1e-4)


def test_jacobi_parameters_are_validated():
    for bad, match in [({"alpha": -1.0}, "alpha"), ({"theta": 1.5}, "theta"), ({"N": 1}, "N")]:
        with pytest.raises(ValueError, match=match):
            estimators.create("algebraic", H_S, **bad)


def test_window_from_a_cutoff_frequency():
    from service.core.config import MethodConfig
    from service.lab import analyze, tune

    est = estimators.create("algebraic", H_S, cutoff=2.0, alpha=1.0, beta=1.0)
    assert est.params["cutoff"] == 2.0 and est.params["T_samples"] > 100
    f = np.geomspace(0.2, 20, 300)
    r = analyze.response(
        MethodConfig("a", "algebraic", {"cutoff": 2.0, "alpha": 1.0, "beta": 1.0}), H_S, f
    )
    assert r["velocity"].cutoff() == pytest.approx(2.0, rel=0.02)
    with pytest.raises(ValueError, match="not both"):
        estimators.create("algebraic", H_S, cutoff=2.0, T=0.2)
    with pytest.raises(ValueError, match="cutoff"):
        estimators.create("algebraic", H_S, cutoff=-1.0)
    assert "cutoff" not in [b.name for b in tune.search_bounds("algebraic", H_S, 10**5, 5000)]
