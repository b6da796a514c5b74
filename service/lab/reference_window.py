"""The smoothed reference's window ``W`` chosen from the data (the tuner's truth-free
criterion).

A centred cubic Savitzky-Golay fit over ``W`` samples estimates the velocity (or
acceleration) ``d_W = k_W * y``. Its error is noise plus bias::

    MSE(W) = sigma^2 ||k_W||^2 + b(W)^2

``sigma`` comes from the high-frequency residual (the third differences of ``y``, which
a smooth signal barely reaches: ``var(Delta^3 y) = 20 sigma^2`` for white noise; median
absolute deviation, so corners and outliers do not inflate it). The bias is read off the
data by comparing the fit with the one over half (and over twice) the window:
``E (d_W - d_W')^2 = (b(W) - b(W'))^2 + sigma^2 ||k_W - k_W'||^2``, and on a smooth
signal the cubic fit's bias grows as ``W^4`` (velocity) or ``W^2`` (acceleration), so
``b(W) - b(W')`` gives ``b(W)``. Once a fit has smoothed a motion away, longer ones
differ little from each other, so the bias is taken to be at least that of every shorter
window whose estimate stood clear of its noise. ``W`` = the argmin of the estimated MSE over a
log-spaced grid from 7 samples to a tenth of the record.

Limits: it assumes white sensor noise (correlated noise looks like signal, and the
window comes out short) and a signal smooth over ``W`` (at corners the bias estimate is
a local average: the window comes out long for a triangle wave's flanks and short for
its corners, and lands between).
"""

from __future__ import annotations

import numpy as np

from ..core.smoothed import savgol_taps

ORDER = 3
BIAS_ORDER = {1: 4, 2: 2}  # the power of W in the cubic fit's velocity / acceleration bias


def noise_std(y: np.ndarray) -> float:
    """sigma (m): ``1.4826 MAD(Delta^3 y) / sqrt(20)`` (third differences of white noise
    have variance ``20 sigma^2``)."""
    d = np.diff(np.asarray(y, float), 3)
    d = d[np.isfinite(d)]
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / np.sqrt(20.0))


def _kernel(w: int, deriv: int, h: float) -> np.ndarray:
    return savgol_taps(w, ORDER, deriv, h)


def _fit(y: np.ndarray, k: np.ndarray) -> np.ndarray:
    """The centred fit at every sample the window fits inside (``valid`` part)."""
    return np.convolve(y, k[::-1], mode="valid")


def _pair_excess(y: np.ndarray, sigma: float, short: int, long: int, deriv: int, h: float):
    """``(excess, noise)``: an unbiased estimate of ``(b(long) - b(short))^2`` (the mean
    square difference of the two fits less its noise part) and that noise part
    ``sigma^2 ||k_long - k_short||^2``."""
    k_long = _kernel(long, deriv, h)
    k_short = np.zeros(long)
    pad = (long - short) // 2
    k_short[pad : pad + short] = _kernel(short, deriv, h)
    d = _fit(y, k_long) - _fit(y, k_short)
    noise = sigma**2 * float(np.sum((k_long - k_short) ** 2))
    return float(np.mean(d * d)) - noise, noise


def estimated_mse(y: np.ndarray, h: float, w: int, deriv: int = 1, sigma: float | None = None):
    """``(noise, bias^2, clear)`` of the window-``w`` fit: its noise part, its bias from
    the half window and from the double one, whichever says more (the double's scaling
    law fails once the fit smooths the motion away, the half's is noisy at low noise),
    and whether that bias stood clear of the noise it was read through."""
    y = np.asarray(y, float)
    sigma = noise_std(y) if sigma is None else sigma
    p = BIAS_ORDER[deriv]
    pairs = [(max(ORDER + 2, (w // 2) | 1), w, 1.0 - (max(ORDER + 2, (w // 2) | 1) / w) ** p)]
    double = (2 * w) | 1
    if double < len(y) // 2:
        pairs.append((w, double, (double / w) ** p - 1.0))
    bias2, clear = 0.0, False
    for short, long, scale in pairs:
        excess, noise = _pair_excess(y, sigma, short, long, deriv, h)
        if excess / scale**2 > bias2:
            bias2, clear = excess / scale**2, excess > noise
    return sigma**2 * float(np.sum(_kernel(w, deriv, h) ** 2)), bias2, clear


def choose_window(y: np.ndarray, h: float, deriv: int = 1, longest: float | None = None):
    """``(W in s, grid)``: the window that minimises the estimated MSE, from 7 samples up
    to ``longest`` (s; default a tenth of the record), log-spaced; ``grid`` holds
    ``(W_s, noise, bias2)`` per candidate."""
    y = np.asarray(y, float)
    n = len(y)
    top = int(longest / h) if longest else n // 10
    ws = sorted({int(w) | 1 for w in np.geomspace(7, max(9, top), 24)})
    sigma = noise_std(y)
    grid, floor = [], 0.0
    for w in ws:
        if w >= n // 2:
            break
        noise, bias2, clear = estimated_mse(y, h, w, deriv, sigma)
        grid.append((w * h, noise, max(bias2, floor)))
        if clear:  # a longer fit is not taken to be less biased than this one
            floor = max(floor, bias2)
    best = min(grid, key=lambda g: g[1] + g[2])
    return best[0], grid
