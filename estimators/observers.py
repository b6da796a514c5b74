"""Linear observers of a constant-acceleration model: Kalman filter and high-gain observer.

Model (sampled exactly at each actual step ``h_k = t_k - t_(k-1)``: ``h`` on a perfect
clock)::

    x = [p, v, a],  x[k] = F(h_k) x[k-1] + w[k],  y[k] = p[k] + n[k]
    F(h) = [[1, h, h^2/2], [0, 1, h], [0, 0, 1]]

Both run in filter form, the estimate at sample ``k`` using ``y[k]``::

    x^- = F x[k-1];  x[k] = x^- + K (y[k] - x^-_0)

with the Kalman gain (time-varying, or its steady state: the alpha-beta-gamma filter) or
the gain that puts every error pole at ``exp(-omega0 h)`` (the discrete image of the
binomial high-gain observer ``(s + omega0)^3``). Exact on quadratics once converged.

On a step ``h_k`` other than ``h`` the Kalman filter predicts with ``F(h_k)`` and the
white-jerk ``Q(h_k)``; the high-gain observer takes the gain of the triple pole
``p = exp(-omega0 h_k)`` in closed form (:func:`triple_pole_gain`). The steady-state
(alpha-beta-gamma) gain belongs to the one step ``h``: that form needs uniform steps.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from scipy.linalg import solve_discrete_are

from .base import Estimator
from .compiled import write3, write_nan
from .params import Param


def transition(h: float) -> np.ndarray:
    """``F`` of the constant-acceleration model over one period ``h`` (s)."""
    return np.array([[1.0, h, 0.5 * h * h], [0.0, 1.0, h], [0.0, 0.0, 1.0]])


def white_jerk_q(h: float, q: float) -> np.ndarray:
    """Process noise over ``h`` of a white jerk of spectral density ``q`` (m^2/s^5)."""
    return q * np.array(
        [
            [h**5 / 20, h**4 / 8, h**3 / 6],
            [h**4 / 8, h**3 / 3, h**2 / 2],
            [h**3 / 6, h**2 / 2, h],
        ]
    )


def steady_state(h: float, q: float, r: float, iterations: int = 200_000):
    """``(K, P^-)`` of the constant-acceleration model: :func:`riccati_steady_state` of
    ``transition(h)`` and ``white_jerk_q(h, q)``."""
    return riccati_steady_state(transition(h), white_jerk_q(h, q), r, iterations)


def riccati_steady_state(
    F: np.ndarray, Q: np.ndarray, r: float, iterations: int = 200_000, require: bool = False
):
    """``(K, P^-)``: the gain and predicted covariance the Riccati recursion of the model
    ``x[k+1] = F x[k] + w`` (``cov w = Q``), ``y = x_0 + n`` (``var n = r``) converges
    to. Started from the discrete algebraic Riccati equation's solution when it is the
    stabilising one (``F (I - K C)`` with spectral radius < 1, ``P^-`` positive
    semi-definite, the equation's residual small): refined by up to 30 steps then,
    instead of up to ``iterations`` from ``diag(r, 1, ..)``. ``require``: ValueError
    when there was no such solution and the recursion did not converge either."""
    dim = F.shape[0]
    C = np.zeros((1, dim))
    C[0, 0] = 1.0
    P = None
    for balanced in (False, True):  # unbalanced is 25x faster; balanced solves ill-scaled ones
        try:
            Pm = solve_discrete_are(F.T, C.T, Q, np.array([[r]]), balanced=balanced)
        except (ValueError, np.linalg.LinAlgError):
            continue
        if _stabilising(F, Q, r, Pm):
            P = Pm - np.outer(Pm[:, 0], Pm[0]) / (Pm[0, 0] + r)
            break
    solved = P is not None
    if solved:  # a refinement of 2-3 steps (rounding may keep it from settling at 1e-13)
        iterations = min(iterations, 30)
    else:  # no usable solution: the recursion from the start, as far as it takes
        P = np.diag([r] + [1.0] * (dim - 1))
    K = np.full(dim, np.nan)
    for _ in range(iterations):
        Pm = F @ P @ F.T + Q
        K_new = Pm[:, 0] / (Pm[0, 0] + r)
        P = Pm - np.outer(K_new, Pm[0])
        if (np.abs(K_new - K) <= 1e-13 * np.abs(K)).all():  # (np.allclose with atol 0)
            return K_new, Pm
        K = K_new
    if require and not solved:
        raise ValueError(f"the Kalman gain did not converge in {iterations} Riccati steps")
    return K, Pm


def _stabilising(F: np.ndarray, Q: np.ndarray, r: float, Pm: np.ndarray) -> bool:
    """Whether ``P^-`` solves the filter's Riccati equation as its stabilising solution
    (a finite solver output can be another, or none: a gain of ~0 that ignores the data)."""
    if not np.isfinite(Pm).all():
        return False
    K = Pm[:, 0] / (Pm[0, 0] + r)
    nxt = F @ (Pm - np.outer(K, Pm[0])) @ F.T + Q
    scale = np.abs(Pm).max() + np.abs(Q).max()
    if not np.abs(nxt - Pm).max() <= 1e-8 * scale:
        return False
    if np.linalg.eigvalsh(0.5 * (Pm + Pm.T)).min() < -1e-9 * np.abs(Pm).max():
        return False
    A = F - np.outer(F @ K, [1.0] + [0.0] * (F.shape[0] - 1))
    return bool(np.abs(np.linalg.eigvals(A)).max() < 1.0)


def steady_state_gain(h: float, q: float, r: float) -> np.ndarray:
    """The steady-state Kalman gain (the alpha-beta-gamma gains
    ``[alpha, beta/h, gamma/(2 h^2)]``)."""
    return steady_state(h, q, r)[0]


def pole_placement_gain(h: float, pole: float) -> np.ndarray:
    """Gain ``K`` giving ``(I - K C) F`` the triple eigenvalue ``pole`` (Ackermann on
    the pair ``(F, C F)``), ``C = [1, 0, 0]``."""
    F = transition(h)
    C = np.array([1.0, 0.0, 0.0])
    # error e[k] = (I - K C) F e[k-1] = (F - K C F) e[k-1]: an observer for (F, C F)
    Cp = C @ F
    O = np.vstack([Cp, Cp @ F, Cp @ F @ F])
    I3 = np.eye(3)
    phi = (F - pole * I3) @ (F - pole * I3) @ (F - pole * I3)
    return phi @ np.linalg.solve(O, np.array([0.0, 0.0, 1.0]))


def triple_pole_gain(h: float, pole: float) -> np.ndarray:
    """The gain of :func:`pole_placement_gain` in closed form: with ``q = 1 - pole``,
    ``det(z I - (I - K C) F(h)) = (z - pole)^3`` gives ``K = [1 - pole^3,
    3 q^2 (1 + pole) / (2 h), q^3 / h^2]`` (the fading-memory filter's gains)."""
    q = 1.0 - pole
    return np.array([1.0 - pole**3, 1.5 * q * q * (1.0 + pole) / h, q**3 / (h * h)])


@numba.njit(cache=True)
def _constant_gain(y, steps, x, fresh, h, k0, k1, k2, omega, out):  # pragma: no cover
    """Filter-form observer with the gain ``k`` on steps of ``h``; on another step
    ``dt`` the triple-pole gain of ``exp(-omega dt)`` (``omega > 0``; the
    alpha-beta-gamma form gets steps of ``h`` only)."""
    n, c = y.shape
    for ch in range(c):
        p, v, a = x[ch, 0], x[ch, 1], x[ch, 2]
        f = fresh[ch]
        for t in range(n):
            yt = y[t, ch]
            if not math.isfinite(yt):
                write_nan(out, t, ch)
                f = True
                continue
            if f:
                p, v, a = yt, 0.0, 0.0
                f = False
            else:
                dt = steps[t]
                g0, g1, g2 = k0, k1, k2
                if dt != h:
                    pole = math.exp(-omega * dt)
                    q = -math.expm1(-omega * dt)
                    g0 = 1.0 - pole * pole * pole
                    g1 = 1.5 * q * q * (1.0 + pole) / dt
                    g2 = q * q * q / (dt * dt)
                hh = 0.5 * dt * dt
                pm = p + dt * v + hh * a
                vm = v + dt * a
                e = yt - pm
                p = pm + g0 * e
                v = vm + g1 * e
                a = a + g2 * e
            write3(out, t, ch, p, v, a)
        x[ch, 0], x[ch, 1], x[ch, 2] = p, v, a
        fresh[ch] = f


@numba.njit(cache=True)
def _kalman(y, steps, x, P, fresh, nominal, Q, q, r, p0, out):  # pragma: no cover - compiled
    """Kalman recursion with ``F`` written out and the symmetric covariance in six
    scalars (``P`` holds ``p00, p01, p02, p11, p12, p22`` per channel); ``Q`` is the
    process noise of a step of ``nominal`` (s), that of another step ``dt`` is computed from the
    white-jerk density ``q`` as :func:`white_jerk_q`."""
    n, c = y.shape
    for ch in range(c):
        x0, x1, x2 = x[ch, 0], x[ch, 1], x[ch, 2]
        p00, p01, p02, p11, p12, p22 = P[ch, 0], P[ch, 1], P[ch, 2], P[ch, 3], P[ch, 4], P[ch, 5]
        f = fresh[ch]
        for t in range(n):
            yt = y[t, ch]
            if not math.isfinite(yt):
                write_nan(out, t, ch)
                f = True
                continue
            if f:
                x0, x1, x2 = yt, 0.0, 0.0
                p00, p01, p02 = p0[0, 0], p0[0, 1], p0[0, 2]
                p11, p12, p22 = p0[1, 1], p0[1, 2], p0[2, 2]
                f = False
            else:
                dt = steps[t]
                if dt == nominal:
                    q00, q01, q02 = Q[0, 0], Q[0, 1], Q[0, 2]
                    q11, q12, q22 = Q[1, 1], Q[1, 2], Q[2, 2]
                else:
                    q00, q01, q02 = q * (dt**5 / 20), q * (dt**4 / 8), q * (dt**3 / 6)
                    q11, q12, q22 = q * (dt**3 / 3), q * (dt**2 / 2), q * dt
                h = dt
                hc = 0.5 * h * h
                # prediction: x^- = F x, P^- = F P F^T + Q
                m0 = x0 + h * x1 + hc * x2
                m1 = x1 + h * x2
                a0 = p00 + h * p01 + hc * p02
                a1 = p01 + h * p11 + hc * p12
                a2 = p02 + h * p12 + hc * p22
                b1 = p11 + h * p12
                b2 = p12 + h * p22
                m00 = a0 + h * a1 + hc * a2 + q00
                m01 = a1 + h * a2 + q01
                m02 = a2 + q02
                m11 = b1 + h * b2 + q11
                m12 = b2 + q12
                m22 = p22 + q22
                # update with y: K = P^- C^T / (C P^- C^T + r)
                s = m00 + r
                k0, k1, k2 = m00 / s, m01 / s, m02 / s
                e = yt - m0
                x0, x1, x2 = m0 + k0 * e, m1 + k1 * e, x2 + k2 * e
                p00, p01, p02 = m00 - k0 * m00, m01 - k0 * m01, m02 - k0 * m02
                p11, p12, p22 = m11 - k1 * m01, m12 - k1 * m02, m22 - k2 * m02
            write3(out, t, ch, x0, x1, x2)
        x[ch, 0], x[ch, 1], x[ch, 2] = x0, x1, x2
        P[ch, 0], P[ch, 1], P[ch, 2], P[ch, 3], P[ch, 4], P[ch, 5] = p00, p01, p02, p11, p12, p22
        fresh[ch] = f


class _ConstantGainCA(Estimator):
    """Filter-form constant-gain observer of the constant-acceleration model."""

    linear = True

    def _gain(self) -> np.ndarray:
        raise NotImplementedError

    def _setup(self) -> None:
        self.gain = self._gain()

    STATE = {"_x": 0, "_fresh": 0}

    def _init_state(self, channels: int) -> None:
        self._x = np.zeros((channels, 3))
        self._fresh = np.ones(channels, dtype=np.bool_)

    #: rad/s: the bandwidth whose triple pole gives the gain of another step (0: none)
    omega = 0.0

    def _step(self, y: np.ndarray, steps: np.ndarray):
        out = np.empty((3,) + y.shape)
        k0, k1, k2 = self.gain
        _constant_gain(y, steps, self._x, self._fresh, self.h, k0, k1, k2, self.omega, out)
        return out[0], out[1], out[2]


class Kalman(_ConstantGainCA):
    """Constant-acceleration Kalman filter: white jerk of density ``q`` (m^2/s^5),
    measurement variance ``r`` (m^2). ``form="kalman"`` propagates the covariance
    (from ``P0 = diag(r, 1, 100)``); ``form="alpha_beta_gamma"`` uses its steady-state
    gain. Defaults: ``r`` of the rig's sensor (5 um noise and 7.6 um quantisation:
    ``(5e-6)^2 + (7.63e-6)^2/12``), ``q = 1``. Finite from the first sample."""

    name = "kalman"
    ratio_only = (
        "q",
        "r",
    )  # (alpha_beta_gamma exactly; kalman once P0 = diag(r, 1, 100) is forgotten)
    PARAMS = (
        Param("q", "float", 1.0, 1e-12, 1e12, unit="m^2/s^5", doc="white-jerk density"),
        Param("r", "float", 2.985e-11, 1e-20, 1.0, unit="m^2", doc="measurement variance"),
        Param("form", "choice", "kalman", choices=("kalman", "alpha_beta_gamma"), doc="gains"),
    )

    def _setup(self) -> None:  # the steady-state gain only where it is used
        steady = self.params["form"] == "alpha_beta_gamma"
        self.gain = self._gain() if steady else None
        self.uniform_steps = steady  # the steady-state gain holds at the step h only

    def _gain(self) -> np.ndarray:
        return steady_state_gain(self.h, self.params["q"], self.params["r"])

    STATE = {**_ConstantGainCA.STATE, "_P": 0}

    def _init_state(self, channels: int) -> None:
        super()._init_state(channels)
        self._P = np.zeros((channels, 6))  # p00, p01, p02, p11, p12, p22

    def _step(self, y: np.ndarray, steps: np.ndarray):
        if self.params["form"] == "alpha_beta_gamma":
            return super()._step(y, steps)
        out = np.empty((3,) + y.shape)
        p0 = np.diag([self.params["r"], 1.0, 100.0])
        _kalman(
            y,
            steps,
            self._x,
            self._P,
            self._fresh,
            self.h,
            white_jerk_q(self.h, self.params["q"]),
            self.params["q"],
            self.params["r"],
            p0,
            out,
        )
        return out[0], out[1], out[2]


class HighGainObserver(_ConstantGainCA):
    """Linear high-gain observer with binomial gains: continuous poles ``(s + omega0)^3``
    (gains ``3 omega0, 3 omega0^2, omega0^3``), realised exactly at each step ``h_k`` as
    the discrete observer with the triple pole ``exp(-omega0 h_k)``. Finite from the first
    sample; converges in a few ``1/omega0``."""

    name = "high_gain_observer"
    PARAMS = (Param("omega0", "float", 50.0, 1e-3, 1e5, unit="rad/s", doc="observer bandwidth"),)

    def _setup(self) -> None:
        w = self.params["omega0"]
        if w * self.h > 20:
            raise ValueError(f"omega0 out of range: omega0 h = {w * self.h:g} must be <= 20")
        self.omega = w
        super()._setup()

    def _gain(self) -> np.ndarray:
        return pole_placement_gain(self.h, math.exp(-self.params["omega0"] * self.h))
