"""The simulated rig's free-running DAQ (``plant/daq.py``): its steps, losses and stalls,
the plant sampled at its instants, reproducibility, the perfect clock bit for bit, and the
settings through the command line, rig files and ``--print-config``."""

from __future__ import annotations

import re
import tomllib

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import estimators
from plant import dynamics, rig_file, wire
from plant.daq import DaqClock, DaqStream, generator
from plant.params import DaqParams, SensorParams
from plant.simulation import PlantSimulation
from plant.sources import ReferenceSource, SimulatedRig
from service.cli import build_parser
from service.commands.options import UsageError
from service.commands.sources import make_source

from . import perfect_clock
from .procs import derivscope_main

H = 1e-3


def _stream(src, reads=(10,)) -> dict[str, dict[str, np.ndarray]]:
    """Every sample a source publishes, per rig: seq, t, y, analytic and truth."""
    batches, i = [], 0
    while read := src.read(reads[i % len(reads)]):
        batches += read
        i += 1
    out = {}
    for rig in src.rig_ids:
        mine = [b for b in batches if b.rig == rig]
        cols = {"seq": np.concatenate([b.seq + np.arange(len(b)) for b in mine])}
        for name in ("t", "y"):
            cols[name] = np.concatenate([getattr(b, name) for b in mine])
        for g in ("analytic", "truth"):
            for q in "yva":
                cols[f"{g}_{q}"] = np.concatenate([getattr(getattr(b, g), q) for b in mine])
        cols["messages"] = mine
        out[rig] = cols
    return out


# -- the clock --------------------------------------------------------------------------
def test_jittered_steps_stay_in_their_band_are_uniform_and_independent_a_free_running_loop():
    F, n = 0.3, 200_000
    s = DaqClock(DaqParams(jitter=F), H, seed=4).take(n)
    assert s.seq == 0 and s.t[0] == 0.0 and s.kept.all()
    steps = np.diff(s.t)
    assert steps.min() >= H * (1 - F) * (1 - 1e-9) and steps.max() <= H * (1 + F) * (1 + 1e-9)
    u = (steps / H - 1) / F  # back to the uniform draws
    assert abs(u.mean()) < 4 / np.sqrt(3 * n)  # E u = 0, var u = 1/3
    assert np.var(u) == pytest.approx(1 / 3, rel=0.02)
    assert np.histogram(u, bins=10, range=(-1, 1))[0].min() > 0.09 * n  # flat
    # independent steps: no correlation from one to the next (jitter around a grid has -1/2)
    assert abs(np.corrcoef(u[:-1], u[1:])[0, 1]) < 0.01
    # no clock behind them: the instants wander off the grid, a random walk of
    # std h F sqrt(i / 3) (about 7.7 h at the end), far beyond the band's F h
    assert np.abs(s.t - np.arange(n) * H).max() > 10 * F * H


def test_the_drop_fraction_is_p_and_seq_counts_the_lost_samples():
    P, n = 0.2, 200_000
    clock = DaqClock(DaqParams(drop=P), H, seed=5)
    s = clock.take(n)
    lost = 1 - s.kept.mean()
    assert abs(lost - P) < 4 * np.sqrt(P * (1 - P) / n)
    np.testing.assert_array_equal(s.t, np.arange(n) * H)  # drops alone keep the grid
    # lost samples are independent: runs of losses are geometric, mean 1 / (1 - P)
    runs = s.runs()
    gaps = np.array([b[0] - a[1] for a, b in zip(runs[:-1], runs[1:], strict=True)])
    assert gaps.min() >= 1 and gaps.mean() == pytest.approx(1 / (1 - P), rel=0.03)
    assert clock.seq == n and clock.take(3).seq == n


