"""`derivscope study` and `derivscope tune`."""

from __future__ import annotations

import csv

import numpy as np
import pytest

import estimators
from service.cli import main
from service.core.config import load
from service.lab import fitted, study, tune

from . import rrd
from .procs import derivscope_main


def _study(*argv: str) -> str:
    """`derivscope study ARGV` run in this process (its runs in its own pool of processes,
    as from the command line); what it said on stderr. Exit 0 or the test fails."""
    proc = derivscope_main("study", *argv)
    assert proc.returncode == 0, proc.stderr
    return proc.stderr


@pytest.fixture(scope="module")
def short_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    err = _study("--f", "0.3", "0.5", "--duration", "6", "--steady-start", "2", "--out", str(out))
    assert "[4/4]" in err  # progress
    return out


def _rows(path):
    with path.open() as fh:
        reader = csv.DictReader(fh)
        return reader.fieldnames, list(reader)


def test_metrics_csv_has_the_exact_columns_and_one_row_per_combination(short_study):
    cols, rows = _rows(short_study / "metrics.csv")
    assert cols == ["h", "f_eq", "method", "quantity", "reference", "mse", "std"]
    keys = {(r["h"], r["f_eq"], r["method"], r["quantity"], r["reference"]) for r in rows}
    assert len(rows) == len(keys) == 2 * 2 * len(estimators.study_methods()) * 2 * 3
    assert {r["quantity"] for r in rows} == {"velocity", "acceleration"}
    assert {r["reference"] for r in rows} == {"analytic", "truth", "smoothed"}
    assert {float(r["h"]) for r in rows} == {1e-3, 5e-3}
    assert all(np.isfinite(float(r["mse"])) and float(r["std"]) >= 0 for r in rows)


def test_a_csv_row_equals_mse_and_std_recomputed_from_the_traces(short_study):
    _, rows = _rows(short_study / "metrics.csv")
    row = next(
        r
        for r in rows
        if float(r["h"]) == 5e-3
        and float(r["f_eq"]) == 0.5
        and r["method"] == "three_point"
        and r["quantity"] == "acceleration"
        and r["reference"] == "truth"
    )
    spec = study.RunSpec(h=5e-3, f=0.5, duration=6.0, start=2.0)
    tr = study.simulate(spec)
    a = estimators.differentiate(tr.y, 5e-3, "three_point").acceleration
    e = (a - tr.truth["a"])[tr.t >= 2.0]
    assert np.isfinite(e).all() and e.size == 800
    assert float(row["mse"]) == pytest.approx(np.mean(e**2), rel=1e-12)
    assert float(row["std"]) == pytest.approx(np.std(e), rel=1e-12)


def test_the_smoothed_rows_and_their_agreement_with_the_truth(short_study):
    """The smoothed reference's row is the method against the fit of the same samples
    (offline, as the live service scores it); agreement.csv compares the rankings."""
    from service.core import smoothed

    _, rows = _rows(short_study / "metrics.csv")
    row = next(
        r
        for r in rows
        if float(r["h"]) == 1e-3
        and float(r["f_eq"]) == 0.5
        and r["method"] == "backward"
        and r["quantity"] == "velocity"
        and r["reference"] == "smoothed"
    )
    spec = study.RunSpec(h=1e-3, f=0.5, duration=6.0, start=2.0)
    tr = study.simulate(spec)
    v_s, _, d = smoothed.offline(tr.y, 1e-3)
    e = (estimators.differentiate(tr.y, 1e-3, "backward").velocity - v_s)[tr.t >= 2.0]
    assert np.isnan(e[-d:]).all() and np.isfinite(e[:-d]).all()  # up to end - D
    assert float(row["mse"]) == pytest.approx(np.mean(e[:-d] ** 2), rel=1e-12)
    cols, agree = _rows(short_study / "agreement.csv")
    assert cols == ["h", "f_eq", "quantity", "methods", "spearman", "same_best", "mse_ratio"]
    assert len(agree) == 2 * 2 * 2  # h x f x quantity
    assert all(-1.0 <= float(r["spearman"]) <= 1.0 and float(r["mse_ratio"]) > 0 for r in agree)
    assert "The smoothed reference against the truth" in (short_study / "summary.md").read_text()


