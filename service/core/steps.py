"""The recent sampling steps of a rig's stream, for its status: a DAQ that runs free
shows here (its steps wander around the nominal period, a pause stands out)."""

from __future__ import annotations

import numpy as np

CAPACITY = 4096  # the most recent steps kept (about 4 s of a 1 kHz rig)


class StepLog:
    """A ring of the last :data:`CAPACITY` steps ``t_k - t_(k-1)`` (s) of one stream."""

    def __init__(self, capacity: int = CAPACITY) -> None:
        self._ring = np.full(capacity, np.nan)
        self._pos = 0
        self._t_last: float | None = None

    def push(self, t: np.ndarray) -> None:
        """The times (s) of the next samples of the stream (increasing)."""
        if not len(t):
            return
        prev = np.nan if self._t_last is None else self._t_last
        steps = np.diff(t, prepend=prev)
        self._t_last = float(t[-1])
        cap = len(self._ring)
        steps = steps[-cap:]
        idx = (self._pos + np.arange(len(steps))) % cap
        self._ring[idx] = steps
        self._pos = int((self._pos + len(steps)) % cap)

    def summary(self) -> dict | None:
        """``{min, median, max, n}`` of the steps kept (s), or None before two samples."""
        s = self._ring[np.isfinite(self._ring)]
        if not len(s):
            return None
        return {
            "min": float(s.min()),
            "median": float(np.median(s)),
            "max": float(s.max()),
            "n": len(s),
        }
