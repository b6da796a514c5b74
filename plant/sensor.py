"""Position sensor model: bias, white Gaussian noise, ADC quantisation and range."""

from __future__ import annotations

import numpy as np

from .params import SensorParams


class Sensor:
    """Measures a true position (m) like a ``bits``-bit ADC over ``span`` centred on 0.

    ``y_meas = clip(q round((y + bias + n) / q), -span/2, span/2 - q)``, ``n ~ N(0, std^2)``
    drawn from a generator seeded with ``seed``: the same seed and the same true
    positions give the same samples bit for bit, whatever the block sizes.
    """

    def __init__(self, params: SensorParams | None = None, seed: int = 0) -> None:
        self.params = params or SensorParams()
        self.params.validate()
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def measure(self, y: np.ndarray, stride: int = 1) -> np.ndarray:
        """The samples of ``y`` (m). ``stride`` k: ``y`` is every k-th instant of a faster
        stream; the noise drawn is that stream's (k draws per sample, every k-th used),
        so a decimated stream is exactly every k-th sample of the full-rate one."""
        p = self.params
        q = p.step
        draws = self.rng.standard_normal((y.shape[0] * stride, *y.shape[1:]))[::stride]
        noisy = y + p.bias + (p.noise_std * draws)
        return np.clip(np.round(noisy / q) * q, -p.span / 2, p.span / 2 - q)
