"""The bounded hand-off between Zenoh's callback threads and the service's worker.

Bounded in messages and in bytes: when either bound would be exceeded the incoming
message is shed (tail drop) and counted against the rig its key names, so the
backlog, and with it latency and memory, is bounded by the queue's size, never by the
length of the run. Two fair shares keep one rig from crowding out the others:

* no rig may hold more than 1/:data:`SHARE` of either bound;
* while the worker is busy (it says so: :attr:`Intake.metering`) or the queue is
  (:data:`BUSY_SHARE` of a rig's share or more queued), a rig that sends more than
  :data:`RATE_MARGIN` times its declared rate is shed first. A
  rig within its declared rate ``1/h`` samples/s sends at most ``1/h`` messages/s (a
  message holds one sample or more), so its messages are metered by a token bucket
  filled at ``RATE_MARGIN / h`` messages/s and holding :data:`RATE_BURST` s of them.
  An idle worker meters nothing: a replay published flat out is not held back while
  the worker keeps up. Messages fetched from a rig's history (:attr:`Item.recovered`)
  are a catch-up, not a flood: they are not metered, and keep both bounds. A history
  that arrives faster than the worker takes it waits in a backlog of its rig (bounded
  in all by :data:`BACKLOG` times the queue's bounds) and enters the queue at most a
  share per pass; the rig's later messages queue behind it, in order.

Every shed message is counted against the rig its key names, with its reason
(:class:`ShedReason`). The worker takes everything queued in one call.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from enum import StrEnum

from plant.wire import RIG_ID, rig_from_key

from ..core.kinds import ItemKind

SHARE = 8  # one rig may hold at most 1/SHARE of the queue's messages and of its bytes
BUSY_SHARE = 0.25  # the queue is busy from this fraction of a rig's share queued
RATE_MARGIN = 2.0  # a busy queue meters a rig at this many times its declared rate
RATE_BURST = 1.0  # s: the bucket holds this long a run of messages at the metered rate
RATE_TABLE = 1024  # rigs metered at most (a rig beyond it keeps its queue share only)
BACKLOG = 4  # the histories waiting for the queue: at most this many times its bounds


class ShedReason(StrEnum):
    QUEUE_FULL = "queue full"
    RIG_SHARE = "over its share of the queue"
    OVER_RATE = "over its declared rate while the service is busy"
    STOPPED = "the service stopped before they were handled"


_ROOM = (ShedReason.QUEUE_FULL, ShedReason.RIG_SHARE)  # a history waits for these


class RateBucket:
    """A token bucket of messages: filled at ``rate`` messages/s up to ``rate *
    RATE_BURST``; each message takes one token (the level never goes below 0)."""

    __slots__ = ("rate", "level", "at")

    def __init__(self, rate: float, now: float) -> None:
        self.rate = rate
        self.level = rate * RATE_BURST
        self.at = now

    def take(self, now: float) -> bool:
        """One message at ``now`` (s): True if a token was there."""
        if now > self.at:
            self.level = min(self.rate * RATE_BURST, self.level + (now - self.at) * self.rate)
            self.at = now
        if self.level >= 1.0:
            self.level -= 1.0
            return True
        return False


@dataclass(slots=True)
class Item:
    kind: ItemKind
    key: str
    payload: bytes = b""
    arrival: float = 0.0  # time.monotonic() when the callback ran
    alive: bool = True
    request: object = None  # VARIANT: the Zenoh query the worker answers
    rig: str | None = None  # SAMPLE: the rig its key names (its share of the queue)
    oversize: int = 0  # SAMPLE: bytes of a payload over the cap (not copied: refused)
    recovered: bool = False  # SAMPLE: fetched from the rig's history, not live


class Intake:
    """A FIFO of :class:`Item` with a bound on messages and on payload bytes."""

    def __init__(self, max_messages: int = 8192, max_bytes: int = 64 << 20) -> None:
        if max_messages < 1 or max_bytes < 1:
            raise ValueError("the queue bounds must be >= 1")
        self.max_messages = max_messages
        self.max_bytes = max_bytes
        self._items: deque[Item] = deque()
        self._bytes = 0
        self._cond = threading.Condition()
        self._waiting = False
        self._closed = False
        self._shed: Counter = Counter()  # (rig or "?", ShedReason) -> shed since last take
        self.shed_total = 0
        self.peak_messages = 0
        self.share_messages = max(1, max_messages // SHARE)
        self.share_bytes = max(1, max_bytes // SHARE)
        self._held: dict[str, list[int]] = {}  # rig -> [messages, bytes] queued now
        self.busy_messages = max(1, int(self.share_messages * BUSY_SHARE))
        self._buckets: dict[str, RateBucket] = {}  # rig -> its declared rate's meter
        self.metering = False  # set by the worker while it is busy serving several rigs
        self._backlog: dict[str, deque[Item]] = {}  # rig -> its history waiting for room
        self._backlog_size = [0, 0]  # messages, bytes in all the backlogs
        self._recovering: set[str] = set()  # rigs with history messages queued now

    def declare_rate(self, rig: str, h: float) -> None:
        """Rig ``rig`` samples every ``h`` s (its accepted ``h``): meter it from now."""
        if not (h > 0 and math.isfinite(h)):
            return
        rate = RATE_MARGIN / h
        known = self._buckets.get(rig)
        if known is not None and known.rate == rate:
            return  # (called for every rig served in a pass: unchanged, no lock taken)
        with self._cond:
            bucket = self._buckets.get(rig)
            if bucket is not None:
                bucket.rate = rate
            elif len(self._buckets) < RATE_TABLE:
                self._buckets[rig] = RateBucket(rate, time.monotonic())

    def put(self, item: Item) -> bool:
        """Queue ``item``; False (and counted) when it had to be shed or we are closed."""
        n = len(item.payload)
        with self._cond:
            if self._closed and item.kind != ItemKind.SAMPLE:
                return False
            # liveliness changes are tiny and must not be lost: they may use a second bound
            limit = self.max_messages if item.kind == ItemKind.SAMPLE else 2 * self.max_messages
            held = self._held.get(item.rig) if item.rig is not None else None
            bucket = self._buckets.get(item.rig) if item.rig is not None else None
            reason = None
            if self._closed:
                reason = ShedReason.STOPPED
            elif len(self._items) >= limit or self._bytes + n > self.max_bytes:
                reason = ShedReason.QUEUE_FULL
            elif held is not None and (
                held[0] >= self.share_messages or held[1] + n > self.share_bytes
            ):
                reason = ShedReason.RIG_SHARE
            elif (
                bucket is not None
                and not item.recovered
                and not bucket.take(item.arrival)
                and (self.metering or len(self._items) >= self.busy_messages)
            ):
                reason = ShedReason.OVER_RATE
            # its rig's history still waits (in order), or fills the rig's share now
            behind = item.rig in self._backlog
            catching_up = item.recovered or item.rig in self._recovering
            if reason is not ShedReason.STOPPED and (behind or (catching_up and reason in _ROOM)):
                return self._wait_for_room(item, n)
            if item.recovered:
                self._recovering.add(item.rig)
            if reason is not None:
                self._count_shed(item, reason)
                return False
            if item.rig is not None:
                if held is None:
                    self._held[item.rig] = [1, n]
                else:
                    held[0] += 1
                    held[1] += n
            self._items.append(item)
            self._bytes += n
            if len(self._items) > self.peak_messages:
                self.peak_messages = len(self._items)
            if self._waiting:
                self._cond.notify()
        return True

    def _wait_for_room(self, item: Item, n: int) -> bool:
        """Lock held: ``item`` (a history's, or one behind it) into its rig's backlog;
        False (shed, counted as a full queue) past the backlogs' bound."""
        size = self._backlog_size
        if size[0] >= BACKLOG * self.max_messages or size[1] + n > BACKLOG * self.max_bytes:
            self._count_shed(item, ShedReason.QUEUE_FULL)
            return False
        self._backlog.setdefault(item.rig, deque()).append(item)
        size[0] += 1
        size[1] += n
        return True

    def _refill(self) -> None:
        """Lock held: each backlog's oldest messages into the queue, up to the rig's
        share and the queue's bounds."""
        for rig in list(self._backlog):
            waiting = self._backlog[rig]
            held = self._held.setdefault(rig, [0, 0])
            while waiting:
                n = len(waiting[0].payload)
                full = len(self._items) >= self.max_messages or self._bytes + n > self.max_bytes
                if full or held[0] >= self.share_messages or held[1] + n > self.share_bytes:
                    break
                self._items.append(waiting.popleft())
                self._bytes += n
                held[0] += 1
                held[1] += n
                self._backlog_size[0] -= 1
                self._backlog_size[1] -= n
            if not waiting:
                del self._backlog[rig]

    def take(self, timeout: float) -> list[Item] | None:
        """Everything queued (waiting up to ``timeout`` s for something); None once
        closed and empty. The backlogs then fill the queue for the next call."""
        with self._cond:
            if not self._items and self._backlog:
                self._refill()
            if not self._items and not self._closed:
                self._waiting = True
                self._cond.wait(timeout)
                self._waiting = False
            if not self._items:
                return None if self._closed else []
            items = list(self._items)
            self._items.clear()
            self._bytes = 0
            self._held.clear()
            self._recovering = set(self._backlog)
            self._refill()
            return items

    def _count_shed(self, item: Item, reason: ShedReason) -> None:
        rig = rig_from_key(item.key)
        self._shed[(rig if rig and RIG_ID.match(rig) else "?", reason)] += 1
        self.shed_total += 1

    def take_shed(self) -> Counter:
        """Messages shed since the last call, per ``(rig, ShedReason)`` (``"?"``: a key
        that names no valid rig)."""
        with self._cond:
            shed, self._shed = self._shed, Counter()
            return shed

    def close(self) -> None:
        """Refuse further items (they are counted as shed); wake the worker."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def drop_all(self) -> Counter:
        """Shed everything still queued (at shutdown past its deadline)."""
        with self._cond:
            for item in self._items:
                if item.kind == ItemKind.SAMPLE:
                    self._count_shed(item, ShedReason.STOPPED)
            for waiting in self._backlog.values():
                for item in waiting:
                    self._count_shed(item, ShedReason.STOPPED)
            self._items.clear()
            self._bytes = 0
            self._held.clear()
            self._backlog.clear()
            self._backlog_size = [0, 0]
        return self.take_shed()

    def size(self) -> tuple[int, int]:
        """Messages and bytes queued now."""
        return len(self._items), self._bytes

    def oldest_age(self) -> float:
        """Seconds the oldest queued message has waited (0 when empty)."""
        try:
            return max(0.0, time.monotonic() - self._items[0].arrival)
        except IndexError:
            return 0.0
