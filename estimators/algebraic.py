"""Algebraic differentiator of Mboup, Join & Fliess (2007) (method notes, section 2).

A truncated Taylor expansion of order ``N`` on a past window ``[t - T, t]`` and an
annihilator give every derivative up to ``N`` as an integral of the signal over the
window: ``P~(T) x(t) = int_0^T Q(tau) y(t - tau) dtau`` with ``x = [y, y', ..., y^(N)]``.
Solving that triangular system pointwise gives FIR kernels over the last ``T/h`` samples.
"""

from __future__ import annotations

from math import comb, factorial

import numpy as np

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


def midpoint_kernels(N: int, n_taps: int, h: float) -> np.ndarray:
    """The study's discretisation: tap ``i`` = ``h K((i + 1/2) h)`` (midpoint rule)."""
    tau = (np.arange(n_taps) + 0.5) * h
    return h * continuous_kernels(N, n_taps * h, tau)


def moment_exact_kernels(N: int, n_taps: int, h: float) -> np.ndarray:
    """Midpoint taps with the least (2-norm) change that makes them exact on polynomials.

    Tap ``i`` sees the sample ``i h`` back, so kernel ``j`` must satisfy
    ``sum_i w_j[i] (-i h)^m / m! = delta_jm`` for ``m = 0..N``: zero output on a
    constant for every derivative, and exact on polynomials of degree ``N``.
    """
    w0 = midpoint_kernels(N, n_taps, h)
    T = n_taps * h
    u = np.arange(n_taps) / n_taps  # lag in units of T, keeps the system well scaled
    A = np.vstack([(-u) ** m for m in range(N + 1)])  # (N+1, n)
    pinv = np.linalg.pinv(A)
    out = np.empty_like(w0)
    for j in range(N + 1):
        b = np.zeros(N + 1)
        b[j] = factorial(j) / T**j
        out[j] = w0[j] + pinv @ (b - A @ w0[j])
    return out


class Algebraic(Estimator):
    """Algebraic (Mboup-Join-Fliess) differentiator, delay-free, order ``N``, window ``T``.

    ``kernel="midpoint"`` is the study's (midpoint rule, not exactly moment-preserving:
    a constant leaks into the acceleration); ``kernel="exact"`` corrects the taps to
    satisfy the discrete moment conditions. Every output is NaN for the first
    ``T/h - 1`` samples (and while a non-finite sample is in the window).
    """

    linear = True

    name = "algebraic"
    PARAMS = (
        Param("T", "window", 200, 3, 10**6, unit="s", doc="window length (study: 200 h)"),
        Param("N", "int", 2, 2, 6, doc="Taylor truncation order (study: 2)"),
        Param("kernel", "choice", "midpoint", choices=("midpoint", "exact"), doc="tap rule"),
    )

    def _setup(self) -> None:
        build = midpoint_kernels if self.params["kernel"] == "midpoint" else moment_exact_kernels
        self.kernels = build(self.params["N"], self.params["T_samples"], self.h)[:3].copy()

    def _init_state(self, channels: int) -> None:
        self._hist = History(self.params["T_samples"] - 1, channels, fill=0.0)

    def _step(self, y: np.ndarray):
        warmup = self._hist.length - self._hist.filled
        out = fir_filter(self._hist.extend(y), self.kernels, warmup=warmup)
        return out[0], out[1], out[2]
