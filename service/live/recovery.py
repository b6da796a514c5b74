"""What a service recovers of the samples it did not see, and where each rig resumes.

Rigs keep a history of their messages on Zenoh (advanced publishers). A rig that
becomes ours with a past (a service that starts or comes back while it runs, or one
that takes a dead member's rigs over) gets a catch-up of its own (:class:`CatchUp`,
:mod:`.history_fetch`): its live messages come from a subscription of its own and wait
while its history is fetched from the rig's cache and checked, then both go on in order
(:attr:`Recovery.catching`: the shared subscription's messages of such a rig are not
taken twice).

Where a rig resumes is what the rig's side says was estimated (:mod:`..core.progress`):
its history is asked for from :data:`WARM_UP_S` s before the rig learned its last
estimate, and in the callbacks an older cached message is not taken at all
(:meth:`Recovery.take`, on the samples' Zenoh timestamps, on the rig's own clock); in
the worker, the messages before the resume seq warm the estimators up without being
published (:meth:`Recovery.split`), and the first message past a resume seq that lies
beyond it is a loss the history could not cover (counted per rig, said once).
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass

import zenoh

from plant.wire import position_key

from ..core.progress import Progress, ask_progress
from .history_fetch import FETCH_S, RigFetch, timestamp_unix

# s: a cached message published this long before the rig learned its last estimate is
# not taken; the estimates may lag their samples by seconds on a loaded host, and what
# is taken before the resume point only warms the estimators up
WARM_UP_S = 10.0
RECOVERED_AGE = 0.5  # s: a message older than this when it arrives came from a history
SETTLE_POLL = 0.3  # s between the progress answers a joining member compares
SETTLE_MAX = 5.0  # s a joining member waits at most for its rigs' owner to stop


@dataclass(slots=True)
class Split:
    """A rig's batches cut at its resume point (indices into the entries)."""

    warm: list[int]  # before the resume seq: estimated, not published
    rest: list[int]  # from it on: served as any
    unrecovered: int  # samples between the resume seq and the first batch of ``rest``


class Recovery:
    """The resume points (:attr:`resume`, by rig), the rigs fed by their own catch-up
    subscriber (:attr:`catching`) and the messages not taken because they were
    estimated already (:attr:`skipped`, by rig). Written by the worker, the catch-up
    and the member check, read by the callbacks (one lock). :attr:`catching` is never
    changed in place but replaced under the lock: any thread may test or iterate it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.resume: dict[str, Progress] = {}
        self.catching: frozenset[str] = frozenset()
        self.skipped: Counter = Counter()  # rig -> messages estimated before, not taken
        self.missed: Counter = Counter()  # rig -> messages Zenoh said were missed for good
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
        cut at its resume point, which is then spent once a batch reaches past it (None:
        no resume point). A rig's catch-up hands its history on before its live
        messages, in order (:mod:`.history_fetch`): a gap between the point and the
        first batch past it is what the history could not cover."""
        point = self.resume.get(rig)
        if point is None:
            return None
        n = point.next_seq
        warm = [i for i, (s, k) in enumerate(zip(first_seqs, lengths, strict=True)) if s + k <= n]
        rest = [i for i in range(len(first_seqs)) if first_seqs[i] + lengths[i] > n]
        if not rest:
            return Split(warm, rest, 0)
        with self._lock:
            self.resume.pop(rig, None)
        return Split(warm, rest, max(0, first_seqs[rest[0]] - n))

    def start_catching(self, rig: str) -> bool:
        """``rig``'s messages come from its catch-up from now on; False if they did."""
        with self._lock:
            if rig in self.catching:
                return False
            self.catching = self.catching | {rig}
            return True

    def stop_catching(self, rigs) -> None:
        """The messages of ``rigs`` come from the shared subscription again."""
        with self._lock:
            self.catching = self.catching.difference(rigs)

    def forget(self, rig: str) -> None:
        """``rig`` is no longer ours: no resume point, no catch-up feed."""
        with self._lock:
            self.resume.pop(rig, None)
            self.catching = self.catching - {rig}


