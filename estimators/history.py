"""A per-channel tail of past samples, so block-wise FIR filtering is causal and
chunk-invariant: each block is filtered as ``concat(tail, block)``."""

from __future__ import annotations

import numpy as np


class History:
    """Keeps the last ``length`` rows of a ``(n, channels)`` stream.

    The tail starts filled with ``fill`` (NaN by default, so outputs that reach back
    before the first sample are NaN); ``filled`` counts the real rows in it.
    """

    def __init__(self, length: int, channels: int, fill: float = np.nan) -> None:
        self.length = length
        self.tail = np.full((length, channels), fill)
        self.filled = 0

    def extend(self, block: np.ndarray) -> np.ndarray:
        """Return ``concat(tail, block)`` and keep its last ``length`` rows."""
        ext = np.concatenate((self.tail, block), axis=0)
        self.filled = min(self.length, self.filled + block.shape[0])
        if self.length:
            self.tail = ext[-self.length :].copy()
        return ext
