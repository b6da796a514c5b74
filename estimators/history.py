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

    @property
    def channels(self) -> int:
        return self._buf.shape[1]

    def take(self, idx: np.ndarray) -> History:
        """A history of the channels ``idx`` only (their tails copied; ``filled`` as here)."""
        out = History.__new__(History)
        out.length, out.fill, out.filled = self.length, self.fill, self.filled
        out._buf = np.empty((self.length + _SPARE, len(idx)))
        out._buf[: self.length] = self._buf[self._end - self.length : self._end, idx]
        out._end = self.length
        return out

    def put(self, idx: np.ndarray, part: History) -> None:
        """Write ``part``'s tails (a history of the same length) into the channels ``idx``."""
        tail = self._buf[self._end - self.length : self._end]
        tail[:, idx] = part._buf[part._end - part.length : part._end]

    def set_tail(self, channel: int, values: np.ndarray) -> None:
        """Channel ``channel``'s tail: ``fill`` then ``values`` (its newest rows, oldest first)."""
        col = self._buf[self._end - self.length : self._end, channel]
        col[: self.length - len(values)] = self.fill
        if len(values):
            col[self.length - len(values) :] = values

    def concat(self, other: History) -> History:
        """A history of these channels then ``other``'s (same length)."""
        out = self.take(np.arange(self.channels))
        out._buf = np.concatenate((out._buf, other.take(np.arange(other.channels))._buf), axis=1)
        return out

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
