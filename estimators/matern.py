"""Fixed-lag smoother of a Matérn velocity prior, with a bank of process-noise levels
weighed by their evidence (a delayed method for motions that start and stop).

Prior: the velocity is a stationary Gaussian process whose spectrum has the ``k``-fold
pole ``-alpha`` (a Matérn process of smoothness ``nu = k - 1/2``; Hartikainen & Särkkä,
2010), the position its integral, measured with white noise::

    x = [p, v, v', .., v^(k-1)],   p' = v,   (d/dt + alpha)^k v = w,   y[k] = p(k h) + n[k]
    E w(t) w(s) = q delta(t - s),  q = sigma^2 2 sqrt(pi) Gamma(k) alpha^(2k-1) / Gamma(k - 1/2)

so that ``sigma`` (m/s) is the velocity's stationary standard deviation, and ``alpha``
(1/s) the rate at which it returns to zero (the cylinder stops between moves; its
correlation time is of order ``1 / alpha``). ``alpha -> 0`` at a fixed ``q`` tends to the
integrated random walk of order ``k + 1`` (``k = 2``: the constant-acceleration model of
``kalman_smoother``).
The model is sampled exactly at ``h`` (Van Loan: ``F = e^(A h)``, ``Q = int_0^h e^(A s) g
q g^T e^(A^T s) ds``).

Bank (multiple-model adaptive estimation, Magill 1965): ``levels`` such smoothers with
``sigma_j^2 = sigma^2 10^-j``, ``j = 0 .. levels - 1``, run side by side, each with its
steady-state fixed-lag gains (as :mod:`estimators.fixed_lag`). Each weighs by the
Gaussian likelihood of its own innovations ``nu_j`` (variance ``S_j``) over the newest
``window`` samples (which include the ``L`` after the estimated time)::

    Lambda_j[k] = sum_{i < W} -(log S_j + min(nu_j[k - i]^2 / S_j, 10^4)) / 2
    x^(k - L | k) = sum_j omega_j x^_j(k - L | k),   omega_j = e^Lambda_j / sum_l e^Lambda_l

(an outlier beyond 100 standard deviations weighs as one at 100: bounded influence on
the weights). A busy stretch is followed by the high levels, a quiet one smoothed by the low ones.
``levels = 1`` is the plain fixed-lag smoother of the prior. The output at sample ``k`` is
of the time ``(k - L) h``: the method's ``delay`` is ``L h`` (s); the acceleration is
``v'`` (``k >= 2``) or the prior's mean ``-alpha v`` (``k = 1``). NaN for the first ``L``
samples and after a non-finite sample (every level restarts from it).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from scipy.linalg import expm

from .base import Estimator
from .compiled import write3
from .fixed_lag import model_lag_gains
from .params import Param

LEVEL_STEP = 10.0  # the ratio of one level's velocity variance to the next one's
RICCATI_STEPS = 5000  # the most Riccati steps a level's steady state may take
MAX_SQUARED_INNOVATION = 1e4  # nu^2 / S beyond this (100 standard deviations) counts as this


def white_noise_density(sigma: float, alpha: float, order: int) -> float:
    """``q`` (m^2/s^(2k+1)) giving the velocity of the prior the stationary variance
    ``sigma^2``: ``sigma^2 = q int |1 / (i omega + alpha)^k|^2 d omega / (2 pi)``."""
    k = order
    log_q = (
        2.0 * math.log(sigma)
        + math.log(2.0 * math.sqrt(math.pi))
        + math.lgamma(k)
        + (2 * k - 1) * math.log(alpha)
        - math.lgamma(k - 0.5)
    )
    return math.exp(log_q)


def continuous_model(alpha: float, order: int) -> tuple[np.ndarray, np.ndarray]:
    """``(A, g)`` of ``x' = A x + g w`` for ``x = [p, v, .., v^(k-1)]``."""
    k = order
    A = np.zeros((k + 1, k + 1))
    A[0, 1] = 1.0
    for j in range(1, k):
        A[j, j + 1] = 1.0
    # (s + alpha)^k = s^k + sum_j C(k, j) alpha^(k - j) s^j
    A[k, 1:] = [-math.comb(k, j) * alpha ** (k - j) for j in range(k)]
    g = np.zeros(k + 1)
    g[k] = 1.0
    return A, g


def sampled_model(h: float, alpha: float, order: int, q: float) -> tuple[np.ndarray, np.ndarray]:
    """``(F, Q)``: the prior sampled exactly at ``h`` (s) by Van Loan's matrix exponential."""
    A, g = continuous_model(alpha, order)
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = q * np.outer(g, g)
    M[n:, n:] = A.T
    E = expm(M * h)
    F = E[n:, n:].T
    Q = F @ E[:n, n:]
    return F, 0.5 * (Q + Q.T)


