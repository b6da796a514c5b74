"""What the service does with each rig it serves, in the worker thread.

A pass's batches take one road, top to bottom (:meth:`RigServing.serve_many`): per rig
the gate admits them into segments; then, segment by segment, every rig's estimators
run together (they are channels of shared banks: one call per method), every rig's
estimates are published, then each rig's scorer scores; then per rig the warnings are
said, the metrics published when due, and the results recorded. Nothing calls back up.
Besides: a rig's first message (a new rig, or one taken over), its liveliness token, its
answer to what it is, its silence, and the rigs a change of the group moves.
"""

from __future__ import annotations

import math
import time
import zlib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from plant import wire

from ..core import messages
from ..core.config import ServiceConfig
from ..core.kinds import RejectKind, RigState
from ..core.pipeline import Admitted, Segment, estimate_many
from ..core.recording.interface import LogLevel, Recording
from ..core.scorer import SMOOTHED
from .group_tracker import GroupTracker
from .ledger import Ledger
from .prometheus import LatencyHistogram
from .publisher import Publisher, metrics_message
from .recovery import Recovery
from .rig import Rig, RigTable
from .status import LatencyRing, rig_status

# decoded batches, their arrival (monotonic s) and whether they came from a history
Entries = list[tuple[wire.PositionBatch, float, bool]]


@dataclass(slots=True)
class _RigPass:
    """One rig's part of a pass while the rigs' segments are estimated together."""

    rig: Rig
    entries: Entries
    arrivals: list[float]
    quiet: bool  # it was quiet before this pass
    unstable_before: str | None
    lost_before: int
    admitted: Admitted | None = None
    segments: list[Segment] = field(default_factory=list)
    next: int = 0  # the next segment to estimate
    warnings: list = field(default_factory=list)
    results: list = field(default_factory=list)
    failed: bool = False


def _raise(rig: str, exc: Exception) -> None:
    raise exc


