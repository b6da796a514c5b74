"""Error metrics of many channels at once, O(1) amortised per sample (NaNs ignored).

* rolling: MSE and STD over the last ``window`` samples (running sums over a ring
  buffer, recomputed exactly once per window so rounding cannot drift);
* steady state: MSE and STD of every sample with ``t >= start`` (Chan's pairwise
  merge of per-batch mean and squared deviations), the study's
  ``MSE = (1/n) sum e_i^2`` and ``STD = sqrt((1/n) sum (e_i - mean(e))^2)``.
"""

from __future__ import annotations

import numpy as np


class RollingMoments:
    """Sum, sum of squares and count of the finite values among the last ``window`` rows.

    The sums are of ``e - shift`` with ``shift`` near the window's mean (re-chosen at
    every exact recompute), so the variance does not cancel catastrophically.
    """

    def __init__(self, window: int, channels: int) -> None:
        if window < 1:
            raise ValueError(f"rolling window must be >= 1 sample, got {window}")
        self.window = window
        self.ring = np.full((window, channels), np.nan)
        self.reset()

    def reset(self) -> None:
        self.ring[:] = np.nan
        self.pos = 0
        self.since_exact = 0
        self.s1 = np.zeros(self.ring.shape[1])
        self.s2 = np.zeros(self.ring.shape[1])
        self.count = np.zeros(self.ring.shape[1])
        self.shift = np.zeros(self.ring.shape[1])

    def update(self, e: np.ndarray) -> None:
        """Push rows ``e`` of shape ``(n, channels)``."""
        n, w = e.shape[0], self.window
        if n >= w:
            self.ring[:] = e[-w:]
            self.pos = 0
            self._exact()
            return
        empty = (self.count == 0) & np.isfinite(e).any(axis=0)
        if empty.any():  # sums are zero there: the shift may change for free
            with np.errstate(invalid="ignore"):
                self.shift[empty] = np.nanmean(e[:, empty], axis=0)
        idx = (self.pos + np.arange(n)) % w
        old = self.ring[idx] - self.shift
        self.s1 -= np.nansum(old, axis=0)
        self.s2 -= np.nansum(old * old, axis=0)
        self.count -= np.isfinite(old).sum(axis=0)
        self.ring[idx] = e
        d = e - self.shift
        self.s1 += np.nansum(d, axis=0)
        self.s2 += np.nansum(d * d, axis=0)
        self.count += np.isfinite(e).sum(axis=0)
        self.pos = (self.pos + n) % w
        self.since_exact += n
        if self.since_exact >= w:
            self._exact()

    def _exact(self) -> None:
        self.count = np.isfinite(self.ring).sum(axis=0).astype(float)
        with np.errstate(invalid="ignore", divide="ignore"):
            self.shift = np.where(self.count > 0, np.nansum(self.ring, axis=0) / self.count, 0.0)
        d = self.ring - self.shift
        self.s1 = np.nansum(d, axis=0)
        self.s2 = np.nansum(d * d, axis=0)
        self.since_exact = 0

    def mse_std(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(mse, std, n)`` per channel; NaN where the window holds no finite value."""
        with np.errstate(invalid="ignore", divide="ignore"):
            c = np.where(self.count > 0, self.count, np.nan)
            dm = self.s1 / c  # mean of e - shift
            var = np.maximum(self.s2 / c - dm * dm, 0.0)
            mean = self.shift + dm
        return var + mean * mean, np.sqrt(var), self.count.copy()


class SteadyMoments:
    """Count, mean and sum of squared deviations of the finite values with ``t >= start``."""

    def __init__(self, start: float, channels: int) -> None:
        self.start = start
        self.n = np.zeros(channels)
        self.mean = np.zeros(channels)
        self.m2 = np.zeros(channels)

    def update(self, t: np.ndarray, e: np.ndarray) -> None:
        sel = e[t >= self.start]
        if sel.shape[0] == 0:
            return
        ok = np.isfinite(sel)
        nb = ok.sum(axis=0).astype(float)
        x = np.where(ok, sel, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mb = np.where(nb > 0, x.sum(axis=0) / np.maximum(nb, 1), 0.0)
        m2b = np.where(ok, (sel - mb) ** 2, 0.0).sum(axis=0)
        n = self.n + nb
        with np.errstate(invalid="ignore", divide="ignore"):
            delta = mb - self.mean
            frac = np.where(n > 0, nb / np.maximum(n, 1), 0.0)
            self.mean = self.mean + delta * frac
            self.m2 = self.m2 + m2b + delta * delta * self.n * frac
        self.n = n

    def mse_std(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(mse, std, n)`` per channel; NaN where no sample was taken yet."""
        with np.errstate(invalid="ignore", divide="ignore"):
            n = np.where(self.n > 0, self.n, np.nan)
            var = self.m2 / n
            return var + self.mean**2 * (n / n), np.sqrt(var), self.n.copy()


def mse_std(e: np.ndarray) -> tuple[float, float]:
    """The study's figures of one error trace, NaNs left out:
    ``MSE = (1/n) sum e_i^2``, ``STD = sqrt((1/n) sum (e_i - mean e)^2)``."""
    x = e[np.isfinite(e)]
    if x.size == 0:
        return float("nan"), float("nan")
    return float(np.mean(x * x)), float(np.std(x))
