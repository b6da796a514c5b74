"""Equations of motion of the rig and their fixed-step RK4 integration (compiled).

State per rig: ``[y, v, p_P, p_N, x]`` -- position (m), velocity (m/s), chamber
pressures (Pa abs) and the normalised spool position ``x`` in [-1, 1] of the
servodistributors (chamber P's valve at ``x``, chamber N's at ``-x``).

    dy/dt   = v
    dv/dt   = (S (p_P - p_N) - b_v v - F_c tanh(v/v_c) - F_ext(t) - F_stop(y, v)) / M
    dp_P/dt = k (r T q_P - p_P S v) / V_P(y),   V_P = V_0 + S (l/2 + y)
    dp_N/dt = k (r T q_N + p_N S v) / V_N(y),   V_N = V_0 + S (l/2 - y)
    dx/dt   = (sat(u)/u_max - x) / tau_v

Chamber mass flows follow ISO 6358 (choked below the critical ratio ``b``, elliptic
subsonic law above it, linearised within 0.1 % of equal pressures to keep the
right-hand side Lipschitz), through ``C (leak + (1 - leak) max(+-x, 0))``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .params import RHO_ANR, ControllerParams, RigParams

# indices into the packed parameter vector (numba takes arrays, not dataclasses)
(
    I_M,
    I_S,
    I_L,
    I_BV,
    I_FC,
    I_VC,
    I_V0,
    I_KST,
    I_CST,
    I_PS,
    I_PE,
    I_RT,
    I_K,
    I_UMAX,
    I_C,
    I_B,
    I_LEAK,
    I_TAU,
    I_FLA,
    I_FLW,
    I_FLS,
    I_TLS,
) = range(22)

(C_LAM, C_RATIO, C_LAW, C_RATE, C_MU, C_KAPPA, C_KMIN, C_KMAX, C_TAU) = range(9)
LAW_CODES = {"twisting": 0, "adaptive_twisting": 1, "plestan2010": 2}

_LIN = 1e-3  # relative pressure difference below which the orifice law is linearised


def pack_rig(p: RigParams) -> np.ndarray:
    """The rig parameters as the float64 vector the compiled code reads."""
    return np.array(
        [
            p.M,
            p.S,
            p.stroke,
            p.b_v,
            p.F_coulomb,
            p.v_coulomb,
            p.V_dead,
            p.k_stop,
            p.c_stop,
            p.p_supply,
            p.p_exhaust,
            p.r_air * p.T_air,
            p.k_poly,
            p.u_max,
            p.sonic_conductance * RHO_ANR * math.sqrt(293.15 / p.T_air),
            p.b_critical,
            p.leak_fraction,
            p.tau_valve,
            p.F_load_amplitude,
            2 * math.pi * p.F_load_frequency,
            p.F_load_step,
            p.t_load_step,
        ]
    )


def pack_controller(c: ControllerParams) -> np.ndarray:
    """The controller gains as a float64 vector."""
    return np.array(
        [c.lam, c.ratio, LAW_CODES[c.law], c.rate, c.mu, c.kappa, c.K_min, c.K_max, c.tau_adapt],
        dtype=float,
    )


@numba.njit(cache=True, inline="always")
def _phi(pr, b):
    """ISO 6358 flow function of the downstream/upstream pressure ratio ``pr`` <= 1."""
    if pr <= b:
        return 1.0
    if pr >= 1.0 - _LIN:
        r = (1.0 - _LIN - b) / (1.0 - b)
        return math.sqrt(1.0 - r * r) * (1.0 - pr) / _LIN
    r = (pr - b) / (1.0 - b)
    return math.sqrt(1.0 - r * r)


@numba.njit(cache=True)
def orifice_flow(p_up, p_dn, cg, b):
    """Mass flow (kg/s) from ``p_up`` to ``p_dn`` (Pa) through conductance ``cg = C rho0``
    (kg/(s Pa)); negative when the flow goes the other way."""
    if p_up >= p_dn:
        return cg * p_up * _phi(p_dn / p_up, b)
    return -cg * p_dn * _phi(p_up / p_dn, b)


@numba.njit(cache=True)
def chamber_flow(p, x, P):
    """Net mass flow into a chamber at pressure ``p`` whose valve spool is at ``x``."""
    leak = P[I_LEAK]
    c_in = P[I_C] * (leak + (1.0 - leak) * max(x, 0.0))
    c_out = P[I_C] * (leak + (1.0 - leak) * max(-x, 0.0))
    return orifice_flow(P[I_PS], p, c_in, P[I_B]) - orifice_flow(p, P[I_PE], c_out, P[I_B])


@numba.njit(cache=True)
def load_force(t, P):
    """Perturbation actuator force (N) at time ``t`` (s): the sinusoid, plus the load
    step from ``t_load_step`` on."""
    step = P[I_FLS] if t >= P[I_TLS] else 0.0
    return P[I_FLA] * math.sin(P[I_FLW] * t) + step


@numba.njit(cache=True)
def derivative(s, u, t, P, out):
    """Write ``ds/dt`` of state ``s`` under valve command ``u`` (V) at time ``t`` into ``out``."""
    y, v, pp, pn, x = s[0], s[1], s[2], s[3], s[4]
    half = 0.5 * P[I_L]
    f_stop = 0.0
    if y > half:
        f_stop = max(P[I_KST] * (y - half) + P[I_CST] * v, 0.0)
    elif y < -half:
        f_stop = min(P[I_KST] * (y + half) + P[I_CST] * v, 0.0)
    force = (
        P[I_S] * (pp - pn)
        - P[I_BV] * v
        - P[I_FC] * math.tanh(v / P[I_VC])
        - load_force(t, P)
        - f_stop
    )
    vp = P[I_V0] + P[I_S] * (half + y)
    vn = P[I_V0] + P[I_S] * (half - y)
    qp = chamber_flow(pp, x, P)
    qn = chamber_flow(pn, -x, P)
    um = P[I_UMAX]
    us = min(max(u, -um), um)
    out[0] = v
    out[1] = force / P[I_M]
    out[2] = P[I_K] * (P[I_RT] * qp - pp * P[I_S] * v) / vp
    out[3] = P[I_K] * (P[I_RT] * qn + pn * P[I_S] * v) / vn
    out[4] = (us / um - x) / P[I_TAU]


@numba.njit(cache=True)
def rk4_step(s, u, t, dt, P, k1, k2, k3, k4, tmp):
    """One classical Runge-Kutta step of ``dt`` (s) with ``u`` held, in place on ``s``."""
    derivative(s, u, t, P, k1)
    for i in range(5):
        tmp[i] = s[i] + 0.5 * dt * k1[i]
    derivative(tmp, u, t + 0.5 * dt, P, k2)
    for i in range(5):
        tmp[i] = s[i] + 0.5 * dt * k2[i]
    derivative(tmp, u, t + 0.5 * dt, P, k3)
    for i in range(5):
        tmp[i] = s[i] + dt * k3[i]
    derivative(tmp, u, t + dt, P, k4)
    for i in range(5):
        s[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@numba.njit(cache=True)
def _sign(x):
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


@numba.njit(cache=True)
def twisting(e, de, dde, ctrl, h, G):
    """Twisting control (V) on ``sigma = de + lam e``; updates ``ctrl = [K, sigma_f]``.

    ``u = -K (sign(sigma) + ratio sign(dsigma))``. The gain by one Euler step of ``h``
    of its law (``ControllerParams``): fixed, ``dK/dt = rate sign(|sigma_f| - mu)``
    (adaptive twisting) or ``dK/dt = kappa |sigma_f| sign(|sigma_f| - mu)`` (Plestan
    2010), kept in ``[K_min, K_max]``; ``sigma_f`` is ``sigma`` through a first-order
    low-pass of time constant ``tau_adapt`` (``d sigma_f/dt = (sigma - sigma_f) /
    tau_adapt``; ``sigma`` itself when ``tau_adapt = 0``).
    """
    sigma = de + G[C_LAM] * e
    dsigma = dde + G[C_LAM] * de
    k = ctrl[0]
    law = G[C_LAW]
    if law > 0:
        tau = G[C_TAU]
        sf = sigma if tau <= 0 else ctrl[1] + min(1.0, h / tau) * (sigma - ctrl[1])
        ctrl[1] = sf
        toward = _sign(abs(sf) - G[C_MU])
        rate = G[C_RATE] if law == 1 else G[C_KAPPA] * abs(sf)
        k = min(max(k + h * rate * toward, G[C_KMIN]), G[C_KMAX])
        ctrl[0] = k
    return -k * (_sign(sigma) + G[C_RATIO] * _sign(dsigma))


@numba.njit(cache=True)
def reference(t, amp, omega, out):
    """The reference ``A sin(w t)`` and its two derivatives at ``t`` (s) into ``out`` (3,)."""
    yr = amp * math.sin(omega * t)
    out[0] = yr
    out[1] = amp * omega * math.cos(omega * t)
    out[2] = -omega * omega * yr


@numba.njit(cache=True)
def references(times, count, amp, omega, ref):
    """:func:`reference` at ``times[j, r]`` (s) into ``ref[:, j, r]`` for ``j < count[r]``."""
    now = np.empty(3)
    for r in range(times.shape[1]):
        for j in range(count[r]):
            reference(times[j, r], amp[r], omega[r], now)
            ref[0, j, r], ref[1, j, r], ref[2, j, r] = now[0], now[1], now[2]


@numba.njit(cache=True)
def _sample(s, t, P, truth, j, r, d):
    """The true ``[y, v, a]`` of state ``s`` at ``t`` into ``truth[:, j, r]`` (``d``: work)."""
    derivative(s, 0.0, t, P, d)  # the acceleration does not depend on u directly
    truth[0, j, r] = s[0]
    truth[1, j, r] = s[1]
    truth[2, j, r] = d[1]


@numba.njit(cache=True)
def control_period(s, u, t, dt, substeps, P, tau, lo, hi, r, truth, w):
    """Integrate state ``s`` over one control period from ``t`` (s): ``substeps`` RK4
    steps of ``dt`` with the command ``u`` (V) held. Samples ``j = lo .. hi - 1`` of rig
    ``r``, at ``t + tau[j, r]`` (sorted, in ``[0, substeps dt)``), get the true ``[y, v,
    a]`` in ``truth[:, j, r]``: the state at the sub-step boundary ``t + i dt`` before
    the instant advanced to it by one RK4 step of ``tau - i dt`` (the same scheme as the
    plant's, so the error is RK4's, O(dt^5) per step). ``w``: work arrays (7, 5)."""
    k1, k2, k3, k4, tmp, c, d = w[0], w[1], w[2], w[3], w[4], w[5], w[6]
    j = lo
    for i in range(substeps):
        t0 = t + i * dt
        while j < hi and (i == substeps - 1 or tau[j, r] < (i + 1) * dt):
            rest = tau[j, r] - i * dt
            c[:] = s
            if rest > 0.0:
                rk4_step(c, u, t0, rest, P, k1, k2, k3, k4, tmp)
            _sample(c, t0 + rest, P, truth, j, r, d)
            j += 1
        rk4_step(s, u, t0, dt, P, k1, k2, k3, k4, tmp)


@numba.njit(cache=True)
def simulate(
    state, ctrl, first, steps, hc, substeps, P, G, amp, omega, at, tau, times, count, truth, ref, u
):
    """Advance every rig over control steps ``first .. first + steps - 1`` (step ``c``
    at ``t = c hc``), sampling it on the way.

    ``state`` (R, 5) and the controller's ``ctrl`` (R, 2) are updated in place. The
    controller sees the true states at each control instant; its output is held over
    the control period (zero-order hold), integrated by ``substeps`` RK4 steps. Sample
    ``j < count[r]`` of rig ``r`` is taken ``tau[j, r]`` s after control step ``first +
    at[j, r]`` (sorted; (m, R) arrays): its true ``[y, v, a]`` go to ``truth[:, j, r]``,
    the reference at ``times[j, r]`` (s) to ``ref[:, j, r]`` (3, m, R), the command held
    then to ``u[j, r]``. A sample at ``tau = 0`` is the state at the control instant (a
    stream on the control clock: every ``k``-th control step, ``tau = 0``).
    """
    R = state.shape[0]
    dt = hc / substeps
    d = np.empty(5)
    w = np.empty((7, 5))
    now = np.empty(3)
    for r in range(R):
        s = state[r]
        j = 0
        for c in range(steps):
            t = (first + c) * hc
            reference(t, amp[r], omega[r], now)
            derivative(s, 0.0, t, P, d)  # the acceleration does not depend on u directly
            ur = twisting(s[0] - now[0], s[1] - now[1], d[1] - now[2], ctrl[r], hc, G)
            lo = j
            while j < count[r] and at[j, r] == c:
                u[j, r] = ur
                reference(times[j, r], amp[r], omega[r], now)
                ref[0, j, r], ref[1, j, r], ref[2, j, r] = now[0], now[1], now[2]
                j += 1
            while lo < j and tau[lo, r] == 0.0:  # on the control instant: the state itself
                truth[0, lo, r], truth[1, lo, r], truth[2, lo, r] = s[0], s[1], d[1]
                lo += 1
            control_period(s, ur, t, dt, substeps, P, tau, lo, j, r, truth, w)


@numba.njit(cache=True)
def observe(state, t, P, amp, omega, truth, ref):
    """The true ``[y, v, a]`` of every rig at time ``t`` into ``truth`` (3, R), and the
    reference ``A sin(w t)`` with its derivatives into ``ref`` (3, R): what
    :func:`simulate` computes at a control instant, for a loop closed outside."""
    d = np.empty(5)
    for r in range(state.shape[0]):
        reference(t, amp[r], omega[r], ref[:, r])
        derivative(state[r], 0.0, t, P, d)
        truth[0, r] = state[r, 0]
        truth[1, r] = state[r, 1]
        truth[2, r] = d[1]


@numba.njit(cache=True)
def act(state, ctrl, t, hc, substeps, P, G, e, de, dde, u, sigma, tau, lo, hi, truth):
    """One control period from ``t`` for every rig, the controller fed from outside:
    tracking error ``e`` (m) and its derivatives ``de`` (m/s), ``dde`` (m/s^2) as the
    loop measured and estimated them. Writes the command ``u`` (V, held over the
    period) and the sliding variable ``sigma = de + lam e`` (m/s). A rig whose
    feedback is not finite (its differentiator has no estimate yet) gets ``u = 0``
    (valve centred) and its gain is left as it is. Samples ``lo[r] .. hi[r] - 1`` of
    rig ``r``, ``tau`` s into the period, get their true ``[y, v, a]`` in ``truth``
    (:func:`control_period`)."""
    dt = hc / substeps
    w = np.empty((7, 5))
    for r in range(state.shape[0]):
        if math.isfinite(e[r]) and math.isfinite(de[r]) and math.isfinite(dde[r]):
            ur = twisting(e[r], de[r], dde[r], ctrl[r], hc, G)
        else:
            ur = 0.0
        u[r] = ur
        sigma[r] = de[r] + G[C_LAM] * e[r]
        control_period(state[r], ur, t, dt, substeps, P, tau, lo[r], hi[r], r, truth, w)
