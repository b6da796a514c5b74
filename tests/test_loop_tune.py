"""`derivscope tune --feedback`: the loop tuner's picks hold the loop, respect the valve
budget, and its TOML runs the same loop again through `rig --feedback`."""

from __future__ import annotations

import csv
import math
import tomllib
from dataclasses import replace

import pytest

from plant.rig_file import RigDescription
from plant.simulation import PlantSimulation
from service.cli import build_parser, main
from service.core.feedback import parse_feedback
from service.lab import loop_tune
from service.lab.loop_study import GiveUp, LoopRuns, LoopSpec, Stop, run_loop, run_loops

SHORT = loop_tune.LoopGoal(fs=(0.5,), seeds=(0,), duration=4.0, start=2.0)


def _tune(method, goal=SHORT, bounds=None, workers=1):
    (r,) = loop_tune.tune_loop([method], RigDescription(), goal, bounds, workers)
    return r


def test_the_loop_tuner_never_picks_an_unstable_candidate_in_a_mostly_unstable_box():
    # H >= 80 samples loses the loop within these 4 s; 30-40 holds it at 8-20 mm RMS
    r = _tune("three_point", bounds=["H_samples=30:2000"], workers=2)
    assert r.found and r.figures["stable"] and r.result.params["H_samples"] < 60
    invalid = r.rejected["unstable"] + r.rejected["lost"]  # (a run stopped once lost: lost)
    assert r.rejected["unstable"] >= 10 and invalid >= 0.75 * r.result.evaluations
    assert not r.default_figures["stable"]  # the study's H = 100 samples cannot close it


def test_a_box_where_every_candidate_is_unstable_or_lost_gives_no_pick():
    r = _tune("backward", bounds=["H_samples=200:400"])
    assert not r.found and r.figures is None
    assert r.rejected["unstable"] > 0 and r.rejected["lost"] > 0  # held at 40 mm RMS: lost
    assert r.rejected["unstable"] + r.rejected["lost"] == r.result.evaluations
    assert "no valid setting" in loop_tune.result_line(r)


@pytest.fixture(scope="module")
def free_backward():
    """backward tuned over 2-20 samples in one process, no budget, no weight."""
    return _tune("backward", bounds=["H_samples=2:20"], workers=1)


def test_the_valve_budget_is_honoured_and_the_weight_trades_tracking_for_valve(free_backward):
    free = free_backward
    budget = 0.8 * free.figures["valve_tv"]
    held = _tune(
        "backward",
        loop_tune.LoopGoal(**{**SHORT.__dict__, "max_valve_tv": budget}),
        ["H_samples=2:20"],
    )
    assert held.found and held.figures["valve_tv"] <= budget
    assert held.rejected["over_budget"] > 0
    assert held.figures["rms_tracking"] >= free.figures["rms_tracking"]
    weighted = _tune(
        "backward",
        loop_tune.LoopGoal(**{**SHORT.__dict__, "valve_weight": 0.01}),
        ["H_samples=2:20"],
    )
    assert weighted.figures["valve_tv"] < free.figures["valve_tv"]


def test_seeds_run_together_give_each_seeds_own_run_bit_for_bit():
    spec = LoopSpec(1e-3, 0.5, "kalman q=3000", 3.0, 1.5)
    rows, stopped = run_loops(LoopRuns(spec, (4, 7)))
    alone = [run_loop(replace(spec, seed=s)) for s in (4, 7)]
    assert stopped == "" and rows == alone and rows[0] != rows[1]