def test_stalls_add_their_length_at_poisson_times_of_the_running_clock():
    E, L, F = 0.2, 0.05, 0.1
    clock = DaqClock(DaqParams(jitter=F, pause_every=E, pause_length=L), H, seed=6)
    s = clock.take(400_000)
    steps = np.diff(s.t)
    stalls = np.round((steps - H) / L).astype(int)  # |jitter| < L / 2: the count is exact
    run = steps - stalls * L
    assert run.min() >= H * (1 - F) * (1 - 1e-9) and run.max() <= H * (1 + F) * (1 + 1e-9)
    np.testing.assert_allclose(steps[stalls > 0] - run[stalls > 0], stalls[stalls > 0] * L)
    total = stalls.sum()
    running = run.sum()  # s the loop ran (400 s): about running / E = 2000 stalls
    assert abs(total - running / E) < 4 * np.sqrt(running / E)
    assert clock.stalls == total
    # exponential intervals of running time: mean E, coefficient of variation 1
    at = np.cumsum(run)[stalls > 0]
    gaps = np.diff(at)
    assert gaps.mean() == pytest.approx(E, rel=0.1)
    assert gaps.std() / gaps.mean() == pytest.approx(1.0, rel=0.1)


def test_pauses_alone_are_steps_of_h_or_h_plus_the_stall():
    s = DaqClock(DaqParams(pause_every=0.5, pause_length=0.02), H, seed=1).take(20_000)
    steps = np.diff(s.t)
    normal = np.isclose(steps, H, rtol=1e-9, atol=0)
    assert 20 < (~normal).sum() < 70  # about 20 s / 0.5 s
    np.testing.assert_allclose(steps[~normal], H + 0.02, rtol=1e-9)  # one stall a step here


def test_the_clock_is_the_same_whatever_the_blocks_it_is_read_in():
    p = DaqParams(jitter=0.4, drop=0.3, pause_every=0.01, pause_length=0.003)
    whole = DaqClock(p, H, seed=9).take(5000)
    clock = DaqClock(p, H, seed=9)
    parts = [clock.take(7), clock.until(0.4), clock.take(1500), clock.until(3.0)]
    parts.append(clock.take(5000 - sum(len(x) for x in parts)))
    np.testing.assert_array_equal(np.concatenate([x.t for x in parts]), whole.t)
    np.testing.assert_array_equal(np.concatenate([x.kept for x in parts]), whole.kept)
    assert [x.seq for x in parts] == list(np.cumsum([0] + [len(x) for x in parts[:-1]]))
    assert parts[1].t[-1] < 0.4 <= parts[2].t[0]
    other = DaqClock(p, H, seed=10).take(5000)
    assert not np.array_equal(other.t, whole.t)


def test_each_mechanism_and_the_sensor_draw_from_their_own_streams():
    jitter_only = DaqClock(DaqParams(jitter=0.2), H, seed=3).take(3000)
    with_drops = DaqClock(DaqParams(jitter=0.2, drop=0.4), H, seed=3).take(3000)
    np.testing.assert_array_equal(with_drops.t, jitter_only.t)  # the same instants
    sensor = np.random.default_rng(3).random(8)  # what a sensor seeded 3 draws from
    draws = {s: generator(3, s).random(8) for s in DaqStream}
    assert all(not np.array_equal(d, sensor) for d in draws.values())
    assert len({d.tobytes() for d in draws.values()}) == len(DaqStream)


