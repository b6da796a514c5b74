"""What a service recovers of the samples it did not see, and where each rig resumes.

Rigs keep a history of their messages on Zenoh (advanced publishers); the service
subscribes with history and recovery, so a service that starts or comes back gets
each rig's cached messages first, and one that takes a dead member's rigs over
fetches theirs through a catch-up subscriber of its own per rig (:attr:`catching`:
the shared subscription's messages of such a rig are not taken twice).

Where a rig resumes is what the rig's side says was estimated (:mod:`..core.progress`):
in the callbacks, a cached message published more than :data:`WARM_UP_S` s before the
rig learned its last estimate is not taken at all (:meth:`Recovery.take`, on the
samples' Zenoh timestamps, on the rig's own clock); in the worker, the messages before
the resume seq warm the estimators up without being published
(:meth:`Recovery.split`), and the first message past a resume seq that lies beyond it
is a loss the history could not cover (counted per rig, said once).
"""

from __future__ import annotations

import contextlib
import math
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass

import zenoh
from zenoh import ext

from plant.wire import position_key

from ..core.progress import Progress, ask_progress

# s: a cached message published this long before the rig learned its last estimate is
# not taken; the estimates may lag their samples by seconds on a loaded host, and what
# is taken before the resume point only warms the estimators up
WARM_UP_S = 10.0
RECOVERED_AGE = 0.5  # s: a message older than this when it arrives came from a history
SETTLE_POLL = 0.3  # s between the progress answers a joining member compares
SETTLE_MAX = 5.0  # s a joining member waits at most for its rigs' owner to stop
HISTORY_WAIT = 1.5  # s a catch-up waits for one rig's history before the next rig's
HOLD_S = 10.0  # s a rig's live messages past its resume point wait for its history
HOLD_MESSAGES = 8192  # messages of one rig held at most meanwhile


def timestamp_unix(ts: zenoh.Timestamp | None) -> float | None:
    """A Zenoh timestamp as unix s (None: none)."""
    if ts is None:
        return None
    return ts.get_time_as_ntp64().as_secs_f64()


@dataclass(slots=True)
class Split:
    """A rig's batches cut at its resume point (indices into the entries)."""

    warm: list[int]  # before the resume seq: estimated, not published
    rest: list[int]  # from it on: served as any
    unrecovered: int  # samples between the resume seq and the first batch of ``rest``
    hold: bool = False  # the history has not filled the way to the point yet: wait


