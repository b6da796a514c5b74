"""Position sensor model: bias, white Gaussian noise, ADC quantisation and range."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .params import SensorParams

DRAW_BLOCK = 1024  # noise drawn ahead per sensor (the same numbers, fewer generator calls)


class Sensor:
    """Measures a true position (m) like a ``bits``-bit ADC over ``span`` centred on 0.

    ``y_meas = clip(q round((y + bias + n) / q), -span/2, span/2 - q)``, ``n ~ N(0, std^2)``
    drawn from a generator seeded with ``seed`` (a number or a ``SeedSequence``): the
    same seed and the same true
    positions give the same samples bit for bit, whatever the block sizes.
    """

    def __init__(
        self, params: SensorParams | None = None, seed: int | np.random.SeedSequence = 0
    ) -> None:
        self.params = params or SensorParams()
        self.params.validate()
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self._draws = np.empty(0)  # drawn ahead, not used yet from _next on
        self._next = 0

    def normals(self, count: int) -> np.ndarray:
        """The next ``count`` draws of this sensor's N(0, 1) stream. Drawn ahead in
        blocks of :data:`DRAW_BLOCK`: the generator gives the same numbers in one call
        as in many, so the stream does not depend on how it is asked for."""
        left = len(self._draws) - self._next
        if count > left:
            fresh = self.rng.standard_normal(max(count - left, DRAW_BLOCK))
            self._draws = np.concatenate((self._draws[self._next :], fresh))
            self._next = 0
        out = self._draws[self._next : self._next + count]
        self._next += count
        return out

    def quantise(self, noisy: np.ndarray) -> np.ndarray:
        """``clip(q round(noisy / q), -span/2, span/2 - q)`` (m): the ADC."""
        p = self.params
        q = p.step
        return np.clip(np.round(noisy / q) * q, -p.span / 2, p.span / 2 - q)

    def measure(self, y: np.ndarray, stride: int = 1) -> np.ndarray:
        """The samples of ``y`` (m). ``stride`` k: ``y`` is every k-th instant of a faster
        stream; the noise drawn is that stream's (k draws per sample, every k-th used),
        so a decimated stream is exactly every k-th sample of the full-rate one."""
        p = self.params
        shape = (y.shape[0] * stride, *y.shape[1:])
        draws = self.normals(int(np.prod(shape))).reshape(shape)[::stride]
        return self.quantise(y + p.bias + (p.noise_std * draws))


class SensorArray:
    """One sensor per rig, sampled together one instant at a time (a closed loop's
    control step): ``measure(y)`` is ``[s.measure(y[i:i+1])[0] for i, s in ...]`` bit for
    bit, with one vectorised ADC for every rig (they share their parameters). It draws
    each sensor's noise ahead: once in an array, a sensor is measured through it only."""

    def __init__(self, sensors: Sequence[Sensor]) -> None:
        self.sensors = list(sensors)
        if any(s.params != self.sensors[0].params for s in self.sensors):
            raise ValueError("a SensorArray's sensors share their parameters")
        self.block = np.empty((0, len(self.sensors)))
        self._next = 0

    def measure(self, y: np.ndarray) -> np.ndarray:
        """One sample of every rig's sensor: ``y`` (R,) true positions (m) -> (R,)."""
        if self._next == len(self.block):  # each sensor's next DRAW_BLOCK draws, in order
            self.block = np.stack([s.normals(DRAW_BLOCK) for s in self.sensors], axis=1)
            self._next = 0
        draws = self.block[self._next]
        self._next += 1
        s0 = self.sensors[0]
        return s0.quantise(y + s0.params.bias + s0.params.noise_std * draws)
