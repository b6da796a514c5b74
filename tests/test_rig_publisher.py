"""`derivscope rig` over real Zenoh sessions on loopback, in another process."""

from __future__ import annotations

import json
import signal
import threading
import time

import numpy as np
import pytest
import zenoh

from plant import wire
from plant.sources import SimulatedRig
from service.cli import main
from service.core.zenoh_session import make_config

from .procs import derivscope_cmd, running


class Collector:
    """A subscriber session listening on 127.0.0.1:port that keeps every position message."""

    def __init__(self, port: int) -> None:
        self.session = zenoh.open(make_config([f"tcp/127.0.0.1:{port}"]))
        self.lock = threading.Lock()
        self.messages: list[tuple[float, dict]] = []
        self.alive: list[tuple[str, str]] = []
        self.errors: list[Exception] = []
        self.sub = self.session.declare_subscriber(wire.POSITION_KEYS, self._on)
        self.live = self.session.liveliness().declare_subscriber(wire.ALIVE_KEYS, self._on_alive)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
            assert str(sample.encoding) == wire.ENCODING
            with self.lock:
                self.messages.append((time.monotonic(), msg))
        except Exception as exc:  # zenoh swallows callback errors: keep them
            self.errors.append(exc)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self.alive.append((str(sample.key_expr), str(sample.kind)))

    def close(self) -> None:
        self.live.undeclare()
        self.sub.undeclare()
        self.session.close()


@pytest.mark.parametrize("precompute", [False, True], ids=["live", "precomputed"])
def test_subscriber_gets_exactly_the_offline_simulation(port, precompute):
    """Live or simulated before the stream (``--precompute``): the same messages."""
    col = Collector(port)
    try:
        cmd = derivscope_cmd(
            "rig",
            "--duration",
            "1",
            "--speed",
            "0",
            "--rigs",
            "2",
            "--seed",
            "5",
            "--batch",
            "10",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            *(["--precompute"] if precompute else []),
        )
        with running(cmd) as proc:
            _, err = proc.communicate(timeout=120)
            assert proc.returncode == 0, err
        time.sleep(0.3)
    finally:
        col.close()
    assert not col.errors
    offline = [b for bs in SimulatedRig(duration=1, seed=5, rigs=2).batches(10) for b in bs]
    for rig in ("rig0", "rig1"):
        got = [m for _, m in col.messages if m["rig"] == rig]
        assert [m["seq"] for m in got] == list(range(0, 1000, 10))  # contiguous, no gap
        want = [b for b in offline if b.rig == rig]
        for m, b in zip(got, want, strict=True):
            decoded = wire.decode_position(json.dumps(m).encode(), rig)
            np.testing.assert_array_equal(decoded.y, b.y)
            np.testing.assert_array_equal(decoded.truth.v, b.truth.v)
            np.testing.assert_array_equal(decoded.analytic.a, b.analytic.a)
            assert m["schema"] == wire.POSITION_SCHEMA and m["h"] == 1e-3
    keys = {k for k, _ in col.alive}
    assert keys == {wire.alive_key("rig0"), wire.alive_key("rig1")}
    assert {kind for _, kind in col.alive} == {"SampleKind.PUT", "SampleKind.DELETE"}


def test_real_time_pacing_does_not_drift(port):
    col = Collector(port)
    try:
        cmd = derivscope_cmd(
            "rig",
            "--duration",
            "4",
            "--speed",
            "1",
            "--batch",
            "10",
            "--connect",
            f"tcp/127.0.0.1:{port}",
        )
        with running(cmd) as proc:
            _, err = proc.communicate(timeout=60)
            assert proc.returncode == 0, err
    finally:
        col.close()
    arrivals = np.array([t for t, _ in col.messages])
    seqs = np.array([m["seq"] for _, m in col.messages])
    assert len(seqs) == 400
    # wall time since the first message against sample time since the first sample
    lateness = (arrivals - arrivals[0]) - (seqs - seqs[0]) * 1e-3
    # delivery delays only ever add lateness; the publisher's schedule is the lower
    # envelope, which must not move by more than one batch (10 ms) over the run
    drift = lateness[-50:].min() - lateness[:50].min()
    assert abs(drift) < 0.010, drift
    # and most messages leave on time: within 10 ms of the schedule's envelope
    assert np.median(lateness - lateness.min()) < 0.010


def test_sigterm_stops_the_publisher_cleanly(port):
    col = Collector(port)
    try:
        cmd = derivscope_cmd("rig", "--duration", "0", "--connect", f"tcp/127.0.0.1:{port}")
        with running(cmd) as proc:
            deadline = time.monotonic() + 30
            while len(col.messages) < 20 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert len(col.messages) >= 20
            proc.send_signal(signal.SIGTERM)
            _, err = proc.communicate(timeout=10)
            assert proc.returncode == 0
            assert "published" in err
    finally:
        col.close()


