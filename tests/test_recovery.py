"""Nothing lost across restarts and handovers: real processes on loopback behind a router
(rigs with a history, `serve` killed with kill -9 and started again, a group member
killed with kill -9, a plain and an advanced subscriber of the test's own)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
import uuid

import numpy as np
import rerun.chunk as rc
import zenoh
from zenoh import ext

import estimators
from plant import wire
from service.core import messages, ownership
from service.core.progress import Progress, ProgressKeeper, attachment
from service.core.zenoh_session import make_config, timestamped
from service.live.history_fetch import Fetched, RigFetch

from . import rrd
from .procs import derivscope_cmd, running, wait_until

DURATION = 12.0  # s of a 1 kHz rig (it outlives the restart: its history dies with it)
RIG, SHORT = "rig0", "rig1"  # a 30 s history; a 1 s one, shorter than the outage


class Watch:
    """The test's session: per rig, every estimate (per seq, how often, by whom), every
    position message through a plain subscriber, and the status."""

    def __init__(self, port: int) -> None:
        self.session = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"]))
        self.lock = threading.Lock()
        self.times: dict[str, dict[int, int]] = {}  # rig -> seq -> times estimated
        self.velocity: dict[str, dict[int, float]] = {}  # rig -> seq -> backward's velocity
        self.positions: dict[str, dict[int, float]] = {}  # rig -> seq -> y (plain subscriber)
        self.by: dict[str, set[str]] = {}  # rig -> the members that estimated it
        self.subs = [
            self.session.declare_subscriber(messages.estimates_key("*"), self._on_est),
            self.session.declare_subscriber(wire.position_key("*"), self._on_pos),
        ]

    def _on_est(self, s: zenoh.Sample) -> None:
        m = json.loads(s.payload.to_bytes())
        v = m["methods"]["backward"]["velocity"]
        with self.lock:
            times = self.times.setdefault(m["rig"], {})
            vel = self.velocity.setdefault(m["rig"], {})
            self.by.setdefault(m["rig"], set()).add(m["service"])
            for i in range(len(m["t"])):
                seq = m["seq"] + i
                times[seq] = times.get(seq, 0) + 1
                vel[seq] = v[i]

    def _on_pos(self, s: zenoh.Sample) -> None:
        rig = wire.rig_from_key(str(s.key_expr))
        b = wire.decode_position(s.payload.to_bytes(), rig, 1 << 20)
        with self.lock:
            ys = self.positions.setdefault(rig, {})
            for i in range(len(b)):
                ys[b.seq + i] = float(b.y[i])

    def count(self, rig: str) -> int:
        with self.lock:
            return len(self.times.get(rig, {}))

    def last(self, rig: str) -> int:
        with self.lock:
            return max(self.times.get(rig, {0: 0}))

    def served(self, group: str = "*") -> int:
        replies = self.session.get(f"derivscope/service/{group}/member/*/status", timeout=2)
        return sum(r.ok is not None for r in replies)

    def members_seen(self, group: str) -> list[list[str]]:
        """Each answering member's own list of the group's members."""
        replies = self.session.get(f"derivscope/service/{group}/member/*/status", timeout=2)
        return [json.loads(r.ok.payload.to_bytes())["members"] for r in replies if r.ok]

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def _offline_equal(watch: Watch, rig: str, first: int) -> int:
    """Backward's estimates of ``rig`` from seq ``first`` on equal the offline library
    over the positions from there (a plain subscriber's); the samples compared."""
    with watch.lock:
        ys, vel = dict(watch.positions[rig]), dict(watch.velocity[rig])
    seqs = [s for s in sorted(ys) if s >= first]
    assert seqs[: len(seqs) // 2] == list(range(first, first + len(seqs) // 2))
    y = np.array([ys[s] for s in seqs])
    ref = estimators.create("backward", 1e-3).update(y).velocity
    got = np.array([vel.get(s, np.nan) for s in seqs], dtype=float)
    ok = np.isfinite(ref)
    np.testing.assert_allclose(got[ok], ref[ok], rtol=1e-9, atol=1e-12)
    return int(ok.sum())


def _times(path) -> np.ndarray:
    """The sample times (s) backward's velocity of :data:`RIG` has in a recording (a
    writer killed with kill -9 may have written none of them yet)."""
    found = rrd.scalars(path).get(f"/rig/{RIG}/velocity/backward")
    return np.zeros(0) if found is None else found[0]


def test_a_restarted_service_estimates_every_sample_once(tmp_path, port):
    ep = f"tcp/127.0.0.1:{port}"
    rec_id = str(uuid.uuid4())

    def serve(name: str) -> list[str]:
        return derivscope_cmd(
            "serve",
            *("--connect", ep, "--listen", "tcp/127.0.0.1:0", "--status-interval", "0"),
            *("--recording-id", rec_id),
            *("--rrd", str(tmp_path / name)),
        )

    def rig(first: int, history: str) -> list[str]:
        return derivscope_cmd(
            "rig",
            *("--duration", str(DURATION), "--connect", ep, "--wait", "30"),
            *("--first-rig", str(first), "--history", history),
        )

    n = int(DURATION * 1000)
    with running(derivscope_cmd("router", "--listen", ep)):
        watch = Watch(port)
        try:
            with running(serve("a.rrd")) as first:
                assert wait_until(watch.served, 60), "the first service did not answer"
                with running(rig(0, "30")) as r, running(rig(1, "1")) as r1:
                    assert wait_until(lambda: min(map(watch.count, (RIG, SHORT))) > 1500, 60)
                    os.killpg(first.pid, signal.SIGKILL)
                    first.wait(10)
                    stopped = watch.last(RIG)
                    time.sleep(1.5)  # longer than rig1's history
                    with running(serve("b.rrd")) as second:  # (the rigs go on alone meanwhile)
                        assert r.wait(60) == 0 and r1.wait(60) == 0
                        done = lambda: watch.count(RIG) >= n and watch.last(SHORT) == n - 1  # noqa: E731
                        assert wait_until(done, 30), (watch.count(RIG), watch.last(SHORT))
                        status = _status(watch)
                        second.send_signal(signal.SIGTERM)
                        err = second.communicate(timeout=30)[1]
            said = f"[{RIG}] resumes from seq {stopped + 1} (estimated before): its history came ("
            assert said in err, err
            with watch.lock:
                times = dict(watch.times[RIG])
                short = dict(watch.times[SHORT])
            assert sorted(times) == list(range(n))  # every sample ...
            assert set(times.values()) == {1}  # ... once
            # a plain subscriber got the position messages, unchanged, on the same key
            assert len(watch.positions[RIG]) >= n - 2000
            assert all(np.isfinite(list(watch.positions[RIG].values())))
            # equal to the offline library on the whole stream (the restart warmed it up)
            assert _offline_equal(watch, RIG, 0) > n - 2000
            rig_st = status["rigs"][RIG]
            assert rig_st["samples_recovered"] > 0 and rig_st["samples_unrecovered"] == 0
            assert rig_st["samples_live"] + rig_st["samples_recovered"] == n - stopped - 1

            # a history shorter than the outage: the loss is counted, named, and the
            # estimators start afresh after it (equal to the offline library from there)
            assert set(short.values()) == {1}
            gap = [s for s in range(n) if s not in short]
            resumed = gap[-1] + 1
            assert gap and gap == list(range(gap[0], resumed)), gap[:3]
            assert status["rigs"][SHORT]["samples_unrecovered"] == len(gap)
            assert f"[{SHORT}] {len(gap)} samples could not be recovered" in err, err
            assert _offline_equal(watch, SHORT, resumed) > 200

            # the second recording continues the first: one recording, one timeline
            runs = [rc.RrdReader(str(tmp_path / f)).recordings() for f in ("a.rrd", "b.rrd")]
            assert {(x.recording_id, x.application_id) for r in runs for x in r} == {
                (rec_id, "derivscope")
            }
            t_a, t_b = _times(tmp_path / "a.rrd"), _times(tmp_path / "b.rrd")
            assert t_a.max(initial=0.0) < t_b.min() <= (stopped + 1) * 1e-3 + 0.05
            assert t_b.max() >= (n - 1) * 1e-3 - 0.05
        finally:
            watch.close()


def _status(watch: Watch) -> dict:
    for reply in watch.session.get(messages.status_key("derivscope"), timeout=5):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError("no status")


def test_a_late_advanced_subscriber_gets_the_recent_estimates(port):
    ep = f"tcp/127.0.0.1:{port}"
    serve = derivscope_cmd("serve", "--listen", ep, "--status-interval", "0", "--history", "5")
    rig = derivscope_cmd("rig", "--duration", "2", "--connect", ep, "--wait", "30")
    # (the rig, which waits for the service's subscriber, starts with it)
    with running(serve), running(rig) as r:
        session = zenoh.open(make_config(None, [ep]))
        try:
            assert wait_until(lambda: _answers(session), 60)
            assert r.wait(60) == 0
            got: list[int] = []
            sub = ext.declare_advanced_subscriber(
                session,
                messages.estimates_key(RIG),
                lambda s: got.append(json.loads(s.payload.to_bytes())["seq"]),
                history=ext.HistoryConfig(),
            )
            assert wait_until(lambda: got and got[-1] >= 1900, 20), got[-3:]
            sub.undeclare()
            assert len(got) > 50 and got == sorted(got)
        finally:
            session.close()


def _answers(session: zenoh.Session) -> bool:
    for reply in session.get("derivscope/service/*/member/*/status", timeout=2):
        if reply.ok is not None:
            return True
    return False


def test_a_handover_after_kill_9_leaves_no_gap_and_no_duplicate(tmp_path, port):
    ep = f"tcp/127.0.0.1:{port}"
    names = ("ma", "mb")  # rig0 and rig1 are ma's, rig2 and rig3 mb's
    rigs = [f"rig{i}" for i in range(4)]
    owner = {r: ownership.owner(set(names), r) for r in rigs}
    seconds = 8.0
    n = int(seconds * 1000)

    def member(name: str) -> list[str]:
        return derivscope_cmd(
            "serve",
            *("--group", "rectest", "--name", name, "--status-interval", "0"),
            *("--connect", ep, "--listen", "tcp/127.0.0.1:0", "--rrd", str(tmp_path / name)),
        )

    rig = derivscope_cmd(
        "rig",
        *("--rigs", "4", "--duration", f"{seconds:g}", "--connect", ep, "--wait", "30"),
    )
    with contextlib.ExitStack() as stack:
        stack.enter_context(running(derivscope_cmd("router", "--listen", ep)))
        procs = {m: stack.enter_context(running(member(m))) for m in names}
        watch = Watch(port)
        stack.callback(watch.close)
        # each sees the other before the rigs come
        both = lambda: watch.members_seen("rectest") == [sorted(names)] * 2  # noqa: E731
        assert wait_until(both, 60), watch.members_seen("rectest")
        r = stack.enter_context(running(rig))
        assert wait_until(lambda: min(map(watch.count, rigs)) > 1500, 60)
        os.killpg(procs["ma"].pid, signal.SIGKILL)
        procs["ma"].wait(10)
        stopped = [x for x in rigs if owner[x] == "ma"]
        assert r.wait(60) == 0
        assert wait_until(lambda: all(watch.count(x) >= n for x in rigs), 30), [
            watch.count(x) for x in rigs
        ]
        procs["mb"].send_signal(signal.SIGTERM)
        err = procs["mb"].communicate(timeout=30)[1]
        with watch.lock:
            times = {x: dict(watch.times[x]) for x in rigs}
            by = {x: set(watch.by[x]) for x in rigs}
    for x in rigs:
        assert sorted(times[x]) == list(range(n)), x  # no gap ...
        assert set(times[x].values()) == {1}, x  # ... and no duplicate
        assert by[x] == ({"ma", "mb"} if owner[x] == "ma" else {"mb"}), (x, by[x])
    for x in stopped:  # the survivor resumed from where ma's estimates ended
        assert f"[{x}] resumes from seq" in err and "its history came (" in err, err
    assert _offline_equal(watch, "rig0", 0) > n - 2000


class _Rig:
    """A rig of the test's own: an advanced publisher keeping ``kept`` messages of 10
    samples each, publishing one every 5 ms from a thread until stopped."""

    def __init__(self, ep: str, kept: int, first: int) -> None:
        conf = make_config([ep], None)
        timestamped(conf)
        self.session = zenoh.open(conf)
        self.pub = ext.declare_advanced_publisher(
            self.session, wire.position_key(RIG), cache=ext.CacheConfig(max_samples=kept)
        )
        self.next = 0
        for _ in range(first):
            self.put()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run)

    def put(self) -> None:
        t = (self.next + np.arange(10)) * 1e-3
        self.pub.put(wire.encode_position(wire.PositionBatch(RIG, self.next, 1e-3, t, t)))
        self.next += 10

    def _run(self) -> None:
        while not self.stop.wait(0.005):
            self.put()

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.pub.undeclare()
        self.session.close()


def _catch_up(ep: str, rig: _Rig, resume: int) -> tuple[list[int], Fetched]:
    """A catch-up of the test's rig resuming at seq ``resume``, run while it publishes;
    the seqs handed on (its history, then live ones) and what it said."""
    session = zenoh.open(make_config(None, [ep]))
    try:
        seqs: list[int] = []

        def forward(s: zenoh.Sample) -> None:
            seqs.append(wire.decode_position(s.payload.to_bytes(), RIG, 1 << 20).seq)

        point = Progress(RIG, "g", resume, time.time())
        fetch = RigFetch(session, RIG, forward, point, since=None)
        sub = session.declare_subscriber(wire.position_key(RIG), fetch.on_live)
        rig.thread.start()
        got = fetch.run(time.monotonic() + 5.0)
        end = rig.next
        assert wait_until(lambda: seqs and seqs[-1] >= end, 10)  # live ones go on after it
        sub.undeclare()
        return seqs, got
    finally:
        session.close()


def test_a_catch_up_hands_on_the_history_then_the_live_messages_in_order(port):
    ep = f"tcp/127.0.0.1:{port}"
    rig = _Rig(ep, kept=1000, first=300)
    try:
        seqs, got = _catch_up(ep, rig, resume=1500)
    finally:
        rig.close()
    assert got.complete and got.first == 0 and got.history >= 300 and got.shed == 0
    assert seqs == list(range(0, seqs[-1] + 1, 10))  # every message once, in order


def test_a_catch_up_past_the_cache_says_so_and_goes_on_live(port):
    ep = f"tcp/127.0.0.1:{port}"
    rig = _Rig(ep, kept=50, first=300)  # seqs 2500-2990 kept: 1000-2490 are gone
    try:
        t0 = time.monotonic()
        seqs, got = _catch_up(ep, rig, resume=1000)
        took = time.monotonic() - t0
    finally:
        rig.close()
    assert not got.complete and got.first is not None and got.first >= 2500
    assert took < 3.0 and got.queries == 1  # (the cache's oldest is past the point)
    assert seqs[0] == got.first and seqs == list(range(seqs[0], seqs[-1] + 1, 10))


def test_a_rig_at_its_end_waits_for_its_last_samples_to_be_estimated(port):
    """The rig's side (:class:`ProgressKeeper`): a rig a service estimates closes only
    once its last sample was estimated (a session closed at once loses what its transmit
    queue still holds), a rig nothing serves does not wait, a stop ends the wait."""
    ep = f"tcp/127.0.0.1:{port}"
    rig_session = zenoh.open(make_config([ep], None))
    svc = zenoh.open(make_config(None, [ep]))
    try:
        with ProgressKeeper(rig_session, [RIG, SHORT, "rig2"]) as keeper:
            pub = svc.declare_publisher(messages.estimates_key(RIG))
            assert wait_until(lambda: pub.matching_status.matching, 10)

            def estimate(upto: int) -> None:
                pub.put(b"{}", attachment=attachment(upto, "g"))

            estimate(500)
            assert wait_until(lambda: keeper.furthest(RIG) == 500, 10)
            threading.Timer(0.5, estimate, (1000,)).start()
            stop = threading.Event()
            t0 = time.monotonic()
            # RIG estimated to its end half a second later; rig2 neither estimated nor asked
            behind = keeper.wait_for({RIG: 1000, "rig2": 50}, set(), 5.0, stop, grace=0.2)
            assert behind == [] and 0.4 < time.monotonic() - t0 < 3.0
            t0 = time.monotonic()
            assert keeper.wait_for({SHORT: 10}, {SHORT}, 0.5, stop) == [SHORT]
            assert time.monotonic() - t0 >= 0.5  # a service asked about it: waited for it
            threading.Timer(0.2, stop.set).start()
            t0 = time.monotonic()
            assert keeper.wait_for({RIG: 2000}, set(), 5.0, stop) == [RIG]
            assert time.monotonic() - t0 < 2.0
    finally:
        svc.close()
        rig_session.close()
