"""The Rerun recorder: 2-D entities read back, the recording rate, the interval raised
with many rigs; the hand-over's named columns; the recording process and thread writing
what the in-process one writes, and the process started and stopped quietly."""

from __future__ import annotations

import os
import pickle
import sys
import time

import numpy as np
import pytest

import estimators
from plant.sources import SimulatedRig
from plant.wire import LoopSignals, PositionBatch, Signals
from service.core import smoothed
from service.core.config import MethodConfig, ServiceConfig
from service.core.pipeline import RigPipeline
from service.core.recording import handover
from service.core.recording.handover import pack
from service.core.recording.interface import Recording
from service.core.recording.process import NICE, RecorderProcess
from service.core.recording.rerun_writer import (
    FLUSH_BUDGET,
    MAX_LOG_INTERVAL,
    RerunRecorder,
    open_recording,
)
from service.core.recording.thread import RecorderThread
from service.core.segment import BatchResult
from viewer import style

from . import rrd
from .procs import derivscope_cmd, running


def _results(duration: float = 1.0, batch: int = 10, rig: str = "rig0"):
    pipe = RigPipeline(rig, ServiceConfig())
    src = SimulatedRig(duration=duration, seed=5)
    src.rig_ids = [rig]
    return [pipe.accept(bs[0])[0] for bs in src.batches(batch)]


def _record(path, results, **kw) -> RerunRecorder:
    rec, _ = open_recording(rrd=path, say=lambda m: None)
    r = RerunRecorder(rec, [m.name for m in ServiceConfig().methods], **kw)
    for res in results:
        r.add(res)
    r.close()
    return r


def test_every_series_reads_back_as_sent(tmp_path):
    results = _results()
    _record(tmp_path / "a.rrd", results, log_interval=0.1)
    data = rrd.scalars(tmp_path / "a.rrd")
    t = np.concatenate([r.batch.t for r in results])
    y = np.concatenate([r.batch.y for r in results])
    np.testing.assert_array_equal(data["/rig/rig0/position/measured"][1], y)
    np.testing.assert_allclose(data["/rig/rig0/position/measured"][0], t, rtol=0, atol=1e-9)  # ns
    v = np.concatenate([r.estimates["sliding_mode"].velocity for r in results])
    np.testing.assert_array_equal(data["/rig/rig0/velocity/sliding_mode"][1], v)
    truth = np.concatenate([r.batch.truth.a for r in results])
    np.testing.assert_array_equal(data["/rig/rig0/acceleration/truth"][1], truth)
    err = np.concatenate([r.errors[:, 3, 0] for r in results])  # sliding_mode, velocity
    np.testing.assert_array_equal(data["/rig/rig0/error/velocity/sliding_mode"][1], err)


def test_a_long_log_interval_sends_early_instead_of_growing_the_buffers(tmp_path):
    results = _results(duration=5.0, batch=300)
    r = _record(tmp_path / "l.rrd", results, log_interval=2.0)
    assert r._bufs["rig0"].capacity == 2048  # 2 s at 1 kHz; 2100 rows would need 4096
    t, y = rrd.scalars(tmp_path / "l.rrd")["/rig/rig0/position/measured"]
    np.testing.assert_array_equal(y, np.concatenate([res.batch.y for res in results]))


def test_a_new_run_at_a_record_rate_keeps_one_interval_buffered(tmp_path):
    first = _results(duration=25.0, batch=100)
    again = _results(duration=20.0, batch=100)  # time back at 0: no regular flush for 25 s
    r = _record(tmp_path / "n.rrd", first + again, log_interval=2.0, record_rate=100.0)
    assert r._bufs["rig0"].capacity == 1024  # 200 rows an interval; never grown


def test_record_rate_keeps_every_kth_sample(tmp_path):
    results = _results()
    _record(tmp_path / "r.rrd", results, log_interval=0.1, record_rate=100.0)
    t, y = rrd.scalars(tmp_path / "r.rrd")["/rig/rig0/position/measured"]
    assert len(t) == 100  # 1 s at 100 Hz of a 1 kHz stream
    np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-9)
    full = np.concatenate([r.batch.y for r in results])
    np.testing.assert_array_equal(y, full[::10])