@pytest.mark.parametrize(
    ("feedback", "budget", "why"),
    [
        ("backward H_samples=300", None, {Stop.UNSTABLE, Stop.LOST}),  # loses the loop
        ("backward H_samples=4", 100.0, {Stop.OVER_BUDGET}),  # holds it, valve ~1000 V/s
        ("backward H_samples=4", None, {""}),  # valid: runs out
    ],
)
def test_a_run_stops_early_only_once_its_verdict_is_sure(feedback, budget, why):
    spec = LoopSpec(1e-3, 0.5, feedback, 4.0, 2.0)
    goal = loop_tune.LoopGoal(seeds=(0, 1), duration=4.0, start=2.0, max_valve_tv=budget)
    obj = loop_tune.LoopObjective("backward", RigDescription(), goal)
    give_up = GiveUp(2, loop_tune.LOST_SHARE * PlantSimulation.A, budget)
    rows, stopped = run_loops(LoopRuns(spec, (0, 1), give_up))
    full, _ = run_loops(LoopRuns(spec, (0, 1)))
    assert stopped in why
    early, whole = loop_tune.loop_figures(rows, stopped), loop_tune.loop_figures(full)
    assert (obj.rejection(early) is None) == (obj.rejection(whole) is None)
    if stopped:  # the rest of the run was spared
        assert obj.rejection(whole) is not None and rows != full
    else:
        assert rows == full


def test_the_tuned_toml_runs_the_same_loop_through_rig_feedback(tmp_path):
    goal = loop_tune.LoopGoal(fs=(0.3, 0.5), seeds=(0, 1), duration=4.0, start=2.0)
    results = loop_tune.tune_loop(
        ["backward", "three_point"], RigDescription(), goal, ["H_samples=2:12"], 2
    )
    path = tmp_path / "loop.toml"
    path.write_text(loop_tune.loop_toml(results, RigDescription()))
    text = path.read_text()
    assert "f = 0.3, 0.5 Hz, seeds 0, 1" in text and "RMS tracking error" in text
    data = tomllib.loads(text)
    assert set(data["methods"]) == {"backward", "three_point"}
    from service.core.config import load

    assert {m.name for m in load(path).methods} == {"backward", "three_point"}  # a serve config
    parser = build_parser()
    for r, spec in zip(results, loop_tune.tuned_feedbacks(str(path)), strict=True):
        words = parser.parse_args(["rig", "--feedback", *spec.split()]).feedback
        name, _ = parse_feedback(" ".join(words), 1e-3)
        runs = [
            run_loop(LoopSpec(1e-3, f, name, goal.duration, goal.start, s, RigDescription()))
            for f in goal.fs
            for s in goal.seeds
        ]
        again = loop_tune.loop_figures(runs)
        assert again == r.figures
        assert f"rms_tracking = {again['rms_tracking'] * 1e3:.4f} mm" in text


def test_parallel_and_serial_candidates_give_the_same_pick(free_backward):
    b = _tune("backward", bounds=["H_samples=2:20"], workers=2)
    assert free_backward.result.params == b.result.params
    assert free_backward.figures == b.figures


def test_tune_feedback_command_writes_the_loop_toml_and_refuses_a_method(tmp_path, capsys):
    out = tmp_path / "t.toml"
    args = [
        "tune",
        "--feedback",
        "--methods",
        "backward",
        "--bounds",
        "H_samples=2:12",
        "--duration",
        "3",
        "--steady-start",
        "1.5",
        "--seeds",
        "0",
        "--workers",
        "1",
        "--max-valve-tv",
        "5000",
        "--out",
        str(out),
    ]
    parser = build_parser()
    ns = parser.parse_args(args)
    assert ns.run(ns) == 0
    text = out.read_text()
    assert "valve activity <= 5000 V/s, over [1.5, 3] s at f = 0.5 Hz, seeds 0" in text
    assert "rig --feedback backward H_samples=" in text
    assert math.isfinite(tomllib.loads(text)["methods"]["backward"]["H_samples"])
    assert main(["tune", "--feedback", "backward", "H=0.005"]) == 2
    assert "takes no method" in capsys.readouterr().err


