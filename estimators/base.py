"""The streaming estimator interface every method implements."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from .params import Param, resolve

#: the derivatives every method estimates, in this order (the fields of :class:`Estimate`)
QUANTITIES = ("velocity", "acceleration")
#: each quantity's order as a derivative of the position
DERIVATIVE_ORDER = {"velocity": 1, "acceleration": 2}


@dataclass(frozen=True)
class Estimate:
    """Estimates for a block of samples, each of the input's shape.

    ``position`` in m (the method's own smoothed position, or the input where it has
    none), ``velocity`` in m/s, ``acceleration`` in m/s^2. NaN where the method does
    not yet have enough history (see each method's docstring).
    """

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


class Estimator:
    """Causal differentiator fed block by block: ``update(y) -> Estimate``.

    Subclasses set ``name`` and ``PARAMS`` and implement ``_setup`` (after the
    parameters are resolved), ``_init_state(channels)`` and ``_step(y2d)`` on a
    C-contiguous float64 array of shape ``(n, channels)``. Feeding a signal in any
    chunking gives the same outputs as feeding it at once.
    """

    name: ClassVar[str] = ""
    PARAMS: ClassVar[tuple[Param, ...]] = ()
    linear: ClassVar[bool] = False  # linear in y (and time-invariant once warmed up)
    study: ClassVar[bool] = False  # one of the source study's four methods
    delayed: ClassVar[bool] = False  # a smoother: its estimate belongs to ``delay`` s back
    fitted: ClassVar[bool] = False  # its coefficients are fitted to data by the tuner, not searched
    # (numerator, denominator): once started, the estimate depends on these two only
    # through their ratio (a Kalman model's q / r: the steady-state gain's one degree of
    # freedom); the tuner then fixes the denominator at the data's value
    ratio_only: ClassVar[tuple[str, str] | None] = None
    delay: float = 0.0  # s: the estimate at sample k is of the time k h - delay

    def __init__(self, h: float, **params: Any) -> None:
        self.params: dict[str, Any] = resolve(self.name, self.PARAMS, h, params)
        self.h: float = self.params["h"]
        self._setup()
        self._channels: int | None = None

    # -- public API ------------------------------------------------------
    @property
    def channels(self) -> int | None:
        """Number of channels fixed by the first ``update`` (None before)."""
        return self._channels

    def update(self, y: np.ndarray) -> Estimate:
        """Consume samples ``y`` (m), shape ``(n,)`` or ``(n, channels)``, oldest first."""
        arr = np.asarray(y, dtype=np.float64)
        if arr.ndim not in (1, 2):
            raise ValueError(f"y must have shape (n,) or (n, channels), got {arr.shape}")
        y2 = arr.reshape(arr.shape[0], -1) if arr.ndim == 2 else arr[:, None]
        y2 = np.ascontiguousarray(y2)
        c = y2.shape[1]
        if self._channels is None:
            if c == 0:
                raise ValueError("y must have at least one channel")
            self._channels = c
            self._init_state(c)
        elif c != self._channels:
            raise ValueError(
                f"y has {c} channels but this estimator was started with {self._channels}; "
                "call reset() to change"
            )
        p, v, a = self._step(y2)
        shape = arr.shape
        return Estimate(p.reshape(shape), v.reshape(shape), a.reshape(shape))

    def reset(self) -> None:
        """Forget all history (and the channel count)."""
        self._channels = None

    def __repr__(self) -> str:
        shown = ", ".join(f"{k}={v!r}" for k, v in self.params.items() if k != "h")
        return f"{type(self).__name__}(h={self.h!r}, {shown})"

    # -- for subclasses --------------------------------------------------
    def _setup(self) -> None:  # pragma: no cover - optional hook
        pass

    def _init_state(self, channels: int) -> None:
        raise NotImplementedError

    def _step(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError
