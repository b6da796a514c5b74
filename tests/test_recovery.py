"""Nothing lost across a restart: real processes on loopback behind a router (a rig with
a history, `serve` killed with kill -9 and started again, a plain and an advanced
subscriber of the test's own)."""

from __future__ import annotations

import json
import os
import signal
import threading

import numpy as np
import zenoh
from zenoh import ext

import estimators
from plant import wire
from service.core import messages
from service.core.zenoh_session import make_config

from .procs import derivscope_cmd, running, wait_until

DURATION = 12.0  # s of a 1 kHz rig (it outlives the restart: its history dies with it)
RIG = "rig0"


class Watch:
    """The test's session: every estimate (per seq, how often), every position message
    through a plain subscriber, and the status."""

    def __init__(self, port: int) -> None:
        self.session = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"]))
        self.lock = threading.Lock()
        self.times: dict[int, int] = {}  # seq -> times estimated
        self.velocity: dict[int, float] = {}  # seq -> backward's velocity
        self.positions: dict[int, float] = {}  # seq -> y, as a plain subscriber got it
        self.subs = [
            self.session.declare_subscriber(messages.estimates_key(RIG), self._on_est),
            self.session.declare_subscriber(wire.position_key(RIG), self._on_pos),
        ]

    def _on_est(self, s: zenoh.Sample) -> None:
        m = json.loads(s.payload.to_bytes())
        v = m["methods"]["backward"]["velocity"]
        with self.lock:
            for i in range(len(m["t"])):
                seq = m["seq"] + i
                self.times[seq] = self.times.get(seq, 0) + 1
                self.velocity[seq] = v[i]

    def _on_pos(self, s: zenoh.Sample) -> None:
        b = wire.decode_position(s.payload.to_bytes(), RIG, 1 << 20)
        with self.lock:
            for i in range(len(b)):
                self.positions[b.seq + i] = float(b.y[i])

    def served(self) -> bool:
        for reply in self.session.get("derivscope/service/*/member/*/status", timeout=2):
            if reply.ok is not None:
                return True
        return False

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def test_a_restarted_service_estimates_every_sample_once(tmp_path, port):
    ep = f"tcp/127.0.0.1:{port}"
    serve = derivscope_cmd(
        "serve", "--connect", ep, "--status-interval", "0", "--rrd", str(tmp_path / "a.rrd")
    )
    rig = derivscope_cmd(
        "rig", "--duration", str(DURATION), "--connect", ep, "--wait", "30", "--history", "30"
    )
    with running(derivscope_cmd("router", "--listen", ep)):
        watch = Watch(port)
        try:
            with running(serve) as first:
                assert wait_until(watch.served, 60), "the first service did not answer"
                with running(rig) as r:
                    assert wait_until(lambda: len(watch.times) > 1500, 60)
                    os.killpg(first.pid, signal.SIGKILL)
                    first.wait(10)
                    stopped = max(watch.times)
                    with running(serve) as second:  # (the rig goes on alone meanwhile)
                        assert r.wait(60) == 0
                        assert wait_until(lambda: len(watch.times) >= DURATION * 1000, 30), len(
                            watch.times
                        )
                        status = _status(watch)
                        second.send_signal(signal.SIGTERM)
                        err = second.communicate(timeout=30)[1]
            assert f"[{RIG}] fetching its history from seq {stopped + 1}" in err, err
            with watch.lock:
                times, velocity, positions = (
                    dict(watch.times),
                    dict(watch.velocity),
                    watch.positions,
                )
            n = int(DURATION * 1000)
            assert sorted(times) == list(range(n))  # every sample ...
            assert set(times.values()) == {1}  # ... once
            # a plain subscriber got the position messages, unchanged, on the same key
            assert len(positions) >= n - 2000 and all(np.isfinite(list(positions.values())))
            # equal to the offline library on the whole stream (the restart warmed it up)
            y = np.array([positions[i] for i in sorted(positions)])
            ref = estimators.create("backward", 1e-3).update(y).velocity
            got = np.array([velocity[i] for i in sorted(positions)], dtype=float)
            ok = np.isfinite(ref)
            np.testing.assert_allclose(got[ok], ref[ok], rtol=1e-9, atol=1e-12)
            rig_st = status["rigs"][RIG]
            assert rig_st["samples_recovered"] > 0 and rig_st["samples_unrecovered"] == 0
            assert rig_st["samples_live"] + rig_st["samples_recovered"] == n - stopped - 1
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
    with running(serve):
        session = zenoh.open(make_config(None, [ep]))
        try:
            assert wait_until(lambda: _answers(session), 60)
            with running(rig) as r:
                assert r.wait(60) == 0
            got: list[int] = []
            sub = ext.declare_advanced_subscriber(
                session,
                messages.estimates_key(RIG),
                lambda s: got.append(json.loads(s.payload.to_bytes())["seq"]),
                history=ext.HistoryConfig(),
            )
            assert wait_until(lambda: len(got) > 50, 10), len(got)
            sub.undeclare()
            assert got == sorted(got) and got[-1] >= 1900
        finally:
            session.close()


def _answers(session: zenoh.Session) -> bool:
    for reply in session.get("derivscope/service/*/member/*/status", timeout=2):
        if reply.ok is not None:
            return True
    return False
