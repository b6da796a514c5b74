"""Stream a source's samples over Zenoh, paced against absolute deadlines."""

from __future__ import annotations

import contextlib
import math
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import zenoh
from zenoh import ext

from . import wire
from .params import HISTORY_RANGE
from .sources import Source

UNASKED_AFTER = 5.0  # s matched without a service asking what a rig is: none serves it
HEARTBEAT = 0.5  # s: a rig with a history says its last message's number this often


@dataclass
class PublishStats:
    messages: int = 0
    samples: int = 0  # per rig (the most of any: a DAQ that loses samples loses its own)
    total: int = 0  # samples of every rig
    elapsed: float = 0.0  # wall seconds from the first deadline's origin
    max_lag: float = 0.0  # worst lateness of a batch behind its deadline (s)
    unseen: int = 0  # samples (all rigs) published while no subscriber matched
    info_errors: int = 0  # info queries that could not be answered
    ends: dict[str, int] = field(default_factory=dict)  # rig -> the seq after its last sample


def wait_for_subscribers(
    publishers: list[zenoh.Publisher], timeout: float, stop: threading.Event
) -> bool:
    """Block until every publisher has a matching subscriber (or ``timeout`` s, or stop)."""
    deadline = time.monotonic() + timeout
    while not stop.is_set():
        if all(p.matching_status.matching for p in publishers):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return False


class _LossWatch:
    """Says when nobody receives the samples (Zenoh's matching status, checked at most
    every 0.1 s) and how many went unseen: "no service for 7.1 s: 7050 samples unseen".
    And when a subscriber matches but no service asks what a rig is within
    :data:`UNASKED_AFTER` s (a service asks each rig it serves, at its first samples):
    none serves that rig, e.g. because an access control refuses its samples, silently
    on the rig's side (said once)."""

    def __init__(
        self,
        pub: zenoh.Publisher,
        log: Callable[[str], None],
        rigs: list[str],
        asked: set[str],
        history: float = 0.0,
    ) -> None:
        self.pub, self.log = pub, log
        self.history = history  # s of messages each rig keeps for a service that comes
        self.rigs, self.asked = rigs, asked  # (asked: filled by the info queryables)
        self.total = 0
        self.pending = 0  # samples since the last check
        self.since: float | None = None  # when the current loss began
        self.lost = 0  # samples of the current loss
        self.next_check = 0.0
        self.matched_since: float | None = None
        self.said_unasked = False

    def batch(self, samples: int) -> None:
        self.pending += samples
        now = time.monotonic()
        if now < self.next_check:
            return
        self.next_check = now + 0.1
        matched = self.pub.matching_status.matching
        if not matched:
            if self.since is None:
                self.since = now
                self.log("no service receives the samples (no matching subscriber)")
            self.lost += self.pending
            self.total += self.pending
            self.matched_since = None
        else:
            if self.since is not None:
                self._report(now)
            if self.matched_since is None:
                self.matched_since = now
            elif now - self.matched_since >= UNASKED_AFTER and not self.said_unasked:
                self._say_unasked()
        self.pending = 0

    def _say_unasked(self) -> None:
        unasked = [r for r in self.rigs if r not in self.asked]
        if unasked:
            self.said_unasked = True
            names = rig_names(unasked)
            self.log(
                f"no service serves {names}: a subscriber matches, but none asked what the "
                f"rig is in {UNASKED_AFTER:g} s (in a secured deployment: its access control "
                "refuses this identity's samples for that rig)"
            )

    def _report(self, now: float) -> None:
        gone = now - self.since
        kept = (
            f" (within the rigs' {self.history:g} s history: a service that comes back "
            "fetches them)"
            if gone <= self.history
            else f" (the rigs keep the last {self.history:g} s of them)"
            if self.history > 0
            else ""
        )
        self.log(f"no service for {gone:.1f} s: {self.lost} samples unseen{kept}")
        self.since, self.lost = None, 0

    def end(self) -> None:
        if self.since is not None:  # the samples since the last check share its fate
            self.lost += self.pending
            self.total += self.pending
            self._report(time.monotonic())


