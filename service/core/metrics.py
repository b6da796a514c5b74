"""Error metrics of many channels at once, O(1) amortised per sample (NaNs ignored).

* rolling: MSE and STD over the last ``window`` samples (running sums over a ring
  buffer, recomputed exactly once per window so rounding cannot drift);
* steady state: MSE and STD of every sample with ``t >= start`` (Chan's pairwise
  merge of per-batch mean and squared deviations), the study's
  ``MSE = (1/n) sum e_i^2`` and ``STD = sqrt((1/n) sum (e_i - mean(e))^2)``.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def rolling_push(ring, pos, shift, s1, s2, count, e):  # pragma: no cover - compiled
    """Push rows ``e`` into the ring at ``pos``: subtract what leaves the window from the
    shifted sums, add what enters (non-finite values are not counted). Returns the new
    position."""
    n, c = e.shape
    w = ring.shape[0]
    for k in range(c):  # a channel with nothing in its window may re-choose its shift
        if count[k] == 0:
            total, m = 0.0, 0
            for i in range(n):
                if np.isfinite(e[i, k]):
                    total += e[i, k]
                    m += 1
            if m > 0:
                shift[k] = total / m
    for i in range(n):
        for k in range(c):
            old = ring[pos, k]
            if np.isfinite(old):
                d = old - shift[k]
                s1[k] -= d
                s2[k] -= d * d
                count[k] -= 1
            x = e[i, k]
            ring[pos, k] = x
            if np.isfinite(x):
                d = x - shift[k]
                s1[k] += d
                s2[k] += d * d
                count[k] += 1
        pos += 1
        if pos == w:
            pos = 0
    return pos


@numba.njit(cache=True)
def steady_merge(t, e, start, n_acc, mean_acc, m2_acc):  # pragma: no cover - compiled
    """Merge the finite ``e`` rows with ``t >= start`` into per-channel (count, mean, M2)
    with Chan's pairwise formula: ``M2 = M2_a + M2_b + delta^2 n_a n_b / n``."""
    n, c = e.shape
    for k in range(c):
        nb, total = 0, 0.0
        for i in range(n):
            if t[i] >= start and np.isfinite(e[i, k]):
                nb += 1
                total += e[i, k]
        if nb == 0:
            continue
        mb = total / nb
        m2b = 0.0
        for i in range(n):
            if t[i] >= start and np.isfinite(e[i, k]):
                d = e[i, k] - mb
                m2b += d * d
        na = n_acc[k]
        nt = na + nb
        delta = mb - mean_acc[k]
        mean_acc[k] += delta * nb / nt
        m2_acc[k] += m2b + delta * delta * na * nb / nt
        n_acc[k] = nt


@numba.njit(cache=True)
def rolling_recompute(ring, shift, s1, s2, count):  # pragma: no cover - compiled
    """The sums afresh from the ring's finite values, in place: per channel ``count``,
    ``shift`` their mean (0 where there are none), ``s1 = sum(e - shift)``, ``s2 =
    sum((e - shift)^2)`` (two passes, row by row)."""
    rows, c = ring.shape
    count[:] = 0.0
    s1[:] = 0.0
    s2[:] = 0.0
    for i in range(rows):
        for k in range(c):
            x = ring[i, k]
            if np.isfinite(x):
                count[k] += 1.0
                s1[k] += x
    for k in range(c):
        shift[k] = s1[k] / count[k] if count[k] > 0 else 0.0
        s1[k] = 0.0
    for i in range(rows):
        for k in range(c):
            x = ring[i, k]
            if np.isfinite(x):
                d = x - shift[k]
                s1[k] += d
                s2[k] += d * d


@numba.njit(cache=True)
def _rolling_figures(shift, s1, s2, count):  # pragma: no cover - compiled
    """Per channel of the shifted sums over ``count`` values: ``dm = s1 / count``,
    ``var = max(s2 / count - dm^2, 0)``, ``MSE = var + (shift + dm)^2``, ``STD =
    sqrt(var)``; NaN where ``count`` is 0."""
    k = count.shape[0]
    mse, std = np.empty(k), np.empty(k)
    for i in range(k):
        c = count[i]
        if c > 0:
            dm = s1[i] / c
            var = s2[i] / c - dm * dm
            if var < 0.0:
                var = 0.0
            mean = shift[i] + dm
            mse[i] = var + mean * mean
            std[i] = np.sqrt(var)
        else:
            mse[i] = std[i] = np.nan
    return mse, std


@numba.njit(cache=True)
def _steady_figures(n, mean, m2):  # pragma: no cover - compiled
    """Per channel: ``var = M2 / n``, ``MSE = var + mean^2``, ``STD = sqrt(var)``; NaN
    where ``n`` is 0."""
    k = n.shape[0]
    mse, std = np.empty(k), np.empty(k)
    for i in range(k):
        if n[i] > 0:
            var = m2[i] / n[i]
            mse[i] = var + mean[i] * mean[i]
            std[i] = np.sqrt(var)
        else:
            mse[i] = std[i] = np.nan
    return mse, std


FIRST_ROWS = 256  # the ring's rows at first: it grows to the window as rows come


class RollingMoments:
    """Sum, sum of squares and count of the finite values among the last ``window`` rows.

    The sums are of ``e - shift`` with ``shift`` near the window's mean (re-chosen at
    every exact recompute), so the variance does not cancel catastrophically. The ring
    grows (doubling) to ``window`` rows as rows come, so a stream that sent a few
    samples costs a few hundred rows, not a whole window.
    """

    def __init__(self, window: int, channels: int) -> None:
        if window < 1:
            raise ValueError(f"rolling window must be >= 1 sample, got {window}")
        self.window = window
        self.ring = np.full((min(window, FIRST_ROWS), channels), np.nan)
        self.reset()

    def reset(self) -> None:
        self.ring[:] = np.nan
        self.pos = 0
        self.since_exact = 0
        self.s1 = np.zeros(self.ring.shape[1])
        self.s2 = np.zeros(self.ring.shape[1])
        self.count = np.zeros(self.ring.shape[1])
        self.shift = np.zeros(self.ring.shape[1])

    def reshape_channels(self, keep: np.ndarray, add: int) -> None:
        """Keep the channels ``keep`` (old indices, in order) and append ``add`` empty ones."""
        rows = self.ring.shape[0]
        self.ring = np.concatenate((self.ring[:, keep], np.full((rows, add), np.nan)), axis=1)
        for name in ("s1", "s2", "count", "shift"):
            setattr(self, name, np.concatenate((getattr(self, name)[keep], np.zeros(add))))

    def update(self, e: np.ndarray) -> None:
        """Push rows ``e`` of shape ``(n, channels)``."""
        n = e.shape[0]
        if not self.make_room(n):
            self.ring[:] = e[-self.window :]
            self.pos = 0
            self._exact()
            return
        self.pos = rolling_push(
            self.ring, self.pos, self.shift, self.s1, self.s2, self.count, np.ascontiguousarray(e)
        )
        self.pushed(n)

    def make_room(self, n: int) -> bool:
        """Grow the ring for ``n`` more rows; False when ``n`` rows fill the whole
        window (they replace it: :meth:`update` recomputes exactly), True when they go
        through :func:`rolling_push` (then :meth:`pushed`)."""
        w = self.window
        rows = self.ring.shape[0]
        if rows < w and self.pos + n >= rows:  # (never wrapped: rows [0, pos) are filled)
            grown = np.full((min(w, max(2 * rows, self.pos + n + 1)), self.ring.shape[1]), np.nan)
            grown[:rows] = self.ring
            self.ring = grown
        return n < w

    def pushed(self, n: int) -> None:
        """``n`` rows went through :func:`rolling_push`: an exact recompute once a window."""
        self.since_exact += n
        if self.since_exact >= self.window:
            self._exact()

    def _exact(self) -> None:
        rolling_recompute(self.ring, self.shift, self.s1, self.s2, self.count)
        self.since_exact = 0

    def mse_std(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(mse, std, n)`` per channel; NaN where the window holds no finite value."""
        mse, std = _rolling_figures(self.shift, self.s1, self.s2, self.count)
        return mse, std, self.count.copy()


class SteadyMoments:
    """Count, mean and sum of squared deviations of the finite values with ``t >= start``."""

    def __init__(self, start: float, channels: int) -> None:
        self.start = start
        self.n = np.zeros(channels)
        self.mean = np.zeros(channels)
        self.m2 = np.zeros(channels)

    def reshape_channels(self, keep: np.ndarray, add: int) -> None:
        """Keep the channels ``keep`` (old indices, in order) and append ``add`` empty ones."""
        for name in ("n", "mean", "m2"):
            setattr(self, name, np.concatenate((getattr(self, name)[keep], np.zeros(add))))

    def update(self, t: np.ndarray, e: np.ndarray) -> None:
        """Merge rows ``e`` (shape ``(n, channels)``) taken at sample times ``t`` (s)."""
        if t[-1] < self.start:
            return
        steady_merge(
            np.ascontiguousarray(t, dtype=np.float64),
            np.ascontiguousarray(e, dtype=np.float64),
            float(self.start),
            self.n,
            self.mean,
            self.m2,
        )

    def mse_std(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(mse, std, n)`` per channel; NaN where no sample was taken yet."""
        mse, std = _steady_figures(self.n, self.mean, self.m2)
        return mse, std, self.n.copy()


def mse_std(e: np.ndarray) -> tuple[float, float]:
    """The study's figures of one error trace, NaNs left out:
    ``MSE = (1/n) sum e_i^2``, ``STD = sqrt((1/n) sum (e_i - mean e)^2)``."""
    x = e[np.isfinite(e)]
    if x.size == 0:
        return float("nan"), float("nan")
    return float(np.mean(x * x)), float(np.std(x))


CHATTER_CUTOFF = 5.0  # Hz: the loop's chattering is what the tracking error has above this
LOOP_FIGURES = ("rms_tracking", "rms_chattering", "valve_tv")


class LoopMetrics:
    """Rolling and steady-state figures of a rig's position loop, from what it publishes.

    * ``rms_tracking`` (m): ``sqrt(mean e^2)``, ``e`` the tracking error;
    * ``rms_chattering`` (m): the same of ``e`` through a causal 2nd-order Butterworth
      high-pass at :data:`CHATTER_CUTOFF` (the reference is at most 1 Hz, the twisting
      loop's limit cycle 15-20 Hz);
    * ``valve_tv`` (V/s): total variation of the command per second, ``sum |u_i - u_i-1|
      / (n h)``: how hard the valve works.

    Streaming: the same numbers whatever the blocks (the filter keeps its state; the
    sums are those of :class:`RollingMoments` and :class:`SteadyMoments`, fed ``e``,
    the filtered ``e`` and ``sqrt|du|``, whose mean square is the mean of ``|du|``).
    """

    def __init__(self, h: float, window: int, steady_start: float) -> None:
        from scipy import signal

        self.h = h
        self._b, self._a = signal.butter(2, CHATTER_CUTOFF, "highpass", fs=1.0 / h)
        self._lfilter = signal.lfilter
        self.rolling = RollingMoments(window, 3)
        self.steady = SteadyMoments(steady_start, 3)
        self._zi = np.zeros(2)
        self._u_last = float("nan")

    def reset(self) -> None:
        """A gap: the filter and the last command start afresh, and so does the rolling
        window (as the estimators' errors); the steady-state sums go on."""
        self._zi = np.zeros(2)
        self._u_last = float("nan")
        self.rolling.reset()

    def update(self, t: np.ndarray, u: np.ndarray, e: np.ndarray) -> None:
        """Samples at times ``t`` (s): command ``u`` (V), tracking error ``e`` (m)."""
        finite = np.isfinite(e)
        hp, self._zi = self._lfilter(self._b, self._a, np.where(finite, e, 0.0), zi=self._zi)
        hp[~finite] = np.nan
        du = np.abs(np.diff(u, prepend=self._u_last))
        self._u_last = float(u[-1])
        rows = np.stack((e, hp, np.sqrt(du)), axis=1)
        self.rolling.update(rows)
        self.steady.update(t, rows)

    def figures(self) -> dict:
        """``{figure: {"rolling": x, "steady": x}}`` (SI units; None where not known yet)."""
        out = {}
        for src, (mse, _, n) in (
            ("rolling", self.rolling.mse_std()),
            ("steady", self.steady.mse_std()),
        ):
            vals = (np.sqrt(mse[0]), np.sqrt(mse[1]), mse[2] / self.h)
            for name, v, count in zip(LOOP_FIGURES, vals, n, strict=True):
                out.setdefault(name, {})[src] = float(v) if count > 0 and np.isfinite(v) else None
        return out