@pytest.mark.parametrize("duration", [3.0, 5.0])
def test_a_run_that_ends_before_the_steady_start_is_refused_naming_both(duration):
    """No silent NaNs: a run no longer than its steady start has nothing to score."""
    from plant.rig_file import RigDescription
    from service.lab import loop_study

    spec = study.RunSpec(h=5e-3, f=0.5, duration=duration, start=5.0)
    said = rf"duration \({duration:g} s\) must be longer than the steady start \(5 s\)"
    with pytest.raises(ValueError, match=said):
        study.run_one(spec)
    with pytest.raises(ValueError, match=said):
        study.run_grid([study.RunSpec(h=5e-3, f=0.5, duration=6.0, start=2.0), spec])
    with pytest.raises(ValueError, match=said):
        loop_study.run_loop_grid([1e-3], [0.5], ["truth"], RigDescription(), duration, 5.0)
    just = study.RunSpec(h=5e-3, f=0.5, duration=5.5, start=5.0, methods=load().methods)
    _, rows, _ = study.run_one(just)
    assert rows and all(np.isfinite(r["mse"]) for r in rows)


def test_sensitivity_is_the_relative_change(short_study):
    _, rows = _rows(short_study / "metrics.csv")
    _, sens = _rows(short_study / "sensitivity.csv")
    assert len(sens) == 2 * len(estimators.study_methods()) * 2 * 3  # f x method x q x ref
    idx = {(float(r["h"]), r["f_eq"], r["method"], r["quantity"], r["reference"]): r for r in rows}
    for s in sens:
        k = (s["f_eq"], s["method"], s["quantity"], s["reference"])
        lo, hi = float(idx[(1e-3, *k)]["mse"]), float(idx[(5e-3, *k)]["mse"])
        assert float(s["mse_change_pct"]) == pytest.approx((hi - lo) / lo * 100, rel=1e-12)


def test_figures_recording_and_summary(short_study):
    pngs = sorted(short_study.glob("*.png"))
    assert [p.name for p in pngs] == [
        "metrics_vs_f_h1ms.png",
        "metrics_vs_f_h5ms.png",
        "traces_f0.5_h1ms.png",
        "traces_f0.5_h5ms.png",
    ]
    from PIL import Image

    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        with Image.open(p) as im:
            im.verify()
        with Image.open(p) as im:
            assert (
                im.size[0] > 800 and len(np.unique(np.asarray(im.convert("L")))) > 20
            )  # not blank
    assert rrd.verify(short_study / "study.rrd").returncode == 0
    data = rrd.scalars(short_study / "study.rrd")
    assert "/rig/h5ms_f0.5/velocity/algebraic" in data
    md = (short_study / "summary.md").read_text()
    assert "## velocity error vs truth, h = 1 ms" in md and "| 0.5 |" in md and "**" in md


JITTER_METHODS = ["backward", "sliding_mode", "kalman_smoother"]


@pytest.fixture(scope="module")
def jitter_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("jitter_study")
    err = _study(
        *("--f", "0.5", "--h", "1e-3", "--duration", "4", "--steady-start", "2"),
        *("--jitter", "0", "0.5", "--methods", *JITTER_METHODS, "--out", str(out)),
    )
    assert "[2/2]" in err and "] h = 1 ms, jitter 0.5, f = 0.5 Hz (" in err
    return out


def _jitter_spec(jitter: float) -> study.RunSpec:
    from plant.params import DaqParams
    from plant.rig_file import RigDescription

    bench = RigDescription(daq=DaqParams(jitter=jitter))
    return study.RunSpec(h=1e-3, f=0.5, duration=4.0, start=2.0, bench=bench)