def test_the_log_interval_grows_with_the_number_of_rigs(tmp_path):
    rec, _ = open_recording(rrd=tmp_path / "m.rrd", say=lambda m: None)
    said: list[str] = []
    r = RerunRecorder(rec, ["backward"], log_interval=0.1, say=said.append)
    rigs = int(1.5 * FLUSH_BUDGET)
    for i in range(rigs):
        r.add_rig(f"rig{i}")
    assert r.effective_interval == pytest.approx(rigs / FLUSH_BUDGET)
    assert said and "raised" in said[-1] and str(rigs) in said[-1]
    for i in range(rigs, 10 * rigs):  # capped: a rig's buffers hold at most that long
        r.add_rig(f"rig{i}")
    r.close()
    assert r.effective_interval == MAX_LOG_INTERVAL


def test_a_files_figures_are_held_and_go_out_a_chunk_per_interval(tmp_path):
    """Held for ``figures_interval``, the rolling series, the table and the bars keep every
    row (every metrics point; one table and bar row per NOW_INTERVAL, the last of the last
    figures), sent as one chunk per entity per interval instead of one per update."""
    names = [m.name for m in ServiceConfig().methods]
    rec, _ = open_recording(rrd=tmp_path / "f.rrd", say=lambda m: None)
    r = RerunRecorder(rec, names, log_interval=1.0, figures_interval=5.0)
    for res in _results(duration=12.0, batch=100):
        r.add(res)
        t = float(res.batch.t[-1])
        table = np.full((len(names), 2, 2), t)  # (each figure its own sample time)
        table[:, 1, 0] = 2 * t  # the acceleration's MSE
        r.add_metrics("rig0", t, table, "truth")
    r.close()
    path = tmp_path / "f.rrd"
    metric_t, metric_v = rrd.scalars(path)["/rig/rig0/metrics/mse/velocity/backward"]
    assert len(metric_t) == 120  # a point per 0.1 s message
    np.testing.assert_allclose(metric_v, metric_t, atol=1e-9)
    tables = rrd.texts(path, "TextDocument:text")["/rig/rig0/summary"]
    assert len(tables) == 13  # t = 0.099 s, then 1.099 ... 11.099, then the last: 11.999
    assert "at t = 0.10 s" in tables[0] and "at t = 12.00 s" in tables[-1], tables[-1]
    bars = rrd.bar_charts(path)
    for q, scale in (("velocity", 1), ("acceleration", 2)):
        for i, m in enumerate(names):
            got = bars[f"/rig/rig0/bars/{q}/{m}"]
            assert got["abscissa"] == [float(i)] and got["color"] == style.method_color(i)
            want = [scale * (k + 0.099) for k in range(12)] + [scale * 11.999]
            np.testing.assert_allclose(got["values"], want, atol=1e-9)
    chunks = rrd.chunks_per_entity(path)
    for entity in ("summary", "bars/velocity/backward", "metrics/std/acceleration"):
        assert chunks[f"/rig/rig0/{entity}"] <= 4, (entity, chunks)  # at 1 s, 6, 11, the end
    assert chunks["/rig/rig0/position"] >= 12  # the per-sample series every log interval


# -- the hand-over: named columns, every field as it was ---------------------------------


def _loop_result(n: int = 12) -> BatchResult:
    """A segment with every part filled: both references, a loop, errors, a late method."""
    rng = np.random.default_rng(3)

    def col():
        return rng.standard_normal(n)

    t = 1e-3 * np.arange(40, 40 + n)
    batch = PositionBatch(
        "rig9",
        40,
        1e-3,
        t,
        col(),
        Signals(col(), col(), col()),
        Signals(col(), col(), col()),
        LoopSignals(col(), col(), col(), "backward"),
    )
    ests = {m: estimators.Estimate(batch.y, col(), col()) for m in ("backward", "smoother")}
    errors = rng.standard_normal((n, 2, 2))
    methods = ("backward", "smoother")
    return BatchResult(batch, ests, errors, "truth", methods=methods, delays=(0, 30))


