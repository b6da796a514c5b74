"""The per-rig processing step: stream checks -> estimators -> errors -> metrics.

One step serves the live service, the study's recording and the benches. Pure logic
(no Zenoh, no Rerun), so it gives the same numbers live, in a replay and offline: time
is the samples' own ``seq * h``. Consecutive batches of a rig that need no reset between
them are estimated as one segment (the estimators are chunk-invariant), so a service
that fell behind pays the per-call overhead once per segment, not once per message.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

import estimators
from estimators.history import History
from plant.wire import PositionBatch

from .config import MethodConfig, ServiceConfig
from .metrics import LoopMetrics, RollingMoments, SteadyMoments
from .segment import BatchResult, concat
from .smoothed import DelayLine, SmoothedReference

# Stream rules a single bad message cannot subvert (live only: they need arrival times)
SEQ_JUMP_SPEED = 100.0  # a stream may run ahead of the wall clock by this factor ...
SEQ_JUMP_SLACK = 1.0  # ... plus this many s of sample time; further is a "seq_jump"
RIVAL_WINDOW = 1.0  # wall s a rival stream must keep arriving, contiguous, to take over ...
MAIN_SILENT = 0.5  # ... while the current stream has been silent this long (wall s)

QUANTITIES = estimators.QUANTITIES
REFERENCES = ("analytic", "truth")  # what an error is taken against, sample by sample
SMOOTHED = "smoothed"  # ... and, a fit's delay later, the position's own smoothed derivatives
ALL_REFERENCES = (*REFERENCES, SMOOTHED)


@dataclass
class Rejection:
    kind: str
    message: str
    index: int = 0  # which of the batches given to ``accept_many``


def _same_signals(a: PositionBatch, b: PositionBatch) -> bool:
    return (
        (a.analytic is None) == (b.analytic is None)
        and (a.truth is None) == (b.truth is None)
        and (a.loop is None) == (b.loop is None)
    )


@dataclass
class _Rival:
    """A stream the rules refused (it went back, or jumped implausibly far) that keeps
    arriving contiguously: if the current one has stopped, it is the rig's new run."""

    next_seq: int
    h: float
    since: float  # wall s of its first message