def rig_names(rigs: list[str], most: int = 5) -> str:
    """``rigs`` named in a line: the first ``most``, then how many more."""
    more = f" and {len(rigs) - most} more" if rigs[most:] else ""
    return ", ".join(rigs[:most]) + more


def _info_replier(
    key: str, info: dict, stats: PublishStats, asked: set[str]
) -> Callable[[zenoh.Query], None]:
    payload = wire.encode_info(info)
    rig = info["rig"]

    def reply(query: zenoh.Query) -> None:
        try:
            asked.add(rig)
            query.reply(key, payload, encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception:  # noqa: BLE001 - a callback must never raise into Zenoh
            stats.info_errors += 1  # the asker times out and shows no info

    return reply


def check_pacing(batch: int, speed: float) -> None:
    """ValueError for a batch size or speed the publisher cannot use."""
    if not (isinstance(batch, int) and 1 <= batch <= 100_000):
        raise ValueError(f"--batch must be an integer in [1, 100000], got {batch!r}")
    if not (math.isfinite(speed) and speed >= 0):
        raise ValueError(f"--speed must be >= 0 (0 = as fast as possible), got {speed!r}")


def publish(
    source: Source,
    session: zenoh.Session,
    batch: int = 10,
    speed: float = 1.0,
    stop: threading.Event | None = None,
    wait: float = math.inf,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
    history: float | dict[str, float] = 0.0,
    drain: Callable[[dict[str, int], set[str], threading.Event], None] | None = None,
) -> PublishStats:
    """Publish every rig of ``source`` on ``derivscope/rig/<rig>/position``.

    ``speed`` is the multiple of real time (0: as fast as possible). What the source
    reads for ``batch`` sampling periods leaves when its last sample exists: at ``start
    + t_last / speed`` (``t_last`` its sample time), so pacing never drifts. Holds a
    liveliness token per rig while it runs, and answers queries on
    ``derivscope/rig/<rig>/info`` with what the rig is (``source.info(rig)``,
    :func:`wire.encode_info`).

    ``history`` > 0 (s; or per rig, by name: a rig not named keeps none): each rig
    publishes through a Zenoh advanced publisher that keeps its last ``history`` s of
    messages (at the source's nominal rate) for a subscriber
    that asks (a service that starts late or comes back), detects its subscribers'
    misses (a heartbeat every :data:`HEARTBEAT` s) and announces itself; a plain
    subscriber receives the same messages. Its samples carry Zenoh timestamps when the
    session timestamps (a history fetched by age needs them).

    ``drain(ends, asked, stop)``, if given, is called after the last sample while every
    entity is still declared (a history can still be fetched): ``ends`` each rig's seq
    after its last sample, ``asked`` the rigs a service asked what they are (it grows);
    it returns when the rig may close (a session closed at once loses what its transmit
    queue still holds).
    """
    check_pacing(batch, speed)
    histories = (
        {r: history.get(r, 0.0) for r in source.rig_ids}
        if isinstance(history, dict)
        else dict.fromkeys(source.rig_ids, history)
    )
    for s in histories.values():
        check_history(s)
    longest = max(histories.values(), default=0.0)
    stop = stop or threading.Event()
    stats = PublishStats()
    asked: set[str] = set()  # the rigs a service asked about
    h = source.h
    if h is None:  # (a piped log's period is known from its first samples only)
        h = HISTORY_H
        if longest > 0:
            log(
                f"the nominal period is not known yet: the history keeps "
                f"{cached_messages(longest, h, batch)} messages ({longest:g} s at "
                f"h = {h * 1e3:g} ms; --h sizes it)"
            )
    kept = {r: cached_messages(s, h, batch) for r, s in histories.items()}
    with _declared(source, session, stats, asked, kept) as (pubs, probes):
        if wait > 0:
            log(f"waiting for a subscriber on {wire.POSITION_KEYS} ...")
            if not wait_for_subscribers(list(probes.values()), wait, stop) and not stop.is_set():
                log(f"no subscriber after {wait:g} s; publishing anyway")
        start = time.monotonic()
        shortest = min(histories.values(), default=0.0)  # (what every rig still holds)
        loss = _LossWatch(probes[source.rig_ids[0]], log, source.rig_ids, asked, shortest)
        for block in source.messages(batch):
            if stop.is_set() or not _paced(block, start, speed, stop, stats):
                break
            per_rig: dict[str, int] = {}
            for b, payload in block:
                pubs[b.rig].put(payload)
                stats.messages += 1
                per_rig[b.rig] = per_rig.get(b.rig, 0) + len(b)
                stats.ends[b.rig] = b.seq + len(b)
            stats.samples += max(per_rig.values())
            stats.total += sum(per_rig.values())
            loss.batch(sum(per_rig.values()))
        loss.end()
        stats.unseen = loss.total
        stats.elapsed = time.monotonic() - start
        if drain is not None and not stop.is_set():
            drain(dict(stats.ends), asked, stop)
    return stats


HISTORY_H = 1e-3  # s: the period a history is sized for when the source's is not known yet


def check_history(history: float) -> None:
    """ValueError for a history length the publisher cannot keep."""
    lo, hi = HISTORY_RANGE
    if not (math.isfinite(history) and lo <= history <= hi):
        raise ValueError(f"--history must be in [{lo:g}, {hi:g}] s (0: none), got {history!r}")


def cached_messages(history: float, h: float, batch: int) -> int:
    """Messages a rig keeps for ``history`` s at one message of ``batch`` samples every
    ``batch h`` s (0: no history)."""
    if history <= 0:
        return 0
    return max(1, math.ceil(history / (batch * h)))


@contextlib.contextmanager
def _declared(
    source: Source,
    session: zenoh.Session,
    stats: PublishStats,
    asked: set[str],
    kept: dict[str, int],
) -> Iterator[tuple[dict, dict[str, zenoh.Publisher]]]:
    """Each rig's publisher (an advanced one keeping ``kept[rig]`` messages, or a plain
    one for none) with a plain one beside it for its matching status (an advanced publisher
    has none), its info queryable and its liveliness token, in that order (who sees a
    rig alive can ask what it is); every entity declared is undeclared on the way out,
    whatever fails."""
    with contextlib.ExitStack() as declared:
        pubs: dict = {}
        probes: dict[str, zenoh.Publisher] = {}
        qos = {
            "encoding": zenoh.Encoding.APPLICATION_JSON,
            "congestion_control": zenoh.CongestionControl.BLOCK,
            "reliability": zenoh.Reliability.RELIABLE,
        }
        for rig in source.rig_ids:
            key = wire.position_key(rig)
            probes[rig] = session.declare_publisher(key, **qos)
            declared.callback(probes[rig].undeclare)
            if kept[rig]:
                pubs[rig] = ext.declare_advanced_publisher(
                    session,
                    key,
                    **qos,
                    cache=ext.CacheConfig(max_samples=kept[rig]),
                    sample_miss_detection=ext.MissDetectionConfig(
                        heartbeat=HEARTBEAT, sporadic_heartbeat=None
                    ),
                    publisher_detection=True,
                )
                declared.callback(pubs[rig].undeclare)
            else:
                pubs[rig] = probes[rig]
        for rig in source.rig_ids:
            info = source.info(rig)
            if info is None:  # (a source that says nothing of a rig answers no query)
                continue
            key = wire.info_key(rig)
            replier = _info_replier(key, info, stats, asked)
            declared.callback(session.declare_queryable(key, replier).undeclare)
        for rig in source.rig_ids:
            declared.callback(session.liveliness().declare_token(wire.alive_key(rig)).undeclare)
        yield pubs, probes


def _paced(
    block: list[tuple[wire.PositionBatch, bytes]],
    start: float,
    speed: float,
    stop: threading.Event,
    stats: PublishStats,
) -> bool:
    """Wait until the last sample of ``block``'s batches exists (``start + t_last / speed``, its
    own sample time; at once for ``speed`` 0, or when late: the lag is kept); False if
    stopped meanwhile."""
    if speed <= 0:
        return True
    due = start + max(float(b.t[-1]) for b, _ in block) / speed
    now = time.monotonic()
    if due > now:
        return not stop.wait(due - now)
    stats.max_lag = max(stats.max_lag, now - due)
    return True