def _pickled(seg):
    return pickle.loads(pickle.dumps(seg, protocol=pickle.HIGHEST_PROTOCOL))


def test_every_field_of_a_segment_survives_the_hand_over_exactly():
    res = _loop_result()
    seg = _pickled(pack(res, ["backward", "smoother"]))
    b, cols = res.batch, seg.columns
    assert (seg.rig, seg.seq, seg.h, seg.primary) == ("rig9", 40, 1e-3, "truth")
    assert seg.methods == ("backward", "smoother") and seg.delays == (0, 30) and seg.has_loop
    assert cols.dtype.names == handover.column_names(seg.methods)
    want = {"t": b.t, "y": b.y, "loop/u": b.loop.u, "loop/sigma": b.loop.sigma}
    want["loop/e"] = b.loop.e
    for ref in ("analytic", "truth"):
        for part in "yva":
            want[handover.reference_column(ref, part)] = getattr(getattr(b, ref), part)
    for j, m in enumerate(seg.methods):
        for qi, q in enumerate(("velocity", "acceleration")):
            want[handover.estimate_column(q, m)] = getattr(res.estimates[m], q)
            want[handover.error_column(q, m)] = res.errors[:, j, qi]
    assert set(want) == set(cols.dtype.names)  # every field checked
    for name, values in want.items():
        np.testing.assert_array_equal(cols[name], values, err_msg=name)


def test_what_a_segment_lacks_is_nan():
    res = _loop_result()
    bare = PositionBatch(res.batch.rig, 40, 1e-3, res.batch.t, res.batch.y)  # no refs, loop
    ests = {"backward": res.estimates["backward"]}  # "smoother" without an estimate
    seg = _pickled(pack(BatchResult(bare, ests, None, None), ["backward", "smoother"]))
    cols = seg.columns
    assert not seg.has_loop and seg.primary is None and seg.delays == ()
    np.testing.assert_array_equal(cols["velocity/backward"], ests["backward"].velocity)
    lacking = [c for c in cols.dtype.names if c not in ("t", "y", "velocity/backward")]
    lacking.remove("acceleration/backward")
    assert len(lacking) == 6 + 2 + 4 + 3  # references, smoother's estimates, errors, loop
    for name in lacking:
        assert np.isnan(cols[name]).all(), name


def test_a_method_added_midway_gets_its_own_fields_and_no_delay():
    res = _loop_result()
    seg = _pickled(pack(res, ["backward", "smoother", "added"]))  # the recording's methods
    assert seg.delays == (0, 30, 0)
    for q in ("velocity", "acceleration"):
        assert np.isnan(seg.columns[handover.estimate_column(q, "added")]).all()
        assert np.isnan(seg.columns[handover.error_column(q, "added")]).all()
    np.testing.assert_array_equal(seg.columns["error/acceleration/smoother"], res.errors[:, 1, 1])
    reordered = BatchResult(  # the segment's methods in another order: placed by name
        res.batch,
        res.estimates,
        res.errors[:, ::-1],
        "truth",
        methods=("smoother", "backward"),
        delays=(30, 0),
    )
    again = pack(reordered, ["backward", "smoother", "added"])
    assert again.delays == (0, 30, 0)
    np.testing.assert_array_equal(again.block, seg.block)


