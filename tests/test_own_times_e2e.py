"""Samples at their own times end to end, with real processes on loopback: a DAQ-style log
replayed and piped into `serve`, and a free-running simulated DAQ (jittered, stalled,
lossy), each estimated sample for sample as the library estimates the same samples."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

import estimators
from service.core.zenoh_session import free_port

from .procs import derivscope_cmd, derivscope_main, running, wait_until
from .test_daq_logs import daq_log
from .test_service_e2e import Client, _status_ok

METHODS = ("backward", "three_point", "algebraic", "sliding_mode", "kalman")


def _serve(port: int, rrd: Path, methods: tuple[str, ...] = METHODS) -> list[str]:
    """`serve` on ``port``, recording to ``rrd`` (its default file would land in the
    working directory)."""
    return derivscope_cmd(
        "serve",
        *("--listen", f"tcp/127.0.0.1:{port}", "--status-interval", "0"),
        *("--methods", *methods, "--rrd", str(rrd)),
    )


@pytest.fixture(scope="module")
def serve_port(tmp_path_factory):
    """One `serve` of :data:`METHODS` for the checks whose rigs are their own (by name):
    its port. (The free-running rig's check serves one more method: its own service.)"""
    port = free_port()
    with running(_serve(port, tmp_path_factory.mktemp("served") / "serve.rrd")):
        yield port


def _joined(client: Client, rig: str, method: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(seq, t, velocity)`` of every sample the service estimated for ``rig``."""
    with client.lock:
        msgs = sorted(client.estimates.get((rig, method), []), key=lambda m: m["seq"])
    seq = np.concatenate([m["seq"] + np.arange(len(m["t"])) for m in msgs])
    t = np.concatenate([m["t"] for m in msgs])
    v = np.array(np.concatenate([m["velocity"] for m in msgs]), dtype=float)  # null -> NaN
    return seq, t, v


def _shortfall(rigs: dict, want: int, said: dict[str, str]) -> str:
    """What a rig that was not estimated to the end got, and what each rig said."""
    keys = ("state", "samples", "lost_samples", "rejected", "samples_live", "samples_recovered")
    got = {rig: {k: rigs.get(rig, {}).get(k) for k in keys} for rig in said}
    return f"want {want} samples a rig, got {got}; the rigs said: {said}"


def test_a_daq_log_replayed_and_piped_in_is_estimated_sample_for_sample(tmp_path, serve_port):
    """A headerless tab-separated log in ms and mm, steps wandering between 0.6 h and
    1.8 h, two pauses of 0.3 s: every sample estimated at its own time, as the library
    estimates it, nothing refused; the pauses restart every method, once each."""
    text, t, y = daq_log(3200)
    log = tmp_path / "log.tsv"
    log.write_text(text)
    layout = ("--columns", "t=0,y=1", "--units", "t=ms,y=mm")
    connect = ("--connect", f"tcp/127.0.0.1:{serve_port}", "--wait", "20")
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
    client = Client(serve_port)
    try:
        assert wait_until(lambda: _status_ok(client), 30), "service did not answer"
        with running(replay) as r, running(piped, stdin=subprocess.PIPE) as p:
            said = {"piped": p.communicate(text, timeout=120)[1]}
            said["replayed"] = r.communicate(timeout=120)[1]
            assert r.returncode == 0 and p.returncode == 0, said

            def done() -> bool:
                st = client.status()["rigs"]
                return all(st.get(k, {}).get("samples") == len(t) for k in ("replayed", "piped"))

            assert wait_until(done, 60), _shortfall(client.status()["rigs"], len(t), said)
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


def test_a_free_running_simulated_rig_through_serve_is_estimated_as_the_library_does(
    tmp_path, port
):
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
    with running(_serve(port, tmp_path / "serve.rrd", (*METHODS, "kalman_smoother"))):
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


def _runs(msgs: list[dict]) -> list[list[dict]]:
    """A rig's messages in arrival order, cut into runs where its seq goes back."""
    runs: list[list[dict]] = []
    for m in msgs:
        if not runs or m["seq"] < runs[-1][-1]["seq"]:
            runs.append([])
        runs[-1].append(m)
    return runs


def _columns(msgs: list[dict], *keys: str) -> list[np.ndarray]:
    return [np.array(np.concatenate([m[k] for m in msgs]), dtype=float) for k in keys]


def test_a_lab_of_rigs_that_pause_restart_and_get_a_variant_is_estimated_rig_by_rig(serve_port):
    """Six rigs through one service, whose estimators are channels of shared banks: three
    free-running (jittered, lossy, stalled), three on a perfect clock that stop and run
    again (a new run each), and a variant added while they stream. Each rig's estimates of
    each run equal the library's on that run's samples alone, the variant's from the
    sample it started at."""
    import json
    import threading

    from plant import wire

    seen: dict[str, list[dict]] = {}
    lock = threading.Lock()

    def on_position(sample) -> None:
        m = json.loads(sample.payload.to_bytes())
        with lock:
            seen.setdefault(m["rig"], []).append(m)

    connect = ("--connect", f"tcp/127.0.0.1:{serve_port}", "--wait", "20")
    free = derivscope_cmd(
        *("rig", "--rigs", "3", "--duration", "14", "--speed", "2", "--seed", "5"),
        *("--jitter", "0.5", "--drop", "0.01", "--pause-every", "1.5", "--pause-length", "0.2"),
        *connect,
    )
    clocked = ("rig", "--rigs", "3", "--first-rig", "3", "--duration", "2", "--speed", "2")
    client = Client(serve_port)
    sub = client.session.declare_subscriber(wire.position_key("*"), on_position)
    try:
        assert wait_until(lambda: _status_ok(client), 30), "service did not answer"
        with running(free) as r:
            with running(derivscope_cmd(*clocked, *connect)) as first:
                assert first.wait(timeout=60) == 0
            add = derivscope_main(  # (the command run in this process)
                *("variant", "add", "kal2", "kalman", "q=2000"),
                *("--connect", f"tcp/127.0.0.1:{serve_port}"),
            )
            assert add.returncode == 0, add.stderr
            with running(derivscope_cmd(*clocked, "--seed", "9", *connect)) as again:
                assert again.wait(timeout=60) == 0
            assert r.wait(timeout=120) == 0
        with lock:
            totals = {rig: sum(len(m["t"]) for m in ms) for rig, ms in seen.items()}
        assert sorted(totals) == [f"rig{i}" for i in range(6)]

        def all_estimated() -> bool:
            with client.lock:
                got = {
                    rig: sum(len(m["t"]) for m in client.estimates.get((rig, "kalman"), []))
                    for rig in totals
                }
            return got == totals

        assert wait_until(all_estimated, 30)
    finally:
        sub.undeclare()
        client.close()
    h = 1e-3
    for rig, msgs in seen.items():
        runs = _runs(msgs)
        assert len(runs) == (1 if rig in ("rig0", "rig1", "rig2") else 2), rig
        for method in (*METHODS, "kal2"):
            with client.lock:
                published = _runs(client.estimates.get((rig, method), []))
            if method == "kal2" and len(published) < len(runs):
                published = [[], *published]  # (added during the first run of rig3..5)
            assert len(published) == len(runs), (rig, method)
            for k, (run, est) in enumerate(zip(runs, published, strict=True)):
                t, y = _columns(run, "t", "y")
                if method == "kal2":
                    if not est:
                        continue
                    start = int(np.searchsorted(t, est[0]["t"][0]))  # its first sample
                    t, y = t[start:], y[start:]
                got_t, got_v = _columns(est, "t", "velocity")
                assert np.array_equal(got_t, t), (rig, method, k)
                lib = estimators.create("kalman", h, q=2000.0) if method == "kal2" else None
                want = (lib or estimators.create(method, h)).update(y, t).velocity
                np.testing.assert_allclose(
                    got_v, want, rtol=1e-12, atol=1e-15, err_msg=f"{rig} run {k} {method}"
                )
                assert np.array_equal(np.isnan(got_v), np.isnan(want)), (rig, method, k)
    with client.lock:  # the variant ran mid-run on the free rigs, from the start of a new run
        assert client.estimates.get(("rig0", "kal2")), "the variant never ran on rig0"
        assert client.estimates["rig3", "kal2"][0]["seq"] == 0
