"""Per-rig stream checks and metrics, without Zenoh: gaps, duplicates, h changes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import estimators
from plant.sources import ReferenceSource, SimulatedRig
from plant.wire import LoopSignals
from service.core.config import ServiceConfig, load
from service.core.pipeline import RigPipeline
from service.core.segment import concat


def _batches(src, n=10):
    return [bs[0] for bs in src.batches(n)]


def test_estimates_equal_offline_batch():
    cfg = ServiceConfig()
    pipe = RigPipeline("rig0", cfg)
    bs = _batches(SimulatedRig(duration=2.0, seed=1))
    outs = [pipe.accept(b)[0] for b in bs]
    y = np.concatenate([b.y for b in bs])
    for m in estimators.study_methods():
        got = np.concatenate([o.estimates[m].velocity for o in outs])
        want = estimators.differentiate(y, 1e-3, m).velocity
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.nanmax(np.abs(want)))
        assert np.array_equal(np.isnan(got), np.isnan(want))


@pytest.mark.parametrize("signals", [(), ("analytic",), ("analytic", "truth"), ("truth", "loop")])
def test_a_segment_of_several_batches_is_their_fields_end_to_end(signals):
    """``concat``: each field the batches' own values in order (a merged segment is what
    the estimators and the scorer see), each a C-contiguous float64 row; the loop's last
    feedback and state; one batch is itself."""
    rng = np.random.default_rng(3)
    bs = _batches(SimulatedRig(duration=0.05, seed=2), n=7)[:4]
    keep = set(signals)
    bs = [
        dataclasses.replace(
            b,
            analytic=b.analytic if "analytic" in keep else None,
            truth=b.truth if "truth" in keep else None,
            loop=LoopSignals(*rng.normal(size=(3, len(b))), f"fb{i}", f"why{i}")
            if "loop" in keep
            else None,
        )
        for i, b in enumerate(bs)
    ]
    assert concat(bs[:1]) is bs[0]
    m = concat(bs)
    assert (m.rig, m.seq, m.h) == (bs[0].rig, bs[0].seq, bs[0].h)
    fields = [("t",), ("y",)] + [(s, k) for s in ("analytic", "truth") for k in "yva"]
    fields += [("loop", k) for k in ("u", "sigma", "e")]
    for path in fields:
        if path[0] in ("analytic", "truth", "loop") and path[0] not in keep:
            assert getattr(m, path[0]) is None
            continue
        got = m
        for k in path:
            got = getattr(got, k)
        want = []
        for b in bs:
            part = b
            for k in path:
                part = getattr(part, k)
            want.append(part)
        assert np.array_equal(got, np.concatenate(want)), path
        assert got.dtype == np.float64 and got.flags.c_contiguous, path
    if "loop" in keep:
        assert (m.loop.feedback, m.loop.unstable) == ("fb3", "why3")


def test_duplicate_and_older_batches_are_dropped():
    pipe = RigPipeline("r", ServiceConfig())
    bs = _batches(ReferenceSource(duration=0.1))
    for b in bs[:5]:
        assert pipe.accept(b)[2] is None
    res, warn, rej = pipe.accept(bs[4])
    assert res is None and rej.kind == "duplicate"
    res, warn, rej = pipe.accept(bs[1])
    assert res is None and rej.kind == "duplicate" and pipe.rejected["duplicate"] == 2
    assert pipe.accept(bs[5])[2] is None and pipe.samples == 60


def test_a_gap_is_counted_and_one_longer_than_a_pause_restarts_the_estimators():
    cfg = ServiceConfig(methods=load(methods=["backward"]).methods)
    pipe = RigPipeline("r", cfg)
    bs = _batches(ReferenceSource(duration=1.0), n=50)
    for b in bs[:6]:
        pipe.accept(b)
    res, warn, rej = pipe.accept(bs[8])
    assert rej is None and [k for k, _ in warn] == ["gap"] and pipe.rejected["gap"] == 1
    assert pipe.lost == 100 and "100 samples lost over 0.101 s" in warn[0][1]
    # 0.1 s without a sample is a pause: the backward difference restarts and needs
    # H = 100 samples of history again; the metrics' windows go on
    assert np.isnan(res.estimates["backward"].velocity).all()
    assert pipe.bank.restarts()["backward"] == {"count": 1, "last_t": float(bs[8].t[0])}
    assert pipe.metrics()["backward"]["velocity"]["analytic"]["rolling"]["n"] > 0
    assert pipe.next_seq == bs[8].seq + 50


def _own_time_batches(rng, n_batches=120, size=10, h=1e-3):
    """Batches of a free-running clock (steps h (1 + 0.5 u)), 1 % of the samples lost
    (seq jumps) and a 0.25 s pause after batch 60: what a DAQ's messages look like."""
    from plant.wire import PositionBatch, Signals

    out, seq, t = [], 0, 0.0
    for i in range(n_batches):
        steps = h * (1 + 0.5 * rng.uniform(-1, 1, size))
        if i == 60:
            steps[0] += 0.25
        times = t + np.cumsum(steps)
        y = 0.04 * np.sin(np.pi * times)
        v = 0.04 * np.pi * np.cos(np.pi * times)
        a = -0.04 * np.pi**2 * np.sin(np.pi * times)
        out.append(PositionBatch("r", seq, h, times, y, Signals(y, v, a)))
        t = float(times[-1])
        seq += size + (1 if rng.uniform() < 0.1 else 0)  # a sample lost after it
    return out


