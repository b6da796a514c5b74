"""`derivscope serve` in its own process, a rig in another, bad input from the test:
real Zenoh sessions on loopback, a real .rrd read back."""

from __future__ import annotations

import json
import signal
import threading
import time

import numpy as np
import zenoh

from plant import wire
from service.core import messages
from service.core.zenoh_session import make_config

from . import rrd
from .procs import derivscope_cmd, running, wait_until


class Client:
    """The test's own session: collects estimates and metrics, sends bad input."""

    def __init__(self, port: int) -> None:
        self.session = zenoh.open(make_config(None, [f"tcp/127.0.0.1:{port}"]))
        self.lock = threading.Lock()
        self.estimates: dict[tuple[str, str], list[dict]] = {}
        self.metrics: list[dict] = []
        self.subs = [
            self.session.declare_subscriber(messages.estimates_key("*"), self._on_est),
            self.session.declare_subscriber("derivscope/rig/*/metrics", self._on_metrics),
        ]

    def _on_est(self, s: zenoh.Sample) -> None:
        m = json.loads(s.payload.to_bytes())
        assert m["schema"] == messages.ESTIMATES_SCHEMA
        with self.lock:  # one message for every method: kept per (rig, method)
            for name, est in m["methods"].items():
                one = {k: m[k] for k in ("rig", "service", "seq", "t")}
                self.estimates.setdefault((m["rig"], name), []).append({**one, **est})

    def _on_metrics(self, s: zenoh.Sample) -> None:
        with self.lock:
            self.metrics.append(json.loads(s.payload.to_bytes()))

    def put(self, rig: str, payload: bytes) -> None:
        self.session.put(wire.position_key(rig), payload)

    def status(self, name: str = "derivscope", timeout: float = 5.0) -> dict:
        for reply in self.session.get(messages.status_key(name), timeout=timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        raise AssertionError("no status reply")

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def _msg(rig: str, seq: int, n: int = 10, h: float = 1e-3, **changes) -> dict:
    t = ((seq + np.arange(n)) * h).tolist()
    msg = {"schema": wire.POSITION_SCHEMA, "rig": rig, "seq": seq, "h": h, "t": t, "y": [0.01] * n}
    msg.update(changes)
    return msg


def _b(msg: dict) -> bytes:
    return json.dumps(msg).encode()


def _wait(pred, timeout=30.0) -> bool:
    return wait_until(pred, timeout)


def test_service_survives_every_bad_input_and_keeps_serving(tmp_path, port):
    out = tmp_path / "svc.rrd"
    svc_cmd = derivscope_cmd(
        "serve",
        "--rrd",
        str(out),
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--max-rigs",
        "3",
        "--max-payload",
        "4096",
        "--status-interval",
        "0",
    )
    rig_cmd = derivscope_cmd(
        "rig", "--duration", "0", "--speed", "1", "--connect", f"tcp/127.0.0.1:{port}"
    )
    # (the rig, which waits for the service's subscriber, starts with it)
    with running(svc_cmd) as svc, running(rig_cmd) as rig:
        client = Client(port)
        try:
            assert _wait(lambda: _status_ok(client)), "service did not answer its status"
            assert _wait(lambda: len(client.estimates.get(("rig0", "backward"), [])) > 50)
            good = 0
            bad = [
                b"{not json",
                _b(_msg("bad", 0, schema="derivscope.position/9")),
                _b({k: v for k, v in _msg("bad", 0).items() if k != "h"}),
                _b(_msg("bad", 0, extra=True)),
                _b(_msg("bad", 0, y=[0.0] * 9)),
                _b(_msg("bad", 0, y=[float("nan")] * 10)),
                _b(_msg("bad", 0, t=[float("inf")] * 10)),
                _b(_msg("bad", 0, t=[0.0] * 10)),
                b"{" + b" " * 5000 + b"}",
            ]
            for p in bad:
                client.put("bad", p)
            # a stream with a duplicate, a gap and an h change, then good data again
            for seq in (0, 10, 10, 0, 40, 50):
                client.put("bad", _b(_msg("bad", seq)))
                good += 1
            client.put("bad", _b(_msg("bad", 60, h=2e-3)))
            # one spoofed message far ahead on the real rig's key: refused, not a gap
            client.put("rig0", _b(_msg("rig0", 10**9)))
            for extra in ("x1", "x2"):  # rig0 and bad fill the cap of 3 with x1
                client.put(extra, _b(_msg(extra, 0)))
            kinds = (
                "not_json",
                "schema",
                "fields",
                "length",
                "nonfinite",
                "time",
                "oversize",
                "duplicate",
                "gap",
                "h_change",
                "too_many_rigs",
            )
            assert _wait(lambda: all(client.status()["rejected"][k] for k in kinds))
            st = client.status()
            n_before = len(client.estimates[("rig0", "backward")])
            # still serving at its pace: 50 more messages within 1 s
            more = lambda: len(client.estimates[("rig0", "backward")]) > n_before + 50  # noqa: E731
            assert _wait(more, 1.0)
            svc.send_signal(signal.SIGTERM)  # mid-stream
            _, err = svc.communicate(timeout=30)
            assert svc.returncode == 0, err
            assert rig.poll() is None  # the rig is unaffected
        finally:
            client.close()
    rej = st["rejected"]
    assert all(rej[kind] >= 1 for kind in kinds), rej
    assert rej["duplicate"] == 2 and rej["gap"] == 1 and rej["too_many_rigs"] == 1
    assert st["rigs"]["bad"]["rejected"]["nonfinite"] == 2
    assert st["rigs"]["x2"]["rejected"] == {"too_many_rigs": 1}
    r0 = st["rigs"]["rig0"]  # the spoof was refused; the real stream lost nothing
    assert r0["state"] == "online" and r0["rejected"] == {"seq_jump": 1}
    assert st["latency_ms"]["p99"] > 0 and st["estimates_out"] > 0
    for name in ("[bad] not_json", "[bad] gap", "[bad] duplicate", "[x2] too_many_rigs"):
        assert name in err
    # rig0's estimates are contiguous: nothing was lost while the bad rig misbehaved
    est = client.estimates[("rig0", "sliding_mode")]
    seqs, ends = [m["seq"] for m in est], [m["seq"] + len(m["t"]) for m in est]
    assert seqs[1:] == ends[:-1] and ends[-1] - seqs[0] >= 10 * len(est)
    assert client.metrics and client.metrics[-1]["schema"] == messages.METRICS_SCHEMA
    # the recording, cut by SIGTERM in mid-stream, verifies and reads back
    v = rrd.verify(out)
    assert v.returncode == 0, v.stderr
    data = rrd.scalars(out)
    t, vel = data["/rig/rig0/velocity/backward"]
    assert len(t) > 500 and np.all(np.diff(t) > 0)
    assert "/rig/rig0/metrics/mse/velocity/sliding_mode" in data
    logs = rrd.texts(out, "TextLog:text")
    assert any("gap" in x for x in logs["/rig/bad/log"])


def _status_ok(client: Client) -> bool:
    try:
        return client.status(timeout=1.0)["schema"] == messages.STATUS_SCHEMA
    except AssertionError:
        return False


def _listening_addresses(port: int) -> list[str]:
    """IPv4/IPv6 addresses with a TCP socket listening on ``port`` (from /proc/net)."""
    out = []
    for path, v6 in (("/proc/net/tcp", False), ("/proc/net/tcp6", True)):
        try:
            lines = open(path).read().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            local, state = ln.split()[1], ln.split()[3]
            addr, p = local.split(":")
            if state != "0A" or int(p, 16) != port:
                continue
            if v6:
                out.append("::" if set(addr) == {"0"} else addr)
            else:
                out.append(".".join(str(int(addr[i : i + 2], 16)) for i in (6, 4, 2, 0)))
    return out


def test_serve_hosts_a_grpc_server_on_loopback_only(tmp_path, port):
    import socket

    from service.core.zenoh_session import free_port

    grpc = free_port()
    cmd = derivscope_cmd(
        "serve",
        "--rerun-server",
        str(grpc),
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--status-interval",
        "0",
    )
    with running(cmd) as svc:
        deadline = time.monotonic() + 30
        ok = False
        while time.monotonic() < deadline and not ok:
            with socket.socket() as s:
                ok = s.connect_ex(("127.0.0.1", grpc)) == 0
            time.sleep(0.1)
        assert ok, "the gRPC server did not come up"
        listening = _listening_addresses(grpc)
        assert listening and all(a == "127.0.0.1" for a in listening), listening
        svc.send_signal(signal.SIGTERM)
        _, err = svc.communicate(timeout=30)
        assert svc.returncode == 0, err
        assert f"127.0.0.1:{grpc}" in err
