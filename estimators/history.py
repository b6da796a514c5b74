"""A per-channel tail of past samples, so block-wise FIR filtering is causal and
chunk-invariant: each block is filtered as ``concat(tail, block)``."""

from __future__ import annotations

import numpy as np

_SPARE = 64  # rows of room beyond the tail: that many 1-sample blocks between moves


class History:
    """Keeps the last ``length`` rows of a ``(n, channels)`` stream.

    The tail starts filled with ``fill`` (NaN by default, so outputs that reach back
    before the first sample are NaN); ``filled`` counts the real rows in it.

    The rows live in one buffer with room after the tail: a block is written after it
    and ``concat(tail, block)`` is a view of the buffer, so a 1-sample block costs one
    row copy, not a copy of the whole tail; the tail moves back to the front only when
    the room is used up (one copy per ``_SPARE`` samples at least).
    """

    def __init__(self, length: int, channels: int, fill: float = np.nan) -> None:
        self.length = length
        self.fill = fill
        self._buf = np.full((length + _SPARE, channels), fill)
        self._end = length  # the tail is rows [end - length, end)
        self.filled = 0

    @property
    def tail(self) -> np.ndarray:
        """The last ``length`` rows (a copy)."""
        return self._buf[self._end - self.length : self._end].copy()

    def reshape_channels(self, keep: np.ndarray, add: int) -> None:
        """Keep the channels ``keep`` (old indices, in this order) and append ``add``
        new ones whose past is ``fill``."""
        rows = self._buf.shape[0]
        self._buf = np.concatenate((self._buf[:, keep], np.full((rows, add), self.fill)), axis=1)

    def extend(self, block: np.ndarray) -> np.ndarray:
        """Return ``concat(tail, block)`` and keep its last ``length`` rows. The result
        is a view, valid until the next call."""
        n, length = block.shape[0], self.length
        if self._end + n > self._buf.shape[0]:
            rows = max(self._buf.shape[0], 2 * (length + n))
            buf = np.empty((rows, self._buf.shape[1]))
            buf[:length] = self._buf[self._end - length : self._end]
            self._buf, self._end = buf, length
        self._buf[self._end : self._end + n] = block
        ext = self._buf[self._end - length : self._end + n]
        self._end += n
        self.filled = min(length, self.filled + n)
        return ext