@numba.njit(cache=True)
def _bank(y, F, K, Gout, M3, S, x, hist, nu, idx, ll, evidence, out):  # pragma: no cover
    """Each level ``j`` runs its steady-state filter ``x_j`` (transition ``F``, shared;
    gain ``K[j]``) and gives
    ``x(k - L | k) = x(k - L | k - L) + sum_{i=1..L} G_i nu[k - L + i]`` as the output rows
    ``M3`` (p, v, a) of the state: ``hist[ch, j]`` is a ring of the filter's last ``L + 1``
    outputs, ``nu[ch, j]`` of its last ``L`` innovations held twice over (``nu[i]`` and
    ``nu[i + L]``: the window is one contiguous slice), ``Gout[j, u] = M3 G_(u+1)``.
    ``ll[ch]`` is a ring of the levels' newest ``W`` log-likelihoods and ``evidence[ch]``
    their sums, kept by adding the newest and dropping the oldest and summed afresh
    whenever the ring wraps (no rounding drift over a long run). ``idx[ch]``: the
    samples since the restart, the newest slots of ``hist``, ``nu`` and ``ll``, and how
    many log-likelihoods the sums hold."""
    n, c = y.shape
    levels, dim = K.shape
    lag = Gout.shape[1]
    m = lag + 1
    W = ll.shape[1]
    xp = np.empty(dim)
    lam = np.empty(levels)
    log_s = np.log(S)
    for ch in range(c):
        cnt, hd, ni, lh, lc = idx[ch, 0], idx[ch, 1], idx[ch, 2], idx[ch, 3], idx[ch, 4]
        for t in range(n):
            yt = y[t, ch]
            if not math.isfinite(yt):
                cnt = 0
                write3(out, t, ch, np.nan, np.nan, np.nan)
                continue
            hd = 0 if cnt == 0 else (hd + 1 if hd + 1 < m else 0)
            if cnt == 0:  # (re)start: every ring from its first slot, as when new
                ni = lh = lc = 0
                for j in range(levels):
                    evidence[ch, j] = 0.0
                    for a in range(dim):
                        x[ch, j, a] = 0.0
                    x[ch, j, 0] = yt
            else:
                if lag:
                    ni = ni + 1 if ni + 1 < lag else 0
                lh = lh + 1 if lh + 1 < W else 0
                for j in range(levels):
                    for a in range(dim):
                        s = 0.0
                        for b in range(dim):
                            s += F[a, b] * x[ch, j, b]
                        xp[a] = s
                    e = yt - xp[0]
                    for a in range(dim):
                        x[ch, j, a] = xp[a] + K[j, a] * e
                    if lag:
                        nu[ch, j, ni] = e
                        nu[ch, j, ni + lag] = e
                    new = -0.5 * (log_s[j] + min(e * e / S[j], MAX_SQUARED_INNOVATION))
                    if lc == W:  # the ring is full: the oldest leaves the sum
                        evidence[ch, j] -= ll[ch, lh, j]
                    ll[ch, lh, j] = new
                    evidence[ch, j] += new
                lc = min(lc + 1, W)
                if lh == W - 1:  # wrapped: the sums afresh
                    for j in range(levels):
                        s = 0.0
                        for i in range(lc):  # the lc newest, back from slot W - 1
                            s += ll[ch, W - 1 - i, j]
                        evidence[ch, j] = s
            for j in range(levels):
                for r in range(3):
                    s = 0.0
                    for a in range(dim):
                        s += M3[r, a] * x[ch, j, a]
                    hist[ch, j, hd, r] = s
            cnt = min(cnt + 1, m)
            if cnt < m:
                write3(out, t, ch, np.nan, np.nan, np.nan)
                continue
            top = -np.inf
            for j in range(levels):
                top = max(top, evidence[ch, j])
            total = 0.0
            finite = math.isfinite(top)
            for j in range(levels):
                lam[j] = math.exp(evidence[ch, j] - top) if finite else 1.0
                total += lam[j]
            old = hd + 1 if hd + 1 < m else 0  # the slot of sample k - L
            p = v = a = 0.0
            for j in range(levels):
                sp, sv, sa = hist[ch, j, old, 0], hist[ch, j, old, 1], hist[ch, j, old, 2]
                for u in range(lag):  # nu[k - L + 1 + u]
                    e = nu[ch, j, ni + 1 + u]
                    sp += Gout[j, u, 0] * e
                    sv += Gout[j, u, 1] * e
                    sa += Gout[j, u, 2] * e
                wj = lam[j] / total
                p += wj * sp
                v += wj * sv
                a += wj * sa
            write3(out, t, ch, p, v, a)
        idx[ch, 0], idx[ch, 1], idx[ch, 2], idx[ch, 3], idx[ch, 4] = cnt, hd, ni, lh, lc


