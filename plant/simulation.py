"""The simulated rig: physics, controller and state, advanced a block of samples at a time."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from . import dynamics
from .params import CONTROL_H, ControllerParams, RigParams

MAX_SUBSTEP = 1e-4  # s: RK4 sub-step ceiling (the 0.1 ms)
LOST = 2.0  # a loop whose tracking error exceeds LOST x the amplitude has lost the reference


def control_steps(h: float, control_h: float) -> int:
    """``k = h / control_h``, the control steps per sampling period; ValueError unless
    ``h`` is an integer multiple of ``control_h`` (to 1e-9 relative)."""
    if not (isinstance(control_h, int | float) and math.isfinite(control_h) and control_h > 0):
        raise ValueError(f"control_h must be a finite number > 0 s, got {control_h!r}")
    k = round(h / control_h)
    if k < 1 or abs(k * control_h - h) > 1e-9 * h:
        raise ValueError(
            f"the sampling period h = {h:g} s must be an integer multiple of the control "
            f"period control_h = {control_h:g} s (or use control_h = h: --control-h same)"
        )
    return k


def rest_pressure(p: RigParams) -> float:
    """Chamber pressure (Pa) where the null-spool leaks in and out balance (bisection)."""
    P = dynamics.pack_rig(p)
    lo, hi = p.p_exhaust, p.p_supply
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if dynamics.chamber_flow(mid, 0.0, P) > 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class Truth:
    """Per-sample true position (m), velocity (m/s), acceleration (m/s^2), shape (n, R)."""

    y: np.ndarray
    v: np.ndarray
    a: np.ndarray


@dataclass(frozen=True)
class Loop:
    """What the position loop did at each sampling instant, each ``(n, R)``: the valve
    command ``u`` (V), the sliding variable ``sigma = de + lam e`` (m/s) and the
    tracking error ``e`` (m) as the controller saw them (NaN while its differentiator
    had no estimate yet)."""

    u: np.ndarray
    sigma: np.ndarray
    e: np.ndarray


@dataclass(frozen=True)
class Instants:
    """Where a block's samples fall, ``(m, R)`` arrays (rig ``r``'s first ``count[r]``
    rows): control step ``step`` (from the block's first), ``tau`` s after it
    (``[0, control_h)``), the reference evaluated at ``times`` (s)."""

    step: np.ndarray
    tau: np.ndarray
    times: np.ndarray
    count: np.ndarray

    def held(self, per_step: np.ndarray) -> np.ndarray:
        """``per_step`` (one row per control step, ``(steps, R)``) at each sample: the
        value of its control step (NaN below a rig's count)."""
        out = np.take_along_axis(per_step, self.step, axis=0)
        out[np.arange(len(self.step))[:, None] >= self.count[None, :]] = np.nan
        return out


@dataclass
class PlantSimulation:
    """``rigs`` independent copies of the bench tracking ``A sin(2 pi f t)``.

    The plant and its controller run at ``control_h`` (s; ``None``: ``h``, the coupled
    experiment), the stream is sampled every ``h = k control_h``. Each call to
    :meth:`advance` integrates the next ``n`` sampling periods (``n k`` control periods,
    RK4 sub-steps of at most 0.1 ms) and returns the truth and the reference at the
    sampling instants: ``sample_index * h``, or instants of the caller's (a free-running
    DAQ's) inside the block, :meth:`window`.
    """

    h: float = 1e-3
    f: float = 0.5
    A: float = 0.04
    rigs: int = 1
    rig: RigParams = field(default_factory=RigParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    control_h: float | None = CONTROL_H  # s; None: h (the coupled experiment)

    def __post_init__(self) -> None:
        for name in ("h", "f", "A"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if self.h > 0.1:
            raise ValueError(f"h must be <= 0.1 s for a position loop, got {self.h}")
        if not 0 < self.A < self.rig.stroke / 2:
            raise ValueError(f"A must be in (0, {self.rig.stroke / 2}) m, got {self.A}")
        if not (isinstance(self.rigs, int) and 1 <= self.rigs <= 10_000):
            raise ValueError(f"rigs must be an integer in [1, 10000], got {self.rigs!r}")
        self.rig.validate()
        self.controller.validate()
        self._P = dynamics.pack_rig(self.rig)
        self._G = dynamics.pack_controller(self.controller)
        if self.control_h is None:
            self.control_h = self.h
        self.k = control_steps(self.h, self.control_h)
        self.substeps = max(1, math.ceil(self.control_h / MAX_SUBSTEP - 1e-9))
        self._amp = np.full(self.rigs, float(self.A))
        self._omega = np.full(self.rigs, 2 * math.pi * self.f)
        self.reset()

    def reset(self) -> None:
        """Carriage at rest at mid-stroke, chambers at the leak-balance pressure."""
        p0 = rest_pressure(self.rig)
        self.state = np.tile(np.array([0.0, 0.0, p0, p0, 0.0]), (self.rigs, 1))
        self.ctrl = np.tile(np.array([self.controller.K0, 0.0]), (self.rigs, 1))  # [K, sigma_f]
        self.index = 0
        self.unstable: list[str | None] = [None] * self.rigs  # why a loop failed, per rig
        self.last_truth = np.zeros((3, self.rigs))  # y, v, a at the last control instant

    @property
    def gain(self) -> np.ndarray:
        """The controller's gain ``K`` now (V), per rig."""
        return self.ctrl[:, 0]

    @property
    def substep(self) -> float:
        """The RK4 step actually used (s)."""
        return self.control_h / self.substeps

    def window(self, n: int) -> tuple[float, float]:
        """The time span ``[start, end)`` (s) of the next ``n`` sampling periods: the
        instants :meth:`advance` can sample (control instants ``c control_h``)."""
        first = self.index * self.k
        return first * self.control_h, (first + n * self.k) * self.control_h

    def instants(self, n: int, at: Sequence[np.ndarray] | None = None) -> Instants:
        """Where the next ``n`` sampling periods' samples fall: at each sampling instant
        (``at`` None: every ``k``-th control instant), or at ``at[r]`` (s, sorted, inside
        :meth:`window`) for rig ``r``; ValueError for an instant outside the window."""
        R, k, hc, first = self.rigs, self.k, self.control_h, self.index * self.k
        if at is None:
            step = np.repeat((np.arange(n) * k)[:, None], R, axis=1)
            return Instants(step, np.zeros((n, R)), (first + step) * hc, np.full(R, n))
        if len(at) != R:
            raise ValueError(f"at: one array of instants per rig ({R}), got {len(at)}")
        count = np.array([len(a) for a in at], dtype=np.int64)
        m = int(count.max(initial=0))
        step = np.zeros((m, R), dtype=np.int64)
        tau, times = np.zeros((m, R)), np.zeros((m, R))
        lo, hi = self.window(n)
        for r, a in enumerate(at):
            a = np.asarray(a, dtype=np.float64)
            if len(a) and not (a[0] >= lo and a[-1] < hi and (np.diff(a) > 0).all()):
                raise ValueError(
                    f"rig {r}: sample instants must increase inside [{lo!r}, {hi!r}) s"
                )
            c = np.floor(a / hc).astype(np.int64)  # the control step before each instant,
            c -= c * hc > a  # with the products the integration uses (c hc)
            c += (c + 1) * hc <= a
            step[: len(a), r], tau[: len(a), r], times[: len(a), r] = c - first, a - c * hc, a
        return Instants(step, tau, times, count)

    def advance(
        self, n: int, at: Sequence[np.ndarray] | None = None
    ) -> tuple[Truth, Truth, np.ndarray]:
        """Simulate ``n`` sampling periods; returns ``(truth, reference, u)`` at the
        sampling instants, each ``(n, rigs)``, or at ``at`` (:meth:`instants`), each
        ``(m, rigs)``: rig ``r``'s in its first ``len(at[r])`` rows, NaN below. ``u`` is
        the command held at each instant."""
        where = self.instants(n, at)
        m = where.step.shape[0]
        truth = np.full((3, m, self.rigs), np.nan)
        ref = np.full((3, m, self.rigs), np.nan)
        u = np.full((m, self.rigs), np.nan)
        dynamics.simulate(
            self.state,
            self.ctrl,
            self.index * self.k,
            n * self.k,
            self.control_h,
            self.substeps,
            self._P,
            self._G,
            self._amp,
            self._omega,
            where.step,
            where.tau,
            where.times,
            where.count,
            truth,
            ref,
            u,
        )
        self.index += n
        return Truth(*truth), Truth(*ref), u

    def loop_of(self, truth: Truth, ref: Truth, u: np.ndarray) -> Loop:
        """The loop of a true-state run (:meth:`advance`): the controller saw the truth."""
        e = truth.y - ref.y
        return Loop(u, (truth.v - ref.v) + self.controller.lam * e, e)

    def advance_closed(
        self,
        n: int,
        measure: Callable[[np.ndarray], np.ndarray],
        feedback,
        trace: dict | None = None,
        at: Sequence[np.ndarray] | None = None,
    ) -> tuple[Truth, Truth, np.ndarray | None, Loop]:
        """Simulate ``n`` samples with the loop closed as on a real bench.

        At each control instant (every ``control_h`` s) the position is measured,
        ``y_m = measure(y)`` (``(R,) -> (R,)``, the sensor), the differentiator
        ``feedback`` (anything with the estimators' ``update(y (1, R)) -> estimate``,
        one channel per rig) estimates velocity and acceleration from those samples,
        and the controller acts on ``e = y_m - y_ref``, ``de = v_hat - v_ref``, ``dde =
        a_hat - a_ref``. Returns ``(truth, reference, y, loop)`` at the sampling instants,
        ``y`` being the measured samples (the stream); or at ``at`` (instants of a DAQ of
        its own, :meth:`advance`), ``y`` then None (the DAQ measures), the loop's ``u``,
        ``sigma`` and ``e`` those of the control instant before each sample (held).
        ``trace`` (a dict) receives the control-rate ``y``, ``v``, ``a`` the loop used,
        ``(n k, R)`` each. A loop that hits an end stop or loses the reference (``|y -
        y_ref| > LOST A``) is marked in :attr:`unstable` with the condition and time;
        the run goes on.
        """
        R, k, hc = self.rigs, self.k, self.control_h
        where = self.instants(n, at)
        m = where.step.shape[0]
        truth = np.full((3, m, R), np.nan)
        ref = np.full((3, m, R), np.nan)
        y_out = np.empty((n, R)) if at is None else None
        held = np.empty((3, n * k, R))  # u, sigma, e of each control step
        # the samples of control step g: lo[g, r] .. hi[g, r] - 1 (on the sampling
        # instants none: there the state at the control instant is the sample)
        lo = np.zeros((n * k, R), dtype=np.int64)
        hi = np.zeros((n * k, R), dtype=np.int64)
        if at is not None:
            steps = np.arange(n * k)
            for r in range(R):
                col = where.step[: where.count[r], r]
                lo[:, r] = np.searchsorted(col, steps, side="left")
                hi[:, r] = np.searchsorted(col, steps, side="right")
        now, ref_now = self.last_truth, np.empty((3, R))
        steps = []
        for j in range(n):
            for c in range(k):
                g = j * k + c
                t = ((self.index + j) * k + c) * hc
                dynamics.observe(self.state, t, self._P, self._amp, self._omega, now, ref_now)
                y_m = measure(now[0])
                est = feedback.update(y_m[None, :])
                v_hat, a_hat = est.velocity[0], est.acceleration[0]
                held[2, g] = y_m - ref_now[0]
                dynamics.act(
                    self.state,
                    self.ctrl,
                    t,
                    hc,
                    self.substeps,
                    self._P,
                    self._G,
                    held[2, g],
                    v_hat - ref_now[1],
                    a_hat - ref_now[2],
                    held[0, g],
                    held[1, g],
                    where.tau,
                    lo[g],
                    hi[g],
                    truth,
                )
                if at is None and c == 0:
                    truth[:, j], ref[:, j], y_out[j] = now, ref_now, y_m
                if trace is not None:
                    steps.append((y_m, v_hat.copy(), a_hat.copy()))
        if at is None:
            times = ((self.index + np.arange(n)) * self.h)[:, None] * np.ones(R)
        else:
            times = where.times
            dynamics.references(where.times, where.count, self._amp, self._omega, ref)
        self._check_stable(truth[0], ref[0], times, where.count)
        if trace is not None:
            for name, col in zip("yva", zip(*steps, strict=True), strict=True):
                trace.setdefault(name, []).append(np.array(col))
        self.index += n
        loop = Loop(*(where.held(q) for q in held))
        return Truth(*truth), Truth(*ref), y_out, loop

    def _check_stable(
        self, y: np.ndarray, y_ref: np.ndarray, times: np.ndarray, count: np.ndarray
    ) -> None:
        """Mark the rigs whose loop failed in the block just simulated (``y``, ``y_ref``:
        the true and reference positions at the samples, taken at ``times`` (s), ``(m,
        R)``, rig ``r``'s first ``count[r]``), at the first sample that shows it: an end
        stop reached, the reference lost (tracking error larger than ``LOST`` times the
        amplitude), a state that is no longer finite. The first condition is kept. (A
        carriage that stands still, e.g. while the loop's differentiator fills its
        window, is at most ``A`` off the reference: only a loop that drives it away gets
        past ``LOST A``.)"""
        half = self.rig.stroke / 2
        taken = np.arange(y.shape[0])[:, None] < count[None, :]
        failed = taken & (
            ~np.isfinite(y) | (np.abs(y) >= half) | (np.abs(y - y_ref) > LOST * self._amp)
        )  # (m, R)
        for r in np.flatnonzero(failed.any(axis=0)):
            if self.unstable[r] is not None:
                continue
            j = int(np.argmax(failed[:, r]))
            t, yj = float(times[j, r]), float(y[j, r])
            if not np.isfinite(yj):
                why = "the state is no longer finite"
            elif abs(yj) >= half:
                why = f"end stop hit (y = {yj * 1e3:+.1f} mm, stroke +-{half * 1e3:.0f} mm)"
            else:
                why = (
                    f"reference lost (|y - y_ref| = {abs(yj - y_ref[j, r]) * 1e3:.1f} mm > "
                    f"{LOST:g} A = {LOST * self._amp[r] * 1e3:.0f} mm)"
                )
            self.unstable[r] = f"unstable at t = {t:.3f} s: {why}"