def test_a_rigs_segments_are_merged_in_order_and_the_other_items_keep_their_place():
    a1, a2, a3 = (pack(r, ["backward"]) for r in _results(duration=0.03, rig="a"))
    (b1,) = (pack(r, ["backward"]) for r in _results(duration=0.01, rig="b"))
    items = [("add_segment", a1), ("warn", "a"), ("add_segment", b1), ("add_segment", a2)]
    items.append(("add_segment", a3))
    merged = [(it[0], _pickled(it[1]) if it[0] == "add_segment" else it[1]) for it in items]
    merged = handover.merge(merged)
    assert [it[0] for it in merged] == ["add_segment", "warn", "add_segment"]
    a, b = merged[0][1], merged[2][1]
    assert (a.rig, a.seq, len(a), b.rig, len(b)) == ("a", a1.seq, 30, "b", 10)
    np.testing.assert_array_equal(a.block, np.concatenate([a1.block, a2.block, a3.block]))
    t = np.concatenate([s.columns["t"] for s in (a1, a2, a3)])
    np.testing.assert_array_equal(a.columns["t"], t)


@pytest.mark.parametrize("where", ["process", "thread"])
def test_the_recording_process_and_thread_write_what_the_recorder_writes(tmp_path, where):
    results = _results(duration=2.0)
    _record(tmp_path / "in_process.rrd", results, log_interval=0.1)
    names = [m.name for m in ServiceConfig().methods]
    out = tmp_path / f"{where}.rrd"
    if where == "process":  # (at nice 10: a busy machine gives SCHED_IDLE no CPU at all)
        recording = RecorderProcess({"rrd": str(out)}, names, 0.1, cpu="fair")
    else:
        rec, _ = open_recording(rrd=out, say=lambda m: None)
        recording = RecorderThread(RerunRecorder(rec, names, 0.1))
    with recording:
        for res in results:
            recording.add(res)
            recording.commit()
    assert isinstance(recording, Recording) and recording.stats().dropped == 0
    assert rrd.verify(out).returncode == 0
    a, b = rrd.scalars(tmp_path / "in_process.rrd"), rrd.scalars(out)
    assert set(a) == set(b)
    for key in a:
        np.testing.assert_array_equal(a[key][0], b[key][0])
        np.testing.assert_array_equal(a[key][1], b[key][1])


