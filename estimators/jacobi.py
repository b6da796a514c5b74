"""Kernels of the Jacobi family of algebraic differentiators (Mboup, Join & Fliess 2009;
the parametrisation of Kiltz & Rudolph 2013 and Othmane et al. 2022).

The estimate of the n-th derivative is the weighted least-squares projection of
``y^(n)`` on the window onto polynomials of degree ``N - n``, weight
``w(x) = (1 - x)^(alpha + n) (1 + x)^(beta + n)`` on ``x = 1 - 2 tau / T`` in [-1, 1]
(``x = 1`` is the newest sample), evaluated at ``x = theta``::

    y^(n)^(t) = int_0^T G_n(tau) y^(n)(t - tau) dtau
    G_n = (2/T) sum_{i=0}^{N-n} P_i(theta) / h_i  w(x) P_i(x),   P_i = P_i^(alpha+n, beta+n)

and, integrating by parts n times, ``y^(n)^(t) = int_0^T K_n(tau) y(t - tau) dtau`` with
``K_n = d^n G_n / dtau^n = (1 - x)^alpha (1 + x)^beta Q_n(x)``, ``Q_n`` a polynomial of
degree ``N``. ``theta = 1`` is delay-free and exact on polynomials of degree ``N``; the
delay is ``(1 - theta) T / 2`` otherwise. The study's estimator is the point
``alpha = beta = 0, N = 2, theta = 1``.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from math import factorial

import numpy as np
from numpy.polynomial import Polynomial
from scipy import special


def _falling(a: float, i: int) -> float:
    out = 1.0
    for k in range(i):
        out *= a - k
    return out


def jacobi_norm(i: int, a: float, b: float) -> float:
    """``h_i = int_{-1}^{1} (1-x)^a (1+x)^b P_i^(a,b)(x)^2 dx``."""
    return float(
        np.exp(
            (a + b + 1) * np.log(2)
            + special.gammaln(i + a + 1)
            + special.gammaln(i + b + 1)
            - special.gammaln(i + a + b + 1)
            - special.gammaln(i + 1)
        )
        / (2 * i + a + b + 1)
    )


def _add(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The sum of two coefficient arrays (lowest power first) of any lengths."""
    if len(p) < len(q):
        p, q = q, p
    out = p.copy()
    out[: len(q)] += q
    return out


def _powers(p: np.ndarray, k: int) -> list[np.ndarray]:
    """``[p^0, p^1, ..., p^k]`` as coefficient arrays."""
    out = [np.ones(1)]
    for _ in range(k):
        out.append(np.convolve(out[-1], p))
    return out


_DOWN, _UP = np.array([-0.5, 0.5]), np.array([0.5, 0.5])  # (x - 1)/2, (x + 1)/2
_ONE_MINUS, _ONE_PLUS = np.array([1.0, -1.0]), np.array([1.0, 1.0])  # 1 - x, 1 + x


@functools.lru_cache(maxsize=32)
def _jacobi_terms(i: int) -> np.ndarray:
    """Row ``s``: the coefficients of ``((x-1)/2)^s ((x+1)/2)^(i-s)`` (``(i+1, i+1)``)."""
    down, up = _powers(_DOWN, i), _powers(_UP, i)
    out = np.vstack([np.convolve(down[s], up[i - s]) for s in range(i + 1)])
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=64)
def _leibniz_factor(i: int, j: int) -> np.ndarray:
    """The coefficients of ``(1 - x)^i (1 + x)^j``."""
    out = np.convolve(_powers(_ONE_MINUS, i)[-1], _powers(_ONE_PLUS, j)[-1])
    out.flags.writeable = False
    return out


def jacobi_coefficients(i: int, a: float, b: float) -> np.ndarray:
    """``P_i^(a,b)(x) = sum_s C(i+a, i-s) C(i+b, s) ((x-1)/2)^s ((x+1)/2)^(i-s)``, as
    coefficients (lowest power first; the explicit sum, no roots or weights computed)."""
    s = np.arange(i + 1)
    c = special.binom(i + a, i - s) * special.binom(i + b, s)
    terms = _jacobi_terms(i)
    out = np.zeros(i + 1)
    for k in range(i + 1):  # (summed in this order: the kernels stay bit for bit the same)
        out += c[k] * terms[k]
    return out


def _derivative(p: np.ndarray, k: int) -> np.ndarray:
    """The ``k``-th derivative of the polynomial with coefficients ``p``."""
    for _ in range(k):
        p = p[1:] * np.arange(1, len(p)) if len(p) > 1 else np.zeros(1)
    return p


@functools.lru_cache(maxsize=256)  # an Algebraic asks for each of its three twice
def kernel_polynomial(n: int, alpha: float, beta: float, N: int, theta: float) -> Polynomial:
    """``Q_n`` with ``K_n(x) = (2/T)(-2/T)^n (1-x)^alpha (1+x)^beta Q_n(x)`` (T factored out)."""
    a, b, M = alpha + n, beta + n, N - n
    p = np.zeros(1)
    for i in range(M + 1):
        w = special.eval_jacobi(i, a, b, theta) / jacobi_norm(i, a, b)
        p = _add(p, w * jacobi_coefficients(i, a, b))
    Q = np.zeros(1)
    for i in range(n + 1):  # Leibniz on (1-x)^a (1+x)^b p(x), a - i >= alpha, b - j >= beta
        for j in range(n + 1 - i):
            k = n - i - j
            coef = factorial(n) / (factorial(i) * factorial(j) * factorial(k))
            scale = coef * (-1) ** i * _falling(a, i) * _falling(b, j)
            term = _leibniz_factor(n - i, n - j)
            Q = _add(Q, scale * np.convolve(term, _derivative(p, k)))
    return Polynomial(Q)


def continuous_kernel(
    n: int, alpha: float, beta: float, N: int, theta: float, T: float, tau: np.ndarray
) -> np.ndarray:
    """``K_n(tau)`` (units 1/s^(n+1)) on lags ``tau`` in (0, T)."""
    x = 1.0 - 2.0 * np.asarray(tau, dtype=np.float64) / T
    Q = kernel_polynomial(n, alpha, beta, N, theta)
    return (2.0 / T) * (-2.0 / T) ** n * (1 - x) ** alpha * (1 + x) ** beta * Q(x)


def moments(
    n: int, alpha: float, beta: float, N: int, theta: float, T: float, basis: Sequence[Polynomial]
) -> np.ndarray:
    """``int_0^T K_n(tau) P(tau / T) dtau`` for each polynomial ``P`` of ``basis`` (of
    degree <= N): Gauss-Jacobi quadrature, exact."""
    x, wq = _gauss_jacobi(N + 2, alpha, beta)
    Q = kernel_polynomial(n, alpha, beta, N, theta)
    base = (2.0 / T) * (-2.0 / T) ** n * Q(x) * (T / 2)
    u = (1 - x) / 2
    return np.array([np.sum(wq * base * P(u)) for P in basis])


@functools.lru_cache(maxsize=16)  # the three kernels of one estimator share them
def _gauss_jacobi(k: int, alpha: float, beta: float) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights of ``k``-point Gauss-Jacobi quadrature (read-only)."""
    x, w = special.roots_jacobi(k, alpha, beta)
    x.flags.writeable = w.flags.writeable = False
    return x, w


def delay(theta: float, T: float) -> float:
    """The continuous estimator's delay ``(1 - theta) T / 2`` (s)."""
    return (1.0 - theta) * T / 2.0