class MaternSmoother(Estimator):
    """Fixed-lag smoother of a Matérn velocity prior (order ``k``, reversion rate
    ``alpha`` 1/s, stationary std ``sigma`` m/s; measurement variance ``r`` m^2) over a
    bank of ``levels`` process-noise levels a decade apart, weighed by their innovations'
    likelihood over the newest ``window`` (s). Delayed by ``lag`` (s)."""

    name = "matern_smoother"
    delayed = True
    uniform_steps = True  # steady-state gains / taps of the one step h
    PARAMS = (
        Param("lag", "window", 20, 0, 100_000, unit="s", doc="smoothing lag L (its delay)"),
        Param(
            "order", "int", 2, 1, 6, doc="k: the velocity's spectrum has the pole -alpha k times"
        ),
        Param("alpha", "float", 5.0, 1e-3, 1e5, unit="1/s", doc="the velocity's reversion rate"),
        Param("sigma", "float", 0.1, 1e-9, 1e6, unit="m/s", doc="velocity std, top level"),
        Param("r", "float", 1e-6, 1e-20, 1.0, unit="m^2", doc="measurement variance"),
        Param(
            "levels",
            "int",
            6,
            1,
            12,
            tunable=False,
            doc="bank size: sigma^2 10^-j, j < levels (1: one smoother)",
        ),
        Param("window", "window", 250, 1, 100_000, unit="s", doc="evidence window W"),
    )

    def _setup(self) -> None:
        p = self.params
        k, alpha, lag = p["order"], p["alpha"], p["lag_samples"]
        # one sampling for every level: F does not depend on q, and Q is linear in it
        F, unit_Q = sampled_model(self.h, alpha, k, 1.0)
        gains, variances = [], []
        for j in range(p["levels"]):
            sigma = p["sigma"] * LEVEL_STEP ** (-j / 2)
            Q = white_noise_density(sigma, alpha, k) * unit_Q
            try:  # (a bounded number of steps: a model the solver cannot settle is refused)
                G, s = model_lag_gains(F, Q, p["r"], lag, iterations=RICCATI_STEPS, require=True)
                usable = (
                    np.isfinite(G).all() and np.isfinite(F).all() and math.isfinite(s) and s > 0
                )
            except ValueError:
                usable = False
            if not usable:
                raise ValueError(
                    f"matern_smoother: no steady-state smoother for order={k}, alpha={alpha:g}, "
                    f"sigma={sigma:g}, r={p['r']:g} at h={self.h:g} (a badly scaled model)"
                )
            gains.append(G)
            variances.append(s)
        G = np.array(gains)  # (levels, L + 1, k + 1)
        # the outputs (p, v, a) of the state: a = v' (k >= 2) or the prior's mean -alpha v
        self.output_rows = np.zeros((3, k + 1))
        self.output_rows[0, 0] = self.output_rows[1, 1] = 1.0
        if k >= 2:
            self.output_rows[2, 2] = 1.0
        else:
            self.output_rows[2, 1] = -alpha
        self.filter_gains = np.ascontiguousarray(G[:, 0])
        self.lag_gains = np.ascontiguousarray(G[:, 1:] @ self.output_rows.T)  # (levels, L, 3)
        self.innovation_variance = np.array(variances)  # m^2, per level
        self.transition = F  # (k + 1, k + 1), every level's
        self.delay = lag * self.h  # s

    STATE = {"_x": 0, "_hist": 0, "_nu": 0, "_idx": 0, "_ll": 0, "_evidence": 0}

    def _init_state(self, channels: int) -> None:
        levels, dim = self.filter_gains.shape
        lag = self.params["lag_samples"]
        self._x = np.zeros((channels, levels, dim))
        self._hist = np.zeros((channels, levels, lag + 1, 3))
        self._nu = np.zeros((channels, levels, 2 * lag))
        self._idx = np.zeros((channels, 5), dtype=np.int64)
        self._ll = np.zeros((channels, self.params["window_samples"], levels))
        self._evidence = np.zeros((channels, levels))

    def _step(self, y: np.ndarray, steps: np.ndarray):
        out = np.empty((3,) + y.shape)
        _bank(
            y,
            self.transition,
            self.filter_gains,
            self.lag_gains,
            self.output_rows,
            self.innovation_variance,
            self._x,
            self._hist,
            self._nu,
            self._idx,
            self._ll,
            self._evidence,
            out,
        )
        return out[0], out[1], out[2]
