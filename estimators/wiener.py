"""Least-squares (Wiener) FIR differentiator: a delayed linear estimator whose taps are
fitted to a recording, for a rig that repeats its motion.

The estimate at sample ``k`` is of the time ``(k - D) h``::

    v^(k - D) = (1 / h^n) sum_{i=0}^{m-1} w_i y[k - i]

(``n = 1`` velocity, ``n = 2`` acceleration; ``m`` taps reaching ``D`` samples past the
estimated time and ``m - 1 - D`` before it). The taps ``w`` are dimensionless, so one set
holds at its own ``h`` only. With the taps fitted by :func:`fit` to the target of a
recording (ridge-regularised least squares), this is the sampled Wiener fixed-lag
smoother of that motion's statistics: the best linear estimate with that window and
delay, for signals like the one it was fitted on (and no better than a generic smoother
on others: see :func:`fit`). The other derivative is not estimated (NaN); the position
is the input ``D`` samples back. NaN for the first ``m - 1`` samples and while the window
holds a non-finite sample.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from .base import DERIVATIVE_ORDER, Estimator
from .fir import fir_filter
from .history import History
from .params import MAX_COEFFICIENTS, Param


class WienerFIR(Estimator):
    """FIR differentiator with fitted taps ``weights`` (``w_i`` multiplies ``y[k - i]``),
    delayed by ``lag`` (``D`` samples, s); ``quantity`` is the derivative the taps give;
    ``fit_h`` the period they were fitted at (s; 0: any, for taps that hold at every
    ``h``). The default is the central difference ``(y[k] - y[k - 2]) / (2 h)``, delayed
    one sample."""

    name = "wiener_fir"
    linear = True
    delayed = True
    uniform_steps = True  # steady-state gains / taps of the one step h
    fitted = True  # the taps come from a fit (service/lab/fitted.py), not from a search
    PARAMS = (
        Param("lag", "window", 1, 0, MAX_COEFFICIENTS, unit="s", doc="delay D"),
        Param(
            "quantity", "choice", "velocity", choices=tuple(DERIVATIVE_ORDER), doc="what w gives"
        ),
        Param("weights", "coefficients", (0.5, 0.0, -0.5), unit="1", doc="taps w_i"),
        Param("fit_h", "float", 0.0, 0.0, 3600.0, unit="s", doc="h of the fit (0: any)"),
    )

    def _setup(self) -> None:
        p = self.params
        w = np.asarray(p["weights"], dtype=float)
        lag = p["lag_samples"]
        if lag >= len(w):
            raise ValueError(f"lag_samples must be < the {len(w)} weights, got {lag}")
        if p["fit_h"] and abs(p["fit_h"] - self.h) > 1e-9 * self.h:
            raise ValueError(
                f"fit_h = {p['fit_h']:g} s: these taps were fitted at that period, not at "
                f"h = {self.h:g} s (refit them: derivscope tune at this h)"
            )
        self._row = DERIVATIVE_ORDER[p["quantity"]]
        kernels = np.zeros((2, len(w)))  # the position D back, the fitted derivative
        kernels[0, lag] = 1.0
        kernels[1] = w / self.h**self._row
        self.kernels = kernels
        self.delay = lag * self.h  # s

    STATE = {"_hist": 1, "_count": 0}

    def _init_state(self, channels: int) -> None:
        self._hist = History(self.kernels.shape[1] - 1, channels)
        self._count = np.zeros(channels, dtype=np.int64)  # samples since the start

    def _step(self, y: np.ndarray, steps: np.ndarray):
        length, count = self._hist.length, self._count
        warmup = 0 if count.min() >= length else np.maximum(0, length - count)
        self._count += y.shape[0]
        out = fir_filter(self._hist.extend(y), self.kernels, warmup=warmup)
        none = np.full_like(out[0], np.nan)  # the derivative the taps do not give
        return (out[0], out[1], none) if self._row == 1 else (out[0], none, out[1])


def design(y: np.ndarray, taps: int, rows: np.ndarray) -> np.ndarray:
    """``(len(rows), taps)``: row ``j`` is ``y[k], y[k-1], .., y[k-taps+1]`` for ``k =
    rows[j]`` (every ``k >= taps - 1``; a copy of those rows only)."""
    win = sliding_window_view(np.asarray(y, dtype=float), taps)[:, ::-1]
    return win[np.asarray(rows) - (taps - 1)]


def moments(taps: int, quantity: str) -> tuple[np.ndarray, np.ndarray]:
    """``(A, c)``: ``A w = c`` makes the taps exact on polynomials of degree up to ``n``
    (the derivative's order) at any delay: ``sum_i w_i (-i)^j = n!`` for ``j = n`` and 0
    for ``j < n`` (a constant gives 0, a ramp its slope: an offset in position never
    biases the estimate). Rows scaled to unit size (``i`` in units of ``taps``)."""
    n = DERIVATIVE_ORDER[quantity]
    u = -np.arange(taps) / taps
    A = np.vander(u, n + 1, increasing=True).T  # row j: (-i / taps)^j
    c = np.zeros(n + 1)
    c[n] = math.factorial(n) / float(taps) ** n
    return A, c


def solve_ridge(
    gram: np.ndarray, xtb: np.ndarray, ridge: float, A: np.ndarray | None = None, c=None
) -> np.ndarray:
    """``argmin ||X w - b||^2 + lambda ||w||^2`` (``G = X^T X``, ``lambda = ridge *
    mean(diag(G))``), subject to ``A w = c`` if given: ``w = w0 - M A^T (A M A^T)^-1 (A
    w0 - c)``, ``M = (G + lambda I)^-1``, ``w0 = M X^T b``."""
    lam = ridge * float(np.mean(np.diag(gram)))
    a = gram + lam * np.eye(gram.shape[0])
    rhs = xtb[:, None] if A is None else np.column_stack((xtb, A.T))
    try:
        sol = cho_solve(cho_factor(a, check_finite=False), rhs, check_finite=False)
    except LinAlgError:  # (not positive definite to rounding: the general solver)
        sol = np.linalg.solve(a, rhs)
    w0 = sol[:, 0]
    if A is None:
        return w0
    MAt = sol[:, 1:]
    return w0 - MAt @ np.linalg.solve(A @ MAt, A @ w0 - c)


def fit(
    y: np.ndarray,
    target: np.ndarray,
    h: float,
    taps: int,
    lag: int,
    rows: np.ndarray,
    ridge: float,
    quantity: str = "velocity",
    exact: bool = True,
) -> np.ndarray:
    """Taps minimising ``sum_k (h^n target[k - D] - sum_i w_i y[k - i])^2 + lambda
    ||w||^2`` over the samples ``k`` in ``rows`` (each ``>= taps - 1``; ``lambda`` as
    :func:`solve_ridge`), exact on polynomials of degree ``n`` if ``exact``
    (:func:`moments`).

    ``target`` is the derivative (m/s or m/s^2) to fit: the truth of a simulated or
    instrumented run. With ``taps`` comparable to the number of rows the taps learn the
    motion itself: fit on one run, use on the next."""
    X = design(y, taps, rows)
    b = np.asarray(target, dtype=float)[np.asarray(rows) - lag] * h ** DERIVATIVE_ORDER[quantity]
    A, c = moments(taps, quantity) if exact else (None, None)
    return solve_ridge(X.T @ X, X.T @ b, ridge, A, c)
