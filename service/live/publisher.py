"""What the service publishes per rig: the estimates message of each segment and the
metrics message, on JSON publishers declared on first use.

With a history (``serve --history S``) each key's publisher is a Zenoh advanced one
keeping about its last ``S`` s of messages, so a listener that comes late fetches them
(a plain subscriber receives the same messages). Each estimates message carries, as its
Zenoh attachment, the seq after it and the group (:func:`~..core.progress.attachment`):
the rig's side learns from it how far the rig was estimated."""

from __future__ import annotations

import contextlib
import math
import time
from collections import Counter

import zenoh
from zenoh import ext

from estimators import Estimate
from plant.wire import PositionBatch

from ..core import messages
from ..core.config import ServiceConfig
from ..core.pipeline import MetricsReport
from ..core.progress import attachment

LEARNING_S = 1.0  # s after its declaration that a publisher may still be learning its matches
# The most samples one estimates message covers (about 330 bytes a sample with four
# methods: 33 kB). Zenoh drops a message that does not fit its transmit queue within
# its wait, whole and uncounted: a long merged segment (a service that fell behind, or
# a rig piped in flat out) goes out in messages that each fit one batch, and the
# service's session waits for room longer than Zenoh's default
# (:func:`~..core.zenoh_session.serving`). A subscriber too slow for its link still
# loses what its queue cannot hold, uncounted here.
MAX_MESSAGE_SAMPLES = 100


def metrics_message(config: ServiceConfig, rig: str, report: MetricsReport) -> dict:
    """The ``derivscope.metrics`` message of ``rig`` from its metrics ``report``."""
    msg = {
        "schema": messages.METRICS_SCHEMA,
        "rig": rig,
        "t": report.t,
        "seq": report.seq,
        "window": config.metrics_window,
        "steady_start": config.steady_start,
        "smoothed": {"window_s": config.smoothed_window, "delay_s": report.smoothed_delay},
        "methods": report.methods,
    }
    if report.loop is not None:
        msg["loop"] = report.loop
    return msg


class Publisher:
    """The lazily declared JSON publishers of one service member (``member``: the name
    the estimates carry), counting what goes out in ``counts``."""

    def __init__(
        self,
        session: zenoh.Session,
        member: str,
        counts: Counter,
        group: str = "derivscope",
        history: float = 0.0,
        log=lambda m: None,
    ) -> None:
        self.session = session
        self.member = member
        self.counts = counts
        self.group = group
        self.history = history  # s of messages each key keeps (0: plain publishers)
        self.log = log
        self._pubs: dict[str, zenoh.Publisher] = {}  # its matching status (and its puts)
        self._kept: dict[str, ext.AdvancedPublisher] = {}  # the puts, with a history
        self._learning: dict[str, float] = {}  # key -> until when its publisher learns

    def _put(self, key: str, payload: bytes, per_s: float, att: bytes | None = None) -> None:
        """``payload`` on ``key`` (about ``per_s`` messages a second: its history's
        size): through the key's publisher, except in its first :data:`LEARNING_S` s
        while it has no match (with a history: all of them), through the session, which
        already knows the subscribers (a new publisher's first puts are lost while it
        learns of them); past that, a key nobody subscribes to costs no more than any
        other."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(
                key, encoding=zenoh.Encoding.APPLICATION_JSON
            )
            if self.history > 0:
                self._keep(key, max(1, min(100_000, math.ceil(self.history * per_s))))
            self._learning[key] = time.monotonic() + LEARNING_S
        until = self._learning.get(key)
        if until is not None:
            # the advanced publisher (a history) has no matching status of its own: it
            # takes over once its learning time is up, even if the plain one matched
            learning = key in self._kept or not pub.matching_status.matching
            if time.monotonic() < until and learning:
                self.session.put(
                    key, payload, encoding=zenoh.Encoding.APPLICATION_JSON, attachment=att
                )
                return
            del self._learning[key]
        self._kept.get(key, pub).put(payload, attachment=att)

    def _keep(self, key: str, kept: int) -> None:
        """``key``'s advanced publisher keeping ``kept`` messages; a session that does
        not timestamp (a history is fetched by age) keeps none, said once."""
        try:
            self._kept[key] = ext.declare_advanced_publisher(
                self.session,
                key,
                encoding=zenoh.Encoding.APPLICATION_JSON,
                cache=ext.CacheConfig(max_samples=kept),
                publisher_detection=True,
            )
        except zenoh.ZError as exc:
            self.history = 0.0
            self.log(f"estimates and metrics keep no history: {exc}")

    def estimates(self, b: PositionBatch, estimates: dict, delays: dict[str, float]) -> None:
        """Every method's estimates of segment ``b``: one message, or one per
        :data:`MAX_MESSAGE_SAMPLES` samples of a longer segment, in order."""
        n = len(b)
        per_s = 1.0 / (min(n, MAX_MESSAGE_SAMPLES) * b.h) if b.h > 0 else 1.0
        key = messages.estimates_key(b.rig)
        for lo in range(0, max(n, 1), MAX_MESSAGE_SAMPLES):
            hi = min(n, lo + MAX_MESSAGE_SAMPLES)
            part = estimates if lo == 0 and hi == n else _samples(estimates, lo, hi)
            payload = messages.encode_estimates(
                b.rig, b.seq + lo, b.t[lo:hi], part, self.member, delays
            )
            self._put(key, payload, per_s, attachment(b.seq + hi, self.group))
            self.counts["estimates_out"] += len(estimates)
        self.counts["samples_in"] += n

    def metrics(self, rig: str, msg: dict, per_s: float = 10.0) -> None:
        """A metrics message (:func:`metrics_message`) of ``rig`` (about ``per_s`` a
        second)."""
        self._put(messages.metrics_key(rig), messages.encode_json(msg), per_s)
        self.counts["metrics_out"] += 1

    def close(self) -> None:
        """Undeclare every publisher."""
        for p in [*self._kept.values(), *self._pubs.values()]:
            with contextlib.suppress(Exception):
                p.undeclare()
        self._pubs.clear()
        self._kept.clear()


def _samples(estimates: dict, lo: int, hi: int) -> dict[str, Estimate]:
    """Every method's estimates of samples ``[lo, hi)`` of a segment (views)."""
    return {
        name: Estimate(e.position[lo:hi], e.velocity[lo:hi], e.acceleration[lo:hi])
        for name, e in estimates.items()
    }