def test_a_free_running_stream_is_estimated_as_the_library_does_on_its_times():
    cfg = ServiceConfig(methods=load(methods=["study", "kalman"]).methods)
    pipe = RigPipeline("r", cfg)
    bs = _own_time_batches(np.random.default_rng(3))
    results, warnings, rejections = pipe.accept_many(bs)
    assert not rejections
    lost = sum(b2.seq - (b1.seq + len(b1)) for b1, b2 in zip(bs[:-1], bs[1:], strict=True))
    assert lost > 0 and pipe.lost == lost and pipe.rejected["gap"] == lost
    t = np.concatenate([b.t for b in bs])
    y = np.concatenate([b.y for b in bs])
    for m in ("backward", "three_point", "algebraic", "sliding_mode", "kalman"):
        got = np.concatenate([r.estimates[m].velocity for r in results])
        est = estimators.create(m, 1e-3)
        want = est.update(y, t).velocity
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15, err_msg=m)
        assert np.array_equal(np.isnan(got), np.isnan(want)), m
        assert pipe.bank.restarts()[m]["count"] == 1 == est.restarts  # the pause only
    steps = pipe.steps.summary()
    assert 0.5e-3 <= steps["min"] and steps["max"] >= 0.25 and 0.9e-3 < steps["median"] < 1.1e-3


def test_a_batch_whose_time_does_not_follow_the_stream_is_refused():
    bs = _own_time_batches(np.random.default_rng(4), n_batches=3)
    pipe = RigPipeline("r", ServiceConfig())
    pipe.accept(bs[0])
    back = dataclasses.replace(bs[1], t=bs[1].t - (bs[1].t[0] - bs[0].t[-1]))  # starts at the last
    res, warn, rej = pipe.accept(back)
    assert (
        res is None and rej.kind == "time" and "not after the stream's last sample" in rej.message
    )
    assert pipe.accept(bs[1])[2] is None and pipe.rejected["time"] == 1


def test_h_change_restarts_with_the_new_period():
    pipe = RigPipeline("r", ServiceConfig())
    for b in _batches(ReferenceSource(duration=0.2, h=1e-3)):
        pipe.accept(b)
    b5 = _batches(ReferenceSource(duration=0.2, h=5e-3))[0]
    res, warn, rej = pipe.accept(b5)
    assert rej is None and warn[0][0] == "h_change" and pipe.h == 5e-3
    assert pipe.bank["backward"].params["H"] == pytest.approx(0.5)  # still 100 samples


def test_method_that_cannot_run_at_this_h_is_reported_not_fatal():
    cfg = load(params=["algebraic.T=0.2"])  # 200 samples at 1 ms, but only 2 at 100 ms
    pipe = RigPipeline("r", cfg)
    b = _batches(ReferenceSource(duration=2.0, h=0.1))[0]
    res, warn, rej = pipe.accept(b)
    assert rej is None and "algebraic" not in res.estimates and "backward" in res.estimates
    assert warn[0][0] == "bad_params" and "T" in warn[0][1]


def test_steady_metrics_against_both_references():
    pipe = RigPipeline("r", ServiceConfig(steady_start=0.5))
    bs = _batches(SimulatedRig(duration=1.5, seed=2), n=100)
    for b in bs:
        pipe.accept(b)
    m = pipe.metrics()["three_point"]["velocity"]
    v_est = estimators.differentiate(np.concatenate([b.y for b in bs]), 1e-3, "three_point")
    t = np.concatenate([b.t for b in bs])
    for ref, arr in (
        ("truth", np.concatenate([b.truth.v for b in bs])),
        ("analytic", np.concatenate([b.analytic.v for b in bs])),
    ):
        e = (v_est.velocity - arr)[t >= 0.5]
        assert m[ref]["steady"]["mse"] == pytest.approx(np.mean(e**2), rel=1e-10)
        assert m[ref]["steady"]["std"] == pytest.approx(np.std(e), rel=1e-9)
        assert m[ref]["steady"]["n"] == e.size


