"""The service's estimates publisher over a real Zenoh session on loopback: a long
segment goes out in messages of at most MAX_MESSAGE_SAMPLES samples, in order, which
together are the segment, each with the seq after it as its attachment."""

from __future__ import annotations

import json
import threading
import time
from collections import Counter

import numpy as np
import zenoh

from estimators import Estimate
from plant.wire import PositionBatch
from service.core import messages, zenoh_session
from service.core.progress import read_attachment
from service.core.zenoh_session import make_config, serving
from service.live.publisher import MAX_MESSAGE_SAMPLES, Publisher


def _segment(n: int, seq: int) -> tuple[PositionBatch, dict]:
    h = 1e-3
    t = (seq + np.arange(n)) * h
    rng = np.random.default_rng(n)
    est = {
        "a": Estimate(rng.normal(size=n), rng.normal(size=n), rng.normal(size=n)),
        "b": Estimate(np.full(n, np.nan), rng.normal(size=n), rng.normal(size=n)),
    }
    return PositionBatch("rig7", seq, h, t, rng.normal(size=n)), est


def test_a_long_segment_goes_out_in_messages_of_at_most_the_cap_in_order(port):
    n, seq = 2 * MAX_MESSAGE_SAMPLES + 37, 5000
    got, lock, done = [], threading.Lock(), threading.Event()

    def on(sample: zenoh.Sample) -> None:
        with lock:
            got.append((json.loads(sample.payload.to_bytes()), sample.attachment.to_bytes()))
            if sum(len(m["t"]) for m, _ in got) >= n + 10:
                done.set()

    listen = f"tcp/127.0.0.1:{port}"
    with (
        zenoh.open(make_config([listen], [])) as pub_session,
        zenoh.open(make_config([], [listen])) as sub_session,
    ):
        sub = sub_session.declare_subscriber(messages.estimates_key("rig7"), on)
        counts = Counter()
        publisher = Publisher(pub_session, "member0", counts)
        b, est = _segment(n, seq)
        short, short_est = _segment(10, seq + n)
        time.sleep(0.5)  # (the subscriber known to the session)
        publisher.estimates(b, est, {})
        publisher.estimates(short, short_est, {})
        assert done.wait(20), f"got {sum(len(m['t']) for m, _ in got)} of {n + 10} samples"
        sub.undeclare()
        publisher.close()
    sizes = [len(m["t"]) for m, _ in got]
    assert sizes == [MAX_MESSAGE_SAMPLES, MAX_MESSAGE_SAMPLES, 37, 10]
    starts = [m["seq"] for m, _ in got]
    assert starts == [seq, seq + MAX_MESSAGE_SAMPLES, seq + 2 * MAX_MESSAGE_SAMPLES, seq + n]
    assert [read_attachment(a) for _, a in got] == [
        (s + k, "derivscope") for s, k in zip(starts, sizes, strict=True)
    ]
    parts = got[:3]
    t = np.concatenate([m["t"] for m, _ in parts])
    assert np.array_equal(t, b.t)
    for name, e in est.items():
        for q in ("position", "velocity", "acceleration"):
            values = np.concatenate(
                [np.array(m["methods"][name][q], dtype=float) for m, _ in parts]
            )
            assert np.array_equal(values, getattr(e, q), equal_nan=True), (name, q)
    assert counts["samples_in"] == n + 10 and counts["estimates_out"] == 4 * len(est)


def _burst_arrives(port: int, conf: zenoh.Config) -> tuple[int, int]:
    """A pass that caught up: 30 messages of 100 samples of four methods (about 33 kB
    each) put in a row right after the subscriber matched; the samples that arrived of
    those sent."""
    n = 30 * MAX_MESSAGE_SAMPLES
    got, lock = [0], threading.Lock()

    def on(sample: zenoh.Sample) -> None:
        with lock:
            got[0] += len(json.loads(sample.payload.to_bytes())["t"])

    listen = f"tcp/127.0.0.1:{port}"
    with (
        zenoh.open(conf) as pub_session,
        zenoh.open(make_config([], [listen])) as sub_session,
    ):
        sub = sub_session.declare_subscriber(messages.estimates_key("rig7"), on)
        publisher = Publisher(pub_session, "member0", Counter())
        b, est = _segment(n, 0)
        est = {**est, "c": est["a"], "d": est["b"]}
        time.sleep(0.5)  # (the subscriber known to the session)
        publisher.estimates(b, est, {})
        deadline = time.monotonic() + 10
        while got[0] < n and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
        publisher.close()
    return got[0], n


def test_a_burst_of_a_caught_up_pass_reaches_a_fresh_subscriber_whole(port):
    # Zenoh's own wait of 1 ms for room in a full transmit queue dropped most of such a
    # burst (a new link's socket takes it slowly); the service's session waits longer
    conf = serving(make_config([f"tcp/127.0.0.1:{port}"], []))
    got, sent = _burst_arrives(port, conf)
    assert got == sent, f"{got} of {sent} samples arrived"


def test_the_service_session_waits_for_room_unless_a_config_file_says_otherwise(tmp_path):
    wait = zenoh_session.WAIT_BEFORE_DROP
    assert serving(make_config()).get_json(wait) == str(zenoh_session.LIVE_WAIT_BEFORE_DROP_US)
    rig = make_config()
    zenoh_session.holds_bursts(rig)  # a rig's or router's history replies
    assert rig.get_json(wait) == str(zenoh_session.HISTORY_WAIT_BEFORE_DROP_US)
    own = tmp_path / "zenoh.json5"
    own.write_text(
        "{ transport: { link: { tx: { queue: { congestion_control: "
        "{ drop: { wait_before_drop: 3000 } } } } } } }"
    )
    assert serving(make_config(config_file=own)).get_json(wait) == "3000"
