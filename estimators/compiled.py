"""Small compiled helpers shared by the recursive (numba) estimators."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def write_nan(out, t, ch):  # pragma: no cover - compiled
    """Mark sample ``t`` of channel ``ch`` as having no estimate (non-finite input)."""
    out[0, t, ch] = np.nan
    out[1, t, ch] = np.nan
    out[2, t, ch] = np.nan


@numba.njit(cache=True, inline="always")
def write3(out, t, ch, p, v, a):  # pragma: no cover - compiled
    """Store position, velocity, acceleration estimates of sample ``t``, channel ``ch``."""
    out[0, t, ch] = p
    out[1, t, ch] = v
    out[2, t, ch] = a