@dataclass
class RigPipeline:
    """The state the service keeps for one rig."""

    rig: str
    config: ServiceConfig
    state: str = "online"
    h: float | None = None
    next_seq: int | None = None
    samples: int = 0
    messages: int = 0
    rejected: Counter = field(default_factory=Counter)
    bank: dict[str, estimators.Estimator] = field(default_factory=dict)
    unavailable: dict[str, str] = field(default_factory=dict)  # name -> why
    info: dict | None = None  # what the rig says it is (derivscope/rig/<rig>/info)
    info_error: str | None = None  # why its answer was refused
    info_wanted: bool = True  # ask it (a new rig, or a new run: another bench, maybe)

    def __post_init__(self) -> None:
        self.methods: tuple[MethodConfig, ...] = self.config.methods
        self.method_names = [m.name for m in self.methods]
        # metrics channels: (method, quantity, reference), in this (row-major) order
        self.channel_keys = [
            (m.name, q, r) for m in self.methods for q in QUANTITIES for r in REFERENCES
        ]
        self._channels = len(self.channel_keys)
        self.rolling: RollingMoments | None = None
        self.steady = SteadyMoments(self.config.steady_start, self._channels)
        # the smoothed reference: per (method, quantity), scored D samples late
        self._s_channels = 2 * len(self.methods)
        self.smoother: SmoothedReference | None = None
        self.delayed: DelayLine | None = None
        self.rolling_s: RollingMoments | None = None
        self.steady_s = SteadyMoments(self.config.steady_start, self._s_channels)
        self.delays: tuple[int, ...] = ()  # per method, samples late (all 0: ())
        self._past_refs: History | None = None  # analytic v a, truth v a (delayed methods)
        self._past_fits: History | None = None  # the smoothed fit's v a (delayed methods)
        self.loop: LoopMetrics | None = None  # the rig's position loop, once it publishes it
        self.feedback: str | None = None  # what its controller runs on
        self.unstable: str | None = None  # why its loop failed, as the rig said
        self.last_t = float("nan")
        self.first_seq: int | None = None  # of this run: a joiner mid-stream shows
        self.last_arrival: float | None = None  # wall s of the last accepted message
        self._rival: _Rival | None = None
        self.shed_until = -np.inf  # wall s: the service shed messages of it, gaps expected

    # -- lifecycle -----------------------------------------------------------
    def _start(self, h: float) -> list[tuple[str, str]]:
        """(Re)create the estimators for sampling period ``h``; returns warnings."""
        self.h = h
        self.bank.clear()
        self.unavailable.clear()
        warnings = []
        for m in self.methods:
            try:
                self.bank[m.name] = estimators.create(m.method, h, **m.params)
            except ValueError as exc:
                self.unavailable[m.name] = str(exc)
                self.rejected["bad_params"] += 1
                warnings.append(("bad_params", f"method {m.name} cannot run at h = {h:g} s: {exc}"))
        window = max(1, round(self.config.metrics_window / h))
        self.rolling = RollingMoments(window, self._channels)
        self._start_smoothed(h)
        self._set_delays()
        self.rolling_s = RollingMoments(window, self._s_channels)
        self.loop = None  # made again at this h when the loop comes
        return warnings

    def set_methods(self, methods: tuple[MethodConfig, ...]) -> list[tuple[str, str]]:
        """Run ``methods`` from the next batch on: the ones kept go on untouched (their
        estimators, windows and metrics), the ones gone are dropped, the new ones (last)
        start afresh at this rig's ``h`` with empty metrics. Returns warnings."""
        old = self.method_names
        names = [m.name for m in methods]
        kept = [n for n in old if n in names]
        added = [m for m in methods if m.name not in old]
        if [n for n in names if n in old] != kept or names[len(kept) :] != [m.name for m in added]:
            raise ValueError("kept methods keep their order; new ones come last")
        keep = [old.index(n) for n in kept]
        per = len(QUANTITIES) * len(REFERENCES)
        main = np.array([i * per + k for i in keep for k in range(per)], dtype=int)
        two = np.array([i * 2 + k for i in keep for k in range(2)], dtype=int)
        if self.rolling is not None:
            self.rolling.reshape_channels(main, per * len(added))
        self.steady.reshape_channels(main, per * len(added))
        if self.rolling_s is not None:
            self.rolling_s.reshape_channels(two, 2 * len(added))
        self.steady_s.reshape_channels(two, 2 * len(added))
        if self.delayed is not None:
            self.delayed.reshape_channels(two, 2 * len(added))
        for name in set(old) - set(names):
            self.bank.pop(name, None)
            self.unavailable.pop(name, None)
        self.methods = tuple(methods)
        self.method_names = names
        self.channel_keys = [
            (m.name, q, r) for m in self.methods for q in QUANTITIES for r in REFERENCES
        ]
        self._channels = len(self.channel_keys)
        self._s_channels = 2 * len(self.methods)
        warnings = []
        if self.h is not None:
            for m in added:
                try:
                    self.bank[m.name] = estimators.create(m.method, self.h, **m.params)
                except ValueError as exc:
                    self.unavailable[m.name] = str(exc)
                    warnings.append(("bad_params", f"method {m.name} cannot run: {exc}"))
            self._set_delays()
        return warnings

    def _set_delays(self) -> None:
        """Each method's delay in whole samples (its estimator's ``delay``, rounded) and,
        if any is late, the references' and the fit's recent past to score it against
        (afresh when the longest delay changed: a delayed method's first samples after
        that go unscored)."""
        h = self.h
        delays = tuple(
            int(round(getattr(self.bank.get(n), "delay", 0.0) / h)) for n in self.method_names
        )
        longest = max(delays, default=0)
        self.delays = delays if longest else ()
        if not longest:
            self._past_refs = self._past_fits = None
        elif self._past_refs is None or self._past_refs.length != longest:
            self._past_refs = History(longest, 4)
            self._past_fits = History(max(1, longest - self.smoother.delay), 2)

    def _start_smoothed(self, h: float) -> None:
        """The smoothed reference and the methods' delay line afresh (nothing before)."""
        self.smoother = SmoothedReference(h, self.config.smoothed_window)
        self.delayed = DelayLine(self.smoother.delay, self._s_channels)
        if self.delays:
            self._past_refs = self._past_fits = None
            self._set_delays()

    def restart(self) -> None:
        """A new run of the same rig (it came back online): forget the old stream."""
        self.h = None
        self.next_seq = None
        self.first_seq = None
        self.delays = ()  # (worked out again when the new run's h is known)
        self._past_refs = self._past_fits = None
        self.bank.clear()
        self.steady = SteadyMoments(self.config.steady_start, self._channels)
        self.steady_s = SteadyMoments(self.config.steady_start, self._s_channels)
        self.loop = self.feedback = self.unstable = None
        self.info = self.info_error = None  # asked again: the run may be another bench
        self.info_wanted = True

    def _reset_estimators(self) -> None:
        for est in self.bank.values():
            est.reset()
        if self.rolling is not None:
            self.rolling.reset()
        if self.rolling_s is not None:  # the fit must not reach over the gap
            self.rolling_s.reset()
            self._start_smoothed(self.h)
        if self.loop is not None:  # its filter and last command: the gap breaks them
            self.loop.reset()

    # -- the stream rules ------------------------------------------------------
    def _rival_wins(self, b: PositionBatch, arrival: float | None) -> bool:
        """Follow the refused stream ``b`` belongs to; True when it has kept arriving for
        :data:`RIVAL_WINDOW` s while the current stream was silent :data:`MAIN_SILENT` s."""
        if arrival is None:
            return False
        r = self._rival
        if r is None or r.h != b.h or r.next_seq != b.seq:
            self._rival = _Rival(b.seq + len(b), b.h, arrival)
            return False
        r.next_seq = b.seq + len(b)
        quiet = arrival - (self.last_arrival if self.last_arrival is not None else arrival)
        return arrival - r.since >= RIVAL_WINDOW and quiet >= MAIN_SILENT

    def _take_over(self, b: PositionBatch) -> tuple[str, list[tuple[str, str]], None]:
        old = self.next_seq
        self.restart()
        self._rival = None
        why = (
            f"the stream that kept arriving (seq {b.seq}) replaces the one that stopped at "
            f"seq {old}: a new run"
        )
        return "start", [("new_run", why)], None

    def _check(
        self, b: PositionBatch, arrival: float | None = None
    ) -> tuple[str, list[tuple[str, str]], Rejection | None]:
        """Classify ``b`` against the stream so far: ``next`` (contiguous), ``start``,
        ``h_change`` or ``gap`` (estimators start afresh before it) or ``drop``; with
        warnings. With ``arrival`` (wall s), a seq jump further ahead than the time
        elapsed allows is refused (``seq_jump``), and a refused stream that keeps
        arriving while the current one has stopped takes over (see :class:`_Rival`)."""
        warnings: list[tuple[str, str]] = []
        if self.state != "online" and self.next_seq is not None and b.seq < self.next_seq:
            # it was offline (token gone) or stale (silent) and its seq went back: a new
            # run of the rig (whose data may have overtaken its new liveliness token),
            # not a duplicate
            self.restart()
            self.state = "online"
            warnings.append(("new_run", f"a new run (seq {b.seq}): the stream starts afresh"))
        if self.h is None:
            return "start", warnings, None
        if b.h != self.h:
            self.rejected["h_change"] += 1
            warnings.append(
                ("h_change", f"h changed from {self.h:g} s to {b.h:g} s at seq {b.seq}: reset")
            )
            return "h_change", warnings, None
        if b.seq < self.next_seq:
            if self._rival_wins(b, arrival):
                return self._take_over(b)
            self.rejected["duplicate"] += 1
            why = f"seq {b.seq} already seen (expected {self.next_seq}): dropped"
            return "drop", warnings, Rejection("duplicate", why)
        if b.seq > self.next_seq and self._implausible(b, arrival):
            if self._rival_wins(b, arrival):
                return self._take_over(b)
            self.rejected["seq_jump"] += 1
            why = (
                f"seq {b.seq} is {(b.seq - self.next_seq) * b.h:.3g} s of samples ahead of "
                f"{self.next_seq}, more than the time since the last message allows: dropped"
            )
            return "drop", warnings, Rejection("seq_jump", why)
        if b.seq > self.next_seq:
            self.rejected["gap"] += 1
            lost = b.seq - self.next_seq
            warnings.append(
                (
                    "gap",
                    f"expected seq {self.next_seq}, got {b.seq} ({lost} samples lost): "
                    "estimators and window reset",
                )
            )
            return "gap", warnings, None
        return "next", warnings, None

    def _implausible(self, b: PositionBatch, arrival: float | None) -> bool:
        if arrival is None or self.last_arrival is None or arrival <= self.shed_until:
            return False  # (a gap of the service's own making, overload, is plausible)
        ahead = (b.seq - self.next_seq) * b.h  # s of sample time
        return ahead > SEQ_JUMP_SLACK + SEQ_JUMP_SPEED * max(0.0, arrival - self.last_arrival)

    def _apply(self, action: str, b: PositionBatch) -> list[tuple[str, str]]:
        if action == "start":
            return self._start(b.h)
        if action == "h_change":
            warnings = self._start(b.h)
            self.steady = SteadyMoments(self.config.steady_start, self._channels)
            self.steady_s = SteadyMoments(self.config.steady_start, self._s_channels)
            return warnings
        if action == "gap":
            self._reset_estimators()
        return []

    # -- batches ---------------------------------------------------------------
    def accept_many(
        self,
        batches: list[PositionBatch],
        on_estimates: Callable[[PositionBatch, dict[str, estimators.Estimate], list[int]], None]
        | None = None,
        arrivals: list[float] | None = None,
    ) -> tuple[list[BatchResult], list[tuple[str, str]], list[Rejection]]:
        """Check each batch against the stream, then estimate the accepted ones, merging
        runs that need no reset into one segment. ``on_estimates(segment, estimates,
        indices)`` (``indices``: which of ``batches`` the segment holds) runs as soon as
        a segment's estimates exist, before its errors and metrics (so a live service
        publishes first). ``arrivals`` (wall s per batch, live only) enable the rules
        against implausible jumps and rival streams. Returns ``(results, warnings,
        rejections)``; a rejected batch changes nothing."""
        results: list[BatchResult] = []
        warnings: list[tuple[str, str]] = []
        rejections: list[Rejection] = []
        segment: list[PositionBatch] = []
        indices: list[int] = []
        for index, b in enumerate(batches):
            arrival = None if arrivals is None else arrivals[index]
            action, warn, rejection = self._check(b, arrival)
            warnings += warn
            if rejection is not None:
                rejection.index = index
                rejections.append(rejection)
                continue
            if action != "next" or (segment and not _same_signals(segment[0], b)):
                if segment:
                    results.append(self._process(segment, indices, on_estimates))
                    segment, indices = [], []
                warnings += self._apply(action, b)
            segment.append(b)
            indices.append(index)
            if self.first_seq is None:
                self.first_seq = b.seq
            self.next_seq = b.seq + len(b)
            self.samples += len(b)
            self.messages += 1
            if arrival is not None:
                self.last_arrival = arrival
        if segment:
            results.append(self._process(segment, indices, on_estimates))
        return results, warnings, rejections

    def accept(
        self, b: PositionBatch
    ) -> tuple[BatchResult | None, list[tuple[str, str]], Rejection | None]:
        """One batch: ``(result, warnings, rejection)`` (result None when rejected)."""
        results, warnings, rejections = self.accept_many([b])
        return (results[0] if results else None), warnings, (rejections or [None])[0]

    def _process(
        self, segment: list[PositionBatch], indices: list[int], on_estimates
    ) -> BatchResult:
        b = concat(segment)
        self.last_t = float(b.t[-1])
        estimates = {name: est.update(b.y) for name, est in self.bank.items()}
        if on_estimates is not None:
            on_estimates(b, estimates, indices)
        primary = "truth" if b.truth is not None else ("analytic" if b.analytic else None)
        errors = self._errors(b, estimates, primary)
        if b.loop is not None:
            self._loop(b)
        return BatchResult(
            b, estimates, errors, primary, len(segment), tuple(self.method_names), self.delays
        )

    def _errors(self, b: PositionBatch, est: dict, primary: str | None) -> np.ndarray | None:
        """Errors ``e[i, method, quantity, reference] = estimate - reference`` for every
        channel at once (NaN where a method or reference is missing); updates the
        rolling and steady metrics. Returns the errors against ``primary``."""
        n, m = len(b), len(self.methods)
        d = np.empty((n, m, 2, 1))  # estimates: velocity, acceleration per method
        for i, name in enumerate(self.method_names):
            e = est.get(name)
            if e is None:
                d[:, i] = np.nan
            else:
                d[:, i, 0, 0] = e.velocity
                d[:, i, 1, 0] = e.acceleration
        ref = np.empty((n, 1, 2, 2))  # references: quantity x (analytic, truth)
        for r, sig in enumerate((b.analytic, b.truth)):
            if sig is None:
                ref[:, 0, :, r] = np.nan
            else:
                ref[:, 0, 0, r] = sig.v
                ref[:, 0, 1, r] = sig.a
        if self.delays:  # a late method against the references of the sample it is of
            past = self._past_refs.extend(ref.reshape(n, 4))
            ref = np.stack([past[len(past) - n - k : len(past) - k] for k in self.delays], 1)
            ref = ref.reshape(n, m, 2, 2)
        err = d - ref  # (n, m, 2, 2), by broadcasting
        flat = err.reshape(n, -1)
        self.rolling.update(flat)
        self.steady.update(b.t, flat)
        # the smoothed reference of the samples D before these, against the estimates
        # of those samples (the delay line's output): the same pairs as offline
        v_s, a_s = self.smoother.update(b.y)
        fit = np.stack((v_s, a_s), axis=1)
        if self.delays:
            late, fit = self._late_pairs(d.reshape(n, m, 2), fit)
        else:
            late = self.delayed.push(d.reshape(n, m * 2)).reshape(n, m, 2)
            fit = fit[:, None, :]
        e_s = (late - fit).reshape(n, m * 2)
        self.rolling_s.update(e_s)
        self.steady_s.update(b.t - self.smoother.delay * b.h, e_s)
        return None if primary is None else err[:, :, :, REFERENCES.index(primary)]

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

    def _loop(self, b: PositionBatch) -> None:
        """The loop's figures; what it runs on and whether it failed, as the rig says."""
        if self.loop is None:
            window = max(1, round(self.config.metrics_window / b.h))
            self.loop = LoopMetrics(b.h, window, self.config.steady_start)
        self.loop.update(b.t, b.loop.u, b.loop.e)
        self.feedback = b.loop.feedback
        self.unstable = b.loop.unstable

    def loop_status(self) -> dict | None:
        """The loop as the status and the metrics message give it (None: no loop)."""
        if self.loop is None:
            return None
        return {"feedback": self.feedback, "unstable": self.unstable, **self.loop.figures()}

    # -- reading the metrics --------------------------------------------------
    def rolling_moments(self) -> tuple | None:
        """The rolling window's ``(mse, std, n)`` per channel (None before the first batch):
        computed once per metrics tick and handed to :meth:`metrics` and
        :meth:`rolling_table`."""
        return self.rolling.mse_std() if self.rolling else None

    def metrics(self, rolling: tuple | None = None) -> dict:
        """Rolling and steady-state MSE/STD per method, quantity and reference (the
        smoothed one a fit's delay late)."""
        rm, rs, rn = rolling or self.rolling_moments() or (None, None, None)
        sm, ss, sn = self.steady.mse_std()
        out: dict = {name: {q: {} for q in QUANTITIES} for name in self.method_names}
        for k, (name, q, r) in enumerate(self.channel_keys):
            entry = {"steady": {"mse": float(sm[k]), "std": float(ss[k]), "n": int(sn[k])}}
            if rm is not None:
                entry["rolling"] = {"mse": float(rm[k]), "std": float(rs[k]), "n": int(rn[k])}
            out[name][q][r] = entry
        srm = self.rolling_s.mse_std() if self.rolling_s is not None else None
        ssm, sss, ssn = self.steady_s.mse_std()
        for i, name in enumerate(self.method_names):
            for qi, q in enumerate(QUANTITIES):
                k = 2 * i + qi
                entry = {"steady": {"mse": float(ssm[k]), "std": float(sss[k]), "n": int(ssn[k])}}
                if srm is not None:
                    entry["rolling"] = {
                        "mse": float(srm[0][k]),
                        "std": float(srm[1][k]),
                        "n": int(srm[2][k]),
                    }
                out[name][q][SMOOTHED] = entry
        return out

    def delays_s(self) -> dict[str, float]:
        """The delayed methods' delays (s): their estimate at ``t`` is of ``t - delay``."""
        if not self.delays:
            return {}
        return {n: d * self.h for n, d in zip(self.method_names, self.delays, strict=True) if d}

    def smoothed_delay(self) -> float | None:
        """How late (s) the smoothed reference scores a sample (None before a stream)."""
        return None if self.smoother is None else self.smoother.delay * self.smoother.h

    def rolling_table(self, primary: str, rolling: tuple | None = None) -> np.ndarray:
        """Rolling ``[MSE, STD]`` against ``primary`` (a reference of
        :data:`ALL_REFERENCES`), shape ``(methods, 2 quantities, 2)``."""
        m = len(self.methods)
        shape = (m, 2, 2)
        if primary == SMOOTHED:
            if self.rolling_s is None:
                return np.full(shape, np.nan)
            mse, std, _ = self.rolling_s.mse_std()
            return np.stack((mse.reshape(m, 2), std.reshape(m, 2)), axis=-1)
        rolling = rolling or self.rolling_moments()
        if rolling is None:
            return np.full(shape, np.nan)
        mse, std, _ = rolling
        r = REFERENCES.index(primary)
        return np.stack((mse.reshape(shape)[:, :, r], std.reshape(shape)[:, :, r]), axis=-1)
