"""Classical finite differences on points spaced ``H = n h`` apart (method notes, section 1).

Acceleration applies the same formula a second time, in series, to the velocity
estimate (the study's "double backward" and "double three-point").
"""

from __future__ import annotations

import numpy as np

from .base import Estimator
from .history import History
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


class _SeriesDifference(Estimator):
    """Velocity = D(y), acceleration = D(velocity), D a finite difference of span ``lags*H``."""

    study = True
    linear = True

    PARAMS = (_H,)
    _lags = 1

    @staticmethod
    def _diff(ext: np.ndarray, n: int, H: float) -> np.ndarray:
        raise NotImplementedError

    def _init_state(self, channels: int) -> None:
        span = self._lags * self.params["H_samples"]
        self._y_hist = History(span, channels)
        self._v_hist = History(span, channels)

    def _step(self, y: np.ndarray):
        n, H = self.params["H_samples"], self.params["H"]
        y = np.where(np.isfinite(y), y, np.nan)  # +-inf would survive as inf, not NaN
        v = self._diff(self._y_hist.extend(y), n, H)
        a = self._diff(self._v_hist.extend(v), n, H)
        return y, v, a


class Backward(_SeriesDifference):
    """Backward difference over ``H`` (velocity NaN for the first ``H/h`` samples,
    acceleration for the first ``2 H/h``)."""

    name = "backward"
    _lags = 1
    _diff = staticmethod(backward_difference)


class ThreePoint(_SeriesDifference):
    """Three-point backward formula over ``H`` (velocity NaN for the first ``2 H/h``
    samples, acceleration for the first ``4 H/h``)."""

    name = "three_point"
    _lags = 2
    _diff = staticmethod(three_point_difference)