def test_config_validation_names_the_problem(tmp_path):
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        load(methods=["nope"])
    with pytest.raises(ValueError, match="method 'sliding_mode': L out of range"):
        load(params=["sliding_mode.L=-1"])
    with pytest.raises(ValueError, match="metrics_window"):
        load(metrics_window=0.0)
    p = tmp_path / "c.toml"
    p.write_text(
        '[service]\nmax_rigs = 3\n[methods.sm_implicit]\nmethod = "sliding_mode"\n'
        'discretization = "implicit"\n[methods.backward]\nH_samples = 50\n'
    )
    cfg = load(p)
    assert cfg.max_rigs == 3 and [m.name for m in cfg.methods] == ["sm_implicit", "backward"]
    p.write_text("[service]\nbogus = 1\n")
    with pytest.raises(ValueError, match="unknown key"):
        load(p)
    p.write_text("[methods.backward]\nH_samples = 0\n")
    with pytest.raises(ValueError, match="H_samples"):
        load(p)


def test_an_offline_rig_whose_seq_goes_back_starts_a_new_run():
    pipe = RigPipeline("r", ServiceConfig())
    bs = _batches(ReferenceSource(duration=0.1))
    for b in bs:
        pipe.accept(b)
    res, warn, rej = pipe.accept(bs[0])  # online: an old seq is a duplicate
    assert rej is not None and rej.kind == "duplicate"
    pipe.state = "offline"  # its liveliness token went away
    res, warn, rej = pipe.accept(bs[0])
    assert rej is None and [k for k, _ in warn] == ["new_run"] and pipe.state == "online"
    assert pipe.next_seq == len(bs[0]) and pipe.rejected["duplicate"] == 1


def _feed(pipe, batch, arrival):
    results, warnings, rejections = pipe.accept_many([batch], arrivals=[arrival])
    return results, [k for k, _ in warnings], [r.kind for r in rejections]


def test_one_spoofed_seq_far_ahead_cannot_stall_the_stream():
    pipe = RigPipeline("r", ServiceConfig(methods=load(methods=["backward"]).methods))
    bs = _batches(ReferenceSource(duration=2.0))
    for b in bs[:50]:
        assert _feed(pipe, b, b.seq * 1e-3)[2] == []
    spoof = type(bs[0])("rig0", 10**9, 1e-3, (10**9 + np.arange(10)) * 1e-3, bs[0].y)
    assert _feed(pipe, spoof, 0.5)[2] == ["seq_jump"]
    for b in bs[50:]:  # the real rig is not taken for a duplicate
        assert _feed(pipe, b, b.seq * 1e-3)[2] == []
    assert pipe.samples == 2000 and pipe.rejected["duplicate"] == 0


def test_a_stream_that_keeps_arriving_replaces_one_that_stopped():
    pipe = RigPipeline("r", ServiceConfig(methods=load(methods=["backward"]).methods))
    bs = _batches(ReferenceSource(duration=3.0))
    for b in bs[:200]:  # 2 s of the old run, still "online" (its token never went)
        _feed(pipe, b, b.seq * 1e-3)
    took_over = None
    for k, b in enumerate(bs[:150]):  # a new run from seq 0, 1 s later
        res, warn, rej = _feed(pipe, b, 3.0 + b.seq * 1e-3)
        if "new_run" in warn:
            took_over = k
            break
        assert rej == ["duplicate"]
    assert took_over is not None and 95 <= took_over <= 105  # about a second
    assert pipe.first_seq == bs[took_over].seq and pipe.next_seq == bs[took_over].seq + 10


def test_a_rival_stream_never_wins_while_the_rig_keeps_streaming():
    pipe = RigPipeline("r", ServiceConfig(methods=load(methods=["backward"]).methods))
    bs = _batches(ReferenceSource(duration=4.0))
    for b in bs[:100]:
        _feed(pipe, b, b.seq * 1e-3)
    for k in range(100, 300):  # the rig goes on; a replayer sends its old samples again
        assert _feed(pipe, bs[k], bs[k].seq * 1e-3)[2] == []
        assert _feed(pipe, bs[k - 100], bs[k].seq * 1e-3 + 1e-4)[2] == ["duplicate"]
    assert pipe.next_seq == 3000 and pipe.rejected["duplicate"] == 200
