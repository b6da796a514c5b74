"""The streaming estimator interface every method implements.

Every method steps on the samples' own times: ``update(y, t)`` takes each sample's
timestamp (s) and hands the subclass the step before each sample. Steps within
:data:`SNAP` of the nominal period ``h`` are taken as ``h`` exactly, so a stream on a
perfect clock gives bit for bit what ``update(y)`` (steps of ``h``) gives. A step longer
than :data:`PAUSE_STEPS` ``h`` (a pause of the sampling clock) restarts the method at the
sample after it, as does, for a method that needs uniform steps (``uniform_steps``),
any step other than ``h``; each restart is counted in ``restarts``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numba
import numpy as np

from .params import Param, resolve

SNAP = 1e-6  # relative to h: a step this close to h is h (a perfect clock's rounding)
PAUSE_STEPS = 10.0  # a step longer than this many h is a pause: the method restarts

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
    parameters are resolved), ``_init_state(channels)`` (a fresh start) and ``_step(y2d,
    steps)`` on a C-contiguous float64 array of shape ``(n, channels)`` and the step (s)
    before each sample (NaN at a fresh start). Feeding a signal in any chunking gives
    the same outputs as feeding it at once.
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
    # True: the method's discretisation holds at the one step h only (fitted taps, a
    # steady-state gain): any other step restarts it (NaN until its window refills)
    uniform_steps: bool = False
    delay: float = 0.0  # s: the estimate at sample k is of the time k h - delay
    # every attribute ``_init_state`` sets that holds the channels' state, with its
    # channel axis (a :class:`~estimators.history.History`: its columns): what lets a
    # :class:`~estimators.channels.ChannelBank` run any subset of its channels in one call
    STATE: ClassVar[dict[str, int]] = {}

    def __init__(self, h: float, **params: Any) -> None:
        self.params: dict[str, Any] = resolve(self.name, self.PARAMS, h, params)
        self.h: float = self.params["h"]
        self._setup()
        self._channels: int | None = None
        self._t_last: float | None = None  # s, the time of the last sample consumed
        self.restarts = 0  # restarts at a pause (or, uniform_steps, at a step other than h)
        self.last_restart: float | None = None  # s, the time of the sample it restarted at

    @property
    def max_step(self) -> float:
        """The longest step (s) the method steps over; a longer one restarts it."""
        return PAUSE_STEPS * self.h

    # -- public API ------------------------------------------------------
    @property
    def channels(self) -> int | None:
        """Number of channels fixed by the first ``update`` (None before)."""
        return self._channels

    def update(self, y: np.ndarray, t: np.ndarray | None = None) -> Estimate:
        """Consume samples ``y`` (m), shape ``(n,)`` or ``(n, channels)``, oldest first,
        taken at the times ``t`` (s, shape ``(n,)``, strictly increasing and after the
        last sample consumed; None: each ``h`` after the one before)."""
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
        steps, breaks, self._t_last = self._steps_after(y2.shape[0], t, self._t_last)
        if not len(steps):
            empty = np.empty(arr.shape)
            return Estimate(empty, empty.copy(), empty.copy())
        if not breaks:
            p, v, a = self._step(y2, steps)
        else:
            p, v, a = self._step_restarting(y2, steps, _breaks(steps, self), t)
        shape = arr.shape
        return Estimate(p.reshape(shape), v.reshape(shape), a.reshape(shape))

    def _steps_after(
        self, n: int, t: np.ndarray | None, last: float | None
    ) -> tuple[np.ndarray, int, float | None]:
        """The step (s) before each of ``n`` samples at ``t`` after a last sample at
        ``last`` (s; None: a fresh start), snapped to ``h`` within :data:`SNAP`, NaN
        before the first sample of a stream; how many of them the method cannot take
        (it restarts there); and the new last time."""
        steps = np.empty(n)
        if t is None:
            steps[:] = self.h
            if last is None:
                steps[:1] = np.nan
                last = -self.h
            return steps, 0, last + n * self.h
        ts = np.asarray(t, dtype=np.float64)
        if ts.shape != (n,):
            raise ValueError(f"t must have shape ({n},) like y's first axis, got {ts.shape}")
        before = np.nan if last is None else last
        bad, breaks = _snapped_steps(
            ts, before, self.h, SNAP, self.max_step, self.uniform_steps, steps
        )
        if bad >= 0:
            before = "the last sample's time" if bad == 0 else f"t[{bad - 1}]"
            raise ValueError(
                f"t[{bad}] = {float(ts[bad])!r} s is not finite or not after {before}: "
                "sample times must be finite and strictly increasing"
            )
        return steps, breaks, (float(ts[-1]) if n else last)

    def _step_restarting(self, y2, steps, breaks, t):
        """``_step`` piece by piece, the method restarted at each of ``breaks``."""
        parts = []
        edges = sorted({0, *breaks.tolist(), y2.shape[0]})
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            if lo in breaks:
                self._init_state(self._channels)
                self.restarts += 1
                self.last_restart = float(t[lo])  # (breaks need times: t is given)
                steps[lo] = np.nan
            if hi > lo:
                parts.append(self._step(np.ascontiguousarray(y2[lo:hi]), steps[lo:hi]))
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))

    def reset(self) -> None:
        """Forget all history (and the channel count and the last sample's time)."""
        self._channels = None
        self._t_last = None

    def __repr__(self) -> str:
        shown = ", ".join(f"{k}={v!r}" for k, v in self.params.items() if k != "h")
        return f"{type(self).__name__}(h={self.h!r}, {shown})"

    # -- for subclasses --------------------------------------------------
    def _setup(self) -> None:  # pragma: no cover - optional hook
        pass

    def _init_state(self, channels: int) -> None:
        raise NotImplementedError

    def _step(self, y: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError


@numba.njit(cache=True)
def _snapped_steps(t, last, h, snap, max_step, uniform, out):  # pragma: no cover - compiled
    """``out[i] = t[i] - t[i-1]`` (``t[-1] = last``; NaN if ``last`` is NaN), ``h`` where
    within ``snap h`` of it. Returns the index of the first time that is not finite or
    not after the one before (-1: none) and the number of steps longer than
    ``max_step`` (or, ``uniform``, other than ``h``)."""
    prev = last
    breaks = 0
    for i in range(t.shape[0]):
        ti = t[i]
        if not np.isfinite(ti) or ti <= prev:
            return i, breaks
        d = ti - prev
        if abs(d - h) <= snap * h:
            d = h
        out[i] = d
        if d > max_step or (uniform and d != h and not np.isnan(d)):
            breaks += 1
        prev = ti
    return -1, breaks


def _breaks(steps: np.ndarray, est: Estimator) -> np.ndarray:
    """Indices of the samples after a step ``est`` cannot take (it restarts there)."""
    off = steps > est.max_step
    if est.uniform_steps:
        off |= (steps != est.h) & ~np.isnan(steps)
    return np.flatnonzero(off)
