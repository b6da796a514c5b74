"""The ``smoothed`` reference: a rig's own velocity and acceleration from its measured
position alone, by a zero-phase local polynomial fit, available ``D = (W - 1) / 2``
samples late.

For a bench with no velocity sensor the only truth is the position. A Savitzky-Golay
fit (a least-squares polynomial of order ``ORDER`` over ``W`` samples centred on sample
``k``) gives ``v_s(k)``, ``a_s(k)`` once sample ``k + D`` has come; each causal method's
estimate of sample ``k`` is then scored against it. What it cannot see: it shares the
sensor's noise (a little of it, averaged over ``W``) and its bandwidth is limited by
``W`` (motion faster than ``~1 / W`` is smoothed away, and so is the chattering), so it
ranks methods well where the motion is slow against ``W`` and says nothing of errors the
sensor itself hides. Streaming and offline give the same numbers (one FIR filter, the
fit's coefficients): :func:`offline` for the study and the tuner.

On the samples' own times the fit is the least-squares cubic on the ``W`` samples'
actual times, centred on sample ``k``'s (:func:`local_fit`); a window whose steps are
all ``h`` (to ``SNAP``) is the FIR filter above, and one that spans a pause of the
sampling clock (a step longer than ``PAUSE_STEPS h``) gives no fit (NaN).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from estimators.base import PAUSE_STEPS, SNAP

WINDOW = 0.02  # s: the default fit window W (chosen from measurements: README)
ORDER = 3  # the local polynomial's order (cubic: exact on a parabola, unbiased velocity)


def window_samples(h: float, window: float) -> int:
    """``W``: the odd number of samples nearest ``window / h`` (at least ``ORDER + 2``)."""
    return max(ORDER + 2, int(round(window / h)) | 1)


def savgol_taps(w: int, order: int, deriv: int, delta: float) -> np.ndarray:
    """The ``w`` taps (oldest sample first; ``w`` odd) whose dot product with a window of
    samples ``delta`` s apart is the ``deriv``-th derivative at its centre of their
    least-squares polynomial of ``order`` (Savitzky-Golay): with the offsets
    ``u_i = (i - D) / D`` (``D = (w - 1) / 2``, in ``[-1, 1]`` for a well-conditioned
    fit), ``c = deriv! / (D delta)^deriv * pinv(U)[deriv]``, ``U_ik = u_i^k``. What
    ``scipy.signal.savgol_coeffs(w, order, deriv, delta, use="dot")`` gives (to rounding),
    without importing scipy.signal (most of a second at every start of a service)."""
    d = (w - 1) // 2
    u = (np.arange(w) - d) / d
    vander = u[:, None] ** np.arange(order + 1)
    return np.linalg.pinv(vander)[deriv] * (math.factorial(deriv) / (d * delta) ** deriv)


def kernels(h: float, window: float) -> np.ndarray:
    """``(2, W)`` FIR kernels (tap ``i`` multiplies the sample ``i`` steps back) whose
    output at sample ``k + D`` is the fit's velocity (m/s) and acceleration (m/s^2) at
    sample ``k``."""
    w = window_samples(h, window)
    return np.array([savgol_taps(w, ORDER, d, h)[::-1] for d in (1, 2)])


@numba.njit(cache=True)
def local_fit(ext_t, ext, h, order, out):  # pragma: no cover - compiled
    """``out[:, j]``: velocity (m/s) and acceleration (m/s^2) at the centre sample of the
    window ``ext[j : j + W]`` (times ``ext_t``) of the least-squares polynomial of
    ``order`` on the samples' actual times; NaN where the window holds a non-finite
    sample or time, or a step longer than ``PAUSE_STEPS h``."""
    w = ext.shape[0] - out.shape[1] + 1
    d = (w - 1) // 2
    scale = d * h  # s: the lags in units of half a window (a well-conditioned system)
    m = order + 1
    for j in range(out.shape[1]):
        tc = ext_t[j + d]
        ok = np.isfinite(tc)
        for i in range(w):
            ti, yi = ext_t[j + i], ext[j + i]
            if not (np.isfinite(ti) and np.isfinite(yi)):
                ok = False
            elif i > 0 and ti - ext_t[j + i - 1] > PAUSE_STEPS * h:
                ok = False
        if not ok:
            out[0, j] = np.nan
            out[1, j] = np.nan
            continue
        G = np.zeros((m, m))
        r = np.zeros(m)
        for i in range(w):
            u = (ext_t[j + i] - tc) / scale
            p = np.empty(m)
            p[0] = 1.0
            for k in range(1, m):
                p[k] = p[k - 1] * u
            for a in range(m):
                r[a] += p[a] * ext[j + i]
                for b in range(m):
                    G[a, b] += p[a] * p[b]
        c = np.linalg.solve(G, r)
        out[0, j] = c[1] / scale
        out[1, j] = 2.0 * c[2] / (scale * scale)


@numba.njit(cache=True)
def _last_uneven(t, last, h):  # pragma: no cover - compiled
    """The index of the last sample of ``t`` whose step (from ``last`` for the first; NaN:
    none) is more than ``SNAP h`` off ``h``, or -1."""
    found = -1
    prev = last
    for i in range(t.shape[0]):
        d = t[i] - prev
        if abs(d - h) > SNAP * h:  # (False for NaN: the first sample of a stream)
            found = i
        prev = t[i]
    return found


@numba.njit(cache=True)
def _smooth_block(tail_y, tail_t, y, t, last, h, kernels, even_before, out):  # pragma: no cover
    """The fit's ``out[:, j]`` (velocity m/s, acceleration m/s^2) for the block ``y`` at
    times ``t`` after the ``tail`` (the last ``W - 1`` samples and their times, updated
    in place): the FIR ``out[q, j] = sum_i kernels[q, i] ext[j + W - 1 - i]`` where the
    block's steps are all ``h`` and the tail was too (``even_before`` steps in a row),
    else :func:`local_fit` on the actual times. NaN where a window holds a non-finite
    sample. Returns the index of the block's last uneven step (-1: none)."""
    n, m = y.shape[0], tail_y.shape[0]
    w = m + 1
    uneven = _last_uneven(t, last, h)
    ext_y = np.empty(m + n)
    ext_t = np.empty(m + n)
    ext_y[:m] = tail_y
    ext_y[m:] = y
    ext_t[:m] = tail_t
    ext_t[m:] = t
    if uneven < 0 and even_before >= m:
        for j in range(n):
            bad = False
            for i in range(w):
                if not np.isfinite(ext_y[j + w - 1 - i]):
                    bad = True
                    break
            for q in range(kernels.shape[0]):
                if bad:
                    out[q, j] = np.nan
                    continue
                acc = 0.0
                for i in range(w):
                    acc += kernels[q, i] * ext_y[j + w - 1 - i]
                out[q, j] = acc
    else:
        local_fit(ext_t, ext_y, h, ORDER, out)
    tail_y[:] = ext_y[n:]
    tail_t[:] = ext_t[n:]
    return uneven


