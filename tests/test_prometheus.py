"""`serve --prometheus`: the status as Prometheus metrics, scraped over HTTP."""

from __future__ import annotations

import signal
import urllib.request

import pytest
from prometheus_client.parser import text_string_to_metric_families

from plant import wire
from service.core.zenoh_session import free_port
from service.live.prometheus import LATENCY_BUCKETS, LatencyHistogram, parse_address

from .procs import derivscope_cmd, running, status_json, wait_until


def _scrape(port: int) -> dict:
    """``{(name, labels): value}`` of every sample on /metrics."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as r:
        text = r.read().decode()
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_the_histogram_counts_into_its_buckets():
    hist = LatencyHistogram()
    for v in (0.0004, 0.0005, 0.0015, 0.3, 99.0):
        hist.add(v)
    cum = dict(hist.cumulative())
    assert cum[repr(LATENCY_BUCKETS[0])] == 2  # le 0.5 ms: 0.4 and 0.5 ms
    assert cum["0.002"] == 3 and cum["0.5"] == 4 and cum["+Inf"] == 5
    assert hist.total == pytest.approx(99.3024)


def test_bad_addresses_are_refused():
    assert parse_address("9464") == ("127.0.0.1", 9464)
    assert parse_address("0.0.0.0:80") == ("0.0.0.0", 80)
    for bad in ("x", "70000", "a:b"):
        with pytest.raises(ValueError, match="--prometheus"):
            parse_address(bad)


def test_the_scrape_agrees_with_the_status(port, tmp_path):
    prom = free_port()
    listen = f"tcp/127.0.0.1:{port}"
    serve = derivscope_cmd(
        "serve",
        "--rrd",
        str(tmp_path / "prom.rrd"),
        "--listen",
        listen,
        "--name",
        "prom",
        "--prometheus",
        str(prom),
        "--methods",
        "backward",
        "--recording-cpu",
        "fair",
    )
    rig = derivscope_cmd(
        "rig", "--rigs", "2", "--duration", "1", "--speed", "0", "--connect", listen
    )
    # (the rig, which waits for the service's subscriber, starts with it)
    with running(serve) as svc, running(rig) as pub:
        assert wait_until(lambda: _alive(prom), 60), "no /metrics"
        _, err = pub.communicate(timeout=120)
        assert pub.returncode == 0, err
        import zenoh

        from service.core.zenoh_session import make_config

        with zenoh.open(make_config(None, [listen])) as s:  # two bad messages of rig0
            s.put(wire.position_key("rig0"), b"not json")
            s.put(wire.position_key("rig0"), b'{"schema": "x"}')

        def settled() -> bool:
            m = _scrape(prom)
            return m.get(("derivscope_rejected_total", (("kind", "schema"),))) == 1

        assert wait_until(settled, 20)
        got = _scrape(prom)
        status = status_json(listen)
        st = status["members"][0]
        assert got[("derivscope_samples_in_total", ())] == st["samples_in"] == 2000
        assert got[("derivscope_messages_in_total", ())] == st["messages_in"] == 202
        assert got[("derivscope_estimates_out_total", ())] == st["estimates_out"]
        assert got[("derivscope_internal_errors_total", ())] == st["internal_errors"]
        assert got[("derivscope_recording_dropped_total", ())] == st["recording"]["dropped"]
        assert st["recording"]["cpu"] == "nice 10"  # --recording-cpu fair (idle: SCHED_IDLE)
        for kind, n in st["rejected"].items():
            assert got[("derivscope_rejected_total", (("kind", kind),))] == n
        assert got[("derivscope_rejected_total", (("kind", "not_json"),))] == 1
        assert got[("derivscope_rig_samples_total", (("rig", "rig1"),))] == 1000
        assert got[("derivscope_rig_rejected_total", (("kind", "schema"), ("rig", "rig0")))] == 1
        assert (
            got[("derivscope_rigs", (("state", "online"),))]
            + got[("derivscope_rigs", (("state", "offline"),))]
            == 2
        )
        assert got[("derivscope_queue_messages", ())] == 0
        # every estimated message is in the histogram, and its buckets agree with the
        # status's percentiles of the same 200 latencies: at least half of them at or
        # below the first bound >= p50, at least 99 % at or below the first >= p99
        count = got[("derivscope_latency_seconds_count", ())]
        assert count == 200
        total = got[("derivscope_latency_seconds_sum", ())]
        assert 0 < total < count * LATENCY_BUCKETS[-1]
        for q, share in (("p50", 0.5), ("p99", 0.99)):
            bound = next(b for b in LATENCY_BUCKETS if b >= st["latency_ms"][q] / 1e3)
            below = got[("derivscope_latency_seconds_bucket", (("le", repr(bound)),))]
            assert below >= share * count - 1, (q, st["latency_ms"], bound, below)
        svc.send_signal(signal.SIGTERM)
        _, err = svc.communicate(timeout=60)
    assert f"Prometheus metrics on http://127.0.0.1:{prom}/metrics" in err


def _alive(port: int) -> bool:
    try:
        _scrape(port)
        return True
    except OSError:
        return False


def test_slow_scrapers_cost_a_bounded_number_of_threads(monkeypatch):
    """100 connections that never send a request: at most MAX_SCRAPERS threads serve
    them (the others are closed at once), each dropped after its timeout; a scrape
    afterwards is answered."""
    import socket
    import threading
    import time

    from service.live import prometheus

    monkeypatch.setattr(prometheus._Handler, "timeout", 0.5)

    from service.core import messages

    class Quiet:  # a service with nothing to say: every figure the collector reads, zero
        latency_hist = LatencyHistogram()

        def status(self):
            zero = dict.fromkeys(
                ("samples_in", "messages_in", "estimates_out", "metrics_out", "uptime_s"), 0
            )
            queue = {"messages": 0, "bytes": 0, "max_messages": 1, "max_bytes": 1}
            queue |= {"peak_messages": 0, "oldest_s": 0.0, "max_wait_s": 0.0}
            return zero | {
                "name": "quiet",
                "rigs": {},
                "rejected": dict.fromkeys(map(str, messages.REJECT_KINDS), 0),
                "samples_per_s": 0.0,
                "queue": queue,
                "worker": {"busy": 0.0, "gather_s": 0.0},
                "recording": None,
                "internal_errors": 0,
            }

    server = prometheus.serve_metrics(Quiet(), f"127.0.0.1:{free_port()}")
    host, port = server.server_address[:2]
    before = threading.active_count()
    idle = [socket.create_connection((host, port), timeout=5) for _ in range(100)]
    try:
        time.sleep(0.5)
        assert threading.active_count() - before <= prometheus.MAX_SCRAPERS
        assert server.turned_away > 0
        time.sleep(1.0)  # their timeouts pass
        with urllib.request.urlopen(f"http://{host}:{port}/metrics", timeout=5) as r:
            assert r.status == 200
    finally:
        for s in idle:
            s.close()
        server.shutdown()
        server.server_close()
