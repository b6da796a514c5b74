"""Algebraic differentiator of Mboup, Join & Fliess (2007) (method notes, section 2).

A truncated Taylor expansion of order ``N`` on a past window ``[t - T, t]`` and an
annihilator give every derivative up to ``N`` as an integral of the signal over the
window: ``P~(T) x(t) = int_0^T Q(tau) y(t - tau) dtau`` with ``x = [y, y', ..., y^(N)]``.
Solving that triangular system pointwise gives FIR kernels over the last ``T/h`` samples.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from math import comb, factorial

import numpy as np
from numpy.polynomial import Legendre, Polynomial
from scipy import special

from . import jacobi
from .base import Estimator
from .fir import fir_filter
from .history import History
from .params import Param


def p_tilde(N: int, T: float) -> np.ndarray:
    """``P~(T)_ij = (-1)^j (N-j)!/(N-i-j)! T^(i+j+1)/(i+j+1)!`` for ``i + j <= N``."""
    P = np.zeros((N + 1, N + 1))
    for i in range(N + 1):
        for j in range(N + 1 - i):
            P[i, j] = (
                (-1) ** j
                * factorial(N - j)
                / factorial(N - i - j)
                * T ** (i + j + 1)
                / factorial(i + j + 1)
            )
    return P


def q_vector(N: int, T: float, tau: np.ndarray) -> np.ndarray:
    """``Q(tau)_i = sum_l C(i,l) C(N+1,l) (T - tau)^l (-tau)^(i-l)``, shape ``(N+1, len(tau))``."""
    tau = np.asarray(tau, dtype=np.float64)
    Q = np.zeros((N + 1, tau.size))
    for i in range(N + 1):
        for l in range(i + 1):
            Q[i] += comb(i, l) * comb(N + 1, l) * (T - tau) ** l * (-tau) ** (i - l)
    return Q


def continuous_kernels(N: int, T: float, tau: np.ndarray) -> np.ndarray:
    """Kernels ``K(tau)`` with ``x(t) = int_0^T K(tau) y(t - tau) dtau``; shape ``(N+1, len(tau))``.

    For ``N = 2``: velocity ``(36 - 192 s + 180 s^2)/T^2``, acceleration
    ``(60 - 360 s + 360 s^2)/T^3``, ``s = tau/T``.
    """
    return np.linalg.solve(p_tilde(N, T), q_vector(N, T, tau))


@dataclass(frozen=True)
class JacobiPoint:
    """A member of the Jacobi family: weight exponents, truncation order, delay parameter."""

    alpha: float = 0.0
    beta: float = 0.0
    N: int = 2
    theta: float = 1.0


STUDY = JacobiPoint()  # the Mboup-Join-Fliess N = 2 estimator of the study


def midpoint_kernels(N: int, n_taps: int, h: float, point: JacobiPoint | None = None) -> np.ndarray:
    """The study's discretisation: tap ``i`` = ``h K((i + 1/2) h)`` (midpoint rule), for
    position, velocity, acceleration; ``point`` defaults to ``(0, 0, N, 1)``."""
    p = point or JacobiPoint(N=N)
    tau = (np.arange(n_taps) + 0.5) * h
    T = n_taps * h
    return np.stack(
        [h * jacobi.continuous_kernel(n, p.alpha, p.beta, p.N, p.theta, T, tau) for n in range(3)]
    )


@functools.lru_cache(maxsize=16)
def _lag_basis(N: int) -> tuple[Polynomial, ...]:
    """The shifted Legendre polynomials of degree 0..N on the lag ``u = tau / T`` in [0, 1]."""
    return tuple(
        Legendre.basis(m, domain=[0.0, 1.0]).convert(kind=Polynomial) for m in range(N + 1)
    )


@functools.lru_cache(maxsize=64)
def _lag_basis_at_taps(N: int, n_taps: int) -> np.ndarray:
    """``_lag_basis(N)`` at the taps' lags ``u = i / n_taps`` (read-only, ``(N+1, n_taps)``)."""
    u = np.arange(n_taps) / n_taps
    A = np.vstack([P(u) for P in _lag_basis(N)])
    A.flags.writeable = False
    return A


def moment_exact_kernels(
    N: int, n_taps: int, h: float, point: JacobiPoint | None = None
) -> np.ndarray:
    """Midpoint taps with the least (2-norm) change that makes their discrete moments
    those of the continuous kernel.

    Tap ``i`` sees the sample ``i h`` back, so kernel ``n`` must satisfy
    ``sum_i w_n[i] (-i h)^m / m! = mu_m`` for ``m = 0..N``, ``mu_m`` the continuous
    kernel's moments: ``delta_nm`` when delay-free (zero output on a constant for every
    derivative, exact on polynomials of degree ``N``). For ``alpha = beta = 0`` these
    are the discrete least-squares (Savitzky-Golay) taps.
    """
    p = point or JacobiPoint(N=N)
    w0 = midpoint_kernels(N, n_taps, h, p)
    T = n_taps * h
    # the moment conditions in the shifted Legendre basis of the lag u = tau / T: the
    # same span as the monomials (-tau)^m / m!, and well conditioned
    basis = _lag_basis(p.N)
    A = _lag_basis_at_taps(p.N, n_taps)  # (N+1, n)
    out = np.empty_like(w0)
    for n in range(3):
        b = jacobi.moments(n, p.alpha, p.beta, p.N, p.theta, T, basis)
        out[n] = w0[n] + np.linalg.lstsq(A, b - A @ w0[n], rcond=None)[0]
    return out


