"""The tuner's path for a fitted method (``Estimator.fitted``, the Wiener FIR): its taps
by ridge least squares against the target, its window and ridge by cross-validation.

The delay is the whole budget, ``D = max_delay / h`` samples (a least-squares fit given
more of the future does no worse in expectation). For each window of ``P`` past samples
(``PASTS`` log-spaced values up to the samples before scoring starts, at most
``MAX_WINDOW``) and each relative ridge in ``RIDGES``, the taps are fitted on four of
five contiguous blocks of the scored samples and scored on the fifth, every block in
turn; the pair with the least cross-validated MSE is refitted on every scored sample.
The MSE reported is the cross-validated one: a fit with ~``P`` free taps scored on its
own data would look better than it is. Blocks of time, not a random split: neighbouring
samples share their window's noise. The price: on a record that never repeats its
motion (one transient) the held-out block is unlike the rest and the fit is judged,
rightly, poor there.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from estimators import wiener

from .tune import DEAD_R2, DEAD_SPREAD, MAX_WINDOW, Objective, TuneResult, defaults

FOLDS = 5
PASTS = 10  # windows tried, log-spaced from MIN_PAST
MIN_PAST = 8  # samples
RIDGES = tuple(10.0**e for e in range(-9, 0))  # lambda / mean(diag(X^T X))


def _solve(gram: np.ndarray, xtb: np.ndarray, ridge: float) -> np.ndarray:
    lam = ridge * float(np.mean(np.diag(gram)))
    a = gram + lam * np.eye(gram.shape[0])
    try:
        return cho_solve(cho_factor(a, check_finite=False), xtb, check_finite=False)
    except LinAlgError:  # (not positive definite to rounding: the general solver)
        return np.linalg.solve(a, xtb)


def pasts(longest: int) -> list[int]:
    """The windows tried: ``PASTS`` log-spaced whole numbers from ``MIN_PAST`` to
    ``longest`` samples (fewer if they coincide)."""
    if longest < MIN_PAST:
        return [max(longest, 0)]
    return sorted({int(round(x)) for x in np.geomspace(MIN_PAST, longest, PASTS)})


def cross_validated(X: np.ndarray, b: np.ndarray) -> tuple[float, float, np.ndarray]:
    """``(cv_sse, ridge, prediction)``: the least held-out sum of squares over
    ``RIDGES`` (blocks as the module says), that ridge, and its held-out prediction."""
    folds = np.array_split(np.arange(len(b)), FOLDS)
    parts = [(X[f].T @ X[f], X[f].T @ b[f]) for f in folds]
    gram = sum(p[0] for p in parts)
    xtb = sum(p[1] for p in parts)
    best = (math.inf, math.nan, np.full(len(b), np.nan))
    for ridge in RIDGES:
        pred = np.empty(len(b))
        for f, (g, x) in zip(folds, parts, strict=True):
            pred[f] = X[f] @ _solve(gram - g, xtb - x, ridge)
        sse = float(np.sum((pred - b) ** 2))
        if sse < best[0]:
            best = (sse, ridge, pred)
    return best


def tune_fitted(obj: Objective, max_lag: int) -> TuneResult:
    """The fitted method ``obj.method`` tuned as the module says, against ``obj``'s
    target over its scored samples (``obj._idx``, the same for every method)."""
    t0 = time.perf_counter()
    order = wiener.ORDER[obj.quantity]
    idx = obj._idx  # target samples t; the estimate of t is made at k = t + D
    scale = obj.h**order
    b = obj.target[idx] * scale
    var = float(np.var(obj.target[idx]))
    best: dict[str, Any] = {"cv": math.inf}
    evaluations = dead = 0
    for past in pasts(min(int(idx.min()), MAX_WINDOW)):
        taps = past + max_lag + 1
        X = wiener.design(obj.y, taps, idx + max_lag)
        if not np.isfinite(X).all():
            continue
        sse, ridge, pred = cross_validated(X, b)
        evaluations += len(RIDGES)
        cv = sse / len(b) / scale**2
        est = pred / scale
        if cv >= (1.0 - DEAD_R2) * var or np.var(est) < DEAD_SPREAD * var:
            dead += 1
            continue
        if cv < best["cv"]:
            best = {"cv": cv, "past": past, "ridge": ridge, "X": X}
    own = defaults(obj.method)
    default_mse = obj(own)
    if not math.isfinite(best["cv"]):
        return TuneResult(obj.method, own, math.inf, own, default_mse, evaluations, dead=dead)
    w = _solve(best["X"].T @ best["X"], best["X"].T @ b, best["ridge"])
    params = {
        "lag_samples": max_lag,
        "quantity": obj.quantity,
        "weights": tuple(float(x) for x in w),
    }
    fit_mse = obj(params)  # the class itself, streamed: the taps as the service runs them
    res = TuneResult(
        obj.method,
        params,
        best["cv"],
        own,
        default_mse,
        evaluations + obj.evaluations,
        dead=dead + obj.dead,
        not_finite=obj.not_finite,
        delay_s=max_lag * obj.h,
    )
    res.edges = [
        f"{len(w)} taps ({best['past']} past, {max_lag} ahead), ridge {best['ridge']:.0e}: "
        f"MSE cross-validated over {FOLDS} blocks of time ({fit_mse:.4e} on its own data)"
    ]
    if best["past"] == max(pasts(min(int(idx.min()), MAX_WINDOW))):
        res.edges.append(
            f"at the longest window ({best['past']} samples): the record's samples before "
            "scoring starts (--start) bound it"
        )
    res.wall_s = time.perf_counter() - t0
    return res
