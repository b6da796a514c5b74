"""Algebraic differentiator of Mboup, Join & Fliess (2007) (method notes, section 2).

A truncated Taylor expansion of order ``N`` on a past window ``[t - T, t]`` and an
annihilator give every derivative up to ``N`` as an integral of the signal over the
window: ``P~(T) x(t) = int_0^T Q(tau) y(t - tau) dtau`` with ``x = [y, y', ..., y^(N)]``.
Solving that triangular system pointwise gives FIR kernels over the last ``T/h`` samples.

On the samples' own times the window is the time span ``[t - T, t]`` and the integral
is taken over the samples in it (:func:`window_weights`): sample ``i``, ``tau_i`` back,
stands for the cell ``[tau_i, tau_(i+1))`` reaching to the next older sample (to ``T``
for the oldest), weighted by the kernel at the cell's midpoint times its width; on a
perfect clock these are the study's midpoint taps. That rule is of order one in the
step (it is exact on constants for the position only); ``kernel="exact"`` adds the least
change to the weights that makes the window's discrete moments those of the continuous
kernel, so the estimate is exact on polynomials of degree ``N`` at any sample times.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from math import comb, factorial

import numba
import numpy as np
from numpy.polynomial import Legendre, Polynomial
from scipy import special

from . import jacobi
from .base import Estimator
from .compiled import write3, write_nan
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


WINDOW_ROOM = 4  # the window on own times holds up to this many T/h samples


@numba.njit(cache=True, inline="always")
def _horner(coef, x):  # pragma: no cover - compiled
    acc = 0.0
    for j in range(coef.shape[0] - 1, -1, -1):
        acc = acc * x + coef[j]
    return acc


@numba.njit(cache=True)
def _solve_small(G, r):  # pragma: no cover - compiled
    """``G x = r`` by Gaussian elimination with partial pivoting (``G``, ``r`` overwritten)."""
    m = r.shape[0]
    for k in range(m):
        piv = k
        for i in range(k + 1, m):
            if abs(G[i, k]) > abs(G[piv, k]):
                piv = i
        if piv != k:
            for j in range(m):
                G[k, j], G[piv, j] = G[piv, j], G[k, j]
            r[k], r[piv] = r[piv], r[k]
        for i in range(k + 1, m):
            f = G[i, k] / G[k, k]
            for j in range(k, m):
                G[i, j] -= f * G[k, j]
            r[i] -= f * r[k]
    for k in range(m - 1, -1, -1):
        acc = r[k]
        for j in range(k + 1, m):
            acc -= G[k, j] * r[j]
        r[k] = acc / G[k, k]
    return r


@numba.njit(cache=True)
def window_weights(tau, T, q_coef, alpha, beta, basis, moments, exact, w):  # pragma: no cover
    """The weights ``w[n, i]`` (``n`` = position, velocity, acceleration) of the samples
    ``tau[i]`` s back (``0 <= tau[0] < tau[1] < .. < T``) in the window integral
    ``x_n(t) = int_0^T K_n(tau) y(t - tau) dtau``: ``w0[n, i] = (e_i - tau_i)
    K_n((tau_i + e_i) / 2)``, ``e_i = tau_(i+1)`` (``T`` for the oldest); with ``exact``,
    plus the least (2-norm) change that gives ``sum_i w[n, i] P_m(tau_i / T) =
    moments[n, m]`` for the basis ``P_m`` (monomial coefficients, rows of ``basis``).
    Returns False when the moment conditions cannot be met (fewer samples than
    conditions)."""
    k = tau.shape[0]
    two_t = 2.0 / T
    for i in range(k):
        end = tau[i + 1] if i + 1 < k else T
        mid = 0.5 * (tau[i] + end)
        x = 1.0 - two_t * mid
        weight = 1.0
        if alpha != 0.0:
            weight *= (1.0 - x) ** alpha
        if beta != 0.0:
            weight *= (1.0 + x) ** beta
        scale = two_t
        for n in range(3):
            w[n, i] = (end - tau[i]) * scale * weight * _horner(q_coef[n], x)
            scale *= -two_t
    if not exact:
        return True
    m = basis.shape[0]
    if k < m:
        return False
    A = np.empty((m, k))
    for j in range(m):
        for i in range(k):
            A[j, i] = _horner(basis[j], tau[i] / T)
    G0 = A @ A.T
    for n in range(3):
        r = moments[n] - A @ w[n, :k]
        lam = _solve_small(G0.copy(), r)
        for i in range(k):
            acc = 0.0
            for j in range(m):
                acc += A[j, i] * lam[j]
            w[n, i] += acc
    return True


@numba.njit(cache=True)
def _own_times(ext_t, ext, first, T, ready, q_coef, alpha, beta, basis, moments, exact, out):
    """The window integral at each sample ``first + j`` of ``ext`` (``(rows, c)``, oldest
    first, times ``ext_t`` on the method's clock; NaN times before the start): over the
    samples less than ``T`` back; NaN until the stream reaches ``ready`` s back and while
    a non-finite sample is in the window."""  # pragma: no cover - compiled
    rows, c = ext.shape
    w = np.empty((3, rows))
    tau = np.empty(rows)
    for j in range(rows - first):
        k = first + j
        tk = ext_t[k]
        lo = k
        while lo > 0 and ext_t[lo - 1] == ext_t[lo - 1] and tk - ext_t[lo - 1] < T:
            lo -= 1
        size = k - lo + 1
        oldest = ext_t[0] == ext_t[0] and lo == 0 and tk - ext_t[0] < T
        ok = tk - ext_t[lo] >= ready and not oldest
        if ok:
            for i in range(size):
                tau[i] = tk - ext_t[k - i]
            ok = window_weights(tau[:size], T, q_coef, alpha, beta, basis, moments, exact, w)
        for ch in range(c):
            if not ok:
                write_nan(out, j, ch)
                continue
            p = v = a = 0.0
            bad = False
            for i in range(size):
                yi = ext[k - i, ch]
                if not math.isfinite(yi):
                    bad = True
                    break
                p += w[0, i] * yi
                v += w[1, i] * yi
                a += w[2, i] * yi
            if bad:
                write_nan(out, j, ch)
            else:
                write3(out, j, ch, p, v, a)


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
        # what the window on own times needs: Q_n's coefficients, the lag basis, moments
        N, T, pt = p["N"], p["T"], self.point
        coefs = [
            jacobi.kernel_polynomial(n, pt.alpha, pt.beta, pt.N, pt.theta).coef for n in range(3)
        ]
        self._q_coef = np.zeros((3, max(len(c) for c in coefs)))
        for n, c in enumerate(coefs):
            self._q_coef[n, : len(c)] = c
        basis = _lag_basis(N)
        self._basis = np.zeros((N + 1, N + 1))
        for m, P in enumerate(basis):
            self._basis[m, : len(P.coef)] = P.coef
        self._moments = np.stack(
            [jacobi.moments(n, pt.alpha, pt.beta, pt.N, pt.theta, T, basis) for n in range(3)]
        )

    STATE = {"_hist": 1, "_times": 1, "_timed": 0, "_clock": 0, "_count": 0, "_even": 0}

    def _init_state(self, channels: int) -> None:
        room = WINDOW_ROOM * self.params["T_samples"]
        self._hist = History(room, channels, fill=0.0)
        # s, each channel's samples' times on its own clock (NaN before its start), kept
        # only while its window is not uniform (``_timed``; else its column is stale)
        self._times = History(room, channels)
        self._timed = np.zeros(channels, dtype=np.bool_)
        self._clock = np.zeros(channels)  # s, the newest sample's time on that clock
        self._count = np.zeros(channels, dtype=np.int64)  # samples since the start
        # steps of h in a row, up to the newest (the start counts as even)
        self._even = np.full(channels, room, dtype=np.int64)

    def _step(self, y: np.ndarray, steps: np.ndarray):
        taps = self.params["T_samples"]
        n = y.shape[0]
        last_uneven = _last_uneven(steps, self.h)
        even_before = self._even.copy()
        if last_uneven >= 0:
            self._even[:] = n - 1 - last_uneven
        else:
            self._even += n
        ext = self._hist.extend(y)
        rows = ext.shape[0] - n
        if last_uneven < 0 and even_before.min() >= taps - 1:  # every window uniform
            count = self._count
            warmup = 0 if count.min() >= taps - 1 else np.maximum(0, taps - 1 - count)
            out = fir_filter(ext[rows - (taps - 1) :], self.kernels, warmup=warmup)
            self._clock += n * self.h
            count += n
            self._timed[:] = False
            return out[0], out[1], out[2]
        # some channels' windows uniform throughout (the FIR taps), the others' not
        fast = (last_uneven < 0) & (even_before >= taps - 1)
        out = np.empty((3, n, y.shape[1]))
        if fast.any():
            cols = np.flatnonzero(fast)
            warmup = np.maximum(0, taps - 1 - self._count[cols])
            out[:, :, cols] = fir_filter(ext[rows - (taps - 1) :, cols], self.kernels, warmup)
            self._clock[cols] += n * self.h
            self._count[cols] += n
            self._timed[cols] = False
        slow = np.flatnonzero(~fast)
        for ch in slow:  # the window was uniform so far: its times are
            if not self._timed[ch]:
                real = min(int(self._count[ch]), rows)
                self._times.set_tail(ch, self._clock[ch] - self.h * np.arange(real - 1, -1, -1.0))
        times = np.full((n, y.shape[1]), np.nan)
        rise = np.cumsum(np.where(np.isnan(steps), 0.0, steps))
        for ch in slow:
            clock = self._clock[ch] + rise
            if self._count[ch] == 0:
                clock -= clock[0]  # the first sample is at 0 on the method's clock
            times[:, ch] = clock
            self._clock[ch] = clock[-1]
            self._count[ch] += n
            self._timed[ch] = True
        ext_t = self._times.extend(times)
        for ch in slow:
            part = np.empty((3, n, 1))
            _own_times(
                np.ascontiguousarray(ext_t[:, ch]),
                np.ascontiguousarray(ext[:, ch : ch + 1]),
                rows,
                float(self.params["T"]),
                float(self.params["T"]) - 1.5 * self.h,
                self._q_coef,
                self.point.alpha,
                self.point.beta,
                self._basis,
                self._moments,
                self.params["kernel"] == "exact",
                part,
            )
            out[:, :, ch] = part[:, :, 0]
        return out[0], out[1], out[2]


@numba.njit(cache=True)
def _last_uneven(steps, h):  # pragma: no cover - compiled
    """The index of the last step other than ``h`` (NaN, a fresh start, is even), or -1."""
    for i in range(steps.shape[0] - 1, -1, -1):
        if steps[i] != h and not np.isnan(steps[i]):
            return i
    return -1
