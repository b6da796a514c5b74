"""Overload is bad input too: the intake is bounded, what it sheds is counted per rig as
`overload`, the stream resumes after a counted gap, the recording stays readable."""

from __future__ import annotations

import signal
import threading
import time

import numpy as np
import orjson
import pytest
import zenoh

from plant import wire
from plant.sources import ReferenceSource
from service.core import messages, pipeline
from service.core.config import ServiceConfig, load
from service.core.kinds import ItemKind
from service.core.recording.rerun_writer import RerunRecorder, open_recording
from service.core.recording.thread import RecorderThread
from service.core.zenoh_session import make_config
from service.live.intake import Intake, Item, ShedReason
from service.live.service import Service

from . import rrd
from .procs import derivscope_cmd, running


def _item(rig: str, n: int = 10) -> Item:
    return Item(ItemKind.SAMPLE, wire.position_key(rig), b"x" * n, time.monotonic())


def test_intake_bounds_messages_and_bytes_and_counts_per_rig():
    q = Intake(max_messages=3, max_bytes=100)
    assert all(q.put(_item("a")) for _ in range(3))
    assert not q.put(_item("a")) and not q.put(_item("b"))  # full: shed, counted
    assert q.size() == (3, 30) and q.peak_messages == 3
    assert [i.kind for i in q.take(0.0)] == [ItemKind.SAMPLE] * 3
    assert q.put(_item("a", 90)) and not q.put(_item("c", 20))  # over the byte bound
    full = ShedReason.QUEUE_FULL
    assert q.take_shed() == {("a", full): 1, ("b", full): 1, ("c", full): 1}
    assert q.take_shed() == {}
    bad_key = Item(ItemKind.SAMPLE, "derivscope/rig/\x00evil/position", b"x" * 50, 0.0)
    assert not q.put(bad_key) and q.take_shed() == {("?", full): 1}  # not a valid rig name
    assert q.put(Item(ItemKind.ALIVE, wire.alive_key("a")))  # liveliness still gets through
    q.close()
    assert not q.put(_item("a")) and len(q.take(0.0)) == 2 and q.take(0.0) is None


def test_a_history_past_the_rigs_share_waits_in_order_and_its_backlog_is_bounded():
    q = Intake(max_messages=16, max_bytes=1 << 20)  # a rig's share: 2 messages
    for i in range(10):  # a history of 10 messages, then a live one behind it
        old = _item("a")
        old.payload, old.recovered, old.rig = str(i).encode(), True, "a"
        assert q.put(old)
    live = _item("a")
    live.payload, live.rig = b"live", "a"
    other = _item("b")
    other.rig = "b"
    assert q.put(live) and q.put(other)  # (another rig's message is not held back)
    got, passes = [], 0
    while items := q.take(0.0):
        got += [i.payload for i in items if i.rig == "a"]
        passes += 1
    assert got == [str(i).encode() for i in range(10)] + [b"live"] and passes == 6
    assert q.take_shed() == {}
    for _ in range(2 + 4 * 16 + 2):  # its share, then the backlogs (4 x the queue)
        old = _item("c")
        old.recovered, old.rig = True, "c"
        q.put(old)
    assert q.take_shed() == {("c", ShedReason.QUEUE_FULL): 2}


def test_a_shed_before_the_rigs_first_message_is_handled_is_a_gap_not_a_seq_jump(port):
    """A flood that fills the queue before the worker has seen the rig at all: the shed
    is filed before the rig's pipeline exists, and the gap it leaves is still ours (CI
    once saw 10 messages refused as ``seq_jump`` here)."""
    methods = load(methods=["backward"]).methods
    session = zenoh.open(make_config([f"tcp/127.0.0.1:{port}"]))
    try:
        svc = Service(ServiceConfig(methods=methods, queue_messages=2), session, log=lambda m: None)
        batches = [bs[0] for bs in ReferenceSource(duration=3.0).batches(10)]

        payloads = [wire.encode_position(b) for b in batches]
        t0 = time.monotonic()

        def put(i):  # flat out: 10 us apart
            item = Item(ItemKind.SAMPLE, wire.position_key("rig0"), payloads[i], t0 + 1e-5 * i)
            return svc.intake.put(item)

        def worker_pass():  # what the worker does once per take, in its order
            items = svc.intake.take(0.0)
            svc.worker.file_shed(svc.intake.take_shed())
            svc.worker.handle_items(items)

        flood = [put(i) for i in range(200)]  # 2 queued, 198 shed, 2 s of samples
        worker_pass()
        assert put(200) and put(201)
        worker_pass()
        st = svc.rigs["rig0"].pipe.rejected
    finally:
        session.close()
    assert flood.count(False) == 198 and svc.ledger.rejected["overload"] == 198
    assert st["seq_jump"] == 0 and st["gap"] == 1, st
    assert svc.counts["samples_in"] == 4 * 10  # the four queued messages were estimated