class RigServing:
    """The per-rig work of the worker; ``config`` is the one running (variants in)."""

    def __init__(
        self,
        config: ServiceConfig,
        rigs: RigTable,
        group: GroupTracker,
        ledger: Ledger,
        counts: Counter,
        publisher: Publisher,
        recording: Recording,
        latency: tuple[LatencyRing, LatencyHistogram],
        log: Callable[[str], None],
        ask_info: Callable[[str], None],
        recovery: Recovery | None = None,
        catch_up: Callable[[list[str]], None] = lambda rigs: None,
    ) -> None:
        self.config = config
        self.rigs = rigs
        self.group = group
        self.ledger = ledger
        self.publisher = publisher
        self.recording = recording
        self.latency, self.latency_hist = latency  # arrival -> published, per message
        self.log = log
        self.ask_info = ask_info  # queries a rig for what it is (the answer comes queued)
        self.counts = counts  # the service's: messages_in
        self.recovery = recovery or Recovery()
        self.catch_up = catch_up  # fetches the history of rigs taken over from a dead member

    # -- a rig's batches ---------------------------------------------------------
    def serve(self, name: str, entries: Entries) -> None:
        """The batches of rig ``name`` taken in one pass, in arrival order."""
        self.serve_many({name: entries})

    def serve_many(
        self, pending: dict[str, Entries], failed: Callable[[str, Exception], None] | None = None
    ) -> None:
        """The batches of each rig in ``pending`` taken in one pass: each rig's gate,
        then every rig's next segment estimated together (one call per method bank),
        published, then scored, round by round, then each rig's warnings, metrics and
        recording: a rig's estimates wait for no other rig's scoring. A rig whose work
        raises goes to ``failed`` (None: raise) and the others go on."""
        failed = failed or _raise
        passes: list[_RigPass] = []
        for name, entries in pending.items():
            try:
                p = self._admit(name, entries)
            except Exception as exc:  # noqa: BLE001 - never stop serving the other rigs
                failed(name, exc)
                continue
            if p is not None:
                passes.append(p)
        live = [p for p in passes if p.segments]  # (a pass may have refused every batch)
        while live:  # round r: the r-th segment of every rig that has one
            work, opened = [], []
            for p in live:
                seg = p.segments[p.next]
                p.next += 1
                try:
                    p.warnings += p.rig.pipe.open(seg)
                    work.append((p.rig.pipe, seg.batch()))
                    opened.append((p, seg))
                except Exception as exc:  # noqa: BLE001
                    p.failed = True
                    failed(p.rig.name, exc)
            estimates = estimate_many(work) if work else []
            published = []  # every rig's estimates out first, then the scoring
            for (p, seg), (_, b), est in zip(opened, work, estimates, strict=True):
                try:
                    if isinstance(est, Exception):
                        raise est
                    self._publish(p, seg, b, est)
                    published.append((p, seg, b, est))
                except Exception as exc:  # noqa: BLE001
                    p.failed = True
                    failed(p.rig.name, exc)
            for p, seg, b, est in published:
                try:
                    p.results.append(p.rig.pipe.score(b, est, len(seg.batches)))
                except Exception as exc:  # noqa: BLE001
                    p.failed = True
                    failed(p.rig.name, exc)
            live = [p for p in live if not p.failed and p.next < len(p.segments)]
        for p in passes:
            if p.failed:
                continue
            try:
                self._finish(p)
            except Exception as exc:  # noqa: BLE001
                failed(p.rig.name, exc)

    def _admit(self, name: str, entries: Entries) -> _RigPass | None:
        """A rig's gate over its batches of this pass (None: nothing to estimate)."""
        rig = self._rig(name, entries[0][0].seq)
        if rig is None:
            for _ in entries:
                text = f"already serving {self.config.max_rigs} rigs"
                self.ledger.refuse(name, RejectKind.TOO_MANY_RIGS, text)
            return None
        entries = self._resume(rig, entries)
        if not entries:
            return None
        pipe = rig.pipe
        arrivals = [a for _, a, _ in entries]
        quiet = rig.quiet
        if quiet:  # it speaks again (a gap, or a new run if its seq went back)
            self.log(f"[{name}] active again after {rig.silence(arrivals[0]):.1f} s")
        rig.last_seen = arrivals[-1]
        p = _RigPass(rig, entries, arrivals, quiet, pipe.scorer.loop.unstable, pipe.lost)
        p.admitted = pipe.admit([b for b, _, _ in entries], arrivals)  # the gate
        p.segments = p.admitted.segments
        return p

    def _publish(self, p: _RigPass, seg, b: wire.PositionBatch, estimates: dict) -> None:
        """Publish one segment's estimates and note their latency."""
        rig, pipe, entries, arrivals = p.rig, p.rig.pipe, p.entries, p.arrivals
        self.publisher.estimates(b, estimates, pipe.bank.delays_s())  # publish
        done = time.monotonic()
        for i in seg.indices:
            self.latency.add(done, arrivals[i])
            self.latency_hist.add(done - arrivals[i])
            n = len(entries[i][0])
            if entries[i][2]:
                rig.samples_recovered += n
            else:
                rig.samples_live += n

    def _finish(self, p: _RigPass) -> None:
        """A rig's pass after its segments: warnings said, metrics, the recording."""
        rig, pipe, name = p.rig, p.rig.pipe, p.rig.name
        loop = pipe.scorer.loop
        self._ask_info_if_wanted(rig)  # a new rig or a new run: what is it?
        if loop.unstable and loop.unstable != p.unstable_before:  # said once per run
            text = f"loop on {loop.feedback}: {loop.unstable}"
            self.log(f"[{name}] {text}")
            self.recording.warn(name, pipe.last_t, text)
        if p.quiet:
            rig.back()
        self.counts["messages_in"] += len(p.entries)
        missed = self.recovery.missed.pop(name, 0)
        if missed and pipe.lost > p.lost_before:  # Zenoh could not recover these: said once
            why = f"{missed} message(s) missed for good"
            self._unrecovered(rig, pipe.lost - p.lost_before, why)
        for kind, text in p.warnings:
            self.ledger.note(name, kind, text)
        for r in p.admitted.rejections:
            self.ledger.note(name, r.kind, r.message)
        results = p.results
        self.metrics(rig, primary=results[-1].primary if results else None)
        for res in results:  # record
            self.recording.add(res)

    def _resume(self, rig: Rig, entries: Entries) -> Entries:
        """Cut ``rig``'s batches at its resume point (what a service of the group
        estimated before): the ones before it warm the estimators up, unpublished; a
        resume point past which nothing was left in the rig's history is counted and
        said. Returns the batches to serve."""
        if rig.name not in self.recovery.resume:
            return entries
        by_seq: dict[int, tuple] = {}  # (in seq order, once each)
        for e in entries:
            by_seq.setdefault(e[0].seq, e)
        entries = [by_seq[s] for s in sorted(by_seq)]
        seqs, lengths = [b.seq for b, _, _ in entries], [len(b) for b, _, _ in entries]
        cut = self.recovery.split(rig.name, seqs, lengths)
        if cut is None:
            return entries
        if cut.warm:
            pipe = rig.pipe
            warm = [entries[i][0] for i in cut.warm]
            admitted = pipe.admit(warm, [entries[i][1] for i in cut.warm])
            for seg in admitted.segments:
                pipe.open(seg)
                pipe.estimate(seg.batch())
            rig.samples_rewarmed += sum(len(b) for b in warm)
        if cut.unrecovered:
            why = "older than the rig's history, or published while no service could fetch it"
            self._unrecovered(rig, cut.unrecovered, why)
        return [entries[i] for i in cut.rest]

    def _unrecovered(self, rig: Rig, n: int, why: str) -> None:
        """``n`` samples of ``rig`` are lost for good: counted and said (log and
        recording)."""
        rig.samples_unrecovered += n
        text = f"{n} samples could not be recovered ({why}); the estimators restart after them"
        self.log(f"[{rig.name}] {text}")
        self.recording.warn(rig.name, rig.pipe.last_t, text)

    def _rig(self, name: str, seq: int) -> Rig | None:
        """The served rig ``name``, served from now on if it is new (None: the table is
        full); its first message has ``seq``."""
        rig = self.rigs.get(name)
        if rig is not None:
            return rig
        if self.group.moved():
            # a sample that overtook its group change (the callbacks switch ownership
            # before the change is queued): act on the change first, so it counts
            self.reconcile_members()
        if self.rigs.full() and not self._free_a_slot(name):
            return None
        rig = self.rigs.add(name, self.config)
        point = self.recovery.resume.get(name)
        if point is not None:  # picked up where the group's estimates of it ended (its
            seq = max(seq, point.next_seq)  # history may start at seq 0): mid-stream
        before = self.group.claim(rig, seq, resumed=point is not None)
        if before is not None:
            self.log(f"[{name}] taken over from {before}: its stream starts afresh")
            self.recording.warn(name, None, f"taken over from {before}: the stream starts afresh")
            return rig
        # (a valid name: the decoder checked it)
        gone = (
            " (offline: its liveliness token is already gone)"
            if rig.pipe.state == RigState.OFFLINE
            else ""
        )
        self.log(f"[{name}] new rig{gone}")
        return rig

    def _free_a_slot(self, newcomer: str) -> bool:
        """The table is full: the rig offline the longest gives its slot to ``newcomer``
        (its last status is kept); False when every served rig is online or stale."""
        old = self.rigs.offline_longest()
        if old is None:
            return False
        summary = rig_status(
            old, self.ledger.by_rig.get(old.name), self.group.by_rig.get(old.name, 0)
        )
        summary["retired"] = True
        self.rigs.retire(old.name, summary)
        why = f"offline, its slot goes to {newcomer} (max_rigs {self.config.max_rigs})"
        self.log(f"[{old.name}] {why}")
        self.recording.warn(old.name, old.pipe.last_t, why)
        return True

    def metrics(self, rig: Rig, primary: str | None = None, final: bool = False) -> None:
        """Publish ``rig``'s metrics message when one is due (``metrics_rate`` in sample
        time; ``final``: now, and not recorded) and record its table against ``primary``
        (the smoothed reference when the stream has neither analytic nor truth)."""
        pipe = rig.pipe
        t = pipe.last_t
        if not math.isfinite(t):
            return
        period = 1.0 / self.config.metrics_rate
        if not final and t - rig.last_metrics < period:
            return
        # each rig's messages at its own phase of the period (its name's): rigs that
        # started together do not all report in the same pass
        first = rig.last_metrics == -math.inf
        rig.last_metrics = t - (
            zlib.crc32(rig.name.encode()) % 997 / 997 * period if first else 0.0
        )
        report = pipe.report(primary or SMOOTHED, table=not final)
        msg = metrics_message(self.config, rig.name, report)
        self.publisher.metrics(rig.name, msg, self.config.metrics_rate)
        if final:
            return
        if report.loop is not None:
            self.recording.add_loop_figures(rig.name, t, report.loop)
        self.recording.add_metrics(rig.name, t, report.table, report.primary, report.names)

    def finish(self) -> None:
        """Every served rig's final metrics (at stop)."""
        for rig in self.rigs.values():
            self.metrics(rig, final=True)

    # -- a rig's events ------------------------------------------------------------
    def _ask_info_if_wanted(self, rig: Rig) -> None:
        """A new rig, or a new run of one (its description was forgotten), is asked."""
        if rig.pipe.info_wanted:
            rig.pipe.info_wanted = False
            self.ask_info(rig.name)

    def alive(self, name: str | None, alive: bool) -> None:
        """A rig's liveliness token came or went. Liveliness travels apart from data and
        may overtake it: it is kept for a rig not served yet too (valid names, bounded)."""
        if not RigTable.valid(name):
            return
        rig = self.rigs.get(name)
        if rig is None:
            self.rigs.note_alive(name, alive)
            return
        if not alive:
            self.log(f"[{name}] offline (liveliness token gone)")
        if rig.token(alive):
            self.log(f"[{name}] back online: a new run, its stream starts afresh")
            self._ask_info_if_wanted(rig)  # it may be another bench under the name
        self.recording.warn(name, rig.pipe.last_t, f"rig {rig.pipe.state} (liveliness)")

    def info(self, name: str | None, payload: bytes) -> None:
        """Keep a rig's description (status) and write it in its recorded log."""
        rig = self.rigs.get(name) if name else None
        if rig is None:
            return
        pipe = rig.pipe
        try:
            pipe.info = wire.decode_info(payload, name, wire.INFO_MAX_BYTES)
            pipe.info_error = None
        except wire.WireError as exc:
            pipe.info_error = str(exc)
            self.log(f"[{name}] rig info refused ({exc.kind}): {exc}")
            return
        described = {k: v for k, v in pipe.info.items() if k != "schema"}
        text = "rig parameters (SI units): " + messages.encode_json(described).decode()
        self.recording.warn(name, pipe.last_t, text, level=LogLevel.INFO)

    def check_silence(self, now: float) -> None:
        """Rigs silent too long go stale, then offline (either way their next data is a
        gap, or a new run if their seq went back)."""
        cfg = self.config
        for name, rig in self.rigs.items():
            quiet = rig.silence(now)
            moved = rig.quiet_for(quiet, cfg.stale_after, cfg.offline_after)
            if moved == RigState.STALE:
                self.log(f"[{name}] stale: no data for {quiet:.1f} s")
                self.recording.warn(name, rig.pipe.last_t, f"rig stale: no data for {quiet:.1f} s")
            elif moved == RigState.OFFLINE:
                self.log(f"[{name}] offline: no data for {quiet:.1f} s")
                self.recording.warn(name, rig.pipe.last_t, "rig offline (silent)")

    def reconcile_members(self) -> None:
        """The member set changed: hand the rigs we no longer own to their new owner
        (final metrics, counted, said) and note the ones we take over."""
        change = self.group.change()
        if change is None:
            return
        for name, to in self.group.leaving(change):
            rig = self.rigs.remove(name)
            self.metrics(rig, final=True)
            self.group.hand_out(rig, to, change.why)
            self.recovery.forget(name)
        self.catch_up(self.group.take_over(change, self.rigs.live()))
