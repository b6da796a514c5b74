"""The recent sampling steps of a rig's stream, for its status: a DAQ that runs free
shows here (its steps wander around the nominal period, a pause stands out)."""

from __future__ import annotations

import numpy as np

CAPACITY = 4096  # the most recent samples' times kept (about 4 s of a 1 kHz rig)


class StepLog:
    """A ring of the times (s) of the last :data:`CAPACITY` samples of one stream; the
    steps ``t_k - t_(k-1)`` between them are taken when asked (status only), so a batch
    costs one copy."""

    def __init__(self, capacity: int = CAPACITY) -> None:
        self._ring = np.empty(capacity)
        self._pos = 0  # where the next time goes
        self._count = 0  # times held

    def push(self, t: np.ndarray) -> None:
        """The times (s) of the next samples of the stream (increasing)."""
        cap = len(self._ring)
        n = len(t)
        if n >= cap:
            self._ring[:] = t[-cap:]
            self._pos, self._count = 0, cap
            return
        end = self._pos + n
        if end <= cap:
            self._ring[self._pos : end] = t
        else:
            first = cap - self._pos
            self._ring[self._pos :] = t[:first]
            self._ring[: n - first] = t[first:]
        self._pos = end % cap
        self._count = min(cap, self._count + n)

    def summary(self) -> dict | None:
        """``{min, median, max, n}`` of the steps between the times kept (s), or None
        before two samples."""
        if self._count < 2:
            return None
        cap = len(self._ring)
        start = (self._pos - self._count) % cap
        times = np.roll(self._ring, -start)[: self._count]
        s = np.diff(times)
        return {
            "min": float(s.min()),
            "median": float(np.median(s)),
            "max": float(s.max()),
            "n": len(s),
        }