@pytest.fixture
def slow_pipeline(monkeypatch):
    """Every segment takes 3 ms more: the worker falls behind a flat-out publisher."""
    slow = threading.Event()
    slow.set()
    original = pipeline.RigPipeline.estimate

    def estimate(self, *args, **kw):
        if slow.is_set():
            time.sleep(0.003)
        return original(self, *args, **kw)

    monkeypatch.setattr(pipeline.RigPipeline, "estimate", estimate)
    return slow


def test_overload_is_shed_counted_and_the_stream_resumes(tmp_path, port, slow_pipeline):
    methods = load(methods=["backward", "sliding_mode"]).methods
    cfg = ServiceConfig(methods=methods, queue_messages=16, queue_bytes=1 << 20)
    out = tmp_path / "overload.rrd"
    rec, _ = open_recording(rrd=out, say=lambda m: None)
    recorder = RecorderThread(RerunRecorder(rec, [m.name for m in methods], 0.1))
    endpoint = f"tcp/127.0.0.1:{port}"
    logs: list[str] = []
    svc_session = zenoh.open(make_config([endpoint]))
    client = zenoh.open(make_config(None, [endpoint]))
    got: list[dict] = []
    try:
        service = Service(cfg, svc_session, recorder, log=logs.append).start()
        sub = client.declare_subscriber(
            messages.estimates_key("rig0"),
            lambda s: got.append(orjson.loads(s.payload.to_bytes())),
        )
        pub = client.declare_publisher(
            wire.position_key("rig0"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        batches = [bs[0] for bs in ReferenceSource(duration=6.0).batches(10)]
        flood, tail = batches[:500], batches[500:]
        for b in flood:  # flat out: far more than a 3 ms-per-segment worker can take
            pub.put(wire.encode_position(b))
        assert service.wait_for(len(flood), timeout=60)
        slow_pipeline.clear()
        for b in tail:  # then at a pace it can follow: 1 s of data in 0.5 s
            pub.put(wire.encode_position(b))
            time.sleep(0.005)
        assert service.wait_for(len(batches), timeout=60)
        time.sleep(0.3)  # the last estimates reach the client
        service.stop()
        st = service.status()
        sub.undeclare()
        pub.undeclare()
    finally:
        client.close()
        svc_session.close()
    shed = st["rejected"]["overload"]
    r0 = st["rigs"]["rig0"]
    assert shed > 0 and r0["rejected"]["overload"] == shed  # counted, against its rig
    assert st["queue"]["peak_messages"] <= 16  # the bound held
    assert r0["rejected"]["gap"] >= 1  # the stream saw the shed messages as a gap
    assert st["samples_in"] + 10 * shed == 10 * len(batches), r0["rejected"]  # nothing else lost
    assert any("[rig0] overload" in line and "shed" in line for line in logs)
    # the good stream resumed: the paced tail was estimated whole, contiguous, and the
    # backward difference is finite again once its window refilled after the gap
    seqs = [m["seq"] for m in got if m["seq"] >= tail[0].seq]
    ends = [m["seq"] + len(m["t"]) for m in got if m["seq"] >= tail[0].seq]
    assert seqs[0] == tail[0].seq and seqs[1:] == ends[:-1] and ends[-1] == 6000
    assert np.isfinite(got[-1]["methods"]["backward"]["velocity"][-1])
    # the recording verifies and tells the story in the rig's log
    assert rrd.verify(out).returncode == 0
    logs_rrd = rrd.texts(out, "TextLog:text")["/rig/rig0/log"]
    assert any("overload" in x for x in logs_rrd) and any("gap" in x for x in logs_rrd)


def test_sigterm_under_overload_leaves_a_verified_recording(tmp_path, port):
    out = tmp_path / "svc.rrd"
    svc_cmd = derivscope_cmd(
        "serve",
        "--rrd",
        str(out),
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--status-interval",
        "0",
        "--queue-messages",
        "64",
        "--drain-timeout",
        "1",
    )
    rig_cmd = derivscope_cmd(
        "rig",
        "--rigs",
        "20",
        "--speed",
        "0",
        "--duration",
        "0",
        "--connect",
        f"tcp/127.0.0.1:{port}",
    )
    with running(svc_cmd) as svc, running(rig_cmd):
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (out.exists() and out.stat().st_size > 1e6):
            time.sleep(0.2)  # until the recording has real data
        t0 = time.monotonic()
        svc.send_signal(signal.SIGTERM)
        _, err = svc.communicate(timeout=30)
        took = time.monotonic() - t0
    assert svc.returncode == 0, err
    assert took < 15, f"SIGTERM took {took:.1f} s"
    assert "overload" in err  # flat out, 20 rigs, a 64-message queue: it shed
    v = rrd.verify(out)
    assert v.returncode == 0, v.stderr
    assert "/rig/rig0/velocity/backward" in rrd.scalars(out)


def test_kill_9_of_the_service_still_leaves_a_verified_recording(tmp_path, port):
    """The recording runs in its own process: when the service dies, that process sees
    it within a second, closes the recording with its footer, and exits."""
    from service.core.processes import process_group as _group

    out = tmp_path / "killed.rrd"
    svc_cmd = derivscope_cmd(
        "serve", "--rrd", str(out), "--listen", f"tcp/127.0.0.1:{port}", "--status-interval", "0"
    )
    rig_cmd = derivscope_cmd(
        "rig", "--duration", "0", "--speed", "1", "--connect", f"tcp/127.0.0.1:{port}"
    )
    with running(svc_cmd) as svc, running(rig_cmd):
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (out.exists() and out.stat().st_size > 2e5):
            time.sleep(0.2)
        assert len(_group(svc.pid)) >= 2  # the service, its recording process (and mp helper)
        svc.kill()  # SIGKILL to the service alone, as a crash would
        svc.wait(timeout=10)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and _group(svc.pid):
            time.sleep(0.1)
        assert not _group(svc.pid), "the recording process did not finish"
    v = rrd.verify(out)
    assert v.returncode == 0, v.stderr
    t, _ = rrd.scalars(out)["/rig/rig0/velocity/backward"]
    assert len(t) > 500


def test_bookkeeping_is_bounded_and_names_are_escaped():
    """20 000 distinct names do not grow the status, the log or memory without bound, and
    a name with a NUL or a right-to-left override is printed escaped."""
    from service.live import ledger

    lines: list[str] = []
    svc = Service(ServiceConfig(), session=None, log=lines.append)
    evil = ["a\x00b", "x\u202egnp.exe", "ok_name"]
    names = evil + [f"r{i}" for i in range(20_000)]
    items = [
        Item(ItemKind.SAMPLE, f"derivscope/rig/{n}/position", b"{not json", 0.0) for n in names
    ]
    items += [Item(ItemKind.ALIVE, wire.alive_key(n), b"", 0.0, True) for n in names]
    svc.worker.handle_items(items)
    svc.worker.take_snapshot()
    st = svc.status()
    assert sum(st["rejected"].values()) == len(names)  # every one counted
    assert len(st["rigs"]) <= ledger.MAX_NAMES + 1  # kept apart, then summed
    assert sum(r["rejected"]["not_json"] for r in st["rigs"].values()) == len(names)
    assert len(lines) <= ledger.WARN_CAP_TOTAL + 1  # the global cap holds
    assert len(svc.rigs.alive) <= 2 * svc.config.max_rigs
    assert not any("\x00" in line or "\u202e" in line for line in lines)
    assert any("'a\\x00b'" in line for line in lines)
    assert len(orjson.dumps(st)) < 100_000


def test_kill_9_of_the_whole_group_loses_only_what_the_recording_held_and_view_repairs_it(
    tmp_path, port
):
    """No process survives to write the footer: `derivscope view` repairs the file
    (`rerun rrd merge`) and everything but the rows the recording still held is there: a
    file alone gets a rig's rows every ``FILE_LOG_INTERVAL`` s of sample time, and the
    hand-over, Rerun's batcher and its writer hold about a second more."""
    import json
    import os

    from service.core.config import FILE_LOG_INTERVAL
    from service.core.messages import status_key
    from viewer import view

    out = tmp_path / "crash.rrd"
    endpoint = f"tcp/127.0.0.1:{port}"
    svc_cmd = derivscope_cmd(
        "serve", "--rrd", str(out), "--listen", endpoint, "--status-interval", "0"
    )
    rig_cmd = derivscope_cmd("rig", "--duration", "0", "--speed", "1", "--connect", endpoint)
    client = zenoh.open(make_config(None, [endpoint]))
    try:
        with running(svc_cmd) as svc, running(rig_cmd):
            samples, deadline = 0, time.monotonic() + 60
            while samples < 4000 and time.monotonic() < deadline:
                time.sleep(0.2)
                for reply in client.get(status_key("derivscope"), timeout=1.0):
                    if reply.ok is not None:
                        samples = json.loads(reply.ok.payload.to_bytes())["samples_in"]
            os.killpg(svc.pid, signal.SIGKILL)  # the service and its recording process
            svc.wait(timeout=10)
    finally:
        client.close()
    assert rrd.verify(out).returncode != 0  # no footer
    fixed = view.readable(out, say=lambda m: None)
    assert fixed != out and rrd.verify(fixed).returncode == 0
    assert view.rigs_in(fixed) == ["rig0"]
    t, _ = rrd.scalars(fixed)["/rig/rig0/position/measured"]
    held = round((FILE_LOG_INTERVAL + 1.0) / 1e-3)  # samples of a 1 kHz rig
    assert len(t) >= samples - held, (len(t), samples, held)


def test_a_busy_worker_gathers_input_and_stops_when_the_load_goes():
    from service.core.config import ServiceConfig
    from service.live.service import Service
    from service.live.worker import (
        BUSY_SATURATED,
        GATHER_BOUND,
        GATHER_GROWTH,
        GATHER_MIN,
        GatherState,
    )

    said: list[str] = []
    svc = Service(ServiceConfig(max_gather=0.16), session=None, log=said.append)
    gathering = svc.worker.gathering
    steps, states = [], []
    # busy, then saturated, then busy again, then quiet
    full = (1 + BUSY_SATURATED) / 2  # busier than saturated
    busy = [0.5] + [0.8] * 4 + [full] * 8 + [0.8] * 2 + [0.6] * 8 + [0.1] * 3
    for b in busy:
        gathering.adapt(b, rigs=2)
        steps.append(gathering.interval)
        states.append(gathering.state)
    # off until busy; growing to the latency bound and held there while busy
    busy_part = [min(GATHER_BOUND, GATHER_MIN * GATHER_GROWTH**k) for k in range(4)]
    assert steps[:5] == pytest.approx([0.0, *busy_part])
    assert states[4] == GatherState.BUSY
    # saturated: past the bound, to the cap
    saturated = steps[5:13]
    assert all(b > a for a, b in zip(saturated, saturated[1:], strict=False) if a < 0.16)
    assert saturated[-1] == 0.16 and states[12] == GatherState.SATURATED
    # busy but not saturated: held; below BUSY_HIGH: back to the bound, then held there
    assert steps[13:15] == [0.16, 0.16]
    back = [max(GATHER_BOUND, 0.16 / GATHER_GROWTH**k) for k in range(1, 9)]
    assert steps[15:23] == pytest.approx(back)
    assert steps[22] == GATHER_BOUND and states[22] == GatherState.BUSY
    # quiet: shorter, then off
    assert steps[23:] == pytest.approx([GATHER_BOUND / GATHER_GROWTH, 0.0, 0.0])
    assert states[-1] == GatherState.OFF
    assert "gathering input" in said[0] and "saturated" in said[1]
    assert (
        f"within the {GATHER_BOUND * 1e3:g} ms bound again" in said[2]
        and "as input comes again" in said[-1]
    )
    gathering.adapt(0.99, rigs=1)  # one rig alone never waits for more input
    assert gathering.interval == 0.0
    never = Service(ServiceConfig(max_gather=0.0), session=None, log=said.append).worker.gathering
    never.adapt(0.99, rigs=2)
    assert never.interval == 0.0


def test_the_worker_counts_the_seconds_it_worked_and_was_saturated():
    """The status's ``worker.busy_s`` and ``saturated_s`` (what `bench service` turns into
    a step's ``worker_busy`` and ``saturated``): a period counts as saturated when it ran
    at an interval past the latency bound."""
    from service.core.config import ServiceConfig
    from service.live.service import Service
    from service.live.worker import BUSY_SATURATED, GatherState

    svc = Service(ServiceConfig(max_gather=0.16), session=None, log=lambda m: None)
    worker = svc.worker
    gathering = worker.gathering
    full = (1 + BUSY_SATURATED) / 2
    periods = [(0.8, 0.5), (full, 0.5), (full, 0.25), (full, 0.5), (0.5, 0.5)]
    states = []
    for busy, period in periods:
        gathering.adapt(busy, rigs=2, period=period)
        states.append(gathering.state)
    # 5 ms, then 7.5 (the bound: still busy), then 11.25 (saturated): the last two
    # periods ran saturated
    assert states == [GatherState.BUSY, GatherState.BUSY, *[GatherState.SATURATED] * 3]
    assert gathering.saturated_s == 1.0
    assert gathering.busy_s == pytest.approx(0.8 * 0.5 + full * 1.25 + 0.5 * 0.5)
    worker.take_snapshot()
    counts = worker.status()["worker"]
    assert counts["busy_s"] == round(gathering.busy_s, 3) and counts["saturated_s"] == 1.0
