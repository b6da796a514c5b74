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
"""

from __future__ import annotations

import numpy as np
from scipy.signal import savgol_coeffs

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


class SmoothedReference:
    """Streams ``y`` (m) in blocks; each block's output belongs ``delay`` samples back."""

    def __init__(self, h: float, window: float = WINDOW) -> None:
        self.h = h
        self.window = window
        self._k = kernels(h, window)
        w = self._k.shape[1]
        self.delay = (w - 1) // 2  # samples
        self._hist = History(w - 1, 1)  # NaN before the first sample: no fit reaches back

    def update(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(v_s, a_s)`` of the samples ``delay`` before each of ``y``'s (NaN while the
        window is not full)."""
        out = fir_filter(self._hist.extend(np.asarray(y, float)[:, None]), self._k)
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


def offline(y: np.ndarray, h: float, window: float = WINDOW) -> tuple[np.ndarray, np.ndarray, int]:
    """``(v_s, a_s, D)`` of a whole record, aligned with ``y`` (``v_s[k]`` is the fit at
    sample ``k``; NaN for the first and last ``D`` samples): what the live reference
    gives ``D`` samples late."""
    ref = SmoothedReference(h, window)  # the live reference over the whole record
    d = ref.delay
    late_v, late_a = ref.update(y)  # output k is the fit at sample k - d
    v, a = np.full(len(y), np.nan), np.full(len(y), np.nan)
    v[: len(y) - d], a[: len(y) - d] = late_v[d:], late_a[d:]
    return v, a, d