class Recovery:
    """The resume points (:attr:`resume`, by rig), the rigs fed by their own catch-up
    subscriber (:attr:`catching`) and the messages not taken because they were
    estimated already (:attr:`skipped`, by rig). Written by the worker and read by the
    callbacks (one lock)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.resume: dict[str, Progress] = {}
        self.catching: set[str] = set()
        self.skipped: Counter = Counter()  # rig -> messages estimated before, not taken
        self.missed: Counter = Counter()  # rig -> messages Zenoh said were missed for good
        self.hold_until: dict[str, float] = {}  # rig -> monotonic s its live messages wait
        self.declared_at: dict[str, float] = {}  # rig -> monotonic s its catch-up was declared
        self.held: dict[str, list] = {}  # rig -> its entries waiting for the history (worker)
        self.historied: set[str] = set()  # rigs whose advanced publisher announced itself

    def set_resume(self, points: dict[str, Progress]) -> None:
        with self._lock:
            self.resume.update(points)

    def take(self, rig: str, sample: zenoh.Sample) -> bool | None:
        """Callback thread: None when ``sample`` of ``rig`` was estimated already (it is
        not taken); else whether it came from a history (older than
        :data:`RECOVERED_AGE` s when it arrives)."""
        at = timestamp_unix(sample.timestamp)
        if at is None:
            return False
        point = self.resume.get(rig)
        if point is not None and at < point.at - WARM_UP_S:
            self.skipped[rig] += 1
            return None
        return time.time() - at > RECOVERED_AGE

    def split(self, rig: str, first_seqs: list[int], lengths: list[int]) -> Split | None:
        """Worker: the batches (``first_seqs``, ``lengths``, sorted by seq) of ``rig``
        cut at its resume point, which is then spent (None: no resume point).

        A catch-up subscriber may deliver live messages before its history: while the
        batches past the point do not run on from it without a gap, they are held
        (``hold``; the caller keeps them and merges them with the next ones) until
        :data:`HOLD_S` s after its catch-up subscriber was declared, at most
        :data:`HOLD_MESSAGES` messages; past that the gap is a loss, counted."""
        point = self.resume.get(rig)
        if point is None:
            return None
        n = point.next_seq
        warm = [i for i, (s, k) in enumerate(zip(first_seqs, lengths, strict=True)) if s + k <= n]
        rest = [i for i in range(len(first_seqs)) if first_seqs[i] + lengths[i] > n]
        if not rest:
            return Split(warm, rest, 0)
        unrecovered = max(0, first_seqs[rest[0]] - n)
        ends = [first_seqs[i] + lengths[i] for i in rest]
        gaps = unrecovered > 0 or any(
            first_seqs[i] > e for i, e in zip(rest[1:], ends, strict=False)
        )
        now = time.monotonic()
        declared = self.declared_at.get(rig)  # (its history can only come after this)
        until = self.hold_until.get(rig, math.inf if declared is None else declared + HOLD_S)
        if gaps and now < until and len(first_seqs) < HOLD_MESSAGES:
            return Split([], [], 0, hold=True)
        with self._lock:
            self.resume.pop(rig, None)
            self.hold_until.pop(rig, None)
            self.declared_at.pop(rig, None)
        return Split(warm, rest, unrecovered)

    def forget(self, rig: str) -> None:
        """``rig`` is no longer ours: no resume point, no catch-up feed."""
        with self._lock:
            self.resume.pop(rig, None)
            self.declared_at.pop(rig, None)
            self.catching.discard(rig)


class CatchUp:
    """Gives each rig with a history that becomes ours (it appears, or we take it over)
    a catch-up subscriber of its own, from a thread of its own (a query and a
    declaration never wait in a Zenoh callback or the worker): it asks where the
    group's estimates of the rig ended, then subscribes with history and recovery; the
    rig's messages come from it only from the request on (:attr:`Recovery.catching`)."""

    def __init__(
        self,
        session: zenoh.Session,
        group: str,
        recovery: Recovery,
        on_sample,
        log,
    ) -> None:
        self.session, self.group = session, group
        self.recovery, self.on_sample, self.log = recovery, on_sample, log
        self._subs: dict[str, object] = {}
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="derivscope-catch-up", daemon=True)
        self._thread.start()

    def request(self, rig: str, settle: bool = False) -> None:
        """Any thread: ``rig`` is ours and has a history; from now on its messages come
        from its catch-up subscriber."""
        if rig in self.recovery.catching:
            return
        self.recovery.catching.add(rig)
        self._queue.put(("settle", rig) if settle else rig)

    def drop(self, rig: str) -> None:
        """``rig`` is ours no more: its catch-up subscriber goes."""
        self.recovery.forget(rig)
        self._queue.put(("drop", rig))

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=5)
        for sub in self._subs.values():
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subs.clear()

    def _run(self) -> None:
        while True:
            jobs = [self._queue.get()]
            with contextlib.suppress(queue.Empty):
                while True:  # what queued meanwhile: one progress query for all of it
                    jobs.append(self._queue.get_nowait())
            for job in jobs:
                if isinstance(job, tuple) and job[0] != "settle":
                    sub = self._subs.pop(job[1], None)
                    if sub is not None:
                        with contextlib.suppress(Exception):
                            sub.undeclare()
            settle = [j[1] for j in jobs if isinstance(j, tuple) and j[0] == "settle"]
            if settle:
                try:
                    self._settle(settle)
                except Exception as exc:  # noqa: BLE001
                    self.log(f"catch-up of {', '.join(settle)} failed: {exc!r}; taken live")
                    self.recovery.catching.difference_update(settle)
            rigs = [j for j in jobs if isinstance(j, str)]
            rigs = [r for r in dict.fromkeys(rigs) if r not in self._subs]
            rigs = [r for r in rigs if r in self.recovery.catching]
            if rigs:
                try:
                    self._subscribe(rigs)
                except Exception as exc:  # noqa: BLE001 - the thread serves every later rig
                    self.log(f"catch-up of {', '.join(rigs)} failed: {exc!r}; taken live")
                    self.recovery.catching.difference_update(rigs)
            if None in jobs:
                return

    def _subscribe(self, rigs: list[str]) -> None:
        """Where the group's estimates of ``rigs`` ended (one query), then each one's
        catch-up subscriber."""
        try:
            known = ask_progress(self.session, self.group, "*" if len(rigs) > 1 else rigs[0])
        except Exception as exc:  # noqa: BLE001 - no answer: each rig from its history's start
            self.log(f"progress query failed: {exc!r}")
            known = {}
        self.recovery.set_resume({r: p for r, p in known.items() if r in rigs})
        for rig in rigs:
            if self._declare(rig) and (point := known.get(rig)) is not None:
                msg = f"[{rig}] fetching its history from seq {point.next_seq} (estimated before)"
                self.log(msg)

    def _settle(self, rigs: list[str]) -> None:
        """Rigs we got by joining a running group: their owner goes on estimating them
        until it sees us; their resume points once its estimates have stopped (two
        answers :data:`SETTLE_POLL` s apart agree, at most :data:`SETTLE_MAX` s)."""
        rigs = [r for r in dict.fromkeys(rigs) if r not in self._subs]
        deadline, last = time.monotonic() + SETTLE_MAX, None
        while True:
            known = ask_progress(self.session, self.group)
            now = {r: known[r].next_seq for r in rigs if r in known}
            if now == last or time.monotonic() > deadline:
                break
            last = now
            time.sleep(SETTLE_POLL)
        self.recovery.set_resume({r: p for r, p in known.items() if r in rigs})
        for rig in rigs:
            if rig in self.recovery.catching and self._declare(rig) and rig in known:
                self.log(f"[{rig}] resumes from seq {known[rig].next_seq}, where its owner stopped")

    def _declare(self, rig: str) -> bool:
        """``rig``'s catch-up subscriber (history, then live); False (taken live from
        the shared subscription) if it could not be declared. One history at a time:
        it returns once the rig's messages come live (or after :data:`HISTORY_WAIT` s);
        histories asked for together lost all but a few of their replies."""
        live, old = threading.Event(), threading.Event()

        def on_sample(sample: zenoh.Sample) -> None:
            at = timestamp_unix(sample.timestamp)
            if at is not None and time.time() - at > RECOVERED_AGE:
                old.set()
            elif old.is_set():  # (a live message may come ahead of the history)
                live.set()
            self.on_sample(sample)

        self.recovery.declared_at[rig] = time.monotonic()
        try:
            self._subs[rig] = ext.declare_advanced_subscriber(
                self.session,
                position_key(rig),
                on_sample,
                history=ext.HistoryConfig(),
                recovery=ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
            )
            live.wait(HISTORY_WAIT)
            return True
        except Exception as exc:  # noqa: BLE001 - one rig's catch-up never stops the rest
            self.log(f"[{rig}] catch-up failed: {exc!r}; taken live")
            self.recovery.catching.discard(rig)
            return False