def _threads_once_recording(proc: RecorderProcess) -> list[int]:
    """The recording process's threads once it has recorded a rig (Rerun's are up)."""
    for res in _results(duration=0.5):
        proc.add(res)
    proc.commit(force=True)
    deadline = time.monotonic() + 30
    while proc.rigs_recorded < 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.rigs_recorded == 1
    tasks = [int(t) for t in os.listdir(f"/proc/{proc.pid}/task")]
    assert len(tasks) > 1  # the recording's own threads, not only its main thread
    return tasks


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux's scheduling policies")
def test_a_recording_ends_at_nice_10_not_at_sched_idle(tmp_path, monkeypatch):
    """Once its owner closes it, every thread of the recording process leaves
    ``SCHED_IDLE`` for nice 10: at ``SCHED_IDLE`` on a machine with a busy task on every
    core its end got so little CPU that it was killed for making no progress (seen in a
    full test run beside two busy loops), its file cut."""
    from service.core.recording import process

    policies: list[tuple[int, int]] = []  # (policy, nice) of each thread, once lifted
    lift = process._share_cpu_again

    def lifted(pid: int) -> None:
        lift(pid)
        for tid in process._thread_ids(pid):
            try:
                policies.append((os.sched_getscheduler(tid), os.getpriority(os.PRIO_PROCESS, tid)))
            except OSError:  # (a thread that just ended)
                pass

    monkeypatch.setattr(process, "_share_cpu_again", lifted)
    proc = RecorderProcess({"rrd": str(tmp_path / "end.rrd")}, ["backward"], 0.1)
    try:
        tasks = _threads_once_recording(proc)
        assert {os.sched_getscheduler(t) for t in tasks} == {os.SCHED_IDLE}  # (while live)
    finally:
        proc.close()
    assert len(policies) >= len(tasks) and set(policies) == {(os.SCHED_OTHER, NICE)}
    assert proc._child.proc.exitcode == 0
    assert rrd.verify(tmp_path / "end.rrd").returncode == 0


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux's scheduling policies")
def test_the_recording_process_and_its_threads_run_below_the_live_path(tmp_path):
    names = [m.name for m in ServiceConfig().methods]
    proc = RecorderProcess({"rrd": str(tmp_path / "idle.rrd")}, names, 0.1)
    try:
        tasks = _threads_once_recording(proc)
        assert {os.sched_getscheduler(t) for t in tasks} == {os.SCHED_IDLE}
        assert os.sched_getscheduler(0) != os.SCHED_IDLE  # (the caller's is its own)
        assert proc.cpu == "SCHED_IDLE"
    finally:
        proc.close()
    assert rrd.verify(tmp_path / "idle.rrd").returncode == 0


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux's scheduling policies")
def test_the_foxglove_sinks_run_below_the_live_path_too(tmp_path):
    """The Foxglove server's and the MCAP writer's threads, started in the recording
    process after it set its policy, have it too."""
    names = [m.name for m in ServiceConfig().methods]
    fox = {"server": ("127.0.0.1", 0), "mcap": str(tmp_path / "idle.mcap")}
    proc = RecorderProcess({"rrd": str(tmp_path / "idle.rrd")}, names, 0.1, foxglove=fox)
    try:
        tasks = _threads_once_recording(proc)
        assert {os.sched_getscheduler(t) for t in tasks} == {os.SCHED_IDLE}
    finally:
        proc.close()
    assert rrd.verify(tmp_path / "idle.rrd").returncode == 0
    assert (tmp_path / "idle.mcap").stat().st_size > 0


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="Linux's per-thread nice")
def test_a_fair_recording_process_is_nice_on_every_thread(tmp_path):
    names = [m.name for m in ServiceConfig().methods]
    proc = RecorderProcess({"rrd": str(tmp_path / "fair.rrd")}, names, 0.1, cpu="fair")
    try:
        tasks = _threads_once_recording(proc)
        assert {os.sched_getscheduler(t) for t in tasks} == {os.SCHED_OTHER}
        assert {os.getpriority(os.PRIO_PROCESS, t) for t in tasks} == {NICE}
        assert proc.cpu == f"nice {NICE}"
    finally:
        proc.close()
    assert rrd.verify(tmp_path / "fair.rrd").returncode == 0


# -- starting and stopping the recording process quietly ---------------------------------


def test_a_recording_process_closed_at_once_is_quiet_and_complete(tmp_path, capfd):
    with RecorderProcess({"rrd": tmp_path / "at_once.rrd"}, ["backward"], 0.1) as proc:
        pass  # (closed before its child has even booted)
    assert proc._child.proc.exitcode == 0
    assert capfd.readouterr().err == ""  # the child's stderr too (it shares the fd)
    assert rrd.verify(tmp_path / "at_once.rrd").returncode == 0
    proc.close()  # a second close does nothing


_ABANDONED = """
import os, signal, sys, time
from service.core.recording.process import RecorderProcess
signal.signal(signal.SIGINT, lambda *a: None)  # the owner lives on; its child must too
proc = RecorderProcess({"rrd": sys.argv[1]}, ["backward"], 0.1)
time.sleep(0.1)
os.killpg(0, signal.SIGINT)  # a Ctrl-C to the whole group while the child boots
time.sleep(0.2)
sys.exit(3)  # and its owner stops without closing it
"""


def test_an_owner_that_stops_early_leaves_no_traceback_and_a_complete_recording(tmp_path):
    out = tmp_path / "abandoned.rrd"
    with running([sys.executable, "-c", _ABANDONED, str(out)]) as p:
        _, err = p.communicate(timeout=120)
    assert p.returncode == 3 and err == ""
    assert rrd.verify(out).returncode == 0  # ended (footer included) before its owner