def test_a_zenoh_config_file_replaces_the_defaults(tmp_path, port, capsys):
    conf = tmp_path / "z.json5"
    conf.write_text(
        "{ mode: 'peer', scouting: { multicast: { enabled: false } },\n"
        f"  connect: {{ endpoints: ['tcp/127.0.0.1:{port}'] }},\n"
        "  listen: { endpoints: ['tcp/127.0.0.1:0'] } }\n"
    )
    col = Collector(port)
    try:
        cmd = derivscope_cmd(
            "rig", "--duration", "0.2", "--speed", "0", "--zenoh-config", str(conf)
        )
        with running(cmd) as proc:
            _, err = proc.communicate(timeout=60)
            assert proc.returncode == 0, err
        time.sleep(0.3)
    finally:
        col.close()
    assert [m["seq"] for _, m in col.messages] == list(range(0, 200, 10))
    capsys.readouterr()  # the refusal: the command's exit status, in this process
    assert main(["rig", "--zenoh-config", str(tmp_path / "nope.json5")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_a_zenoh_config_file_keeps_loopback_and_no_multicast_unless_it_says_so(tmp_path):
    from service.core.zenoh_session import make_config

    bare = tmp_path / "bare.json5"
    bare.write_text("{ mode: 'peer' }\n")
    conf = make_config(None, None, bare, fallback_listen=["tcp/127.0.0.1:7447"])
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert conf.get_json("scouting/multicast/enabled") == "false"
    own = tmp_path / "own.json5"
    own.write_text(
        "{ mode: 'peer', listen: { endpoints: ['tcp/127.0.0.1:0'] },\n"
        "  scouting: { multicast: { enabled: true } } }\n"
    )
    conf = make_config(None, None, own)
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert conf.get_json("scouting/multicast/enabled") == "true"  # the file said so


def test_the_rig_says_how_many_samples_nobody_received(port):
    cmd = derivscope_cmd(
        "rig",
        "--duration",
        "0.5",
        "--speed",
        "1",
        "--wait",
        "0",
        "--connect",
        f"tcp/127.0.0.1:{port}",
    )
    with running(cmd) as proc:
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "no service receives the samples" in err
    assert "500 samples unseen" in err and "500 samples published while no service" in err


def test_remote_peers_cannot_read_the_admin_space(port):
    from service.core.zenoh_session import free_port, make_config

    p = free_port()
    conf = make_config([f"tcp/127.0.0.1:{p}"])
    assert conf.get_json("adminspace/permissions/read") == "false"  # set, not just defaulted
    svc = zenoh.open(conf)
    client = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{p}"]))
    try:
        time.sleep(0.5)
        keys = [str(r.ok.key_expr) for r in client.get("@/**", timeout=2.0) if r.ok]
        assert not any(k.startswith(f"@/{svc.info.zid()}") for k in keys), keys  # own only
    finally:
        client.close()
        svc.close()


def _flat(batches):
    return [(b.rig, b.seq, b.t.tolist(), b.y.tolist(), b.truth.v.tolist()) for b in batches]


def test_a_precomputed_stream_hands_out_the_sources_own_blocks_then_ends():
    """Read ahead in blocks of 10, the stream is the source's own, block for block, a
    free-running DAQ's losses and stalls included; then it ends, and it refuses an
    endless source and another block size."""
    from plant.params import DaqParams
    from plant.sources import Precomputed

    daq = DaqParams(jitter=0.2, drop=0.05, pause_every=0.2, pause_length=0.01)
    make = lambda: SimulatedRig(duration=0.5, seed=3, rigs=3, daq=daq)  # noqa: E731
    want = [_flat(bs) for bs in make().batches(10)]
    ahead = Precomputed(make(), 10)
    got = [_flat(bs) for bs in ahead.batches(10)]
    assert got == want and len(got) >= 40
    assert ahead.read(10) == [] and ahead.rig_ids == ["rig0", "rig1", "rig2"]
    # its wire messages, encoded ahead, are the live source's, message for message
    live = [[(b.rig, b.seq, p) for b, p in block] for block in make().messages(10)]
    told = [[(b.rig, b.seq, p) for b, p in block] for block in Precomputed(make(), 10).messages(10)]
    assert told == live and len(told) == len(want)
    assert all(wire.decode_position(p).seq == seq for block in told for _, seq, p in block)
    assert ahead.info("rig1") == make().info("rig1")
    with pytest.raises(ValueError, match="blocks of 10, not 5"):
        ahead.read(5)
    with pytest.raises(ValueError, match="needs a duration"):
        Precomputed(SimulatedRig(duration=None), 10)


def test_precompute_refuses_an_endless_or_piped_stream_by_name(capsys):
    for extra in (["--duration", "0"], ["--source", "stdin"]):
        assert main(["rig", "--precompute", "--wait", "0", *extra]) == 2
        err = capsys.readouterr().err
        assert "--precompute reads the stream to its end" in err, err