def test_the_jitter_axis_steps_the_methods_on_the_samples_times(jitter_study):
    cols, rows = _rows(jitter_study / "metrics.csv")
    assert cols == list(study.JITTER_METRIC_COLUMNS)
    assert {r["jitter"] for r in rows} == {"0.0", "0.5"}
    refs = {j: {r["reference"] for r in rows if r["jitter"] == j} for j in ("0.0", "0.5")}
    assert refs == {"0.0": {"analytic", "truth", "smoothed"}, "0.5": {"analytic", "truth"}}
    row = next(
        r
        for r in rows
        if r["jitter"] == "0.5"
        and r["method"] == "backward"
        and r["quantity"] == "velocity"
        and r["reference"] == "truth"
    )
    tr = study.simulate(_jitter_spec(0.5))
    steps = np.diff(tr.t)
    assert steps.min() < 0.6e-3 and steps.max() > 1.4e-3  # the run is the jittered one
    sel = tr.t >= 2.0
    on_times = estimators.create("backward", 1e-3).update(tr.y, tr.t).velocity
    e = (on_times - tr.truth["v"])[sel]
    assert float(row["mse"]) == pytest.approx(np.mean(e**2), rel=1e-12)
    nominal = estimators.create("backward", 1e-3).update(tr.y).velocity  # steps of h
    assert float(row["mse"]) != pytest.approx(np.mean(((nominal - tr.truth["v"])[sel]) ** 2))
    # a method whose gains hold at the one step h restarts at every other step
    est = {(r["jitter"], r["method"]): float(r["estimated"]) for r in rows}
    assert est[("0.0", "kalman_smoother")] == 1.0 and est[("0.5", "kalman_smoother")] < 0.05
    assert est[("0.5", "backward")] == 1.0


