"""Fixed-lag Kalman smoother of the constant-acceleration model: the estimate of the
state ``L`` samples back, given everything up to now (a delayed, not a causal, method).

Model and filter as :mod:`estimators.observers` (steady-state gain ``K``, predicted
covariance ``P^-``, ``C = [1, 0, 0]``, ``S = C P^- C^T + r``). With ``nu[k] = y[k] -
C F x(k-1|k-1)`` the innovation, every estimate of an earlier state moves with it
(Anderson & Moore, fixed-lag smoothing)::

    x(k-i|k) = x(k-i|k-1) + P_i C^T nu[k] / S,   i = 0..L
    P_0 = P^-,   P_(i+1) = P_i (F (I - K C))^T

``i = 0`` is the filter (``alpha_beta_gamma``); the output at sample ``k`` is ``x(k-L|k)``,
which belongs to the time ``(k - L) h``: the method's ``delay`` is ``L h`` (s). NaN for
the first ``L`` samples and after a non-finite sample (the filter restarts from it).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .base import Estimator
from .compiled import write3
from .observers import riccati_steady_state, transition, white_jerk_q
from .params import Param


def lag_gains(h: float, q: float, r: float, lag: int) -> np.ndarray:
    """``(lag + 1, 3)``: row ``i`` is ``P_i C^T / S``, the gain of the estimate ``i``
    samples back on the newest innovation (row 0: the filter gain ``K``)."""
    return model_lag_gains(transition(h), white_jerk_q(h, q), r, lag)[0]


def model_lag_gains(F: np.ndarray, Q: np.ndarray, r: float, lag: int, **riccati):
    """``(G, S)`` of the steady-state fixed-lag smoother of the model ``(F, Q, r)``
    (``C = [1, 0, ..]``): ``G[i] = P_i C^T / S`` (``(lag + 1, dim)``) and the innovation
    variance ``S = P^-_00 + r`` (m^2); ``riccati``: options of
    :func:`~estimators.observers.riccati_steady_state`."""
    K, Pm = riccati_steady_state(F, Q, r, **riccati)
    dim = F.shape[0]
    C = np.zeros(dim)
    C[0] = 1.0
    A = F @ (np.eye(dim) - np.outer(K, C))
    s = Pm[0, 0] + r
    out = np.empty((lag + 1, dim))
    Pi = Pm.copy()
    for i in range(lag + 1):
        out[i] = Pi[:, 0] / s
        Pi = Pi @ A.T
    return out, s


@numba.njit(cache=True)
def _smooth(y, buf, head, count, h, G, out):  # pragma: no cover - compiled
    """``buf[ch, j]`` is a ring of the ``L + 1`` latest smoothed states; ``head[ch]`` the
    slot of the newest, ``count[ch]`` how many states the ring holds since the start."""
    n, c = y.shape
    m = G.shape[0]
    lag = m - 1
    hh = 0.5 * h * h
    for ch in range(c):
        hd, cnt = head[ch], count[ch]
        for t in range(n):
            yt = y[t, ch]
            if not math.isfinite(yt):
                cnt = 0
                write3(out, t, ch, np.nan, np.nan, np.nan)
                continue
            if cnt == 0:
                nh = 0
                buf[ch, nh, 0], buf[ch, nh, 1], buf[ch, nh, 2] = yt, 0.0, 0.0
            else:
                p, v, a = buf[ch, hd, 0], buf[ch, hd, 1], buf[ch, hd, 2]
                pm, vm = p + h * v + hh * a, v + h * a
                e = yt - pm
                nh = (hd + 1) % m
                buf[ch, nh, 0], buf[ch, nh, 1], buf[ch, nh, 2] = pm, vm, a
                for i in range(min(cnt, lag) + 1):  # i samples back from the new one
                    j = (nh - i) % m
                    buf[ch, j, 0] += G[i, 0] * e
                    buf[ch, j, 1] += G[i, 1] * e
                    buf[ch, j, 2] += G[i, 2] * e
            hd = nh
            cnt = min(cnt + 1, m)
            if cnt == m:
                j = (hd - lag) % m
                write3(out, t, ch, buf[ch, j, 0], buf[ch, j, 1], buf[ch, j, 2])
            else:
                write3(out, t, ch, np.nan, np.nan, np.nan)
        head[ch], count[ch] = hd, cnt


class KalmanSmoother(Estimator):
    """Fixed-lag Kalman smoother of the constant-acceleration model (white jerk of
    density ``q`` m^2/s^5, measurement variance ``r`` m^2, steady-state gains): the
    estimate at sample ``k`` is of the state at ``k - L``. Delayed by ``lag`` (s);
    ``lag = 0`` is the ``kalman`` filter with ``form="alpha_beta_gamma"``, exactly."""

    name = "kalman_smoother"
    linear = True
    delayed = True
    uniform_steps = True  # steady-state gains / taps of the one step h
    ratio_only = ("q", "r")  # (steady-state gains: exactly)
    PARAMS = (
        Param("lag", "window", 20, 0, 100_000, unit="s", doc="smoothing lag L (its delay)"),
        Param("q", "float", 1.0, 1e-12, 1e12, unit="m^2/s^5", doc="white-jerk density"),
        Param("r", "float", 2.985e-11, 1e-20, 1.0, unit="m^2", doc="measurement variance"),
    )

    def _setup(self) -> None:
        p = self.params
        self.gains = lag_gains(self.h, p["q"], p["r"], p["lag_samples"])
        self.delay = p["lag_samples"] * self.h  # s

    STATE = {"_buf": 0, "_head": 0, "_count": 0}

    def _init_state(self, channels: int) -> None:
        m = self.gains.shape[0]
        self._buf = np.zeros((channels, m, 3))
        self._head = np.zeros(channels, dtype=np.int64)
        self._count = np.zeros(channels, dtype=np.int64)

    def _step(self, y: np.ndarray, steps: np.ndarray):
        out = np.empty((3,) + y.shape)
        _smooth(y, self._buf, self._head, self._count, self.h, self.gains, out)
        return out[0], out[1], out[2]
