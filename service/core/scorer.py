"""The scorer of one rig: every method's errors against every reference, and their
rolling and steady-state moments.

References, sample by sample: ``analytic`` (the reference trajectory's own derivatives)
and ``truth`` (the simulated plant's), when the stream carries them; and ``smoothed``
(:mod:`.smoothed`: the position's own zero-phase fit, ``D`` samples late), so a real
bench with no velocity sensor is scored too. A delayed method (a smoother, ``k``
samples late) is scored against the references of the sample its estimate is of.
Metrics channels are ``(method, quantity, reference)`` in row-major order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

import estimators
from estimators.history import History
from plant.wire import PositionBatch

from .config import ServiceConfig
from .metrics import LoopMetrics, RollingMoments, SteadyMoments, rolling_push, steady_merge
from .smoothed import DelayLine, SmoothedReference, delayed_rows

QUANTITIES = estimators.QUANTITIES
REFERENCES = ("analytic", "truth")  # what an error is taken against, sample by sample
SMOOTHED = "smoothed"  # ... and, a fit's delay later, the position's own smoothed derivatives
ALL_REFERENCES = (*REFERENCES, SMOOTHED)

Figures = tuple[np.ndarray, np.ndarray, np.ndarray]  # (mse, std, n) per channel


@dataclass(frozen=True)
class Moments:
    """The metrics' figures at one instant, computed once and read by the metrics message
    and the recording's table alike."""

    rolling: Figures | None  # per (method, quantity, reference); None before a stream
    steady: Figures
    rolling_s: Figures | None  # per (method, quantity) against the smoothed reference
    steady_s: Figures


@numba.njit(cache=True)
def _score_block(
    d, ref, t, fit, start, late, late_t, main, pos, steady, smooth, pos_s, steady_s
):  # pragma: no cover - compiled
    """One block's scoring when no method is late, in one call: the errors
    ``e[i, j, q, r] = d[2 j + q, i] - ref[2 r + q, i]`` (``d``: each method's velocity
    and acceleration rows, ``ref``: analytic v, a, truth v, a) into the rolling window
    ``main`` (ring, shift, s1, s2, count at ``pos``) and the steady sums (n, mean, M2 from
    ``start`` s); the estimates ``D`` samples back (the delay line ``late``, their times
    ``late_t``) against the smoothed fit ``fit`` into ``smooth`` and ``steady_s``. Returns
    the errors and the two rings' new positions."""
    n, m = d.shape[1], d.shape[0] // 2
    err = np.empty((n, m * 4))
    rows = np.empty((n, m * 2))
    for i in range(n):
        for j in range(m):
            for q in range(2):
                x = d[j * 2 + q, i]
                rows[i, j * 2 + q] = x
                for r in range(2):
                    err[i, j * 4 + q * 2 + r] = x - ref[r * 2 + q, i]
    ring, shift, s1, s2, count = main
    pos = rolling_push(ring, pos, shift, s1, s2, count, err)
    if not t[n - 1] < start:
        steady_merge(t, err, start, steady[0], steady[1], steady[2])
    back = delayed_rows(late, rows)
    e_s = np.empty((n, m * 2))
    for i in range(n):
        for k in range(m * 2):
            e_s[i, k] = back[i, k] - fit[k % 2, i]
    ring, shift, s1, s2, count = smooth
    pos_s = rolling_push(ring, pos_s, shift, s1, s2, count, e_s)
    t_back = delayed_rows(late_t, t.reshape(n, 1))[:, 0]
    if not t_back[n - 1] < start:
        steady_merge(t_back, e_s, start, steady_s[0], steady_s[1], steady_s[2])
    return err, pos, pos_s


class LoopScore:
    """A rig's position loop, from what it publishes: its figures (:class:`LoopMetrics`,
    made at the stream's ``h`` when the loop first comes), what its controller runs on
    and why it failed, as the rig says."""

    def __init__(self, window: float, steady_start: float) -> None:
        self.window = window  # s
        self.steady_start = steady_start  # s
        self.metrics: LoopMetrics | None = None
        self.feedback: str | None = None
        self.unstable: str | None = None

    def update(self, b: PositionBatch) -> None:
        if self.metrics is None:
            self.metrics = LoopMetrics(b.h, max(1, round(self.window / b.h)), self.steady_start)
        self.metrics.update(b.t, b.loop.u, b.loop.e)
        self.feedback = b.loop.feedback
        self.unstable = b.loop.unstable

    def reset(self) -> None:
        """A gap: its filter and last command break (the steady sums go on)."""
        if self.metrics is not None:
            self.metrics.reset()

    def forget(self) -> None:
        """A new run: nothing of the old loop."""
        self.metrics = self.feedback = self.unstable = None

    def status(self) -> dict | None:
        """The loop as the status and the metrics message give it (None: no loop)."""
        if self.metrics is None:
            return None
        return {"feedback": self.feedback, "unstable": self.unstable, **self.metrics.figures()}


