"""Classical finite differences on points spaced ``H = n h`` apart (method notes, section 1).

Acceleration applies the same formula a second time, in series, to the velocity
estimate (the study's "double backward" and "double three-point").

On the samples' own times the nodes are the samples ``n`` and ``2 n`` back, at their
actual times: the backward difference is the slope of the chord through its two nodes,
the three-point formula the derivative at the newest node of the parabola through its
three (exact on a straight line and on a parabola respectively, whatever the spacing).
A span within ``SNAP`` of ``H`` is ``H``: on a perfect clock these are the formulas below.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .base import SNAP, Estimator
from .compiled import write3
from .params import Param

_H = Param("H", "window", 100, 1, 10**6, unit="s", doc="point spacing H = n h (study: 100 h)")


def backward_difference(ext: np.ndarray, n: int, H: float) -> np.ndarray:
    """``v(t) = (y(t) - y(t-H)) / H`` on ``ext`` (its first ``n`` rows are history).

    Exact on a straight line; on a parabola it returns the slope at ``t - H/2``.
    """
    return (ext[n:] - ext[:-n]) / H


def three_point_difference(ext: np.ndarray, n: int, H: float) -> np.ndarray:
    """``v(t) = (3 y(t) - 4 y(t-H) + y(t-2H)) / (2H)`` (its first ``2n`` rows are history).

    Exact on a parabola (truncation error ``H^2/3 y'''``).
    """
    return (3.0 * ext[2 * n :] - 4.0 * ext[n:-n] + ext[: -2 * n]) / (2.0 * H)


@numba.njit(cache=True, inline="always")
def _chord(x0, x1, d1):  # pragma: no cover - compiled
    return (x0 - x1) / d1


@numba.njit(cache=True, inline="always")
def _parabola(x0, x1, x2, d1, d2):  # pragma: no cover - compiled
    """The derivative at the newest node of the parabola through ``x0`` (now), ``x1``
    (``d1`` s before) and ``x2`` (``d2`` s before that)."""
    d12 = d1 + d2
    return x0 * (1.0 / d1 + 1.0 / d12) - x1 * (d12 / (d1 * d2)) + x2 * (d1 / (d2 * d12))


@numba.njit(cache=True)
def _series_run(y, steps, ybuf, vbuf, tbuf, clock, pos, n, H, lags, out):  # pragma: no cover
    """The series finite difference sample by sample, each channel's tails in rings of
    ``lags n`` rows (its oldest at ``pos[ch]``; ``tbuf`` its samples' times on its own
    clock ``clock[ch]``, which adds up the steps): ``D(x)(t) = (x(t) - x(t-n)) / H`` for
    ``lags = 1``, ``(3 x(t) - 4 x(t-n) + x(t-2n)) / (2H)`` for 2 where each span is ``H``
    to :data:`SNAP`, the chord or the parabola on the actual spans otherwise; velocity
    ``D(y)``, acceleration ``D(v)``. On uniform spans the same IEEE operations, in the
    same order, as :func:`backward_difference` and :func:`three_point_difference` on
    arrays. Updates ``clock`` and ``pos`` in place."""
    span = lags * n
    two_h = 2.0 * H
    tol = SNAP * H
    for ch in range(y.shape[1]):
        ck = clock[ch]
        p = pos[ch]
        for t in range(y.shape[0]):
            ck = ck + steps[t] if not np.isnan(steps[t]) else 0.0
            older = (p + n) % span  # x(t - n) when lags = 2 (x(t - 2n) is at p)
            d1 = ck - tbuf[older if lags == 2 else p, ch]
            even1 = abs(d1 - H) <= tol
            d2 = 0.0
            even = even1
            if lags == 2:
                d2 = tbuf[older, ch] - tbuf[p, ch]
                even = even1 and abs(d2 - H) <= tol
            yt = y[t, ch]
            if not math.isfinite(yt):
                yt = np.nan
            if lags == 1:
                if even1:
                    vt = (yt - ybuf[p, ch]) / H
                    at = (vt - vbuf[p, ch]) / H
                else:
                    vt = _chord(yt, ybuf[p, ch], d1)
                    at = _chord(vt, vbuf[p, ch], d1)
            elif even:
                vt = (3.0 * yt - 4.0 * ybuf[older, ch] + ybuf[p, ch]) / two_h
                at = (3.0 * vt - 4.0 * vbuf[older, ch] + vbuf[p, ch]) / two_h
            else:
                vt = _parabola(yt, ybuf[older, ch], ybuf[p, ch], d1, d2)
                at = _parabola(vt, vbuf[older, ch], vbuf[p, ch], d1, d2)
            ybuf[p, ch] = yt
            vbuf[p, ch] = vt
            write3(out, t, ch, yt, vt, at)
            tbuf[p, ch] = ck
            p = (p + 1) % span
        clock[ch] = ck
        pos[ch] = p


class _SeriesDifference(Estimator):
    """Velocity = D(y), acceleration = D(velocity), D a finite difference of span ``lags*H``."""

    study = True
    linear = True

    PARAMS = (_H,)
    _lags = 1
    STATE = {"_y_ring": 1, "_v_ring": 1, "_t_ring": 1, "_clock": 0, "_pos": 0}

    def _init_state(self, channels: int) -> None:
        span = self._lags * self.params["H_samples"]
        self._y_ring = np.full((span, channels), np.nan)  # the samples before: NaN
        self._v_ring = np.full((span, channels), np.nan)
        self._t_ring = np.full((span, channels), np.nan)  # s, on each channel's clock
        self._clock = np.zeros(channels)  # s, the newest sample's time on that clock
        self._pos = np.zeros(channels, dtype=np.int64)  # each ring's oldest row

    def _step(self, y: np.ndarray, steps: np.ndarray):
        out = np.empty((3, *y.shape))
        _series_run(
            y,
            steps,
            self._y_ring,
            self._v_ring,
            self._t_ring,
            self._clock,
            self._pos,
            self.params["H_samples"],
            float(self.params["H"]),
            self._lags,
            out,
        )
        return out[0], out[1], out[2]


class Backward(_SeriesDifference):
    """Backward difference over ``H`` (velocity NaN for the first ``H/h`` samples,
    acceleration for the first ``2 H/h``)."""

    name = "backward"
    _lags = 1


class ThreePoint(_SeriesDifference):
    """Three-point backward formula over ``H`` (velocity NaN for the first ``2 H/h``
    samples, acceleration for the first ``4 H/h``)."""

    name = "three_point"
    _lags = 2
