"""`serve --prometheus [[HOST:]PORT]`: the status as Prometheus metrics.

Served by ``prometheus-client``'s HTTP server on 127.0.0.1 by default. Nothing is
counted twice: every scrape reads the service's status snapshot (the same figures the
status queryable answers) and the arrival-to-publication latency histogram the worker
keeps, so a scrape costs the worker nothing.
"""

from __future__ import annotations

import bisect
import socketserver
import threading
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from prometheus_client import CollectorRegistry, make_wsgi_app
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
)

from ..core.kinds import RigState
from ..core.messages import REJECT_KINDS

DEFAULT_PORT = 9464
#: latency buckets, s: batch-1 latencies are ~1 ms, a service that gathers 20-300 ms
LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
RIG_STATES = (RigState.ONLINE, RigState.OFFLINE, RigState.STALE)


class LatencyHistogram:
    """Counts of latencies (s) per bucket of :data:`LATENCY_BUCKETS`, their sum and
    count; written by the worker only (one bisect per message)."""

    def __init__(self) -> None:
        self.counts = [0] * (len(LATENCY_BUCKETS) + 1)  # the last: above every bound
        self.total = 0.0

    def add(self, seconds: float) -> None:
        self.counts[bisect.bisect_left(LATENCY_BUCKETS, seconds)] += 1
        self.total += seconds

    def cumulative(self) -> list[tuple[str, int]]:
        """``[(le, count <= le), ..., ("+Inf", n)]``, as Prometheus wants them."""
        out, running = [], 0
        for bound, c in zip(LATENCY_BUCKETS, self.counts, strict=False):
            running += c
            out.append((repr(bound), running))
        out.append(("+Inf", running + self.counts[-1]))
        return out


class StatusCollector:
    """A ``prometheus-client`` collector over a :class:`~.service.Service`."""

    def __init__(self, service) -> None:
        self.service = service

    def collect(self):
        s = self.service.status()
        yield from _counters(s)
        yield from _per_rig(s.get("rigs", {}))
        yield from _gauges(s)
        hist = self.service.latency_hist
        member = s.get("name", "")
        yield HistogramMetricFamily(
            "derivscope_latency_seconds",
            f"arrival to estimates published, per position message (member {member})",
            buckets=hist.cumulative(),
            sum_value=hist.total,
        )


def _counters(s: dict):
    """The service's totals and its rejections by kind."""

    def counter(name: str, doc: str, value: float) -> CounterMetricFamily:
        return CounterMetricFamily(f"derivscope_{name}", doc, value=value)

    yield counter("samples_in", "position samples estimated", s["samples_in"])
    yield counter("messages_in", "position messages handled", s["messages_in"])
    yield counter("estimates_out", "method estimates published", s["estimates_out"])
    yield counter("metrics_out", "metrics messages published", s["metrics_out"])
    yield counter(
        "internal_errors",
        "errors in the worker's housekeeping, status or recording hand-over (served on)",
        s.get("internal_errors", 0),
    )
    if s.get("recording") is not None:
        yield counter(
            "recording_dropped",
            "items the recording fell too far behind to take (the stream was served)",
            s["recording"].get("dropped", 0),
        )
    rejected = CounterMetricFamily(
        "derivscope_rejected", "position messages rejected, by kind", labels=["kind"]
    )
    for kind in REJECT_KINDS:
        rejected.add_metric([kind], s["rejected"].get(kind, 0))
    yield rejected


def _per_rig(rigs: dict):
    """Samples and rejections per rig, and the rigs by state."""
    per_rig = CounterMetricFamily(
        "derivscope_rig_samples", "samples estimated per rig", labels=["rig"]
    )
    per_rig_bad = CounterMetricFamily(
        "derivscope_rig_rejected", "messages rejected per rig and kind", labels=["rig", "kind"]
    )
    states = {state: 0 for state in RIG_STATES}
    for rig, r in rigs.items():
        per_rig.add_metric([rig], r.get("samples", 0))
        for kind, n in (r.get("rejected") or {}).items():
            per_rig_bad.add_metric([rig, kind], n)
        state = r.get("state", RigState.ONLINE)
        states[state] = states.get(state, 0) + 1
    yield per_rig
    yield per_rig_bad
    by_state = GaugeMetricFamily("derivscope_rigs", "rigs by state", labels=["state"])
    for state, n in states.items():
        by_state.add_metric([state], n)
    yield by_state


def _gauges(s: dict):
    """The queue, the worker's load, the rate and the uptime."""
    q = s["queue"]
    yield GaugeMetricFamily("derivscope_queue_messages", "messages queued", value=q["messages"])
    yield GaugeMetricFamily("derivscope_queue_bytes", "payload bytes queued", value=q["bytes"])
    yield GaugeMetricFamily(
        "derivscope_queue_oldest_seconds", "age of the oldest queued message", q["oldest_s"]
    )
    yield GaugeMetricFamily(
        "derivscope_worker_busy_ratio", "fraction of time the worker works", s["worker"]["busy"]
    )
    yield GaugeMetricFamily(
        "derivscope_samples_per_second", "samples estimated per second", s["samples_per_s"]
    )
    yield GaugeMetricFamily("derivscope_uptime_seconds", "since the start", s["uptime_s"])


def parse_address(text: str) -> tuple[str, int]:
    """``PORT`` or ``HOST:PORT`` (host 127.0.0.1 unless given)."""
    host, _, port = text.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"--prometheus: expected [HOST:]PORT, got {text!r}") from None
    if not 0 <= number <= 65535:
        raise ValueError(f"--prometheus: port must be in [0, 65535], got {number}")
    return host or "127.0.0.1", number


SCRAPE_TIMEOUT = 5.0  # s a connection may take to send its request and read the answer
MAX_SCRAPERS = 16  # connections served at once; more are closed at once (counted)


class _Handler(WSGIRequestHandler):
    timeout = SCRAPE_TIMEOUT  # (a connection that sends nothing is dropped, not kept)

    def log_message(self, format, *args) -> None:  # noqa: A002 - the base class's name
        pass  # (scrapes are not news)


class _BoundedServer(socketserver.ThreadingMixIn, WSGIServer):
    """A threaded WSGI server that serves at most :data:`MAX_SCRAPERS` connections at
    once, each for at most :data:`SCRAPE_TIMEOUT` s of silence: 500 slow clients cost
    16 threads, not 500."""

    daemon_threads = True
    request_queue_size = 128  # (connections waiting to be accepted, then served or closed)

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.slots = threading.BoundedSemaphore(MAX_SCRAPERS)
        self.turned_away = 0

    def process_request(self, request, client_address) -> None:
        if not self.slots.acquire(blocking=False):
            self.turned_away += 1
            self.shutdown_request(request)
            return
        super().process_request(request, client_address)

    def process_request_thread(self, request, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.slots.release()


def serve_metrics(service, address: str):
    """Start the HTTP endpoint (``/metrics``); returns its server (``shutdown()``)."""
    host, port = parse_address(address)
    registry = CollectorRegistry(auto_describe=False)
    registry.register(StatusCollector(service))
    server = make_server(host, port, make_wsgi_app(registry), _BoundedServer, _Handler)
    threading.Thread(target=server.serve_forever, name="prometheus", daemon=True).start()
    return server
