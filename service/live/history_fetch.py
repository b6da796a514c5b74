"""One rig's catch-up: its live messages wait while its history is fetched from the rig's
cache with plain queries, checked to run without a gap from the resume point up to the
first live message (asked again for what is missing), then everything goes on in order:
the history, the live messages that waited, the live ones as they come.

The rig's cache is the queryable of its Zenoh advanced publisher
(``<key>/@adv/**``; its replies carry the key of the samples, so a query accepts any
key); ``_time=[T..]`` asks for the messages published from ``T`` on (the samples' Zenoh
timestamps, the rig's clock) and ``_max=N`` for the newest ``N`` at most.
"""

from __future__ import annotations

import datetime
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from plant import wire

from ..core.progress import Progress

FETCH_S = 6.0  # s a rig's catch-up asks for its history at most
QUERY_TIMEOUT = 2.0  # s one query of the cache waits for its replies
RETRY_PAUSE = 0.2  # s between two queries of the same history
FETCH_MESSAGES = 8192  # messages of one rig at most: the history's newest, and live ones held


@dataclass(slots=True)
class _Message:
    seq: int  # the first sample's
    n: int  # samples
    at: float | None  # unix s it was published (its Zenoh timestamp; None: none)
    sample: zenoh.Sample


@dataclass(slots=True)
class Fetched:
    """What a rig's catch-up handed on."""

    history: int = 0  # messages of its history
    first: int | None = None  # the first one's seq
    queries: int = 0
    complete: bool = False  # from the resume point to the first live message, no gap
    shed: int = 0  # live messages past :data:`FETCH_MESSAGES` held (not handed on)
    elapsed: float = 0.0  # s from the first query until everything went on


def timestamp_unix(ts: zenoh.Timestamp | None) -> float | None:
    """A Zenoh timestamp as unix s (None: none)."""
    return None if ts is None else ts.get_time_as_ntp64().as_secs_f64()


def _rfc3339(unix: float) -> str:
    t = datetime.datetime.fromtimestamp(unix, datetime.UTC)
    return t.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def covered(msgs: list[_Message], start: int | None, end: int | None) -> int | None:
    """The seq up to which ``msgs`` (sorted by seq, one per seq) run without a gap from
    ``start`` (None: their first), or None if none holds ``start``; past ``end`` (None:
    no end) nothing is needed."""
    reach: int | None = None
    for m in msgs:
        if reach is None:
            if start is None or m.seq <= start < m.seq + m.n:
                reach = m.seq + m.n
        elif m.seq <= reach:
            reach = max(reach, m.seq + m.n)
        else:
            break
        if end is not None and reach is not None and reach >= end:
            break
    return reach


class RigFetch:
    """``rig``'s catch-up (``point``: where its estimates resume, None: from its
    history's start; ``since``: unix s, the oldest message wanted, on the rig's clock).
    :meth:`on_live` is the callback of the rig's own live subscription (declared before
    :meth:`run`); ``forward`` takes each message, in order."""

    def __init__(
        self,
        session: zenoh.Session,
        rig: str,
        forward: Callable[[zenoh.Sample], None],
        point: Progress | None,
        since: float | None,
        max_payload: int = 1 << 20,
    ) -> None:
        self.session, self.rig, self.forward = session, rig, forward
        self.point, self.since = point, since
        self.max_payload = max_payload
        self.key = wire.position_key(rig)
        self._lock = threading.Lock()
        self._passing = False  # the history went on: live messages go on as they come
        self._live: list[tuple[int | None, zenoh.Sample]] = []  # (seq, sample) held
        self.result = Fetched()

    def _seq(self, sample: zenoh.Sample) -> tuple[int, int] | None:
        try:
            b = wire.decode_position(sample.payload.to_bytes(), self.rig, self.max_payload)
        except wire.WireError:
            return None  # (refused by the worker, named)
        return b.seq, len(b)

    def on_live(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: a live message of the rig, held until the history went on."""
        if not self._passing:
            with self._lock:
                if not self._passing:
                    if len(self._live) >= FETCH_MESSAGES:
                        self.result.shed += 1
                        return
                    got = self._seq(sample)
                    self._live.append((None if got is None else got[0], sample))
                    return
        self.forward(sample)

    def _first_live(self) -> int | None:
        with self._lock:
            return next((s for s, _ in self._live if s is not None), None)

    def _query(self, since: float | None) -> list[_Message]:
        params = [f"_max={FETCH_MESSAGES}"]
        if since is not None:
            params.append(f"_time=[{_rfc3339(since)}..]")
        out = []
        replies = self.session.get(
            f"{self.key}/@adv/**?{';'.join(params)}",
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            accept_replies=zenoh.ReplyKeyExpr.ANY,
            timeout=QUERY_TIMEOUT,
        )
        for reply in replies:
            s = reply.ok
            if s is None or str(s.key_expr) != self.key:
                continue
            got = self._seq(s)
            if got is not None:
                out.append(_Message(got[0], got[1], timestamp_unix(s.timestamp), s))
        self.result.queries += 1
        return out

    def run(self, deadline: float) -> Fetched:
        """Fetch the history until it reaches from the resume point to the first live
        message, or the cache shows it no longer holds the resume point (its oldest
        message lies past it, and it runs on from there without a gap), or two queries
        bring it no further, or ``deadline`` (monotonic s); then hand everything on, in
        order."""
        start = None if self.point is None else self.point.next_seq
        began = time.monotonic()
        got: dict[int, _Message] = {}
        since, idle, reached = self.since, 0, None
        while True:
            answer = sorted(self._query(since), key=lambda m: m.seq)
            for m in answer:
                got.setdefault(m.seq, m)
            msgs = sorted(got.values(), key=lambda m: m.seq)
            end = self._first_live()
            bottom = start if start is not None else (msgs[0].seq if msgs else None)
            reach = covered(msgs, bottom, end)
            if reach is not None and (end is None or reach >= end):
                self.result.complete = True
                break
            if reach is None and answer and start is not None and answer[0].seq > start:
                top = covered(answer, None, end)  # (the cache's own oldest on)
                if end is None or (top is not None and top >= end):
                    break  # it no longer holds the resume point: asking again brings no more
            idle = idle + 1 if reach == reached else 0
            reached = reach
            if idle >= 2 or time.monotonic() + RETRY_PAUSE >= deadline:
                break
            time.sleep(RETRY_PAUSE)
            if reach is not None:  # ask again from the first gap on only
                last = max((m for m in msgs if m.seq < reach), key=lambda m: m.seq)
                if last.at is not None:
                    since = last.at
        self._hand_on(sorted(got.values(), key=lambda m: m.seq))
        self.result.elapsed = time.monotonic() - began
        return self.result

    def give_up(self) -> None:
        """No history: the held live messages go on, and the next ones as they come."""
        self._hand_on([])

    def _hand_on(self, msgs: list[_Message]) -> None:
        end = self._first_live()
        history = [m for m in msgs if end is None or m.seq < end]
        for m in history:
            self.forward(m.sample)
        with self._lock:  # the held live messages, then live ones as they come
            if end is None:  # none came yet: what the history already holds is not taken
                top = max((m.seq + m.n for m in history), default=None)
                live = [s for q, s in self._live if top is None or q is None or q >= top]
            else:
                live = [s for _, s in self._live]
            for s in live:
                self.forward(s)
            self._live.clear()
            self._passing = True
        self.result.history = len(history)
        self.result.first = history[0].seq if history else None