def test_front_writes_the_named_columns_marks_unstable_settings_and_draws_from_the_csv(
    tmp_path, monkeypatch
):
    import matplotlib.axes

    from service.lab import loop_front

    args = ["study", "--feedback", "backward", "--front", "--f", "0.5", "--h", "1e-3"]
    args += ["--duration", "4", "--steady-start", "2", "--workers", "2", "--out", str(tmp_path)]
    assert main(args) == 0
    with open(tmp_path / "loop_front.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == loop_front.FRONT_COLUMNS
        rows = list(reader)
    assert rows[0]["method"] == "truth" and rows[0]["stable"] == "True"
    sweep = [r for r in rows if r["method"] == "backward"]
    assert len(sweep) >= 10 and sweep[0]["params"] == "H_samples=1"
    assert {r["stable"] for r in sweep} == {"True", "False"}  # long windows lose the loop
    assert (tmp_path / "loop_front.png").stat().st_size > 0

    drawn = []
    real = matplotlib.axes.Axes.plot
    monkeypatch.setattr(
        matplotlib.axes.Axes,
        "plot",
        lambda self, *a, **k: drawn.append((list(a[0]), list(a[1]), a[2])) or real(self, *a, **k),
    )
    edited = tmp_path / "edited.csv"
    edited.write_text(
        "method,params,rms_tracking,rms_chattering,valve_tv,stable\n"
        "truth,,0.0006,0.0001,350,True\n"
        "three_point,H_samples=3,0.0012,0.001,2000,True\n"
        "three_point,H_samples=5,0.0015,0.0007,1100,True\n"
        "three_point,H_samples=90,0.06,0.01,300,False\n"
    )
    loop_front.plot_front(edited, tmp_path / "edited.png")
    marks = {m: (x, y) for x, y, m in drawn}
    assert marks["*"] == ([350.0], [0.6])  # the true-state loop, a point
    assert marks["x"] == ([300.0], [60.0])  # the unstable setting, a cross
    x, y = marks["o-"]
    assert x[:2] == [2000.0, 1100.0] and y[:2] == [1.2, 1.5] and math.isnan(x[2])
    assert marks["--"] == ([1100.0, 2000.0], [1.5, 1.2])  # the Pareto front


def test_study_tuned_runs_each_method_at_its_loop_tuned_setting(tmp_path):
    tuned = tmp_path / "loop.toml"
    tuned.write_text("[methods.backward]\nH_samples = 5\n\n[methods.kalman]\nq = 4000.0\n")
    args = ["study", "--feedback", "all", "--tuned", str(tuned), "--f", "0.5", "--h", "1e-3"]
    args += ["--duration", "4", "--steady-start", "2", "--workers", "1", "--out", str(tmp_path)]
    assert main(args) == 0
    with open(tmp_path / "loop.csv", newline="") as fh:
        feedbacks = [r["feedback"] for r in csv.DictReader(fh)]
    assert feedbacks == ["truth", "backward H_samples=5", "kalman q=4000.0"]
    assert main(["study", "--feedback", "backward", "--tuned", str(tuned)]) == 2
    assert main(["study", "--tuned", str(tuned)]) == 2


def test_bench_loop_tune_checks_the_pick_and_the_hand_picked_on_the_same_held_out_seeds():
    from service.bench import loop_tune as bench_loop_tune
    from service.bench.settings import HAND_PICKED, LoopTuneBench

    bench = LoopTuneBench(
        methods=("backward",),
        check_fs=(0.5,),
        seeds=(0,),
        duration=3.0,
        start=1.5,
        protocol_duration=3.0,
        protocol_start=1.5,
        protocol_seeds=(10, 11),
        workers=2,
    )
    (row,) = bench_loop_tune.run(bench)
    assert not set(bench.seeds) & set(bench.protocol_seeds)  # checked out of sample

    def pooled(feedback):  # each seed alone, by run_loop
        runs = [run_loop(LoopSpec(1e-3, 0.5, feedback, 3.0, 1.5, s)) for s in (10, 11)]
        return loop_tune.loop_figures(runs)

    pick = pooled(row["feedback"])
    hand = pooled(HAND_PICKED["backward"])
    assert row["rms_tracking_mm"] == pick["rms_tracking"] * 1e3
    assert row["vs_hand_picked"] == pick["rms_tracking"] / hand["rms_tracking"]
    assert row["valve_vs_hand_picked"] == pick["valve_tv"] / hand["valve_tv"]
    assert row["hand_picked_mm"] == hand["rms_tracking"] * 1e3
    assert row["stable_all_f"] and row["workers"] == 2 and row["tune_s"] > 0
