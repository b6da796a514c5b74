"""Levant's second-order robust exact differentiator (Levant 2003; method notes, section 3).

Non-recursive form, ``e = z0 - f``::

    z0' = -lambda_2 L^(1/3) |e|^(2/3) sign(e) + z1
    z1' = -lambda_1 L^(2/3) |e|^(1/3) sign(e) + z2
    z2' = -lambda_0 L sign(e)

with ``lambda_2 = l_2``, ``lambda_1 = l_1 sqrt(l_2)``, ``lambda_0 = l_0`` from Levant's
recursive gains ``l = (1.1, 1.5, 2)``. Three discrete-time realisations, each on the
actual step ``h_n = t_n - t_(n-1)`` (the sampling period ``h`` on a perfect clock):

* ``explicit_euler`` (the study's): ``z[n+1] = z[n] + h_(n+1) F(z[n], f[n])``;
* ``taylor``: Livne & Levant (2014), the same plus the Taylor term ``h_(n+1)^2/2 z2`` in ``z0``;
* ``implicit``: implicit Euler ``z[n+1] = z[n] + h_(n+1) F(z[n+1], f[n+1])`` with the set-valued
  sign (Brogliato-Polyakov style): one scalar cubic per step, solved exactly by Newton;
  no discretisation chattering on noise-free input.

The explicit schemes output, at sample ``n``, the state predicted from samples before
``n`` (their natural estimate of time ``t_n``); the implicit one outputs the state
after consuming sample ``n``. Outputs are finite from the first sample (the state starts
at ``[y0, 0, 0]`` and converges in finite time). A non-finite sample gives NaN and the
state restarts at the next finite sample.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .base import Estimator
from .compiled import write3, write_nan
from .params import Param

DISCRETIZATIONS = ("explicit_euler", "taylor", "implicit")


@numba.njit(cache=True)
def _run(y, steps, z, dz, need_init, a0, a1, a2, mode, out):  # pragma: no cover - compiled
    """Every scheme on the actual step ``dt`` before each sample. The explicit ones keep
    the derivative ``dz = F(z, f)`` of the last sample and apply it with the step to the
    next, when that step is known: on steps of ``h`` the same IEEE operations as
    ``z[n+1] = z[n] + h F(z[n], f[n])``."""
    n, c = y.shape
    for ch in range(c):
        z0, z1, z2 = z[ch, 0], z[ch, 1], z[ch, 2]
        d0, d1, d2 = dz[ch, 0], dz[ch, 1], dz[ch, 2]
        fresh = need_init[ch]
        for t in range(n):
            f = y[t, ch]
            if not math.isfinite(f):
                write_nan(out, t, ch)
                fresh = True
                continue
            h = steps[t]
            if fresh:
                z0, z1, z2 = f, 0.0, 0.0
                fresh = False
                write3(out, t, ch, z0, z1, z2)
                if mode == 2:
                    continue
            elif mode != 2:  # explicit schemes: the prior estimate of time t
                z0 = z0 + h * d0
                if mode == 1:
                    z0 += 0.5 * (h * h) * z2
                z1 = z1 + h * d1
                z2 = z2 + h * d2
                write3(out, t, ch, z0, z1, z2)
            if mode == 2:
                # implicit Euler: e' = w - s (h a2 |e'|^(2/3) + h^2 a1 |e'|^(1/3) + h^3 a0)
                h2, h3 = h * h, h * h * h
                w = z0 + h * z1 + h2 * z2 - f
                if abs(w) <= h3 * a0:
                    x = 0.0
                    s = w / (h3 * a0)
                else:
                    r = abs(w) / h3  # xi^3 + a2 xi^2 + a1 xi + a0 = r, x = h xi
                    xi = r ** (1.0 / 3.0)
                    for _ in range(100):
                        g = ((xi + a2) * xi + a1) * xi + a0 - r
                        dg = (3.0 * xi + 2.0 * a2) * xi + a1
                        step = g / dg
                        xi -= step
                        if step <= 1e-15 * xi:
                            break
                    x = h * xi
                    s = 1.0 if w > 0 else -1.0
                z2 = z2 - h * a0 * s
                z1 = z1 - h * a1 * x * s + h * z2
                z0 = z0 - h * a2 * x * x * s + h * z1
                write3(out, t, ch, z0, z1, z2)
            else:
                e = z0 - f
                phi = abs(e) ** (1.0 / 3.0)
                s = 1.0 if e > 0 else (-1.0 if e < 0 else 0.0)
                d0 = -a2 * phi * phi * s + z1
                d1 = -a1 * phi * s + z2
                d2 = -a0 * s
        z[ch, 0], z[ch, 1], z[ch, 2] = z0, z1, z2
        dz[ch, 0], dz[ch, 1], dz[ch, 2] = d0, d1, d2
        need_init[ch] = fresh


class SlidingMode(Estimator):
    """Levant's differentiator of order ``k = 2`` with Lipschitz constant ``L`` (m/s^3).

    ``L`` bounds ``|y'''|`` of the noise-free signal (study: 10). ``gains`` are Levant's
    recursive ``(l_0, l_1, l_2)``; ``discretization`` one of ``explicit_euler`` (study),
    ``taylor``, ``implicit``.
    """

    study = True

    name = "sliding_mode"
    PARAMS = (
        Param("L", "float", 10.0, 1e-9, 1e12, unit="m/s^3", doc="bound on |y'''| (study: 10)"),
        Param("gains", "floats", (1.1, 1.5, 2.0), length=3, doc="recursive gains l0, l1, l2"),
        Param(
            "discretization",
            "choice",
            "explicit_euler",
            choices=DISCRETIZATIONS,
            doc="discrete-time realisation",
        ),
    )

    def _setup(self) -> None:
        L = self.params["L"]
        l0, l1, l2 = self.params["gains"]
        # non-recursive gains times the powers of L (method notes, section 3)
        self._a0 = l0 * L
        self._a1 = l1 * math.sqrt(l2) * L ** (2.0 / 3.0)
        self._a2 = l2 * L ** (1.0 / 3.0)
        self._mode = DISCRETIZATIONS.index(self.params["discretization"])

    STATE = {"_z": 0, "_dz": 0, "_need_init": 0}

    def _init_state(self, channels: int) -> None:
        self._z = np.zeros((channels, 3))
        self._dz = np.zeros((channels, 3))  # explicit schemes: F(z, f) of the last sample
        self._need_init = np.ones(channels, dtype=np.bool_)

    def _step(self, y: np.ndarray, steps: np.ndarray):
        out = np.empty((3,) + y.shape)
        _run(
            y,
            steps,
            self._z,
            self._dz,
            self._need_init,
            self._a0,
            self._a1,
            self._a2,
            self._mode,
            out,
        )
        return out[0], out[1], out[2]