class SmoothedReference:
    """Streams ``y`` (m) in blocks, at the times ``t`` (s; None: each ``h`` after the
    one before); each block's output belongs ``delay`` samples back. The same numbers
    whatever the blocks (one compiled loop for any block)."""

    def __init__(self, h: float, window: float = WINDOW) -> None:
        self.h = h
        self.window = window
        self._k = np.ascontiguousarray(kernels(h, window))
        w = self._k.shape[1]
        self.delay = (w - 1) // 2  # samples
        self._tail_y = np.full(w - 1, np.nan)  # NaN before the first sample: no fit reaches back
        self._tail_t = np.full(w - 1, np.nan)  # s, of those samples
        self._even = w  # steps of h in a row up to the newest (the start counts as even)
        self._t_last = np.nan  # s (NaN: no sample yet)

    def update(self, y: np.ndarray, t: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(v_s, a_s)`` of the samples ``delay`` before each of ``y``'s (NaN while the
        window is not full)."""
        fit = self.fit(y, t)
        return fit[0], fit[1]

    def fit(self, y: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
        """:meth:`update`'s ``(v_s, a_s)`` as the rows of one ``(2, n)`` array."""
        y = np.ascontiguousarray(y, dtype=np.float64)
        n = len(y)
        if t is None:
            last = self._t_last if self._t_last == self._t_last else -self.h
            t = last + self.h * np.arange(1, n + 1)
        t = np.ascontiguousarray(t, dtype=np.float64)
        out = np.empty((2, n))
        uneven = _smooth_block(
            self._tail_y, self._tail_t, y, t, self._t_last, self.h, self._k, self._even, out
        )
        if n:
            self._t_last = float(t[-1])
            self._even = n - 1 - uneven if uneven >= 0 else self._even + n
        return out


@numba.njit(cache=True)
def delayed_rows(tail, rows):  # pragma: no cover - compiled
    """The rows ``len(tail)`` before each of ``rows`` (a new array); ``tail`` (updated in
    place) becomes the newest ``len(tail)`` rows."""
    n, d = rows.shape[0], tail.shape[0]
    ext = np.empty((d + n, rows.shape[1]))
    ext[:d] = tail
    ext[d:] = rows
    tail[:] = ext[n:]
    return ext[:n]


class DelayLine:
    """The last ``delay`` rows of a ``(n, channels)`` stream: each block comes out as the
    rows ``delay`` samples before it (NaN before the first)."""

    def __init__(self, delay: int, channels: int) -> None:
        self.delay = delay
        self.tail = np.full((delay, channels), np.nan)  # the last ``delay`` rows, oldest first

    def reshape_channels(self, keep: np.ndarray, add: int) -> None:
        """Keep the channels ``keep`` (old indices, in order) and append ``add`` new ones."""
        self.tail = np.concatenate((self.tail[:, keep], np.full((self.delay, add), np.nan)), 1)

    def push(self, rows: np.ndarray) -> np.ndarray:
        """The rows ``delay`` samples before each of ``rows``."""
        return delayed_rows(self.tail, np.ascontiguousarray(rows, dtype=np.float64))

    def push_ext(self, rows: np.ndarray) -> np.ndarray:
        """The ``delay`` rows before ``rows``, then ``rows`` (a new array)."""
        ext = np.concatenate((self.tail, rows))
        self.tail = ext[rows.shape[0] :].copy()
        return ext


def offline(
    y: np.ndarray, h: float, window: float = WINDOW, t: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, int]:
    """``(v_s, a_s, D)`` of a whole record, aligned with ``y`` (``v_s[k]`` is the fit at
    sample ``k``; NaN for the first and last ``D`` samples): what the live reference
    gives ``D`` samples late."""
    ref = SmoothedReference(h, window)  # the live reference over the whole record
    d = ref.delay
    late_v, late_a = ref.update(y, t)  # output k is the fit at sample k - d
    v, a = np.full(len(y), np.nan), np.full(len(y), np.nan)
    v[: len(y) - d], a[: len(y) - d] = late_v[d:], late_a[d:]
    return v, a, d
