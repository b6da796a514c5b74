"""Method variants added and removed while a rig streams (real processes)."""

from __future__ import annotations

import json
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
import zenoh

import estimators
from service.cli import build_parser, make_source
from service.live import messages
from service.live.zenoh_session import make_config

from . import rrd
from .procs import derivscope_cmd, running, wait_until


class Tap:
    """The estimates messages of rig0, as they arrive."""

    def __init__(self, listen: str) -> None:
        self.session = zenoh.open(make_config(None, [listen]))
        self.lock = threading.Lock()
        self.est: list[dict] = []
        self.subs = [self.session.declare_subscriber(messages.estimates_key("rig0"), self._on_est)]

    def _on_est(self, s) -> None:
        with self.lock:
            self.est.append(json.loads(s.payload.to_bytes()))

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def _variant(listen: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        derivscope_cmd("variant", *args, "--connect", listen),
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_a_variant_added_and_removed_while_a_rig_streams(tmp_path, port):
    listen = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "v.rrd"
    serve = derivscope_cmd(
        "serve", "--listen", listen, "--rrd", str(out), "--methods", "backward", "three_point"
    )
    rig = derivscope_cmd("rig", "--duration", "12", "--connect", listen)
    with running(serve) as svc:
        tap = Tap(listen)
        try:
            with running(rig) as pub:
                assert wait_until(lambda: len(tap.est) > 100, 30)
                add = _variant(listen, "add", "bw5", "backward", "H=0.005")
                assert add.returncode == 0, add.stderr
                assert "bw5 = backward {'H': 0.005}" in add.stdout
                listed = _variant(listen, "list")
                assert "backward, three_point, bw5 = backward" in listed.stdout
                gone = _variant(listen, "remove", "bw5")
                assert gone.returncode == 0 and "bw5" not in gone.stdout
                for args, why in (
                    (("add", "x", "nosuch"), "unknown method 'nosuch'"),
                    (("add", "y", "backward", "H=-1"), "method 'y': H out of range"),
                    (("add", "three_point", "kalman"), "method 'three_point' is configured twice"),
                    (("remove", "backward"), "'backward' is a configured method"),
                    (("remove", "bw5"), "no variant named 'bw5'"),
                ):
                    bad = _variant(listen, *args)
                    assert bad.returncode == 1 and why in bad.stderr, (args, bad.stderr)
                _, err = pub.communicate(timeout=60)
                assert pub.returncode == 0, err
            time.sleep(1.0)
        finally:
            tap.close()
        svc.send_signal(signal.SIGTERM)
        _, err = svc.communicate(timeout=60)
    assert "variant add bw5" in err and "variant remove bw5" in err
    with tap.lock:
        est = list(tap.est)
    # the rig's samples, offline: the same source the command line built
    src = make_source(build_parser().parse_args(["rig", "--duration", "12"]))
    y = src.read(src.total)[0].y
    # (while the routes to a new publisher settle, its first messages may not all reach the
    # tap (one of the first ten went missing twice on a loaded host): from the 50th on, before
    # the variant comes, every sample once; a busy worker merges a rig's messages of one
    # pass into one segment, so messages may cover more than the rig's 10 samples)
    spans = sorted((m["seq"], m["seq"] + len(m["t"])) for m in est)
    start = spans[50][0]
    covered = [k for a, b in spans if a >= start for k in range(a, b)]
    assert covered == list(range(start, 12000))
    # the configured methods' streams are untouched: the offline computation throughout
    for name in ("backward", "three_point"):
        v = np.full(len(y), np.nan)
        for m in est:
            v[m["seq"] : m["seq"] + len(m["t"])] = np.array(m["methods"][name]["velocity"], float)
        want = estimators.differentiate(y, 1e-3, name).velocity
        np.testing.assert_allclose(
            v[start:], want[start:], rtol=0, atol=1e-12 * np.nanmax(np.abs(want))
        )
    # the variant from its first sample on: a fresh estimator, the offline computation
    with_v = [m for m in est if "bw5" in m["methods"]]
    assert with_v, "the variant was never published"
    first = min(m["seq"] for m in with_v)
    last = max(m["seq"] + len(m["t"]) for m in with_v)
    assert 0 < first and last < 12000  # added and removed mid-stream
    got = np.full(last - first, np.nan)
    for m in with_v:
        got[m["seq"] - first : m["seq"] - first + len(m["t"])] = np.array(
            m["methods"]["bw5"]["velocity"], float
        )
    want = estimators.differentiate(y[first:last], 1e-3, "backward", H=0.005).velocity
    assert np.isnan(got[:5]).all()  # its warm-up shows
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.nanmax(np.abs(want)))
    # recorded like any method (a series of the velocity view), the recording verified
    assert rrd.verify(out).returncode == 0
    data = rrd.scalars(out)
    assert any(k.startswith("/rig/rig0/velocity") and k.endswith("bw5") for k in data), sorted(data)


def test_a_delayed_variant_is_published_with_its_delay_and_recorded_at_its_time(tmp_path, port):
    listen = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "late.rrd"
    serve = derivscope_cmd("serve", "--listen", listen, "--rrd", str(out), "--methods", "backward")
    rig = derivscope_cmd("rig", "--duration", "6", "--connect", listen)
    with running(serve) as svc:
        tap = Tap(listen)
        try:
            with running(rig) as pub:
                assert wait_until(lambda: len(tap.est) > 50, 30)
                add = _variant(listen, "add", "ks", "kalman_smoother", "lag=0.02", "q=1e3")
                assert add.returncode == 0, add.stderr
                _, err = pub.communicate(timeout=60)
                assert pub.returncode == 0, err
            time.sleep(1.0)
        finally:
            tap.close()
        svc.send_signal(signal.SIGTERM)
        svc.communicate(timeout=60)
    src = make_source(build_parser().parse_args(["rig", "--duration", "6"]))
    b = src.read(src.total)[0]
    with tap.lock:
        late = [m for m in tap.est if "ks" in m["methods"]]
    assert late and all(m["methods"]["ks"]["delay"] == 0.02 for m in late)
    assert all("delay" not in m["methods"]["backward"] for m in tap.est)
    first = min(m["seq"] for m in late)
    last = max(m["seq"] + len(m["t"]) for m in late)
    got = np.full(last - first, np.nan)
    for m in late:
        got[m["seq"] - first : m["seq"] - first + len(m["t"])] = np.array(
            m["methods"]["ks"]["velocity"], float
        )
    want = estimators.differentiate(b.y[first:last], 1e-3, "kalman_smoother", lag=0.02, q=1e3)
    np.testing.assert_allclose(got, want.velocity, rtol=0, atol=1e-12)
    # recorded at the time each estimate is of: 20 samples before it was made
    assert rrd.verify(out).returncode == 0
    t, v = rrd.scalars(out)["/rig/rig0/velocity/ks"]
    assert t[0] == pytest.approx(b.t[first], abs=1e-9)  # (its first 20 are warm-up)
    k = np.rint(t / 1e-3).astype(int)
    np.testing.assert_allclose(v, want.velocity[k - first + 20], rtol=0, atol=1e-12)