def test_the_jitter_axis_zero_is_the_plain_grid_and_the_change_is_relative(jitter_study):
    _, rows = _rows(jitter_study / "metrics.csv")
    spec = study.RunSpec(
        h=1e-3, f=0.5, duration=4.0, start=2.0, methods=load(methods=JITTER_METHODS).methods
    )
    _, plain, _ = study.run_one(spec)
    zero = [r for r in rows if r["jitter"] == "0.0"]
    assert [(r["method"], r["quantity"], r["reference"], r["mse"]) for r in zero] == [
        (r["method"], r["quantity"], r["reference"], repr(r["mse"])) for r in plain
    ]
    cols, change = _rows(jitter_study / "jitter.csv")
    assert cols == list(study.JITTER_COLUMNS)
    idx = {(r["jitter"], r["method"], r["quantity"], r["reference"]): r for r in rows}
    assert len(change) == len(JITTER_METHODS) * 2 * 2  # method x quantity x (analytic, truth)
    for c in change:
        k = (c["method"], c["quantity"], c["reference"])
        lo, hi = float(idx[("0.0", *k)]["mse"]), float(idx[("0.5", *k)]["mse"])
        if np.isfinite(hi):
            assert float(c["mse_change_pct"]) == pytest.approx((hi - lo) / lo * 100, rel=1e-12)
    names = {p.name for p in jitter_study.glob("*.png")}
    assert {
        "metrics_vs_f_h1ms.png",
        "metrics_vs_f_h1ms_jitter0.5.png",
        "metrics_vs_jitter_h1ms.png",
        "traces_f0.5_h1ms.png",
        "traces_f0.5_h1ms_jitter0.5.png",
    } == names
    md = (jitter_study / "summary.md").read_text()
    assert "## velocity error vs truth, h = 1 ms, jitter 0.5: MSE (STD)" in md
    assert "## Sensitivity to the DAQ's jitter: change from jitter 0, % (MSE / STD)" in md
    assert "/rig/h1ms_f0.5_jitter0.5/velocity/backward" in rrd.scalars(jitter_study / "study.rrd")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--jitter", "1"], "--jitter: daq.jitter = 1.0 is out of range: allowed 0 .. < 1"),
        (["--jitter", "0", "0.1", "0"], "--jitter 0 0.1 0: each value once"),
        (["--feedback", "truth", "--jitter", "0.1"], "--jitter: the closed-loop study's"),
    ],
)
def test_a_bad_jitter_axis_exits_2(tmp_path, argv, message, capsys):
    out = tmp_path / "out"
    assert main(["study", "--out", str(out), "--steady-start", "1", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert not out.exists()  # refused before anything ran


def test_tuner_finds_the_analytic_backward_optimum():
    # y = A sin(wt) + white noise: J(H) = A^2 |(1 - e^{-jwH})/H - jw|^2 / 2 + 2 sigma^2 / H^2
    A, f, h, sigma, n = 0.04, 0.5, 1e-3, 1e-4, 100_000
    w = 2 * np.pi * f
    H = np.arange(1, 500) * h
    J = A**2 * np.abs((1 - np.exp(-1j * w * H)) / H - 1j * w) ** 2 / 2 + 2 * sigma**2 / H**2
    h_star = int(np.argmin(J)) + 1  # 32 samples
    t = np.arange(n) * h
    y = A * np.sin(w * t) + sigma * np.random.default_rng(7).standard_normal(n)
    obj = tune.Objective(y, h, A * w * np.cos(w * t), "velocity", t >= 5, "backward")
    res = tune.tune_method(obj, tune.search_bounds("backward", h, n, 5000))
    assert abs(res.params["H_samples"] - h_star) <= 2, (res.params, h_star)
    assert res.mse < res.default_mse


@pytest.mark.parametrize("method", estimators.METHODS)
def test_tuner_stays_within_its_bounds(method):
    h, n = 5e-3, 1600  # short and coarse: the bounds bite
    t = np.arange(n) * h
    y = 0.04 * np.sin(2 * np.pi * 0.5 * t) + 1e-4 * np.random.default_rng(1).standard_normal(n)
    target = 0.04 * (2 * np.pi * 0.5) ** 2 * -np.sin(2 * np.pi * 0.5 * t)
    bounds = tune.search_bounds(method, h, n, 400)
    obj = tune.Objective(y, h, target, "acceleration", t >= 2, method)
    if estimators.method_class(method).fitted:  # fitted, not searched
        res = fitted.tune_fitted(obj)
    else:
        res = tune.tune_method(obj, bounds)
    for b in bounds:
        assert b.contains(res.params[b.name]), (b, res.params)
    assert np.isfinite(res.mse)
    estimators.create(method, h, **res.params)  # a valid setting


def test_tune_command_writes_a_config_serve_accepts(tmp_path, capsys):
    out = tmp_path / "tuned.toml"
    argv = ["tune", "--duration", "6", "--steady-start", "2", "--quantity", "acceleration"]
    code = main([*argv, "--reference", "analytic", "--out", str(out)])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    cfg = load(out)
    assert [m.name for m in cfg.methods] == estimators.causal_methods()  # tune: all, by default
    for m in estimators.causal_methods():
        assert m in printed.out


def test_tune_on_a_recording_without_reference_uses_the_smoothed_reference(tmp_path, capsys):
    import pandas as pd

    h = 1e-3
    t = np.arange(8000) * h
    y = 0.04 * np.sin(np.pi * t) + 5e-6 * np.random.default_rng(2).standard_normal(t.size)
    rec = tmp_path / "bench.csv"
    pd.DataFrame({"t": t, "y": y}).to_csv(rec, index=False)
    out = tmp_path / "t.toml"
    argv = ["tune", "--file", str(rec), "--methods", "backward", "--steady-start", "2"]
    code = main([*argv, "--out", str(out)])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "vs smoothed" in printed.out and load(out).methods[0].name == "backward"
    assert main(["tune", "--file", str(rec), "--reference", "truth"]) == 2
    assert "has no truth" in capsys.readouterr().err
