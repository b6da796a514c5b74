"""Levant & Livne's filtering differentiator (Levant & Livne 2019/2020): the order-
``m = 2 + n_f`` sliding-mode differentiator applied to the ``n_f``-fold integral of the
signal, written on the error states so the integral is never formed::

    sigma = s0 - f            (n_f = 0: Levant's differentiator)
    sigma = s0                (n_f >= 1)
    s_j'  = -lambda_(m-j) L^((j+1)/(m+1)) |sigma|^((m-j)/(m+1)) sign(sigma) + s_(j+1)
            - f  [only for j = n_f - 1],     j = 0..m  (no s_(m+1))

``s_(n_f)``, ``s_(n_f+1)``, ``s_(n_f+2)`` estimate ``f, f', f''``. Gains: Levant's
recursive ``l = (1.1, 1.5, 2, 3, 5, 8)`` turned non-recursive by the substitution of the
method notes, ``lambda_m = l_m``, ``lambda_j = l_j lambda_(j+1)^(j/(j+1))`` (for ``m = 2``:
``1.1, 2.12, 2``, the study's). ``discretization`` as for ``sliding_mode``:
``explicit_euler``, ``taylor`` (Livne-Levant Taylor terms on the whole chain) or
``implicit`` (implicit Euler with the set-valued sign, no discretisation chattering; it
outputs the state after consuming each sample, the explicit ones the prediction).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .base import Estimator
from .compiled import write3, write_nan
from .params import Param

RECURSIVE_GAINS = (1.1, 1.5, 2.0, 3.0, 5.0, 8.0)
MAX_FILTERING_ORDER = 3


def nonrecursive_gains(m: int, recursive: tuple[float, ...] = RECURSIVE_GAINS) -> np.ndarray:
    """``lambda_0..lambda_m`` from Levant's recursive gains (method notes, section 3)."""
    lam = np.empty(m + 1)
    lam[m] = recursive[m]
    for j in range(m - 1, -1, -1):
        lam[j] = recursive[j] * lam[j + 1] ** (j / (j + 1))
    return lam


@numba.njit(cache=True)
def _run(y, steps, s, ds, fresh, nf, gain, expo, taylor, out):  # pragma: no cover - compiled
    """The explicit schemes; ``ds[ch]`` is ``F(s, f)`` of the last sample, applied with
    the step to the next when that step is known (on steps of ``h``: the same IEEE
    operations as ``s[k+1] = s[k] + h F(s[k], f[k])``)."""
    n, c = y.shape
    m = s.shape[1] - 1
    fact = np.ones(m + 2)
    for i in range(1, m + 2):
        fact[i] = fact[i - 1] * i
    for ch in range(c):
        for t in range(n):
            f = y[t, ch]
            if not math.isfinite(f):
                write_nan(out, t, ch)
                fresh[ch] = True
                continue
            if fresh[ch]:
                for j in range(m + 1):
                    s[ch, j] = 0.0
                s[ch, nf] = f
                fresh[ch] = False
            else:
                h = steps[t]
                for j in range(m + 1):
                    inc = h * ds[ch, j]
                    if taylor:
                        hp = h
                        for l in range(2, m - j + 1):
                            hp *= h
                            inc += hp / fact[l] * s[ch, j + l]
                    s[ch, j] += inc
            write3(out, t, ch, s[ch, nf], s[ch, nf + 1], s[ch, nf + 2])
            sigma = s[ch, 0] - f if nf == 0 else s[ch, 0]
            a = abs(sigma)
            sg = 1.0 if sigma > 0 else (-1.0 if sigma < 0 else 0.0)
            for j in range(m + 1):
                ds[ch, j] = -gain[j] * (a ** expo[j]) * sg
                if j < m:
                    ds[ch, j] += s[ch, j + 1]
                if j == nf - 1:
                    ds[ch, j] -= f