@pytest.mark.parametrize(
    ("params", "message"),
    [
        (DaqParams(jitter=1.0), "jitter must be in [0, 1)"),
        (DaqParams(jitter=-0.1), "jitter must be in [0, 1)"),
        (DaqParams(drop=0.6), "drop must be a probability in [0, 0.5]"),
        (DaqParams(pause_every=1.0), "pauses need both pause_every and pause_length"),
        (DaqParams(pause_length=1.0), "pauses need both pause_every and pause_length"),
        (DaqParams(pause_every=-1.0, pause_length=1.0), "must be >= 0 s"),
        (DaqParams(jitter=float("nan")), "daq jitter must be a finite number"),
    ],
)
def test_settings_out_of_range_are_refused_by_name(params, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        params.validate()
    with pytest.raises(ValueError, match="daq"):
        SimulatedRig(duration=0.1, daq=params)


# -- the plant at the DAQ's instants -----------------------------------------------------
def test_instants_on_the_control_clock_give_the_finer_streams_samples_bit_for_bit():
    """A 5 ms rig (control 1 ms) sampled at control instants that are not every 5th
    equals the 1 ms rig (the same motion) at those instants; sampling leaves the plant
    as it is."""
    n5 = 300
    fine = PlantSimulation(h=1e-3, control_h=1e-3, rigs=2)
    f_truth, f_ref, f_u = fine.advance(5 * n5)
    coarse = PlantSimulation(h=5e-3, control_h=1e-3, rigs=2)
    picks = [np.arange(0, 5 * n5, 3), np.arange(1, 5 * n5, 7)]  # control steps, per rig
    truth, ref, u = coarse.advance(n5, at=[c * 1e-3 for c in picks])
    for r, c in enumerate(picks):
        m = len(c)
        for a, b in ((truth, f_truth), (ref, f_ref)):
            for q in "yva":
                np.testing.assert_array_equal(getattr(a, q)[:m, r], getattr(b, q)[c, r])
        np.testing.assert_array_equal(u[:m, r], f_u[c, r])
        assert np.isnan(truth.y[m:, r]).all()  # below a rig's count: nothing
    np.testing.assert_array_equal(coarse.state, fine.state)
    np.testing.assert_array_equal(coarse.ctrl, fine.ctrl)


def test_the_truth_between_control_instants_is_the_physics_integrated_to_the_instant():
    """Against an independent integration (DOP853, rtol 1e-13) from the state at the
    control instant with the command held: far below the sensor's 7.6 um step."""
    rng = np.random.default_rng(0)
    worst = np.zeros(3)
    for blocks in (300, 1234, 2001):
        sim = PlantSimulation(h=1e-3, f=0.5)
        sim.advance(blocks)
        start, _ = sim.window(1)
        s0 = sim.state[0].copy()
        taus = np.sort(rng.uniform(0, 1e-3, 4))
        truth, ref, u = sim.advance(1, at=[start + taus])
        for j, tau in enumerate(taus):

            def rhs(t, s, u_held=u[j, 0], P=sim._P):
                out = np.empty(5)
                dynamics.derivative(s, u_held, t, P, out)
                return out

            sol = solve_ivp(rhs, (start, start + tau), s0, method="DOP853", rtol=1e-13, atol=1e-15)
            s = sol.y[:, -1]
            exact = (s[0], s[1], rhs(start + tau, s)[1])
            got = (truth.y[j, 0], truth.v[j, 0], truth.a[j, 0])
            worst = np.maximum(worst, np.abs(np.subtract(got, exact)))
    assert worst[0] < 1e-12 and worst[1] < 1e-9 and worst[2] < 1e-6, worst  # m, m/s, m/s^2


def test_instants_outside_the_block_are_refused():
    sim = PlantSimulation(h=1e-3)
    with pytest.raises(ValueError, match="must increase inside"):
        sim.advance(10, at=[np.array([0.0, 0.0105])])
    with pytest.raises(ValueError, match="must increase inside"):
        sim.advance(10, at=[np.array([0.002, 0.001])])
    with pytest.raises(ValueError, match="one array of instants per rig"):
        sim.advance(10, at=[np.array([0.0]), np.array([0.0])])


FREE = DaqParams(jitter=0.3, drop=0.1, pause_every=0.3, pause_length=0.02)


@pytest.mark.parametrize("feedback", [None, "truth", "backward H=0.005"])
def test_a_free_running_rigs_stream(feedback):
    """Its instants are its clock's; messages hold consecutive seq and split exactly at
    the lost samples; the reference is exact at each instant; the samples are the plant
    through the sensor; every message passes the wire's checks."""
    kw = {}
    if feedback:
        kw["feedback_name"] = feedback
        if feedback != "truth":
            kw["feedback"] = estimators.create("backward", 1e-3, H=0.005)
    src = SimulatedRig(h=2e-3, duration=2.0, rigs=2, seed=7, f=0.7, daq=FREE, **kw)
    got = _stream(src)  # blocks of 10 periods: 20 ms
    end, _ = src.sim.window(0)
    w = 2 * np.pi * 0.7
    for i, rig in enumerate(src.rig_ids):
        g = got[rig]
        taken = DaqClock(FREE, 2e-3, seed=7 + i).until(end)
        np.testing.assert_array_equal(g["seq"], np.flatnonzero(taken.kept))
        np.testing.assert_array_equal(g["t"], taken.t[taken.kept])
        assert (np.diff(g["t"]) > 0).all() and g["t"][-1] < 2.0
        assert len(g["messages"]) > 120  # drops split about every 10th sample
        for b in g["messages"]:  # a message ends where a sample is lost or a block ends
            after = b.seq + len(b)
            assert (
                after == len(taken)
                or not taken.kept[after]
                or np.floor(taken.t[after] / 0.02) > np.floor(b.t[-1] / 0.02)
            )
            assert wire.decode_position(wire.encode_position(b)).seq == b.seq
        np.testing.assert_allclose(g["analytic_y"], 0.04 * np.sin(w * g["t"]), rtol=0, atol=1e-17)
        np.testing.assert_allclose(
            g["analytic_v"], 0.04 * w * np.cos(w * g["t"]), rtol=0, atol=1e-16
        )
        np.testing.assert_allclose(g["analytic_a"], -(w**2) * g["analytic_y"], rtol=1e-15)
        q = SensorParams().step
        assert np.abs(g["y"] - g["truth_y"]).max() < q / 2 + 6 * 5e-6  # noise and rounding
        assert np.std(g["y"] - g["truth_y"]) == pytest.approx(np.hypot(5e-6, q / 12**0.5), rel=0.2)
        if feedback:
            assert g["messages"][-1].loop.feedback == feedback
            assert g["messages"][-1].loop.unstable is None


def test_a_closed_loops_motion_does_not_depend_on_its_daq():
    """The loop measures on the control clock: the DAQ only looks (the same plant, gain
    and loop figures at every control instant), with noise of its own."""
    runs = []
    for daq in (DaqParams(), FREE):
        src = SimulatedRig(
            h=2e-3,
            duration=1.0,
            rigs=2,
            daq=daq,
            feedback_name="backward H=0.005",
            feedback=estimators.create("backward", 1e-3, H=0.005),
        )
        _stream(src, (7, 50))
        runs.append(src)
    np.testing.assert_array_equal(runs[0].sim.state, runs[1].sim.state)
    np.testing.assert_array_equal(runs[0].sim.ctrl, runs[1].sim.ctrl)


def test_the_same_seed_gives_the_same_stream_whatever_the_reads_and_another_seed_another():
    a = _stream(SimulatedRig(duration=1.0, rigs=2, seed=3, daq=FREE), (7, 100, 33))
    b = _stream(SimulatedRig(duration=1.0, rigs=2, seed=3, daq=FREE), (50,))
    c = _stream(SimulatedRig(duration=1.0, rigs=2, seed=4, daq=FREE), (50,))
    for rig in a:
        for k in a[rig]:
            if k != "messages":
                np.testing.assert_array_equal(a[rig][k], b[rig][k])
    assert not np.array_equal(a["rig0"]["t"][:100], c["rig0"]["t"][:100])
    assert not np.array_equal(a["rig0"]["t"][:100], a["rig1"]["t"][:100])  # a clock a rig


def test_drops_alone_remove_samples_and_change_nothing_else():
    whole = _stream(SimulatedRig(h=5e-3, duration=2.0, seed=2))["rig0"]
    lossy = _stream(SimulatedRig(h=5e-3, duration=2.0, seed=2, daq=DaqParams(drop=0.3)))["rig0"]
    kept = DaqClock(DaqParams(drop=0.3), 5e-3, seed=2).take(len(whole["t"])).kept
    np.testing.assert_array_equal(lossy["seq"], np.flatnonzero(kept))
    assert 0.2 < 1 - kept.mean() < 0.4
    for k in whole:
        if k != "messages":
            np.testing.assert_array_equal(lossy[k], whole[k][lossy["seq"]])
    for b in lossy["messages"]:  # split exactly at the lost samples (and the blocks of 10)
        after = b.seq + len(b)
        assert after == len(kept) or not kept[after] or after % 10 == 0
    assert len(lossy["messages"]) > len(whole["messages"])


def test_the_perfect_clock_gives_the_stream_of_the_code_before_the_daq_bit_for_bit():
    stored = np.load(perfect_clock.FILE)
    now = perfect_clock.streams()
    assert set(stored.files) == set(now)
    for k in stored.files:
        assert stored[k].dtype == now[k].dtype, k
        np.testing.assert_array_equal(now[k], stored[k], err_msg=k)
    explicit = _stream(SimulatedRig(h=1e-3, duration=0.4, rigs=2, seed=3, daq=DaqParams()))
    for rig in ("rig0", "rig1"):
        np.testing.assert_array_equal(explicit[rig]["y"], stored[f"open_h1ms/{rig}/y"])


def test_the_reference_source_runs_on_the_daq_too():
    src = ReferenceSource(duration=1.0, rigs=2, seed=1, daq=DaqParams(jitter=0.5, drop=0.2))
    got = _stream(src)
    for i, rig in enumerate(src.rig_ids):
        g = got[rig]
        taken = DaqClock(src.daq, H, seed=1 + i).until(src.index * H)
        np.testing.assert_array_equal(g["t"], taken.t[taken.kept])
        np.testing.assert_array_equal(g["truth_y"], g["analytic_y"])
        np.testing.assert_allclose(g["analytic_y"], 0.04 * np.sin(np.pi * g["t"]), atol=1e-17)


def test_a_block_whose_every_sample_is_lost_or_stalled_is_skipped_not_the_end():
    daq = DaqParams(pause_every=0.05, pause_length=0.2)  # stalls longer than a block
    src = SimulatedRig(duration=3.0, daq=daq)
    got = _stream(src, (5,))["rig0"]
    assert np.diff(got["t"]).max() > 0.19 and got["t"][-1] > 2.5
    assert src.read(5) == []


def test_the_rigs_info_holds_its_daq():
    src = SimulatedRig(duration=0.1, daq=FREE)
    assert src.info("rig0")["daq"] == {
        "jitter": 0.3,
        "drop": 0.1,
        "pause_every": 0.3,
        "pause_length": 0.02,
    }


# -- the settings: command line, rig file, --print-config ----------------------------------
def _source(*argv: str):
    return make_source(build_parser().parse_args(["rig", "--duration", "1", *argv]))


def test_the_flags_and_the_rig_files_daq_table_make_the_rigs_daq(tmp_path):
    src = _source(
        "--jitter", "0.2", "--drop", "0.05", "--pause-every", "2", "--pause-length", "0.1"
    )
    assert src.daq == DaqParams(jitter=0.2, drop=0.05, pause_every=2.0, pause_length=0.1)
    path = tmp_path / "daq.toml"
    path.write_text("[daq]\njitter = 0.1\ndrop = 0.2\npause_every = 5.0\npause_length = 0.5\n")
    assert rig_file.load(path).daq == DaqParams(0.1, 0.2, 5.0, 0.5)
    over = _source("--rig-config", str(path), "--jitter", "0.4", "--pause-length", "0.01")
    assert over.daq == DaqParams(jitter=0.4, drop=0.2, pause_every=5.0, pause_length=0.01)
    lab = _source("--rigs", str(path), str(path))  # a lab: each rig its file's DAQ
    assert [p.daq for p in lab.parts] == [DaqParams(0.1, 0.2, 5.0, 0.5)] * 2
    ref = _source("--source", "reference", "--jitter", "0.3")
    assert isinstance(ref, ReferenceSource) and ref.daq == DaqParams(jitter=0.3)
    assert _source().daq == DaqParams()


def test_print_config_writes_the_daq_table_with_a_comment_per_key():
    proc = derivscope_main("rig", "--print-config")  # (in the test's process: the text counts)
    assert proc.returncode == 0, proc.stderr
    assert tomllib.loads(proc.stdout)["daq"] == {
        "jitter": 0.0,
        "drop": 0.0,
        "pause_every": 0.0,
        "pause_length": 0.0,
    }
    table = proc.stdout.split("[daq]\n")[1].splitlines()
    lines = {ln.split()[0]: ln for ln in table if "=" in ln and not ln.startswith("#")}
    assert set(lines) == set(rig_file.DAQ_KEYS)
    assert "# 1: " in lines["jitter"] and "(0 .. <1)" in lines["jitter"]
    assert "(0 .. 0.5)" in lines["drop"] and "# s: " in lines["pause_every"]
    edited = proc.stdout.replace("jitter = 0.0 ", "jitter = 0.25").replace(
        "drop = 0.0 ", "drop = 0.125"
    )
    assert rig_file.parse(tomllib.loads(edited)).daq == DaqParams(jitter=0.25, drop=0.125)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[daq]\njitter = 1.0\n", "daq.jitter = 1.0 is out of range: allowed 0 .. < 1"),
        ("[daq]\ndrop = 0.75\n", "daq.drop = 0.75 is out of range: allowed 0 .. 0.5"),
        ("[daq]\npause_every = -1.0\n", "daq.pause_every = -1.0 is out of range"),
        ("[daq]\npause_every = 2.0\n", "[daq]: daq pauses need both pause_every and pause_"),
        ('[daq]\njitter = "some"\n', "daq.jitter must be a number (1), got 'some'"),
        ("[daq]\nskew = 0.1\n", "unknown key daq.skew (allowed: drop, jitter, pause_every"),
    ],
)
def test_a_bad_daq_table_is_named(tmp_path, text, message):
    path = tmp_path / "bench.toml"
    path.write_text(text)
    with pytest.raises(ValueError) as exc:
        rig_file.load(path)
    assert message in str(exc.value) and str(path) in str(exc.value)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--jitter", "1"], "--jitter: daq.jitter = 1.0 is out of range: allowed 0 .. < 1"),
        (["--jitter", "-0.5"], "--jitter: daq.jitter = -0.5 is out of range"),
        (["--drop", "0.9"], "--drop: daq.drop = 0.9 is out of range: allowed 0 .. 0.5"),
        (["--pause-every", "x"], "--pause-every: expected a number, got 'x'"),
        (["--pause-every", "1"], "--pause-every/--pause-length: daq pauses need both"),
        (["--source", "replay", "--file", "r.csv", "--drop", "0.1"], "--drop: the simulated"),
    ],
)
def test_bad_daq_flags_exit_2_naming_the_option(argv, message):
    # (the refusal, not a Python start: `rig` run in the test's process)
    proc = derivscope_main("rig", "--wait", "0", "--speed", "0", "--duration", "0.1", *argv)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and "usage: derivscope rig" in proc.stderr