def unit_cutoff(point: JacobiPoint, n: int = 1) -> float:
    """Cutoff (Hz) of the continuous derivative-``n`` estimator with ``T = 1 s``: the
    lowest frequency where ``|G(f) / (j 2 pi f)^n|`` falls below -3 dB. Kernels scale as
    ``K_T(tau) = K_1(tau / T) / T^(n+1)``, so the cutoff for a window ``T`` is this / T."""
    x, wq = special.roots_jacobi(400, point.alpha, point.beta)
    Q = jacobi.kernel_polynomial(n, point.alpha, point.beta, point.N, point.theta)
    tau = (1 - x) / 2
    base = wq * 2.0 * (-2.0) ** n * Q(x) / 2.0  # (2/T)(-2/T)^n Q(x) dtau, T = 1

    def gain(f: float) -> float:
        w = 2 * np.pi * f
        return abs(np.sum(base * np.exp(-1j * w * tau))) / w**n

    lo, hi = 1e-3, 1e-3
    while gain(hi) >= 2**-0.5:
        lo, hi = hi, hi * 1.25
        if hi > 1e4:
            return math.nan
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if gain(mid) >= 2**-0.5 else (lo, mid)
    return 0.5 * (lo + hi)


class Algebraic(Estimator):
    """Algebraic differentiator of the Jacobi family: weights ``alpha, beta``, truncation
    order ``N``, window ``T``, delay parameter ``theta`` (1 = delay-free). The defaults
    are the study's Mboup-Join-Fliess estimator (``0, 0, 2, 1``).

    ``kernel="midpoint"`` is the study's (midpoint rule, not exactly moment-preserving:
    a constant leaks into the acceleration); ``kernel="exact"`` corrects the taps to
    satisfy the discrete moment conditions. Every output is NaN for the first
    ``T/h - 1`` samples (and while a non-finite sample is in the window).
    """

    study = True
    linear = True

    name = "algebraic"
    PARAMS = (
        Param("T", "window", 200, 3, 10**6, unit="s", doc="window length (study: 200 h)"),
        Param("N", "int", 2, 2, 6, doc="Taylor truncation order (study: 2)"),
        Param("kernel", "choice", "midpoint", choices=("midpoint", "exact"), doc="tap rule"),
        Param("alpha", "float", 0.0, -0.99, 50.0, doc="Jacobi weight exponent at the newest end"),
        Param("beta", "float", 0.0, -0.99, 50.0, doc="Jacobi weight exponent at the oldest end"),
        Param("theta", "float", 1.0, -1.0, 1.0, doc="delay parameter: 1 = delay-free"),
        Param(
            "cutoff",
            "float",
            0.0,
            0.0,
            1e6,
            unit="Hz",
            tunable=False,
            doc="instead of T: the velocity's -3 dB frequency (0: use T)",
        ),
    )

    def __init__(self, h: float, **params) -> None:
        fc = params.get("cutoff") or 0.0
        if fc:
            if "T" in params or "T_samples" in params:
                raise ValueError("give the window T (or T_samples) or cutoff, not both")
            try:
                fc = float(fc)
            except (TypeError, ValueError):
                raise ValueError(f"cutoff must be a number of Hz > 0, got {fc!r}") from None
            if not (np.isfinite(fc) and fc > 0):
                raise ValueError(f"cutoff must be a finite number of Hz > 0, got {fc!r}")
            d = {p.name: p.default for p in self.PARAMS}
            point = JacobiPoint(
                float(params.get("alpha", d["alpha"])),
                float(params.get("beta", d["beta"])),
                int(params.get("N", d["N"])),
                float(params.get("theta", d["theta"])),
            )
            T = unit_cutoff(point) / fc
            params = {**params, "T_samples": max(3, round(T / float(h)))}
        super().__init__(h, **params)

    def _setup(self) -> None:
        p = self.params
        self.point = JacobiPoint(p["alpha"], p["beta"], p["N"], p["theta"])
        build = midpoint_kernels if p["kernel"] == "midpoint" else moment_exact_kernels
        self.kernels = build(p["N"], p["T_samples"], self.h, self.point)
        if not np.isfinite(self.kernels).all():
            raise ValueError(f"alpha, beta = {p['alpha']}, {p['beta']}: kernel not finite")
        self.delay = jacobi.delay(p["theta"], p["T"])  # s, of the continuous estimator

    def _init_state(self, channels: int) -> None:
        self._hist = History(self.params["T_samples"] - 1, channels, fill=0.0)

    def _step(self, y: np.ndarray):
        warmup = self._hist.length - self._hist.filled
        out = fir_filter(self._hist.extend(y), self.kernels, warmup=warmup)
        return out[0], out[1], out[2]