@numba.njit(cache=True)
def _run_implicit(y, steps, s, fresh, nf, gain, out):  # pragma: no cover - compiled
    """Implicit Euler with the set-valued sign: ``s[k+1] = s[k] + h F(s[k+1], f[k+1])``.

    Back-substitution down the chain gives ``sigma' = w - S sum_j h^(j+1) g_j x^(m-j)``
    with ``w = sum_j h^j s_j - h^n_f f``, ``x = |sigma'|^(1/(m+1))``, ``S = sign(sigma')``:
    one scalar polynomial in ``x`` per step (Newton, monotone from above)."""
    n, c = y.shape
    m = s.shape[1] - 1
    hp = np.ones(m + 2)
    for ch in range(c):
        for t in range(n):
            f = y[t, ch]
            if not math.isfinite(f):
                write_nan(out, t, ch)
                fresh[ch] = True
                continue
            if fresh[ch]:
                for j in range(m + 1):
                    s[ch, j] = 0.0
                s[ch, nf] = f
                fresh[ch] = False
                write3(out, t, ch, s[ch, nf], s[ch, nf + 1], s[ch, nf + 2])
                continue
            h = steps[t]  # the actual step: its powers
            for j in range(1, m + 2):
                hp[j] = hp[j - 1] * h
            w = -hp[nf] * f
            for j in range(m + 1):
                w += hp[j] * s[ch, j]
            cm = hp[m + 1] * gain[m]
            if abs(w) <= cm:
                x = 0.0
                sg = w / cm
            else:
                r = abs(w) / hp[m + 1]  # xi^(m+1) + sum_j g_j xi^(m-j) = r, x = h xi
                xi = r ** (1.0 / (m + 1))
                for _ in range(100):
                    p = xi ** (m + 1) - r
                    dp = (m + 1) * xi**m
                    for j in range(m + 1):
                        p += gain[j] * xi ** (m - j)
                        if j < m:
                            dp += gain[j] * (m - j) * xi ** (m - j - 1)
                    step = p / dp
                    xi -= step
                    if step <= 1e-15 * xi:
                        break
                x = h * xi
                sg = 1.0 if w > 0 else -1.0
            nxt = 0.0
            for j in range(m, -1, -1):
                v = s[ch, j] + h * (-gain[j] * x ** (m - j) * sg + nxt)
                if j == nf - 1:
                    v -= h * f
                s[ch, j] = v
                nxt = v
            write3(out, t, ch, s[ch, nf], s[ch, nf + 1], s[ch, nf + 2])


class FilteringDifferentiator(Estimator):
    """Levant-Livne filtering differentiator, differentiation order 2, filtering order
    ``n_f`` (0 = Levant's differentiator), Lipschitz constant ``L`` (m/s^3)."""

    name = "filtering_differentiator"
    PARAMS = (
        Param("L", "float", 10.0, 1e-9, 1e12, unit="m/s^3", doc="bound on |y'''|"),
        Param("n_f", "int", 1, 0, MAX_FILTERING_ORDER, doc="filtering order"),
        Param(
            "discretization",
            "choice",
            "explicit_euler",
            choices=("explicit_euler", "taylor", "implicit"),
            doc="discrete-time realisation",
        ),
    )

    def _setup(self) -> None:
        nf = self.params["n_f"]
        m = 2 + nf
        lam = nonrecursive_gains(m)
        L = self.params["L"]
        j = np.arange(m + 1)
        # s_j' gain: lambda_(m-j) L^((j+1)/(m+1)), power (m-j)/(m+1)
        self._gain = lam[m - j] * L ** ((j + 1) / (m + 1))
        self._expo = (m - j) / (m + 1)
        self._m, self._nf = m, nf

    STATE = {"_s": 0, "_ds": 0, "_fresh": 0}

    def _init_state(self, channels: int) -> None:
        self._s = np.zeros((channels, self._m + 1))
        self._ds = np.zeros((channels, self._m + 1))  # explicit: F(s, f) of the last sample
        self._fresh = np.ones(channels, dtype=np.bool_)

    def _step(self, y: np.ndarray, steps: np.ndarray):
        out = np.empty((3,) + y.shape)
        d = self.params["discretization"]
        if d == "implicit":
            _run_implicit(y, steps, self._s, self._fresh, self._nf, self._gain, out)
        else:
            _run(
                y,
                steps,
                self._s,
                self._ds,
                self._fresh,
                self._nf,
                self._gain,
                self._expo,
                d == "taylor",
                out,
            )
        return out[0], out[1], out[2]
