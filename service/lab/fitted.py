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

import estimators
from estimators import wiener

from .objective import MAX_WINDOW, Objective, TuneResult, defaults, is_dead

FOLDS = 5
PASTS = 10  # windows tried, log-spaced from MIN_PAST
MIN_PAST = 8  # samples
RIDGES = tuple(10.0**e for e in range(-9, 0))  # lambda / mean(diag(X^T X))
CHUNK = 4096  # rows of the design matrix built at once (its memory: CHUNK x taps)


def pasts(longest: int) -> list[int]:
    """The windows tried: ``PASTS`` log-spaced whole numbers from ``MIN_PAST`` to
    ``longest`` samples (fewer if they coincide)."""
    if longest < MIN_PAST:
        return [max(longest, 0)]
    return sorted({int(round(x)) for x in np.geomspace(MIN_PAST, longest, PASTS)})


def _grams(y, taps, rows, b, folds):
    """Per fold: ``(X_f^T X_f, X_f^T b_f)``, the design built ``CHUNK`` rows at a time."""
    out = []
    for f in folds:
        g, x = np.zeros((taps, taps)), np.zeros(taps)
        for lo in range(0, len(f), CHUNK):
            part = f[lo : lo + CHUNK]
            X = wiener.design(y, taps, rows[part])
            g += X.T @ X
            x += X.T @ b[part]
        out.append((g, x))
    return out


def _predict(y, taps, rows, W):
    """``X W`` for the design of ``y`` at ``rows``, built ``CHUNK`` rows at a time."""
    return np.concatenate(
        [wiener.design(y, taps, rows[lo : lo + CHUNK]) @ W for lo in range(0, len(rows), CHUNK)]
    )


def cross_validated(y, taps, rows, b, quantity, exact=True):
    """``(cv_sse, ridge, prediction, gram, xtb)``: for the design of ``y`` with ``taps``
    at the samples ``rows`` against ``b``, the least held-out sum of squares over
    ``RIDGES`` (blocks as the module says, the taps exact on polynomials of the
    derivative's order if ``exact``), that ridge, its held-out prediction, and the whole
    design's ``X^T X``, ``X^T b`` (for the refit). Each block's design is built once
    for every ridge (its taps for all ridges, then one product)."""
    folds = np.array_split(np.arange(len(b)), FOLDS)
    parts = _grams(y, taps, rows, b, folds)
    gram = sum(p[0] for p in parts)
    xtb = sum(p[1] for p in parts)
    A, c = wiener.moments(taps, quantity) if exact else (None, None)
    pred = np.empty((len(b), len(RIDGES)))  # column j: held-out prediction at RIDGES[j]
    for f, (g, x) in zip(folds, parts, strict=True):
        W = np.column_stack([wiener.solve_ridge(gram - g, xtb - x, r, A, c) for r in RIDGES])
        pred[f] = _predict(y, taps, rows[f], W)
    sse = np.sum((pred - b[:, None]) ** 2, axis=0)
    j = int(np.argmin(sse))
    return float(sse[j]), RIDGES[j], pred[:, j], gram, xtb


def _best_window(obj: Objective, windows: list[int]) -> tuple[dict[str, Any], dict[str, int]]:
    """The window and ridge of least cross-validated MSE over ``windows`` (past
    samples), the fit's Gram matrices with them; and the candidates counted as dead or
    not finite."""
    order = estimators.DERIVATIVE_ORDER[obj.quantity]
    max_lag, idx = obj.max_lag, obj.scored  # target sample t: its estimate at t + max_lag
    scale = obj.h**order
    b = obj.target[idx] * scale
    var = float(np.var(obj.target[idx]))
    best: dict[str, Any] = {"cv": math.inf}
    counts = {"evaluations": 0, "dead": 0, "not_finite": 0}
    for past in windows:
        taps = past + max_lag + 1
        if not np.isfinite(obj.y[idx.min() - past : idx.max() + max_lag + 1]).all():
            counts["not_finite"] += 1  # (a gap in the record: its windows have no estimate)
            continue
        sse, ridge, pred, gram, xtb = cross_validated(obj.y, taps, idx + max_lag, b, obj.quantity)
        counts["evaluations"] += len(RIDGES)
        cv = sse / len(b) / scale**2
        if is_dead(cv, pred / scale, var):
            counts["dead"] += 1
            continue
        if cv < best["cv"]:
            best = {"cv": cv, "past": past, "ridge": ridge, "taps": taps, "gram": gram, "xtb": xtb}
    return best, counts


def tune_fitted(obj: Objective) -> TuneResult:
    """The fitted method ``obj.method`` tuned as the module says, against ``obj``'s
    target over its scored samples (``obj.scored``, the same for every method), delayed
    by its whole budget ``obj.max_lag``."""
    t0 = time.perf_counter()
    order = estimators.DERIVATIVE_ORDER[obj.quantity]
    max_lag, idx = obj.max_lag, obj.scored
    windows = pasts(min(int(idx.min()), MAX_WINDOW)) if idx.size else []
    best, counts = _best_window(obj, windows)
    own = {**defaults(obj.method), "quantity": obj.quantity}
    found = math.isfinite(best["cv"])
    params, fit_mse = own, math.inf
    if found:
        A, c = wiener.moments(best["taps"], obj.quantity)
        w = wiener.solve_ridge(best["gram"], best["xtb"], best["ridge"], A, c)
        params = {
            "lag_samples": max_lag,
            "quantity": obj.quantity,
            "weights": tuple(float(x) for x in w),
            "fit_h": obj.h,
        }
        fit_mse = obj(params)  # the class itself, streamed: the taps as the service runs them
        found = math.isfinite(fit_mse)
    dead, not_finite = counts["dead"] + obj.dead, counts["not_finite"] + obj.not_finite
    # the default (the central difference, 1 sample late) where the budget allows it
    default_mse = obj(own) if own["lag_samples"] <= max_lag and order == 1 else math.inf
    res = TuneResult(
        obj.method,
        params if found else own,
        best["cv"] if found else math.inf,
        own,
        default_mse,
        counts["evaluations"] + len(obj.cache),
        dead=dead,
        not_finite=not_finite,
        delay_s=max_lag * obj.h if found else 0.0,
    )
    if found:
        res.edges = [
            f"{best['taps']} taps ({best['past']} past, {max_lag} ahead), exact on degree "
            f"{order}, ridge {best['ridge']:.0e}: MSE cross-validated over {FOLDS} blocks of "
            f"time ({fit_mse:.4e} on its own data)"
        ]
        if best["past"] == windows[-1]:
            res.edges.append(
                f"at the longest window ({best['past']} samples): the record's samples before "
                "scoring starts (--start) bound it"
            )
    res.wall_s = time.perf_counter() - t0
    return res
