"""The /4 position message's time check, compiled (imported when the first message is
decoded, so the command line's start-up does not load numba)."""

from __future__ import annotations

import numba
import numpy as np

NONFINITE, OUT_OF_ORDER = 1, 2


@numba.njit(cache=True)
def first_bad_time(t):  # pragma: no cover - compiled
    """``(i, kind)``: the first time that is not finite (:data:`NONFINITE`) or not after
    the one before (:data:`OUT_OF_ORDER`); ``(-1, 0)`` when all are good."""
    prev = -np.inf
    for i in range(t.shape[0]):
        ti = t[i]
        if not np.isfinite(ti):
            return i, 1
        if ti <= prev:
            return i, 2
        prev = ti
    return -1, 0
