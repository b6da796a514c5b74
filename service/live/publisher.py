"""What the service publishes per rig: the estimates message of each segment and the
metrics message, on JSON publishers declared on first use."""

from __future__ import annotations

import contextlib
import time
from collections import Counter

import zenoh

from plant.wire import PositionBatch

from ..core import messages
from ..core.config import ServiceConfig
from ..core.pipeline import MetricsReport

LEARNING_S = 1.0  # s after its declaration that a publisher may still be learning its matches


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
    ) -> None:
        self.session = session
        self.member = member
        self.counts = counts
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._learning: dict[str, float] = {}  # key -> until when its publisher learns

    def _put(self, key: str, payload: bytes) -> None:
        """``payload`` on ``key``: through the key's publisher, except in its first
        :data:`LEARNING_S` s while it has no match, through the session, which already
        knows the subscribers (a new publisher's first puts are lost while it learns of
        them); past that, a key nobody subscribes to costs no more than any other."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(
                key, encoding=zenoh.Encoding.APPLICATION_JSON
            )
            self._learning[key] = time.monotonic() + LEARNING_S
        until = self._learning.get(key)
        if until is not None:
            if time.monotonic() < until and not pub.matching_status.matching:
                self.session.put(key, payload, encoding=zenoh.Encoding.APPLICATION_JSON)
                return
            del self._learning[key]
        pub.put(payload)

    def estimates(self, b: PositionBatch, estimates: dict, delays: dict[str, float]) -> None:
        """Every method's estimates of segment ``b``, one message."""
        payload = messages.encode_estimates(b.rig, b.seq, b.t, estimates, self.member, delays)
        self._put(messages.estimates_key(b.rig), payload)
        self.counts["samples_in"] += len(b)
        self.counts["estimates_out"] += len(estimates)

    def metrics(self, rig: str, msg: dict) -> None:
        """A metrics message (:func:`metrics_message`) of ``rig``."""
        self._put(messages.metrics_key(rig), messages.encode_json(msg))
        self.counts["metrics_out"] += 1

    def close(self) -> None:
        """Undeclare every publisher."""
        for p in self._pubs.values():
            with contextlib.suppress(Exception):
                p.undeclare()
        self._pubs.clear()
