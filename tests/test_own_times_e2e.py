"""Samples at their own times end to end, with real processes on loopback: a DAQ-style log
replayed and piped into `serve`, and a free-running simulated DAQ (jittered, stalled,
lossy), each estimated sample for sample as the library estimates the same samples."""

from __future__ import annotations

import subprocess

import numpy as np

import estimators

from .procs import derivscope_cmd, running, wait_until
from .test_daq_logs import daq_log
from .test_service_e2e import Client, _status_ok

METHODS = ("backward", "three_point", "algebraic", "sliding_mode", "kalman")


def _serve(port: int, methods: tuple[str, ...] = METHODS) -> list[str]:
    return derivscope_cmd(
        "serve",
        *("--listen", f"tcp/127.0.0.1:{port}", "--status-interval", "0"),
        *("--methods", *methods),
    )


def _joined(client: Client, rig: str, method: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(seq, t, velocity)`` of every sample the service estimated for ``rig``."""
    with client.lock:
        msgs = sorted(client.estimates.get((rig, method), []), key=lambda m: m["seq"])
    seq = np.concatenate([m["seq"] + np.arange(len(m["t"])) for m in msgs])
    t = np.concatenate([m["t"] for m in msgs])
    v = np.array(np.concatenate([m["velocity"] for m in msgs]), dtype=float)  # null -> NaN
    return seq, t, v


def test_a_daq_log_replayed_and_piped_in_is_estimated_sample_for_sample(tmp_path, port):
    """A headerless tab-separated log in ms and mm, steps wandering between 0.6 h and
    1.8 h, two pauses of 0.3 s: every sample estimated at its own time, as the library
    estimates it, nothing refused; the pauses restart every method, once each."""
    text, t, y = daq_log(3200)
    log = tmp_path / "log.tsv"
    log.write_text(text)
    layout = ("--columns", "t=0,y=1", "--units", "t=ms,y=mm")
    connect = ("--connect", f"tcp/127.0.0.1:{port}", "--wait", "20")
    replay = derivscope_cmd(
        "rig",
        "--source",
        "replay",
        "--file",
        str(log),
        "--rig-id",
        "replayed",
        "--speed",
        "20",
        *layout,
        *connect,
    )
    piped = derivscope_cmd("rig", "--source", "stdin", "--rig-id", "piped", *layout, *connect)
    h = float(np.median(np.diff(t)))
    with running(_serve(port)):
        client = Client(port)
        try:
            assert wait_until(lambda: _status_ok(client), 30), "service did not answer"
            with running(replay) as r, running(piped, stdin=subprocess.PIPE) as p:
                p.communicate(text, timeout=120)
                r.wait(timeout=120)
                assert r.returncode == 0 and p.returncode == 0

                def done() -> bool:
                    st = client.status()["rigs"]
                    return all(
                        st.get(k, {}).get("samples") == len(t) for k in ("replayed", "piped")
                    )

                assert wait_until(done, 60), client.status()["rigs"]
                assert wait_until(
                    lambda: all(
                        len(_joined(client, rig, m)[0]) == len(t)
                        for rig in ("replayed", "piped")
                        for m in METHODS
                    ),
                    30,
                )
                st = client.status()
        finally:
            client.close()
    for rig in ("replayed", "piped"):
        r = st["rigs"][rig]
        assert r["rejected"] == {} and r["lost_samples"] == 0, r
        assert r["steps"]["max"] > 0.29 and r["steps"]["min"] < 0.7 * r["steps"]["median"]
        assert set(r["restarts"]) == set(METHODS), r["restarts"]
        assert all(x["count"] == 2 for x in r["restarts"].values()), r["restarts"]
        for m in METHODS:
            seq, got_t, got_v = _joined(client, rig, m)
            assert seq.tolist() == list(range(len(t)))
            np.testing.assert_array_equal(got_t, t)
            est = estimators.create(m, r["h"])
            want = est.update(y, t).velocity
            np.testing.assert_allclose(got_v, want, rtol=1e-12, atol=1e-15, err_msg=f"{rig} {m}")
            assert np.array_equal(np.isnan(got_v), np.isnan(want))
            assert np.isfinite(want).mean() > 0.5  # estimated, not merely NaN alike
    assert abs(st["rigs"]["replayed"]["h"] - h) < 1e-6 * h


def test_a_free_running_simulated_rig_through_serve_is_estimated_as_the_library_does(port):
    """A jittered, stalled and lossy DAQ: every sample the rig published is estimated at
    its own time exactly as the library estimates the same samples; the lost samples are
    counted, each stall restarts every method and nothing spikes."""
    import json
    import threading

    from plant import wire

    seen: list[dict] = []
    lock = threading.Lock()

    def on_position(sample) -> None:
        with lock:
            seen.append(json.loads(sample.payload.to_bytes()))

    rig = derivscope_cmd(
        *("rig", "--duration", "6", "--speed", "4", "--seed", "5"),
        *("--jitter", "0.5", "--drop", "0.01", "--pause-every", "1.5", "--pause-length", "0.2"),
        *("--connect", f"tcp/127.0.0.1:{port}", "--wait", "20"),
    )
    with running(_serve(port, (*METHODS, "kalman_smoother"))):
        client = Client(port)
        sub = client.session.declare_subscriber(wire.position_key("*"), on_position)
        try:
            assert wait_until(lambda: _status_ok(client), 30), "service did not answer"
            with running(rig) as r:
                r.wait(timeout=120)
                assert r.returncode == 0
            with lock:
                total = sum(len(m["t"]) for m in seen)
            assert wait_until(lambda: client.status()["rigs"]["rig0"]["samples"] == total, 30)
            assert wait_until(
                lambda: all(len(_joined(client, "rig0", m)[0]) == total for m in METHODS), 30
            )
            st = client.status()["rigs"]["rig0"]
        finally:
            sub.undeclare()
            client.close()
    msgs = sorted(seen, key=lambda m: m["seq"])
    seq = np.concatenate([m["seq"] + np.arange(len(m["t"])) for m in msgs])
    t = np.concatenate([m["t"] for m in msgs])
    y = np.concatenate([m["y"] for m in msgs])
    v_true = np.concatenate([m["truth"]["v"] for m in msgs])
    lost = int(seq[-1] + 1 - seq[0] - len(seq))
    assert lost > 0 and st["lost_samples"] == lost and st["rejected"] == {"gap": lost}
    steps = np.diff(t)
    pauses = int((steps > 10 * st["h"]).sum())
    assert pauses >= 1 and st["steps"]["max"] > 0.2
    for m in METHODS:
        got_seq, got_t, got_v = _joined(client, "rig0", m)
        assert np.array_equal(got_seq, seq) and np.array_equal(got_t, t)
        est = estimators.create(m, st["h"])
        want = est.update(y, t).velocity
        np.testing.assert_allclose(got_v, want, rtol=1e-12, atol=1e-15, err_msg=m)
        assert np.array_equal(np.isnan(got_v), np.isnan(want)), m
        assert st["restarts"][m]["count"] == pauses == est.restarts, m
        finite = got_v[np.isfinite(got_v)]
        assert len(finite) > 0.5 * len(t) and np.abs(finite).max() < 3 * np.abs(v_true).max(), m
    # a method that needs uniform steps restarts at every other step: it says so, no guess
    assert st["restarts"]["kalman_smoother"]["count"] > len(t) / 2
