"""Han's discrete tracking differentiator (Han 2009, "From PID to active disturbance
rejection control"), with the time-optimal synthesis function ``fhan``::

    x1[k+1] = x1[k] + h_(k+1) x2[k]
    x2[k+1] = x2[k] + h_(k+1) u[k],   u[k] = fhan(x1[k] - y[k], x2[k], r, h0)

(``h_(k+1) = t_(k+1) - t_k``, the actual step: ``h`` on a perfect clock)

``x1`` tracks ``y``, ``x2`` its derivative; ``u`` (the commanded second derivative) is
the acceleration estimate. ``r`` (m/s^2) bounds the tracked acceleration: the speed
factor; ``h0 >= h`` (s) is the filter factor (``h0 = h`` is Han's plain choice, larger
filters noise at the cost of lag). Outputs at sample ``k`` are the prediction from
samples before ``k`` (finite from the first sample, which initialises ``x1``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .base import Estimator
from .compiled import write3, write_nan
from .params import Param


@numba.njit(cache=True, inline="always")
def _sign(x):
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


@numba.njit(cache=True)
def fhan(x1, x2, r, h0):
    """Han's time-optimal control for the double integrator, discrete form."""
    d = r * h0 * h0
    a0 = h0 * x2
    y = x1 + a0
    a1 = math.sqrt(d * (d + 8.0 * abs(y)))
    a2 = a0 + _sign(y) * (a1 - d) / 2.0
    sy = (_sign(y + d) - _sign(y - d)) / 2.0
    a = (a0 + y - a2) * sy + a2
    sa = (_sign(a + d) - _sign(a - d)) / 2.0
    return -r * (a / d - _sign(a)) * sa - r * _sign(a)


@numba.njit(cache=True)
def _run(y, steps, x, fresh, r, h0, out):  # pragma: no cover - compiled
    """``x[ch] = [x1, x2, u]`` of the last sample; the step to the next sample is applied
    when it is known (on steps of ``h``: the same IEEE operations as Han's recursion)."""
    n, c = y.shape
    for ch in range(c):
        x1, x2, u = x[ch, 0], x[ch, 1], x[ch, 2]
        f = fresh[ch]
        for t in range(n):
            yt = y[t, ch]
            if not math.isfinite(yt):
                write_nan(out, t, ch)
                f = True
                continue
            if f:
                x1, x2 = yt, 0.0
                f = False
            else:
                h = steps[t]
                x1 = x1 + h * x2
                x2 = x2 + h * u
            u = fhan(x1 - yt, x2, r, h0)
            write3(out, t, ch, x1, x2, u)
        x[ch, 0], x[ch, 1], x[ch, 2] = x1, x2, u
        fresh[ch] = f


class TrackingDifferentiator(Estimator):
    """Han's tracking differentiator (``fhan``), speed factor ``r``, filter factor ``h0``."""

    name = "tracking_differentiator"
    PARAMS = (
        Param("r", "float", 50.0, 1e-6, 1e9, unit="m/s^2", doc="speed factor"),
        Param("h0", "window", 10, 1, 10**5, unit="s", doc="filter factor (>= h; 10 h)"),
    )

    STATE = {"_x": 0, "_fresh": 0}

    def _init_state(self, channels: int) -> None:
        self._x = np.zeros((channels, 3))  # x1, x2 and u of the last sample
        self._fresh = np.ones(channels, dtype=np.bool_)

    def _step(self, y: np.ndarray, steps: np.ndarray):
        out = np.empty((3,) + y.shape)
        _run(y, steps, self._x, self._fresh, self.params["r"], self.params["h0"], out)
        return out[0], out[1], out[2]
