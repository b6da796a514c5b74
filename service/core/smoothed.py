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

import numba
import numpy as np
from scipy.signal import savgol_coeffs

from estimators.base import PAUSE_STEPS, SNAP
from estimators.fir import fir_filter
from estimators.history import History

WINDOW = 0.02  # s: the default fit window W (chosen from measurements: README)
ORDER = 3  # the local polynomial's order (cubic: exact on a parabola, unbiased velocity)


def window_samples(h: float, window: float) -> int:
    """``W``: the odd number of samples nearest ``window / h`` (at least ``ORDER + 2``)."""
    return max(ORDER + 2, int(round(window / h)) | 1)


def kernels(h: float, window: float) -> np.ndarray:
    """``(2, W)`` FIR kernels (tap ``i`` multiplies the sample ``i`` steps back) whose
    output at sample ``k + D`` is the fit's velocity (m/s) and acceleration (m/s^2) at
    sample ``k``."""
    w = window_samples(h, window)
    rows = [savgol_coeffs(w, ORDER, deriv=d, delta=h, use="dot")[::-1] for d in (1, 2)]
    return np.array(rows)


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


class SmoothedReference:
    """Streams ``y`` (m) in blocks, at the times ``t`` (s; None: each ``h`` after the
    one before); each block's output belongs ``delay`` samples back."""

    def __init__(self, h: float, window: float = WINDOW) -> None:
        self.h = h
        self.window = window
        self._k = kernels(h, window)
        w = self._k.shape[1]
        self.delay = (w - 1) // 2  # samples
        self._hist = History(w - 1, 1)  # NaN before the first sample: no fit reaches back
        self._times = History(w - 1, 1)  # s, of those samples
        self._even = w  # steps of h in a row up to the newest (the start counts as even)
        self._t_last: float | None = None

    def update(self, y: np.ndarray, t: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(v_s, a_s)`` of the samples ``delay`` before each of ``y``'s (NaN while the
        window is not full)."""
        y = np.asarray(y, float)
        n = len(y)
        w = self._k.shape[1]
        if t is None:
            last = self._t_last if self._t_last is not None else -self.h
            t = last + self.h * np.arange(1, n + 1)
        t = np.asarray(t, float)
        last_uneven = _last_uneven(t, np.nan if self._t_last is None else self._t_last, self.h)
        even_before = self._even
        if n:
            self._t_last = float(t[-1])
            self._even = n - 1 - last_uneven if last_uneven >= 0 else self._even + n
        ext = self._hist.extend(y[:, None])
        ext_t = self._times.extend(t[:, None])
        if last_uneven < 0 and even_before >= w - 1:
            out = fir_filter(ext, self._k)
        else:
            out = np.empty((2, n))
            local_fit(ext_t[:, 0].copy(), ext[:, 0].copy(), self.h, ORDER, out)
            out = out[:, :, None]
        return out[0, :, 0], out[1, :, 0]


class DelayLine:
    """The last ``delay`` rows of a ``(n, channels)`` stream: each block comes out as the
    rows ``delay`` samples before it (NaN before the first)."""

    def __init__(self, delay: int, channels: int) -> None:
        self.delay = delay
        self._hist = History(delay, channels)

    def reshape_channels(self, keep: np.ndarray, add: int) -> None:
        self._hist.reshape_channels(keep, add)

    def push(self, rows: np.ndarray) -> np.ndarray:
        return self._hist.extend(rows)[: rows.shape[0]].copy()

    def push_ext(self, rows: np.ndarray) -> np.ndarray:
        """The ``delay`` rows before ``rows``, then ``rows`` (a copy)."""
        return self._hist.extend(rows).copy()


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