class CatchUp:
    """Gives each rig with a history that becomes ours (it appears, or we take it over)
    a catch-up of its own, from a thread of its own (a query and a declaration never
    wait in a Zenoh callback or the worker): it asks where the group's estimates of the
    rig ended, subscribes to the rig's live messages (they wait) and fetches its
    history (:class:`~.history_fetch.RigFetch`); the rig's messages come from it only
    from the request on (:attr:`Recovery.catching`)."""

    def __init__(
        self,
        session: zenoh.Session,
        group: str,
        recovery: Recovery,
        on_sample,
        log,
        max_payload: int = 1 << 20,
    ) -> None:
        self.session, self.group = session, group
        self.recovery, self.on_sample, self.log = recovery, on_sample, log
        self.max_payload = max_payload  # bytes: a larger message is not read for its seq
        self._subs: dict[str, object] = {}
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="derivscope-catch-up", daemon=True)
        self._thread.start()

    def request(self, rig: str, settle: bool = False) -> None:
        """Any thread: ``rig`` is ours and has a history; from now on its messages come
        from its catch-up."""
        if self.recovery.start_catching(rig):
            self._queue.put(("settle", rig) if settle else rig)

    def drop(self, rig: str) -> None:
        """``rig`` is ours no more: its catch-up subscription goes."""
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
                    self.recovery.stop_catching(settle)
            rigs = [j for j in jobs if isinstance(j, str)]
            rigs = [r for r in dict.fromkeys(rigs) if r not in self._subs]
            rigs = [r for r in rigs if r in self.recovery.catching]
            if rigs:
                try:
                    self._subscribe(rigs)
                except Exception as exc:  # noqa: BLE001 - the thread serves every later rig
                    self.log(f"catch-up of {', '.join(rigs)} failed: {exc!r}; taken live")
                    self.recovery.stop_catching(rigs)
            if None in jobs:
                return

    def _subscribe(self, rigs: list[str]) -> None:
        """Where the group's estimates of ``rigs`` ended (one query), then each one's
        catch-up."""
        try:
            known = ask_progress(self.session, self.group, "*" if len(rigs) > 1 else rigs[0])
        except Exception as exc:  # noqa: BLE001 - no answer: each rig from its history's start
            self.log(f"progress query failed: {exc!r}")
            known = {}
        self.recovery.set_resume({r: p for r, p in known.items() if r in rigs})
        self._fetch(rigs, known, "resumes from seq {} (estimated before)")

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
        rigs = [r for r in rigs if r in self.recovery.catching]
        self._fetch(rigs, known, "resumes from seq {}, where its owner stopped")

    def _fetch(self, rigs: list[str], known: dict[str, Progress], said: str) -> None:
        """Each rig's live subscription first (its messages wait), then each one's
        history, one rig at a time (histories asked for together lost replies); a line
        each on what came."""
        fetches = {}
        for rig in rigs:
            point = known.get(rig)
            since = None if point is None else point.at - WARM_UP_S
            fetch = RigFetch(self.session, rig, self.on_sample, point, since, self.max_payload)
            if self._declare(rig, fetch):
                fetches[rig] = fetch
        for rig, fetch in fetches.items():
            try:
                got = fetch.run(time.monotonic() + FETCH_S)
            except Exception as exc:  # noqa: BLE001 - one rig's catch-up never stops the rest
                self.log(f"[{rig}] history fetch failed: {exc!r}; taken live")
                fetch.give_up()
                continue
            point = known.get(rig)
            where = "" if point is None else said.format(point.next_seq) + ": "
            first = "" if got.first is None else f" from seq {got.first}"
            what = f"{got.history} messages{first}, {got.queries} queries in {got.elapsed:.2f} s"
            if got.complete and not got.shed:
                self.log(f"[{rig}] {where}its history came ({what})")
            else:
                shed = f"; {got.shed} live messages shed" if got.shed else ""
                self.log(f"[{rig}] {where}its history came incomplete ({what}{shed})")

    def _declare(self, rig: str, fetch: RigFetch) -> bool:
        """``rig``'s live subscription of its catch-up (its messages wait for the
        history); False (taken live from the shared subscription) if it could not be
        declared."""
        try:
            self._subs[rig] = self.session.declare_subscriber(position_key(rig), fetch.on_live)
            return True
        except Exception as exc:  # noqa: BLE001 - one rig's catch-up never stops the rest
            self.log(f"[{rig}] catch-up failed: {exc!r}; taken live")
            self.recovery.stop_catching([rig])
            return False