def test_a_daq_flag_beside_a_file_names_the_file(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text("[daq]\npause_every = 3.0\npause_length = 0.1\n")
    with pytest.raises(UsageError, match=f"over {path}'s \\[daq\\]: daq pauses need both"):
        _source("--rig-config", str(path), "--pause-length", "0")


def test_the_service_takes_a_free_running_rigs_stream_a_lost_sample_a_gap():
    from service.core.config import ServiceConfig
    from service.live import demo

    def rig():
        return SimulatedRig(duration=3.0, seed=11, daq=FREE)

    sent = _stream(rig())["rig0"]
    lost_runs = int((np.diff(sent["seq"]) > 1).sum())
    res = demo.run(rig(), ServiceConfig(steady_start=1.0), log=lambda m: None)
    assert res.complete and res.status["samples_in"] == len(sent["t"])
    rejected = {k: v for k, v in res.status["rejected"].items() if v}
    assert rejected == {"gap": lost_runs} and lost_runs > 100
    assert res.status["rigs"]["rig0"]["t"] == sent["t"][-1]  # its own time, not seq h


def test_a_lab_keeps_its_rigs_side_by_side_in_time_while_one_stalls(tmp_path):
    steady, stalling = tmp_path / "steady.toml", tmp_path / "stalling.toml"
    steady.write_text("[daq]\njitter = 0.1\n")
    stalling.write_text("[daq]\npause_every = 0.05\npause_length = 0.2\n")
    lab = _source("--rigs", str(steady), str(stalling))
    reads, alone = 0, 0
    while batches := lab.read(10):
        t = np.concatenate([b.t for b in batches])
        assert t.max() - t.min() < 10 * H  # one block of 10 periods, whoever stalls
        reads += 1
        alone += {b.rig for b in batches} == {"rig0"}
    assert reads > 50 and alone > 20  # rig1 stalled in those, rig0 went on
