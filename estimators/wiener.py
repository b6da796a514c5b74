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

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .base import Estimator
from .fir import fir_filter
from .history import History
from .params import Param

ORDER = {"velocity": 1, "acceleration": 2}


class WienerFIR(Estimator):
    """FIR differentiator with fitted taps ``weights`` (``w_i`` multiplies ``y[k - i]``),
    delayed by ``lag`` (``D`` samples, s); ``quantity`` is the derivative the taps give.
    The default is the central difference ``(y[k] - y[k - 2]) / (2 h)``, delayed one
    sample."""

    name = "wiener_fir"
    linear = True
    delayed = True
    fitted = True  # the taps come from :func:`fit`, not from the tuner's search
    PARAMS = (
        Param("lag", "window", 1, 0, 100_000, unit="s", doc="delay D"),
        Param("quantity", "choice", "velocity", choices=tuple(ORDER), doc="what w gives"),
        Param("weights", "coefficients", (0.5, 0.0, -0.5), unit="1", doc="taps w_i (h^n / m)"),
    )

    def _setup(self) -> None:
        p = self.params
        w = np.asarray(p["weights"], dtype=float)
        lag = p["lag_samples"]
        if lag >= len(w):
            raise ValueError(f"lag_samples must be < the {len(w)} weights, got {lag}")
        kernels = np.full((3, len(w)), np.nan)
        kernels[0] = 0.0
        kernels[0, lag] = 1.0
        row = ORDER[p["quantity"]]
        kernels[row] = w / self.h**row
        self.kernels = kernels
        self.delay = lag * self.h  # s

    def _init_state(self, channels: int) -> None:
        self._hist = History(self.kernels.shape[1] - 1, channels)

    def _step(self, y: np.ndarray):
        warmup = self._hist.length - self._hist.filled
        out = fir_filter(self._hist.extend(y), self.kernels, warmup=warmup)
        return out[0], out[1], out[2]


def design(y: np.ndarray, taps: int, rows: np.ndarray) -> np.ndarray:
    """``(len(rows), taps)``: row ``j`` is ``y[k], y[k-1], .., y[k-taps+1]`` for ``k =
    rows[j]`` (every ``k >= taps - 1``), a view of ``y``."""
    win = sliding_window_view(np.asarray(y, dtype=float), taps)[:, ::-1]
    return win[rows - (taps - 1)]


def fit(
    y: np.ndarray,
    target: np.ndarray,
    h: float,
    taps: int,
    lag: int,
    rows: np.ndarray,
    ridge: float,
    quantity: str = "velocity",
) -> np.ndarray:
    """Taps minimising ``sum_k (h^n target[k - D] - sum_i w_i y[k - i])^2 + lambda
    ||w||^2`` over the samples ``k`` in ``rows`` (each ``>= taps - 1``), ``lambda =
    ridge * mean(diag(X^T X))`` (relative, so it does not depend on the signal's scale).

    ``target`` is the derivative (m/s or m/s^2) to fit: the truth of a simulated or
    instrumented run, or a non-causal reference. With ``taps`` comparable to the number
    of rows the taps learn the motion itself: fit on one run, use on the next."""
    X = design(y, taps, rows)
    b = np.asarray(target, dtype=float)[rows - lag] * h ** ORDER[quantity]
    return solve_ridge(X.T @ X, X.T @ b, ridge)


def solve_ridge(gram: np.ndarray, xtb: np.ndarray, ridge: float) -> np.ndarray:
    """``(G + lambda I)^-1 X^T b`` with ``lambda = ridge * mean(diag(G))``."""
    lam = ridge * float(np.mean(np.diag(gram)))
    return np.linalg.solve(gram + lam * np.eye(gram.shape[0]), xtb)
