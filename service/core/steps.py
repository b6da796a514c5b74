"""The recent sampling steps of a rig's stream, for its status: a DAQ that runs free
shows here (its steps wander around the nominal period, a pause stands out)."""

from __future__ import annotations

import numpy as np

CAPACITY = 4096  # the most recent samples' times kept (about 4 s of a 1 kHz rig)
MEDIAN_EVERY = 1024  # samples between two medians of the steps (a status shows the last)


class StepLog:
    """A ring of the times (s) of the last :data:`CAPACITY` samples of one stream; the
    steps ``t_k - t_(k-1)`` between them are taken when asked (status only), so a batch
    costs one copy."""

    def __init__(self, capacity: int = CAPACITY) -> None:
        self._ring = np.empty(capacity)
        self._pos = 0  # where the next time goes
        self._count = 0  # times held
        self._median: float | None = None  # s, the steps' median when last taken
        self._since_median = 0  # samples pushed since

    def push(self, t: np.ndarray) -> None:
        """The times (s) of the next samples of the stream (increasing)."""
        cap = len(self._ring)
        n = len(t)
        self._since_median += n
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

    def steps(self) -> np.ndarray:
        """The steps between the times kept (s), in no particular order: the ring's own
        differences, the one across its wrap (newest to oldest) replaced by the step it
        skips (last slot to first), so no copy puts the times in order."""
        cap, pos, count = len(self._ring), self._pos, self._count
        if count < cap:  # (not wrapped: the times are the slots before ``pos``)
            return np.diff(self._ring[pos - count : pos])
        s = np.diff(self._ring)
        if pos:
            s[pos - 1] = self._ring[0] - self._ring[-1]
        return s

    def summary(self) -> dict | None:
        """``{min, median, max, n}`` of the steps between the times kept (s), or None
        before two samples. The median (the costly part: a selection over up to 4095
        steps) is that of at most :data:`MEDIAN_EVERY` samples ago; min and max are of
        every step kept, so a pause shows at once."""
        if self._count < 2:
            return None
        s = self.steps()
        if self._median is None or self._since_median >= MEDIAN_EVERY:
            self._median, self._since_median = float(np.median(s)), 0
        return {"min": float(s.min()), "median": self._median, "max": float(s.max()), "n": len(s)}