def test_a_serve_that_cannot_start_prints_its_error_and_nothing_from_the_recording(tmp_path):
    cmd = derivscope_cmd("serve", "--zenoh-config", str(tmp_path / "missing.json5"))
    with running(cmd, cwd=tmp_path) as p:
        _, err = p.communicate(timeout=120)
    assert p.returncode == 2 and "missing.json5" in err
    assert "Traceback" not in err and "Error" not in err, err


# -- delayed methods (smoothers): scored and drawn at the time they are of ---------------

LATE = (
    MethodConfig("backward", "backward"),
    MethodConfig("smoother", "kalman_smoother", {"lag_samples": 30, "q": 1e3, "r": 1e-10}),
    MethodConfig("late_jacobi", "algebraic", {"T_samples": 100, "theta": 0.5}),  # 25 late
)


BANK = MethodConfig("bank", "matern_smoother", {"lag_samples": 40, "order": 3, "r": 1e-10})


def _late_results(duration: float = 2.0, batch: int = 7, record_rate=None, methods=LATE):
    cfg = ServiceConfig(methods=methods)
    pipe = RigPipeline("rig0", cfg)
    src = SimulatedRig(duration=duration, seed=5)
    return pipe, [pipe.accept(bs[0])[0] for bs in src.batches(batch)]


def test_a_delayed_method_is_scored_against_the_sample_it_is_of():
    pipe, results = _late_results(methods=(*LATE, BANK))
    assert pipe.delays == (0, 30, 25, 40)
    y = np.concatenate([r.batch.y for r in results])
    truth = np.concatenate([r.batch.truth.v for r in results])
    err = np.concatenate([r.errors for r in results])  # against the truth
    for i, m in enumerate((*LATE, BANK)):
        d = pipe.delays[i]
        off = estimators.differentiate(y, 1e-3, m.method, **m.params).velocity
        want = off[d:] - truth[: len(truth) - d]
        ok = np.isfinite(want)
        np.testing.assert_allclose(err[d:, i, 0][ok], want[ok], rtol=0, atol=1e-12)
        assert np.isnan(err[d:, i, 0][~ok]).all()


@pytest.mark.parametrize("where", ["in process", "process", "in process, a method added midway"])
def test_a_delayed_method_is_recorded_at_the_time_it_is_of(tmp_path, where):
    """Every sample of a delayed method in the row of the sample it is of; also when a
    variant is added while rows are held for it (they are widened and filled, not sent
    early: that left a gap of its delay)."""
    _, results = _late_results()
    names = [m.name for m in LATE]
    path = tmp_path / "r.rrd"
    if where.startswith("in process"):
        rec, _ = open_recording(rrd=path, say=lambda m: None)
        r = RerunRecorder(rec, names, log_interval=0.1)
        for k, res in enumerate(results):
            if where.endswith("midway") and k == len(results) // 2:
                assert r._bufs["rig0"].n > 0  # rows are held for the delayed methods
                r.set_methods([*names, "added_later"])
            r.add(res)
        r.close()
    else:
        proc = RecorderProcess({"rrd": str(path)}, names, 0.1)
        for res in results:
            proc.add(res)
            proc.commit()
        proc.close()
    assert rrd.verify(path).returncode == 0
    data = rrd.scalars(path)
    t = np.concatenate([r.batch.t for r in results])
    y = np.concatenate([r.batch.y for r in results])
    for m, d in (("smoother", 30), ("late_jacobi", 25)):
        spec = next(x for x in LATE if x.name == m)
        off = estimators.differentiate(y, 1e-3, spec.method, **spec.params).velocity
        want_t, want_v = t[: len(t) - d], off[d:]  # the estimate of sample k came at k + d
        ok = np.isfinite(want_v)
        got_t, got_v = data[f"/rig/rig0/velocity/{m}"]
        np.testing.assert_allclose(got_t, want_t[ok], rtol=0, atol=1e-9)
        np.testing.assert_allclose(got_v, want_v[ok], rtol=0, atol=1e-12)
        err_t, _ = data[f"/rig/rig0/error/velocity/{m}"]
        np.testing.assert_allclose(err_t, want_t[ok], rtol=0, atol=1e-9)
    v = np.concatenate([r.estimates["backward"].velocity for r in results])
    got_t, got_v = data["/rig/rig0/velocity/backward"]  # a causal one: as it came
    np.testing.assert_array_equal(got_v, v[np.isfinite(v)])
    np.testing.assert_allclose(got_t, t[np.isfinite(v)], rtol=0, atol=1e-9)


