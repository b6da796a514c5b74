"""The service's worker thread: it takes everything the intake holds, handles it in
arrival order, and keeps house between takes.

Per take: the messages the intake shed before it are filed first (the gaps they leave
in these items are then known to be ours, not an implausible jump); samples are decoded
and grouped by rig, and each rig's batches served once (a liveliness change, a group
change or a variants request first serves what arrived before it: order matters); then
the recording's hand-over. Every :data:`~.status.SNAPSHOT_INTERVAL` s: the silence check
and the status snapshot; every ``status_interval`` s: the status line. An error in one
of these steps is counted and said once, and the worker goes on serving.
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path

from plant import wire

from ..core.kinds import ItemKind, RejectKind
from ..core.recording.interface import Recording
from . import status
from .intake import RATE_MARGIN, SHARE, Intake, Item, ShedReason
from .ledger import Ledger
from .serving import Entries, RigServing
from .status import SNAPSHOT_INTERVAL, LatencyRing
from .variants_controller import VariantsController

SHED_GRACE = 1.0  # s after a shed in which a gap in that rig's stream is ours (overload)
SWITCH_INTERVAL = 0.0005  # s: the GIL hand-over the service asks for (default 5 ms)
# A busy worker hands the GIL to a waiting Zenoh callback only every SWITCH_INTERVAL, so
# under overload callbacks (one per message) would be capped near 2000/s; a worker that
# is behind (a take of YIELD_BACKLOG messages or more) yields after every YIELD_RIGS
# rigs served together, and every YIELD_EVERY decoded messages. Below that, yielding
# costs more than it gives.
YIELD_EVERY = 256
YIELD_BACKLOG = 1024
YIELD_RIGS = 16
# A busy worker gathers input: a pass over a rig has a fixed cost (its gate, scorer,
# publication and recording hand-over; its estimators run with every other rig's, in
# one call per method) besides its cost per message (`bench service --offline`), so
# merging a rig's messages into one segment per pass frees the worker.
# Without waiting, a busy worker merges what arrived during its last pass anyway; a
# worker busy more than BUSY_HIGH of the time also waits for input, starting its passes
# at most every ``gather`` s: GATHER_MIN at first, GATHER_GROWTH times longer while
# still that busy, up to GATHER_BOUND (latency grows by about the interval: at this
# bound, shorter than a 10-sample message's period at 1 kHz, a pass still takes each
# rig's message as it comes, and estimates stay within the 20 ms target at 60 rigs);
# past it only while the worker is saturated (busier than BUSY_SATURATED: it would fall
# behind; at 60 rigs it keeps up at 0.8-0.9 busy, so a lower threshold only adds
# latency), up to the
# config's ``max_gather``. GATHER_GROWTH times shorter below BUSY_LOW, and from past
# the bound back to it below BUSY_HIGH; off below GATHER_MIN. A single rig never gathers.
GATHER_MIN = 0.005  # s
GATHER_BOUND = 0.0075  # s
GATHER_GROWTH = 1.5
BUSY_HIGH, BUSY_LOW, BUSY_SATURATED = 0.75, 0.4, 0.95
BUSY_PERIOD = 0.5  # s over which the busy fraction is measured
BACKLOG_SAID_EVERY = 10.0  # s: the recording's backlog is said at most this often
METER_HOLD = 5.0  # s of a quiet worker (busy < BUSY_LOW) before the intake stops metering


class GatherState(StrEnum):
    """Why the worker waits between passes (the status's ``worker.gathering``)."""

    OFF = "off"  # passes as input comes
    BUSY = "busy"  # busier than BUSY_HIGH: within GATHER_BOUND
    SATURATED = "saturated"  # past GATHER_BOUND, so as not to fall behind


class Gathering:
    """The worker's pass interval (``interval``, s; 0: as input comes), adapted to how
    busy it is (see :data:`GATHER_MIN`), up to ``top`` s."""

    def __init__(self, top: float, log: Callable[[str], None]) -> None:
        self.top = top
        self.log = log
        self.interval = 0.0
        self.busy = 0.0  # fraction of the last BUSY_PERIOD the worker spent working
        self.busy_s = 0.0  # s the worker spent working, all told (the periods measured)
        self.saturated_s = 0.0  # s it gathered past GATHER_BOUND (saturated), all told

    def adapt(self, busy: float, rigs: int, period: float = 0.0) -> None:
        """The worker was busy a fraction ``busy`` of the last ``period`` s, serving
        ``rigs``: the interval for the next period."""
        self.busy = busy
        self.busy_s += busy * period
        if self.state == GatherState.SATURATED:  # (the interval the period ran at)
            self.saturated_s += period
        was, top = self.interval, self.top
        bound = min(top, GATHER_BOUND)
        if rigs <= 1 or top < GATHER_MIN:
            self.interval = 0.0
        elif busy > BUSY_SATURATED:
            self.interval = min(top, max(GATHER_MIN, GATHER_GROWTH * self.interval))
        elif busy > BUSY_HIGH:  # up to the bound (held past it)
            if self.interval < bound:
                self.interval = min(bound, max(GATHER_MIN, GATHER_GROWTH * self.interval))
        elif busy < BUSY_LOW and self.interval:
            shorter = self.interval / GATHER_GROWTH
            self.interval = shorter if shorter >= GATHER_MIN else 0.0
        elif self.interval > bound:  # busy no more than BUSY_HIGH: back towards the bound
            self.interval = max(bound, self.interval / GATHER_GROWTH)
        if self.interval and not was:
            self.log(
                f"worker busy {busy:.0%}: gathering input, a pass at most every "
                f"{self.interval * 1e3:.3g} ms (up to {bound * 1e3:g} ms while this busy, "
                f"{top * 1e3:.0f} ms while saturated; latency grows by about the interval)"
            )
        elif was <= bound < self.interval:
            self.log(
                f"worker saturated (busy {busy:.0%}): passes up to every {top * 1e3:.0f} ms, "
                f"past the {bound * 1e3:g} ms latency bound, so as not to fall behind"
            )
        elif was > bound >= self.interval and self.interval:
            self.log(f"worker busy {busy:.0%}: passes within the {bound * 1e3:g} ms bound again")
        elif was and not self.interval:
            self.log(f"worker busy {busy:.0%}: passes as input comes again")

    @property
    def state(self) -> GatherState:
        if not self.interval:
            return GatherState.OFF
        return GatherState.SATURATED if self.interval > GATHER_BOUND else GatherState.BUSY


class Metering:
    """When the intake meters each rig at its declared rate (:attr:`Intake.metering`):
    from a period busier than :data:`BUSY_HIGH` with several rigs served, until the
    worker has been quiet (below :data:`BUSY_LOW`) for :data:`METER_HOLD` s, so that a
    flood held back does not let itself in again as soon as the worker breathes."""

    def __init__(self, intake: Intake, log: Callable[[str], None]) -> None:
        self.intake, self.log = intake, log
        self.quiet_since: float | None = None

    def adapt(self, busy: float, rigs: int, now: float) -> None:
        if not self.intake.metering:
            if busy > BUSY_HIGH and rigs > 1:
                self.intake.metering, self.quiet_since = True, None
                self.log(
                    f"worker busy {busy:.0%}: a rig over {RATE_MARGIN:g} x its declared rate "
                    "is shed first (counted as overload)"
                )
            return
        if busy >= BUSY_LOW:
            self.quiet_since = None
        elif self.quiet_since is None:
            self.quiet_since = now
        elif now - self.quiet_since >= METER_HOLD:
            self.intake.metering = False
            self.log(f"worker quiet for {METER_HOLD:g} s: every rig's messages are taken again")


class SampleRate:
    """Samples estimated per second, over the last second or more."""

    def __init__(self) -> None:
        self._mark = (time.monotonic(), 0)
        self.per_s = 0.0

    def update(self, now: float, total: int) -> None:
        mark_t, mark_n = self._mark
        if now - mark_t >= 1.0:
            self.per_s = (total - mark_n) / (now - mark_t)
            self._mark = (now, total)


class Worker:
    """The loop of the service's worker thread (:meth:`run`) and what it keeps: the
    last status snapshot, the longest wait in the queue, the gathering interval."""

    def __init__(
        self,
        intake: Intake,
        serving: RigServing,
        variants: VariantsController,
        ledger: Ledger,
        counts: Counter,
        recording: Recording,
        recorded: bool,
        latency: LatencyRing,
        log: Callable[[str], None],
        status_interval: float = 0.0,
    ) -> None:
        self.intake = intake
        self.serving = serving
        self.variants = variants
        self.ledger = ledger
        self.counts = counts  # the service's: internal_errors, samples_in
        self.recording = recording
        self.recorded = recorded  # False: the status's recording block is null
        self.latency = latency
        self.log = log
        self.status_interval = status_interval
        self.max_payload = serving.config.max_payload
        self.gathering = Gathering(serving.config.max_gather, log)
        self.metering = Metering(intake, log)
        self.rate = SampleRate()
        self.max_wait = 0.0  # s, the longest a message waited in the queue
        self.passes = 0  # takes that held something
        self.drain_deadline = math.inf  # monotonic s: past it, what is queued is shed
        self.started = time.monotonic()
        self._failed_steps: set[str] = set()  # housekeeping steps that raised (said once)
        self._said_dropped, self._said_at = 0, -math.inf
        self._snapshot: dict | None = None
        self._lock = threading.Lock()  # the snapshot, read by status queries

    # -- the loop ------------------------------------------------------------------
    def run(self) -> None:
        next_status = time.monotonic() + self.status_interval
        next_snapshot = time.monotonic() + SNAPSHOT_INTERVAL
        period_start, worked = time.monotonic(), 0.0
        while True:
            if time.monotonic() > self.drain_deadline:
                self.file_shed(self.intake.drop_all())
            items = self.intake.take(timeout=0.2)
            if items is None:
                break
            began = time.monotonic()
            self.file_shed(self.intake.take_shed())
            if items:
                self.passes += 1
                self.guarded("pass", self.handle_items, items)
            self.guarded("recording hand-over", self.recording.commit)
            now = time.monotonic()
            worked += now - began
            if now - period_start >= BUSY_PERIOD:
                busy, rigs = worked / (now - period_start), len(self.serving.rigs)
                self.gathering.adapt(busy, rigs, now - period_start)
                self.metering.adapt(busy, rigs, now)
                period_start, worked = now, 0.0
            gather = self.gathering.interval
            if gather and now < self.drain_deadline:
                rest = began + gather - now
                if rest > 0:
                    time.sleep(rest)
            if now >= next_snapshot:
                next_snapshot = now + SNAPSHOT_INTERVAL
                self.guarded("silence check", self.serving.check_silence, now)
                self.guarded("status snapshot", self.take_snapshot)
            if self.status_interval > 0 and now >= next_status:
                next_status = now + self.status_interval
                self.guarded("status line", lambda: self.log(status.status_line(self.status())))

    def guarded(self, what: str, fn, *args) -> None:
        """Run a step of the loop; an error in it is counted (``internal_errors``) and
        said, with where it was raised, the first time for each step, and the worker
        goes on serving: a worker that died would leave the service up but deaf, its
        callbacks blocked on a full queue."""
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - no step stops the worker
            self.counts["internal_errors"] += 1
            if what not in self._failed_steps:
                self._failed_steps.add(what)
                frame = traceback.extract_tb(exc.__traceback__)[-1]
                where = f"{Path(frame.filename).name}:{frame.lineno} in {frame.name}"
                self.log(
                    f"internal error in the {what} (counted, the worker goes on): "
                    f"{exc!r} at {where}"
                )

    # -- one take --------------------------------------------------------------------
    def handle_items(self, items: list[Item]) -> None:
        """Decode in arrival order, group by rig, serve each rig once per group."""
        if not items:
            return
        self.max_wait = max(self.max_wait, time.monotonic() - items[0].arrival)
        pending: dict[str, Entries] = {}
        for i, item in enumerate(items):
            if i % YIELD_EVERY == YIELD_EVERY - 1:
                time.sleep(0)  # (only a take of more than YIELD_EVERY messages gets here)
            kind = item.kind
            if kind == ItemKind.SAMPLE:
                key_rig = wire.rig_from_key(item.key)
                if item.oversize:  # (its payload was never copied)
                    text = f"payload of {item.oversize} bytes > cap {self.max_payload}"
                    self.ledger.refuse(key_rig, RejectKind.OVERSIZE, text)
                    continue
                try:
                    batch = wire.decode_position(item.payload, key_rig, self.max_payload)
                except wire.WireError as exc:
                    self.ledger.refuse(exc.rig or key_rig, exc.kind, str(exc))
                    continue
                except Exception as exc:  # noqa: BLE001 - a decoder bug must not stop the rest
                    text = f"decoder error: {exc!r}"
                    self.ledger.refuse(key_rig, RejectKind.CALLBACK_ERROR, text)
                    continue
                pending.setdefault(batch.rig, []).append((batch, item.arrival, item.recovered))
            elif kind == ItemKind.ALIVE:
                rig = wire.rig_from_key(item.key)
                if rig in pending:
                    self._serve(rig, pending.pop(rig))
                self.serving.alive(rig, item.alive)
            elif kind == ItemKind.INFO:
                try:
                    self.serving.info(wire.rig_from_key(item.key), item.payload)
                except Exception as exc:  # noqa: BLE001 - an answer never stops the worker
                    self.log(f"rig info not kept: {exc!r}")
            else:  # MEMBERS, VARIANT: what arrived before them, first
                for rig, entries in pending.items():
                    self._serve(rig, entries)
                pending.clear()
                if kind == ItemKind.MEMBERS:
                    self.guarded("member change", self.serving.reconcile_members)
                else:
                    self._variant(item)
        if len(items) < YIELD_BACKLOG:
            self._serve_many(pending)
            return
        rigs = list(pending)
        for lo in range(0, len(rigs), YIELD_RIGS):  # a long take: let Zenoh's callbacks in
            self._serve_many({rig: pending[rig] for rig in rigs[lo : lo + YIELD_RIGS]})
            time.sleep(0)

    def _serve(self, rig: str, entries: Entries) -> None:
        self._serve_many({rig: entries})

    def _serve_many(self, pending: dict[str, Entries]) -> None:
        """Serve the rigs of ``pending`` together (their estimators in one call per
        method); a rig whose work raises is rejected (counted) and the others go on."""
        try:
            self.serving.serve_many(pending, self._failed)
        except Exception as exc:  # noqa: BLE001 - a fault of the pass itself: every rig in it
            for rig in pending:
                self._failed(rig, exc)
        for rig in pending:
            served = self.serving.rigs.get(rig)
            h = served.pipe.h if served is not None else None
            if h is not None:  # its declared rate meters it while the queue is busy
                self.intake.declare_rate(rig, h)

    def _failed(self, rig: str, exc: Exception) -> None:
        self.ledger.reject(rig, RejectKind.CALLBACK_ERROR, f"internal error: {exc!r}")

    def _variant(self, item: Item) -> None:
        try:
            self.serving.config = self.variants.handle(item, self.serving.config)
        except Exception as exc:  # noqa: BLE001 - a request never stops the worker
            self.log(f"variant request failed: {exc!r}")

    def file_shed(self, shed: Counter) -> None:
        """File messages the intake shed (per ``(rig, ShedReason)``) as ``overload``
        rejections of their rigs, each with its reason."""
        now = time.monotonic()
        q = self.intake
        for (rig, reason), n in shed.items():
            self.serving.rigs.note_shed(rig, now, now + SHED_GRACE)
            if reason == ShedReason.RIG_SHARE:
                bounds = f"1/{SHARE}: {q.share_messages} messages, {q.share_bytes} bytes"
            elif reason == ShedReason.OVER_RATE:
                bounds = f"{RATE_MARGIN:g} x 1/h messages/s, from {q.busy_messages} queued"
            else:
                bounds = f"bounds {q.max_messages} messages, {q.max_bytes} bytes"
            text = f"{n} message(s) shed: {reason} ({bounds}); the stream resumes after a gap"
            self.ledger.refuse(rig if rig != "?" else None, RejectKind.OVERLOAD, text, n)

    # -- the status ------------------------------------------------------------------
    def take_snapshot(self) -> None:
        """The status as the worker sees it now (read by queries from other threads);
        the samples rate updated, a recording that falls behind said."""
        now = time.monotonic()
        self.rate.update(now, self.counts["samples_in"])
        stats = self.recording.stats() if self.recorded else None
        if stats is not None:
            self._say_backlog(stats.dropped, now)
        g, s = self.gathering, self.serving
        snap = status.snapshot(
            s.config,
            s.rigs,
            self.ledger,
            s.group,
            self.counts,
            worker={
                "busy": round(g.busy, 3),
                "gather_s": g.interval,
                "gathering": g.state,
                "passes": self.passes,
                "busy_s": round(g.busy_s, 3),
                "saturated_s": round(g.saturated_s, 3),
            },
            samples_per_s=self.rate.per_s,
            recording=stats,
        )
        with self._lock:
            self._snapshot = snap

    def _say_backlog(self, dropped: int, now: float) -> None:
        if dropped > self._said_dropped and now >= self._said_at + BACKLOG_SAID_EVERY:
            self._said_dropped, self._said_at = dropped, now
            self.log(
                f"the recording is behind: {dropped} items not recorded so far (its "
                "process cannot keep up; every estimate is still on Zenoh; "
                "--recording-cpu fair gives it a share of a busy machine)"
            )

    def status(self) -> dict:
        """The status as the queryable answers it (the last snapshot, at most
        :data:`SNAPSHOT_INTERVAL` old, plus the queue as it is now)."""
        with self._lock:
            snap = self._snapshot
        uptime = time.monotonic() - self.started
        return status.live_status(snap, self.intake, self.latency, uptime, self.max_wait)
