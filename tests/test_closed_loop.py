"""The loop closed through the sensor and a differentiator (issue: closed loop)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import rerun.chunk as rc

import estimators
from estimators import Estimator
from plant import wire
from plant.sensor import Sensor
from plant.simulation import PlantSimulation
from plant.sources import SimulatedRig


class Oracle(Estimator):
    """Test-only: returns the plant's true state at the control instant being computed
    (read from the simulation it is given), whatever the samples."""

    name = "oracle_truth"
    sim: PlantSimulation | None = None

    def _init_state(self, channels: int) -> None:
        pass

    def _step(self, y, steps):
        now = self.sim.last_truth
        return now[0][None, :].copy(), now[1][None, :].copy(), now[2][None, :].copy()


@pytest.fixture
def oracle():
    estimators.register(Oracle)
    try:
        yield Oracle.name
    finally:
        estimators.unregister(Oracle.name)


@pytest.mark.parametrize(("h", "control_h"), [(1e-3, 1e-3), (5e-3, 1e-3), (5e-3, None)])
def test_a_perfect_sensor_and_an_oracle_give_the_true_state_run_bit_for_bit(oracle, h, control_h):
    n = round(3.0 / h)
    open_loop = PlantSimulation(h=h, f=0.5, rigs=2, control_h=control_h)
    truth, ref, u = open_loop.advance(n)
    closed = PlantSimulation(h=h, f=0.5, rigs=2, control_h=control_h)
    est = estimators.create(oracle, closed.control_h)
    est.sim = closed
    ctruth, cref, y, loop = closed.advance_closed(n, lambda y_true: y_true.copy(), est)
    for a, b in ((truth, ctruth), (ref, cref)):
        for q in "yva":
            np.testing.assert_array_equal(getattr(a, q), getattr(b, q))
    np.testing.assert_array_equal(loop.u, u)
    np.testing.assert_array_equal(y, truth.y)
    np.testing.assert_array_equal(closed.state, open_loop.state)
    np.testing.assert_array_equal(closed.ctrl, open_loop.ctrl)
    assert closed.unstable == [None, None]


@pytest.mark.parametrize(
    ("method", "params", "exact"),
    [
        ("backward", {"H": 0.005}, True),
        ("kalman", {}, True),
        ("algebraic", {"T": 0.02}, False),
    ],
)
def test_the_loop_uses_the_methods_estimate_of_the_sensors_samples(method, params, exact):
    """Inside the loop the controller gets what ``estimators.differentiate`` computes
    over the same sensor samples at the control period (FIR methods to 1e-12 of the
    signal's scale: a whole array is filtered by FFT)."""
    sim = PlantSimulation(h=5e-3, f=0.5, control_h=1e-3)
    sensor = Sensor(seed=3)
    trace: dict = {}
    est = estimators.create(method, 1e-3, **params)
    for _ in range(4):  # in blocks, as a rig publishes
        sim.advance_closed(100, sensor.measure, est, trace)
    y, v, a = (np.concatenate(trace[q])[:, 0] for q in "yva")
    assert y.shape == (2000,)
    offline = estimators.differentiate(y, 1e-3, method, **params)
    for got, want in ((v, offline.velocity), (a, offline.acceleration)):
        assert np.array_equal(np.isnan(got), np.isnan(want))
        if exact:
            np.testing.assert_array_equal(got, want)
        else:
            ok = np.isfinite(want)
            scale = np.abs(want[ok]).max()
            np.testing.assert_allclose(got[ok], want[ok], rtol=0, atol=1e-12 * scale)


def test_the_published_stream_is_what_the_loop_measured_and_the_noise_is_the_open_loops():
    """The rig's samples are the loop's own measurements at the sampling instants; the
    sensor's noise is drawn as in the open loop (one draw per control period)."""
    est = estimators.create("backward", 1e-3, H=0.005)
    rig = SimulatedRig(h=5e-3, duration=1.0, seed=2, feedback_name="backward H=0.005", feedback=est)
    batches = [b for (b,) in rig.batches(20)]
    y = np.concatenate([b.y for b in batches])
    truth = np.concatenate([b.truth.y for b in batches])
    again = Sensor(seed=2)  # the same seed: the same draws, one per control period
    draws = again.rng.standard_normal(len(y) * 5)[::5]
    p = again.params
    want = np.clip(np.round((truth + p.bias + p.noise_std * draws) / p.step) * p.step, -0.25, 0.25)
    np.testing.assert_array_equal(y, want)
    assert all(b.loop.feedback == "backward H=0.005" for b in batches)
    e = np.concatenate([b.loop.e for b in batches])
    ref = np.concatenate([b.analytic.y for b in batches])
    np.testing.assert_array_equal(e, y - ref)


def test_a_loop_too_slow_for_the_controller_is_reported_unstable_with_its_condition():
    # the study's backward difference (H = 100 ms) lags the 15-20 Hz loop: it fails
    est = estimators.create("backward", 1e-3)
    rig = SimulatedRig(h=1e-3, duration=3.0, feedback_name="backward", feedback=est)
    batches = [b for (b,) in rig.batches(100)]
    why = batches[-1].loop.unstable
    assert why is not None and why.startswith("unstable at t = ")
    assert "reference lost" in why or "end stop" in why
    assert all(np.isfinite(b.y).all() and np.isfinite(b.loop.u).all() for b in batches)
    first = next(i for i, b in enumerate(batches) if b.loop.unstable)
    assert all(b.loop.unstable == why for b in batches[first:])  # kept, not overwritten
    # a short window holds the same loop
    est = estimators.create("backward", 1e-3, H=0.005)
    rig = SimulatedRig(h=1e-3, duration=3.0, feedback_name="backward H=0.005", feedback=est)
    assert [b for (b,) in rig.batches(100)][-1].loop.unstable is None


def test_the_loop_travels_on_the_wire_and_a_short_loop_is_refused():
    est = estimators.create("backward", 1e-3, H=0.005)
    rig = SimulatedRig(duration=0.1, feedback_name="backward H=0.005", feedback=est)
    (b,) = rig.read(10)
    # no velocity before the method's window (5 samples) is full: no sigma; no control
    # before it has an acceleration too (10): the valve stays centred
    assert np.isnan(b.loop.sigma[:5]).all() and np.isfinite(b.loop.sigma[5:]).all()
    assert (b.loop.u == 0).all()
    got = wire.decode_position(wire.encode_position(b), "rig0")
    for k in ("u", "sigma", "e"):
        np.testing.assert_array_equal(getattr(got.loop, k), getattr(b.loop, k))
    assert got.loop.feedback == "backward H=0.005" and got.loop.unstable is None
    msg = json.loads(wire.encode_position(b))
    assert msg["schema"] == wire.POSITION_SCHEMA
    msg["loop"]["e"] = msg["loop"]["e"][:3]
    with pytest.raises(wire.WireError, match=r"loop.e has 3 values") as exc:
        wire.decode_position(json.dumps(msg).encode(), "rig0")
    assert exc.value.kind == "length"
    del msg["loop"]
    msg["schema"] = "derivscope.position/2"  # a rig of before: read as it was
    assert wire.decode_position(json.dumps(msg).encode(), "rig0").loop is None


def test_the_closed_loop_study_names_failed_loops_and_runs_each_loop_once():
    from plant.rig_file import RigDescription
    from service.lab import loop_study

    feedbacks = ["truth", "backward H=0.005", "backward"]
    said: list[str] = []
    rows = loop_study.run_loop_grid(
        [1e-3, 5e-3], [0.5], feedbacks, RigDescription(), 4.0, 2.0, workers=1, progress=said.append
    )
    assert len(said) == 3 and said[-1].startswith("[3/3] loop on backward")  # 3 loops, not 6
    assert [(r["h"], r["feedback"]) for r in rows] == [
        (h, fb) for h in (1e-3, 5e-3) for fb in feedbacks
    ]
    by = {(r["h"], r["feedback"]): r for r in rows}
    for fb in feedbacks:  # the loop runs at control_h = 1 ms whatever h: the same run
        assert {k: v for k, v in by[(1e-3, fb)].items() if k != "h"} == {
            k: v for k, v in by[(5e-3, fb)].items() if k != "h"
        }
    assert by[(1e-3, "truth")]["stable"] and by[(1e-3, "backward H=0.005")]["stable"]
    bad = by[(1e-3, "backward")]
    assert not bad["stable"] and bad["condition"].startswith("unstable at t = ")
    assert all(np.isfinite(r[k]) for r in rows for k in ("rms_tracking", "valve_tv"))
    assert by[(1e-3, "truth")]["rms_tracking"] < 2e-3 < bad["rms_tracking"]
    with pytest.raises(ValueError, match="unknown method 'nosuch'"):
        loop_study.run_loop_grid([1e-3], [0.5], ["nosuch"], RigDescription(), 1.0, 0.5)


def test_the_service_scores_records_and_reports_the_loop(tmp_path):
    """Over real Zenoh sessions (the embedded demo): the loop's figures in the status,
    the failure said once in the log and the status, u/sigma/e in the recording."""
    from service.core.config import ServiceConfig
    from service.live import demo

    from . import rrd

    cfg = ServiceConfig(steady_start=1.0)
    runs = {}
    for name, spec in (("good", "backward H=0.005"), ("bad", "backward")):
        params = {"H": 0.005} if name == "good" else {}
        est = estimators.create("backward", 1e-3, **params)
        src = SimulatedRig(duration=3.0, feedback_name=spec, feedback=est)
        runs[name] = demo.run(src, cfg, rrd=tmp_path / f"{name}.rrd", log=lambda m: None)
    good = runs["good"].status["rigs"]["rig0"]["loop"]
    assert good["feedback"] == "backward H=0.005" and good["unstable"] is None
    assert 0 < good["rms_tracking"]["steady"] < 3e-3
    assert 0 < good["rms_chattering"]["steady"] < good["rms_tracking"]["steady"]
    assert good["valve_tv"]["steady"] > 10.0
    bad = runs["bad"].status["rigs"]["rig0"]["loop"]
    assert bad["unstable"].startswith("unstable at t = ")
    assert bad["rms_tracking"]["steady"] > 10 * good["rms_tracking"]["steady"]
    data = rrd.scalars(tmp_path / "good.rrd")
    u = [k for k in data if k.startswith("/rig/rig0/loop/command")]
    assert len(u) == 1 and len(data[u[0]][0]) == 3000
    logs = rrd.texts(tmp_path / "bad.rrd", "TextLog:text")["/rig/rig0/log"]
    assert sum("loop on backward: unstable at t = " in t for t in logs) == 1
    figures = rrd.texts(tmp_path / "good.rrd", "TextDocument:text")["/rig/rig0/loop/summary"]
    assert figures and "RMS tracking error (mm)" in figures[-1]
    # the dashboard: a loop tab whose views show what was logged
    origins = rrd.blueprint_origins(tmp_path / "good.rrd")
    loop_views = {o for o in origins if o.startswith("rig/rig0/loop/")}
    assert loop_views == {
        f"rig/rig0/loop/{k}" for k in ("command", "sliding", "tracking", "summary")
    }
    reader = rc.RrdReader(str(tmp_path / "good.rrd"))
    logged = {str(p).strip("/") for p in reader.store().schema().entity_paths()}
    assert loop_views <= logged


def test_a_rig_file_names_the_feedback_and_the_command_line_overrides_it(tmp_path):
    from service.cli import build_parser
    from service.commands.sources import make_source

    good = tmp_path / "bench.toml"
    good.write_text('feedback = "backward H=0.005"\n')
    parser = build_parser()
    (b,) = make_source(parser.parse_args(["rig", "--rig-config", str(good)])).read(10)
    assert b.loop.feedback == "backward H=0.005"
    args = parser.parse_args(["rig", "--rig-config", str(good), "--feedback", "truth"])
    (b,) = make_source(args).read(10)
    assert b.loop.feedback == "truth"
    (b,) = make_source(parser.parse_args(["rig"])).read(10)
    assert b.loop is None  # the idealised controller, its loop not published
    bad = tmp_path / "bad.toml"
    bad.write_text('feedback = "backward H=-1"\n')
    with pytest.raises(ValueError, match=r"bad.toml: feedback: backward at control_h = 0.001 s"):
        make_source(parser.parse_args(["rig", "--rig-config", str(bad)]))
    bad.write_text("feedback = 3\n")
    with pytest.raises(ValueError, match=r"bad.toml: feedback must be a text"):
        make_source(parser.parse_args(["rig", "--rig-config", str(bad)]))


def test_a_closed_loop_rig_and_the_service_in_their_own_processes(tmp_path, port):
    """`derivscope rig --feedback` and `derivscope serve` as processes: the loop's
    figures and what it runs on reach the status; the rig's info says it too."""
    import signal

    from . import rrd
    from .procs import derivscope_cmd, running, status_json

    listen = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "loop.rrd"
    serve = derivscope_cmd(
        "serve", "--rrd", str(out), "--listen", listen, "--name", "loops", "--steady-start", "1"
    )
    rig = derivscope_cmd(
        "rig",
        "--rigs",
        "2",
        "--feedback",
        "backward",
        "H=0.005",
        "--duration",
        "3",
        "--connect",
        listen,
    )
    with running(serve) as svc:
        with running(rig) as pub:
            _, err = pub.communicate(timeout=120)
            assert pub.returncode == 0, err
        status = status_json(listen)
        rigs = status["members"][0]["rigs"]
        for name in ("rig0", "rig1"):
            loop = rigs[name]["loop"]
            assert loop["feedback"] == "backward H=0.005" and loop["unstable"] is None
            assert 0 < loop["rms_tracking"]["steady"] < 3e-3
            assert rigs[name]["info"]["feedback"] == "backward H=0.005"
        svc.send_signal(signal.SIGTERM)
        svc.communicate(timeout=60)
    assert rrd.verify(out).returncode == 0


def test_the_studys_loop_figures_are_the_live_ones_of_the_true_tracking_error():
    """run_loop's figures, brute force from the same (deterministic) run: the tracking
    error through the live service's causal 5 Hz Butterworth high-pass from t = 0,
    RMS over [start, T]; the valve's total variation per s over the same samples."""
    from scipy import signal

    from plant.rig_file import RigDescription
    from service.lab import loop_study

    spec = loop_study.LoopSpec(control_h=1e-3, f=0.5, feedback="truth", duration=3.0, start=1.0)
    row = loop_study.run_loop(spec)
    b = RigDescription()
    sim = PlantSimulation(h=1e-3, f=0.5, rig=b.rig, controller=b.controller, control_h=1e-3)
    truth, ref, u = sim.advance(3000)
    e = truth.y[:, 0] - ref.y[:, 0]
    hp = signal.lfilter(*signal.butter(2, 5.0, "highpass", fs=1e3), e)
    steady = slice(1000, None)
    du = np.abs(np.diff(u[:, 0]))[999:]  # |u_i - u_(i-1)| for i >= 1000
    assert row["rms_tracking"] == pytest.approx(np.sqrt(np.mean(e[steady] ** 2)), rel=1e-12)
    assert row["rms_chattering"] == pytest.approx(np.sqrt(np.mean(hp[steady] ** 2)), rel=1e-9)
    assert row["valve_tv"] == pytest.approx(du.mean() / 1e-3, rel=1e-12)
    assert 0 < row["rms_chattering"] < row["rms_tracking"]