def test_rows_held_for_a_delayed_method_go_out_when_it_is_removed_and_on_a_new_run(tmp_path):
    cfg = ServiceConfig(methods=LATE)
    pipe = RigPipeline("rig0", cfg)
    batches = [bs[0] for bs in SimulatedRig(duration=3.0, seed=5).batches(10)]
    results = [pipe.accept(b)[0] for b in batches[:100]]  # 1 s with the smoothers
    pipe.set_methods(LATE[:1])  # the smoothers removed: nothing is held any more
    results += [pipe.accept(b)[0] for b in batches[100:]]
    again = RigPipeline("rig0", cfg)  # a new run of the rig: seq from 0 again
    rerun = [again.accept(bs[0])[0] for bs in SimulatedRig(duration=0.5, seed=6).batches(10)]
    names = [m.name for m in LATE]
    rec, _ = open_recording(rrd=tmp_path / "r.rrd", say=lambda m: None)
    r = RerunRecorder(rec, names, log_interval=0.1)
    for res in results:
        r.add(res)
    assert r._bufs["rig0"].n < 200 and r._bufs["rig0"].capacity <= 1024  # sent as it went
    for res in rerun:
        r.add(res)
    r.close()
    assert rrd.verify(tmp_path / "r.rrd").returncode == 0
    t, v = rrd.scalars(tmp_path / "r.rrd")["/rig/rig0/velocity/backward"]
    want = np.concatenate([x.estimates["backward"].velocity for x in results + rerun])
    assert len(v) == np.isfinite(want).sum()  # every sample of both runs, none held back
    np.testing.assert_array_equal(np.sort(v), np.sort(want[np.isfinite(want)]))


def test_a_delayed_method_is_scored_against_the_smoothed_fit_of_its_sample():
    # delays on both sides of the fit's own (D = 10 samples at W = 20 ms): an estimate
    # 5 late waits 5 samples for the fit, one 30 late meets a fit made 20 samples before
    methods = (
        MethodConfig("backward", "backward"),
        MethodConfig("early", "kalman_smoother", {"lag_samples": 5, "q": 1e3, "r": 1e-10}),
        MethodConfig("late", "kalman_smoother", {"lag_samples": 30, "q": 1e3, "r": 1e-10}),
    )
    cfg = ServiceConfig(methods=methods)
    pipe = RigPipeline("rig0", cfg)
    results = [pipe.accept(bs[0])[0] for bs in SimulatedRig(duration=7.0, seed=5).batches(7)]
    y = np.concatenate([r.batch.y for r in results])
    t = np.concatenate([r.batch.t for r in results])
    fit_v, _, D = smoothed.offline(y, 1e-3, cfg.smoothed_window)
    assert D == 10 and pipe.delays == (0, 5, 30)
    got = pipe.metrics()
    for m in methods:
        d = dict(zip(pipe.method_names, pipe.delays, strict=True))[m.name]
        est = estimators.differentiate(y, 1e-3, m.method, **m.params).velocity
        # the pair scored at arrival k: the fit of sample k - max(d, D), the estimate of
        # it (made at k - max(d, D) + d), stamped at t_k - D h
        k = np.arange(max(d, D), len(y))
        j = k - max(d, D)
        e = est[j + d] - fit_v[j]
        use = (t[k] - D * 1e-3 >= cfg.steady_start) & np.isfinite(e)
        steady = got[m.name]["velocity"]["smoothed"]["steady"]
        assert steady["n"] == use.sum()
        assert steady["mse"] == pytest.approx(np.mean(e[use] ** 2), rel=1e-9)
