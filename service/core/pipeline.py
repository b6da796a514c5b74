"""The per-rig step: the stream rules, the estimator bank and the scorer of one rig.

One step serves the live service, the study's recording and the benches. Pure logic
(no Zenoh, no Rerun), so it gives the same numbers live, in a replay and offline: time
is the samples' own. Consecutive batches of a rig that need no reset between them are
estimated as one segment (the estimators are chunk-invariant), so a service that fell
behind pays the per-call overhead once per segment, not once per message.

A call's work, in order (:meth:`RigPipeline.accept_many` does it all; the live worker
calls the steps itself, publishing between estimate and score):

1. :meth:`~RigPipeline.admit`: the gate classifies every batch, the stream advances,
   the accepted batches are cut into segments, each opened by the gate's decision;
2. per segment, :meth:`~RigPipeline.open` applies that decision (start, restart,
   reset), :meth:`~RigPipeline.estimate` runs the bank, :meth:`~RigPipeline.score`
   the scorer.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass

import numpy as np

import estimators
from plant.wire import PositionBatch

from .bank import ChannelPool, EstimatorBank, estimate_rigs
from .budget import rig_refusal
from .config import MethodConfig, ServiceConfig
from .gate import H_CHANGES, Rejection, Stream, StreamAction, classify
from .kinds import RejectKind, RigState, StreamWarning
from .scorer import ALL_REFERENCES, QUANTITIES, REFERENCES, SMOOTHED, Scorer
from .segment import BatchResult, Segment
from .steps import StepLog

__all__ = [
    "ALL_REFERENCES",
    "QUANTITIES",
    "REFERENCES",
    "SMOOTHED",
    "Admitted",
    "MetricsReport",
    "Rejection",
    "RigPipeline",
    "Segment",
]

_OPENS_A_STREAM = (StreamAction.START, StreamAction.H_CHANGE, StreamAction.NEW_RUN)


def _same_signals(a: PositionBatch, b: PositionBatch) -> bool:
    return (
        (a.analytic is None) == (b.analytic is None)
        and (a.truth is None) == (b.truth is None)
        and (a.loop is None) == (b.loop is None)
    )


@dataclass(slots=True)
class Admitted:
    """What the gate let through (in segments) and what it refused."""

    segments: list[Segment]
    rejections: list[Rejection]


@dataclass(frozen=True)
class MetricsReport:
    """What one metrics tick of a rig publishes and records, computed once."""

    t: float  # s, the last sample estimated
    seq: int  # of that sample
    smoothed_delay: float | None  # s (None before a stream)
    methods: dict  # rolling and steady MSE/STD per method, quantity and reference
    loop: dict | None  # the loop's figures (None: no loop)
    primary: str  # the reference of ``table``
    table: np.ndarray | None  # rolling [MSE, STD] against ``primary`` (None: not asked)
    names: list[str]  # the methods of ``table``'s first axis


@dataclass
class RigPipeline:
    """What the service keeps for one rig: its stream, estimators and scores."""

    rig: str
    config: ServiceConfig
    state: RigState = RigState.ONLINE
    samples: int = 0
    messages: int = 0
    rejected: Counter = dataclasses.field(default_factory=Counter)
    info: dict | None = None  # what the rig says it is (derivscope/rig/<rig>/info)
    info_error: str | None = None  # why its answer was refused
    info_wanted: bool = True  # ask it (a new rig, or a new run: another bench, maybe)
    lost: int = 0  # samples the stream's seq jumped over (gaps)
    # the channel banks this rig's estimators are channels of (None: its own)
    pool: ChannelPool | None = dataclasses.field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.stream = Stream()
        self.bank = EstimatorBank(self.config.methods, key=self.rig, pool=self.pool)
        self.scorer = Scorer(self.config, self.bank.names)
        self.last_t = float("nan")  # s, the last sample estimated
        self.steps = StepLog()

    # -- reading --------------------------------------------------------------
    @property
    def h(self) -> float | None:
        return self.stream.h

    @property
    def next_seq(self) -> int | None:
        return self.stream.next_seq

    @property
    def first_seq(self) -> int | None:
        return self.stream.first_seq

    @property
    def method_names(self) -> list[str]:
        return self.bank.names

    @property
    def delays(self) -> tuple[int, ...]:
        """Per method, samples late (a smoother); () when none is."""
        return self.bank.delays

    @property
    def unavailable(self) -> dict[str, str]:
        return self.bank.unavailable

    @property
    def loop(self):
        """The loop's figures (None until the rig publishes its loop)."""
        return self.scorer.loop.metrics

    @property
    def unstable(self) -> str | None:
        return self.scorer.loop.unstable

    @property
    def feedback(self) -> str | None:
        return self.scorer.loop.feedback

    def loop_status(self) -> dict | None:
        return self.scorer.loop.status()

    def delays_s(self) -> dict[str, float]:
        return self.bank.delays_s()

    def smoothed_delay(self) -> float | None:
        return self.scorer.smoothed_delay()

    def metrics(self) -> dict:
        """Rolling and steady-state MSE/STD per method, quantity and reference."""
        return self.scorer.metrics(self.scorer.moments())

    def rolling_table(self, primary: str):
        """Rolling ``[MSE, STD]`` against ``primary``, shape ``(methods, 2, 2)``."""
        return self.scorer.rolling_table(primary)

    def report(self, primary: str, table: bool = True) -> MetricsReport:
        """The metrics now, for the metrics message and (``table``) the recording's
        rolling table against ``primary``: the moments are computed once for both."""
        moments = self.scorer.moments()
        return MetricsReport(
            self.last_t,
            self.stream.next_seq - 1,
            self.scorer.smoothed_delay(),
            self.scorer.metrics(moments),
            self.scorer.loop.status(),
            primary,
            self.scorer.rolling_table(primary, moments) if table else None,
            self.bank.names,
        )

    # -- the steps ------------------------------------------------------------
    def admit(self, batches: list[PositionBatch], arrivals: list[float] | None = None) -> Admitted:
        """The gate over ``batches`` in order: each is classified against the stream so
        far and the decision applied to the stream and the counters; the accepted ones
        are cut into segments (a new one wherever the estimators must (re)start or the
        signals differ). ``arrivals`` (wall s per batch, live only) enable the rules
        against implausible jumps and rival streams."""
        stream = self.stream
        segments: list[Segment] = []
        rejections: list[Rejection] = []
        seg = None
        for index, b in enumerate(batches):
            arrival = None if arrivals is None else arrivals[index]
            if b.h != stream.h and (over := self.over_budget(b.h)) is not None:
                self.rejected[RejectKind.BUDGET] += 1  # (nothing built: the stream waits)
                rejections.append(Rejection(RejectKind.BUDGET, over, index))
                continue
            d = classify(stream, self.state, b, arrival)
            action = d.action
            if action is not StreamAction.NEXT:
                kind = d.counted
                if kind is not None:
                    self.rejected[kind] += 1
                self.lost += d.lost
                if d.state is not None:
                    self.state = d.state
                if action is StreamAction.DROP:
                    stream.rival = d.rival
                    rejections.append(dataclasses.replace(d.rejection, index=index))
                    continue
                if action is StreamAction.NEW_RUN:
                    stream.rival = d.rival
                    stream.forget()
                if action is StreamAction.H_CHANGE and arrival is not None:
                    stream.h_changes = [*stream.h_changes[-(H_CHANGES - 1) :], arrival]
            if seg is not None and action is StreamAction.NEXT and _same_signals(seg.batches[0], b):
                seg.batches.append(b)
                seg.indices.append(index)
            else:
                seg = Segment(d, [b], [index])
                segments.append(seg)
            stream.advance(b, arrival)
            self.samples += len(b)
            self.messages += 1
        return Admitted(segments, rejections)

    def over_budget(self, h: float) -> str | None:
        """Why this rig cannot be scored at ``h`` (s) within its budget (None: it can);
        checked before anything is built for a new ``h``."""
        return rig_refusal(self.config, h, len(self.bank.methods))

    def open(self, seg: Segment) -> list[StreamWarning]:
        """Apply the decision that opens ``seg`` to the bank and the scorer (before it is
        estimated): a new run forgets the old one, a stream starts at its ``h``, a gap
        resets. Returns the gate's warnings and the bank's."""
        d = seg.opening
        warnings = list(d.warnings)
        if d.action is StreamAction.NEW_RUN:
            self._forget_run()
        if d.action in _OPENS_A_STREAM:
            warnings += self._start(seg.batches[0].h)
        if d.action is StreamAction.H_CHANGE:
            self.scorer.restart_steady()
        return warnings

    def estimate(self, b: PositionBatch) -> dict[str, estimators.Estimate]:
        """Every method's estimates of ``b`` (a segment's batch), at its samples' times."""
        self._estimated(b)
        return self.bank.estimate(b.y, b.t)

    def _estimated(self, b: PositionBatch) -> None:
        self.steps.push(b.t)
        self.last_t = float(b.t[-1])

    def score(self, b: PositionBatch, estimates: dict, messages: int = 1) -> BatchResult:
        """Errors and metrics of ``b``'s estimates (``messages``: batches merged in it)."""
        primary = "truth" if b.truth is not None else ("analytic" if b.analytic else None)
        errors = self.scorer.score(b, estimates, primary)
        return BatchResult(
            b, estimates, errors, primary, messages, tuple(self.bank.names), self.bank.delays
        )

    def accept_many(
        self, batches: list[PositionBatch], arrivals: list[float] | None = None
    ) -> tuple[list[BatchResult], list[StreamWarning], list[Rejection]]:
        """Every step over ``batches``: ``(results, warnings, rejections)``, one result
        per segment; a rejected batch changes nothing."""
        admitted = self.admit(batches, arrivals)
        results: list[BatchResult] = []
        warnings: list[StreamWarning] = []
        for seg in admitted.segments:
            warnings += self.open(seg)
            b = seg.batch()
            results.append(self.score(b, self.estimate(b), len(seg.batches)))
        return results, warnings, admitted.rejections

    def accept(
        self, b: PositionBatch
    ) -> tuple[BatchResult | None, list[StreamWarning], Rejection | None]:
        """One batch: ``(result, warnings, rejection)`` (result None when rejected)."""
        results, warnings, rejections = self.accept_many([b])
        return (results[0] if results else None), warnings, (rejections or [None])[0]

    # -- lifecycle -------------------------------------------------------------
    def _start(self, h: float) -> list[StreamWarning]:
        """The estimators afresh at sampling period ``h`` (s); ``bad_params`` counted."""
        warnings = self.bank.start(h)
        for kind, _ in warnings:
            self.rejected[kind] += 1
        self.scorer.start(h, self.bank.delays)
        return warnings

    def restart(self) -> None:
        """A new run of the same rig (it came back online): forget the old stream."""
        self.stream.forget()
        self._forget_run()

    def _forget_run(self) -> None:
        self.steps = StepLog()
        self.bank.forget()
        self.scorer.forget()
        self.info = self.info_error = None  # asked again: the run may be another bench
        self.info_wanted = True

    def set_methods(self, methods: tuple[MethodConfig, ...]) -> list[StreamWarning]:
        """Run ``methods`` from the next batch on: the ones kept go on untouched (their
        estimators, windows and metrics), the ones gone are dropped, the new ones (last)
        start afresh at this rig's ``h`` with empty metrics. Returns warnings."""
        keep, warnings = self.bank.set_methods(methods)
        self.scorer.set_methods(keep, self.bank.names)
        if self.bank.h is not None:
            self.scorer.set_delays(self.bank.delays)
        return warnings


def estimate_many(
    work: list[tuple[RigPipeline, PositionBatch]],
) -> list[dict[str, estimators.Estimate] | ValueError]:
    """:meth:`RigPipeline.estimate` for one segment's batch of each of several rigs
    (distinct rigs sharing a :class:`ChannelPool`), in one call per method bank; per
    rig, its estimates or the ValueError its batch gave."""
    for pipe, b in work:
        pipe._estimated(b)
    return estimate_rigs([(pipe.bank, b.y, b.t) for pipe, b in work])