class Scorer:
    """Errors and metrics of one rig's methods (``names``, in the bank's order)."""

    def __init__(self, config: ServiceConfig, names: list[str]) -> None:
        self.window = config.metrics_window  # s
        self.steady_start = config.steady_start  # s
        self.smoothed_window = config.smoothed_window  # s
        self._set_names(names)
        self.h: float | None = None
        self.rolling: RollingMoments | None = None
        self.steady = SteadyMoments(self.steady_start, self._channels)
        self.smoother: SmoothedReference | None = None
        self.delayed: DelayLine | None = None  # the estimates, D samples back
        self.rolling_s: RollingMoments | None = None
        self.steady_s = SteadyMoments(self.steady_start, self._s_channels)
        self.delays: tuple[int, ...] = ()  # per method, samples late (none late: ())
        self._past_refs: History | None = None  # analytic v a, truth v a (delayed methods)
        self._past_fits: History | None = None  # the smoothed fit's v a (delayed methods)
        self.loop = LoopScore(self.window, self.steady_start)

    def _set_names(self, names: list[str]) -> None:
        self.names = list(names)
        self.channel_keys = [(n, q, r) for n in self.names for q in QUANTITIES for r in REFERENCES]
        self._channels = len(self.channel_keys)
        self._s_channels = 2 * len(self.names)

    # -- lifecycle -----------------------------------------------------------
    def start(self, h: float, delays: tuple[int, ...]) -> None:
        """A stream at sampling period ``h`` (s): windows, fit and delay lines afresh."""
        self.h = h
        window = max(1, round(self.window / h))
        self.rolling = RollingMoments(window, self._channels)
        self._start_smoothed()
        self.set_delays(delays, fresh=True)
        self.rolling_s = RollingMoments(window, self._s_channels)
        self.loop.metrics = None  # made again at this h when the loop comes

    def _start_smoothed(self) -> None:
        """The smoothed reference and the methods' delay line afresh (nothing before)."""
        self.smoother = SmoothedReference(self.h, self.smoothed_window)
        self.delayed = DelayLine(self.smoother.delay, self._s_channels)
        self._fit_times = DelayLine(self.smoother.delay, 1)  # s, of the samples fitted

    def set_delays(self, delays: tuple[int, ...], fresh: bool = False) -> None:
        """The methods' delays (samples): if any is late, the references' and the fit's
        recent past to score it against (afresh when the longest delay changed, or when
        ``fresh``: a delayed method's first samples after that go unscored)."""
        longest = max(delays, default=0)
        self.delays = delays if longest else ()
        if fresh or not longest:
            self._past_refs = self._past_fits = None
        if not longest:
            return
        if self._past_refs is None or self._past_refs.length != longest:
            self._past_refs = History(longest, 4)
            self._past_fits = History(max(1, longest - self.smoother.delay), 2)

    def restart_steady(self) -> None:
        """A new sampling period: the steady-state sums start again."""
        self.steady = SteadyMoments(self.steady_start, self._channels)
        self.steady_s = SteadyMoments(self.steady_start, self._s_channels)

    def reset(self) -> None:
        """A gap: the rolling windows, the fit (it must not reach over the gap), the
        delay lines and the loop's filter start afresh; the steady sums go on."""
        if self.rolling is not None:
            self.rolling.reset()
        if self.rolling_s is not None:
            self.rolling_s.reset()
            self._start_smoothed()
            if self.delays:
                self.set_delays(self.delays, fresh=True)
        self.loop.reset()

    def forget(self) -> None:
        """A new run: its steady state, delays and loop start from nothing."""
        self.delays = ()  # (set again when the new run's h is known)
        self._past_refs = self._past_fits = None
        self.restart_steady()
        self.loop.forget()

    def set_methods(self, keep: list[int], names: list[str]) -> None:
        """Channels of the methods kept (``keep``: old indices, in order) go on; those of
        the new methods (last in ``names``) start empty."""
        added = len(names) - len(keep)
        per = len(QUANTITIES) * len(REFERENCES)
        main = np.array([i * per + k for i in keep for k in range(per)], dtype=int)
        two = np.array([i * 2 + k for i in keep for k in range(2)], dtype=int)
        if self.rolling is not None:
            self.rolling.reshape_channels(main, per * added)
        self.steady.reshape_channels(main, per * added)
        if self.rolling_s is not None:
            self.rolling_s.reshape_channels(two, 2 * added)
        self.steady_s.reshape_channels(two, 2 * added)
        if self.delayed is not None:
            self.delayed.reshape_channels(two, 2 * added)
        self._set_names(names)

    # -- scoring ---------------------------------------------------------------
    def score(self, b: PositionBatch, est: dict, primary: str | None) -> np.ndarray | None:
        """Errors ``e[i, method, quantity, reference] = estimate - reference`` for every
        channel at once (NaN where a method or reference is missing), into the rolling
        and steady moments; the smoothed reference's pairs; the loop's figures. Returns
        the errors against ``primary`` (None: no reference in the stream)."""
        n, m = len(b), len(self.names)
        ests = [est.get(name) for name in self.names]
        sigs = (b.analytic, b.truth)
        missing = None in ests or None in sigs  # (neither kind equals None: no array compared)
        nan = np.full(n, np.nan) if missing else None  # (a missing method's or reference's row)
        rows = []  # estimates: velocity, acceleration per method, one row each (2 m, n)
        for e in ests:
            rows += (nan, nan) if e is None else (e.velocity, e.acceleration)
        d2 = np.array(rows) if rows else np.empty((0, n))
        refs = []  # references: analytic v, a, truth v, a, one row each (4, n)
        for sig in sigs:
            refs += (nan, nan) if sig is None else (sig.v, sig.a)
        ref2 = np.array(refs)
        if not self.delays and self._one_call(n):
            err = self._score_in_one_call(b, d2, ref2).reshape(n, m, 2, 2)
        else:
            d = d2.reshape(m, 2, n).transpose(2, 0, 1)[..., None]  # (n, m, 2, 1)
            ref = ref2.reshape(2, 2, n).transpose(2, 1, 0)[:, None]  # (n, 1, quantity, ref)
            if self.delays:  # a late method against the references of the sample it is of
                past = self._past_refs.extend(np.ascontiguousarray(ref.reshape(n, 4)))
                ref = np.stack([past[len(past) - n - k : len(past) - k] for k in self.delays], 1)
                ref = ref.reshape(n, m, 2, 2)
            err = d - ref  # (n, m, 2, 2), by broadcasting
            flat = err.reshape(n, -1)
            self.rolling.update(flat)
            self.steady.update(b.t, flat)
            self._score_smoothed(b, np.ascontiguousarray(d.reshape(n, m, 2)))
        if b.loop is not None:
            self.loop.update(b)
        return None if primary is None else err[:, :, :, REFERENCES.index(primary)]

    def _one_call(self, n: int) -> bool:
        """Whether a block of ``n`` rows is scored by :func:`_score_block` (both rolling
        windows longer than it; made room for)."""
        return self.rolling.make_room(n) & self.rolling_s.make_room(n)

    def _score_in_one_call(self, b: PositionBatch, d: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """:meth:`score`'s errors and moments, and the smoothed reference's, when no method
        is late (``d``: each method's velocity and acceleration rows; ``ref``: analytic v,
        a, truth v, a): what the two-step path gives, in one compiled call."""
        n = len(b)
        fit = self.smoother.fit(b.y, b.t)
        r, rs = self.rolling, self.rolling_s
        t = np.ascontiguousarray(b.t, dtype=np.float64)
        err, r.pos, rs.pos = _score_block(
            d,
            ref,
            t,
            fit,
            float(self.steady.start),
            self.delayed.tail,
            self._fit_times.tail,
            (r.ring, r.shift, r.s1, r.s2, r.count),
            r.pos,
            (self.steady.n, self.steady.mean, self.steady.m2),
            (rs.ring, rs.shift, rs.s1, rs.s2, rs.count),
            rs.pos,
            (self.steady_s.n, self.steady_s.mean, self.steady_s.m2),
        )
        r.pushed(n)
        rs.pushed(n)
        return err

    def _score_smoothed(self, b: PositionBatch, d: np.ndarray) -> None:
        """The smoothed reference of the samples ``D`` before these, against the
        estimates of those samples (the delay line's output): the same pairs as offline."""
        n, m, _ = d.shape
        v_s, a_s = self.smoother.update(b.y, b.t)
        fit = np.stack((v_s, a_s), axis=1)
        if self.delays:
            late, fit = self._late_pairs(d, fit)
        else:
            late = self.delayed.push(d.reshape(n, m * 2)).reshape(n, m, 2)
            fit = fit[:, None, :]
        e_s = (late - fit).reshape(n, m * 2)
        self.rolling_s.update(e_s)
        self.steady_s.update(self._fit_times.push(b.t[:, None])[:, 0], e_s)

    def _late_pairs(self, d: np.ndarray, fit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(estimates, fits)``, each ``(n, methods, 2)``, of the same samples: a method
        ``k`` samples late against the fit ``D`` late (the fit's ``D``): its estimate made
        ``D - k`` samples ago if ``k <= D``, else today's against the fit made ``k - D``
        ago."""
        n, m, _ = d.shape
        D = self.smoother.delay
        ext = self.delayed.push_ext(d.reshape(n, m * 2)).reshape(-1, m, 2)  # D + n rows
        # (the fits made before: only a method later than the fit meets one)
        fits = self._past_fits.extend(fit) if max(self.delays) > D else fit
        est = np.empty((n, m, 2))
        out = np.empty((n, m, 2))
        for i, k in enumerate(self.delays):
            if k <= D:
                est[:, i] = ext[k : k + n, i]
                out[:, i] = fit
            else:
                est[:, i] = d[:, i]
                back = k - D
                out[:, i] = fits[len(fits) - n - back : len(fits) - back]
        return est, out

    # -- reading the metrics --------------------------------------------------
    def moments(self) -> Moments:
        """Every window's and sum's ``(mse, std, n)`` now."""
        return Moments(
            self.rolling.mse_std() if self.rolling is not None else None,
            self.steady.mse_std(),
            self.rolling_s.mse_std() if self.rolling_s is not None else None,
            self.steady_s.mse_std(),
        )

    def metrics(self, moments: Moments) -> dict:
        """Rolling and steady-state MSE/STD per method, quantity and reference (the
        smoothed one a fit's delay late)."""

        def lists(figs: Figures | None) -> list | None:  # (one conversion an array)
            return None if figs is None else [a.tolist() for a in figs]

        rolling, (sm, ss, sn) = lists(moments.rolling), lists(moments.steady)
        rolling_s, (tm, ts, tn) = lists(moments.rolling_s), lists(moments.steady_s)
        out: dict = {name: {q: {} for q in QUANTITIES} for name in self.names}
        for k, (name, q, r) in enumerate(self.channel_keys):
            entry = {"steady": {"mse": sm[k], "std": ss[k], "n": int(sn[k])}}
            if rolling is not None:
                rm, rs, rn = rolling
                entry["rolling"] = {"mse": rm[k], "std": rs[k], "n": int(rn[k])}
            out[name][q][r] = entry
        for i, name in enumerate(self.names):
            for qi, q in enumerate(QUANTITIES):
                k = 2 * i + qi
                entry = {"steady": {"mse": tm[k], "std": ts[k], "n": int(tn[k])}}
                if rolling_s is not None:
                    rm, rs, rn = rolling_s
                    entry["rolling"] = {"mse": rm[k], "std": rs[k], "n": int(rn[k])}
                out[name][q][SMOOTHED] = entry
        return out

    def rolling_table(self, primary: str, moments: Moments | None = None) -> np.ndarray:
        """Rolling ``[MSE, STD]`` against ``primary`` (a reference of
        :data:`ALL_REFERENCES`), shape ``(methods, 2 quantities, 2)``."""
        m = len(self.names)
        shape = (m, 2, 2)
        if primary == SMOOTHED:
            if self.rolling_s is None:
                return np.full(shape, np.nan)
            fig = moments.rolling_s if moments is not None else self.rolling_s.mse_std()
            mse, std, _ = fig
            return np.stack((mse.reshape(m, 2), std.reshape(m, 2)), axis=-1)
        if self.rolling is None:
            return np.full(shape, np.nan)
        mse, std, _ = moments.rolling if moments is not None else self.rolling.mse_std()
        r = REFERENCES.index(primary)
        return np.stack((mse.reshape(shape)[:, :, r], std.reshape(shape)[:, :, r]), axis=-1)

    def smoothed_delay(self) -> float | None:
        """How late (s) the smoothed reference scores a sample (None before a stream)."""
        return None if self.smoother is None else self.smoother.delay * self.smoother.h
