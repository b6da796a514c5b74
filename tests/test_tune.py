"""The tuner: its search finds the optimum in its box, never picks a dead estimate, says
when a value sits on an edge; the truth-free window; delayed estimators; the fixed-lag
Kalman smoother."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest

import estimators
from estimators import Estimator, Param, observers
from service.bench import tune as bench_tune
from service.bench.report import Format
from service.core import smoothed
from service.core.config import load
from service.lab import reference_window, tune

from .markdown import tables
from .procs import derivscope_main

H = 1e-3


def _sine(n=4000, sigma=0.01, seed=1, f=1.0, amp=0.5):
    t = np.arange(n) * H
    w = 2 * np.pi * f
    y = amp * np.sin(w * t) + sigma * np.random.default_rng(seed).standard_normal(n)
    return t, y, amp * w * np.cos(w * t)


# --- the fixed-lag Kalman smoother ----------------------------------------------------


def test_smoother_at_lag_zero_is_the_steady_state_kalman_filter_exactly():
    t, y, _ = _sine()
    f = estimators.differentiate(y, H, "kalman", q=1e3, r=1e-4, form="alpha_beta_gamma")
    s = estimators.differentiate(y, H, "kalman_smoother", q=1e3, r=1e-4, lag_samples=0)
    for q in estimators.QUANTITIES:
        np.testing.assert_array_equal(getattr(s, q), getattr(f, q))


@pytest.mark.parametrize("lag", [1, 7, 40])
def test_smoother_equals_rts_smoothing_of_the_filter_over_the_lag(lag):
    # x(k-L|k) by Rauch-Tung-Striebel backwards over [k-L, k] from the forward filter:
    # x(j|k) = x(j|j) + J (x(j+1|k) - F x(j|j)), J = P F^T (P^-)^-1 (steady state)
    t, y, _ = _sine(n=1500, sigma=1e-3)
    q, r = 1e3, 1e-6
    f = estimators.differentiate(y, H, "kalman", q=q, r=r, form="alpha_beta_gamma")
    s = estimators.differentiate(y, H, "kalman_smoother", q=q, r=r, lag_samples=lag)
    K, Pm = observers.steady_state(H, q, r)
    F = observers.transition(H)
    J = (Pm - np.outer(K, Pm[0])) @ F.T @ np.linalg.inv(Pm)
    X = np.stack([f.position, f.velocity, f.acceleration], 1)
    for k in (lag, lag + 3, 700, 1499):
        x = X[k].copy()
        for j in range(k - 1, k - lag - 1, -1):
            x = X[j] + J @ (x - F @ X[j])
        got = np.array([s.position[k], s.velocity[k], s.acceleration[k]])
        np.testing.assert_allclose(got, x, rtol=1e-9, atol=1e-12)
    assert np.isnan(s.velocity[:lag]).all() and np.isfinite(s.velocity[lag:]).all()


def test_smoother_streams_like_batch_and_restarts_after_a_gap():
    t, y, _ = _sine(n=900)
    y[400] = np.nan
    batch = estimators.differentiate(y, H, "kalman_smoother", lag_samples=25, q=1e4, r=1e-4)
    est = estimators.create("kalman_smoother", H, lag_samples=25, q=1e4, r=1e-4)
    assert est.delay == pytest.approx(25 * H)
    rng = np.random.default_rng(3)
    cuts = np.sort(rng.choice(np.arange(1, 900), 40, replace=False))
    v = np.concatenate([est.update(part).velocity for part in np.split(y, cuts)])
    np.testing.assert_array_equal(v, batch.velocity)
    assert np.isnan(batch.velocity[400:426]).all() and np.isfinite(batch.velocity[426:]).all()


def test_smoothers_are_named_not_part_of_all():
    assert "kalman_smoother" in estimators.METHODS
    assert "kalman_smoother" not in estimators.expand(["all"])
    assert estimators.expand(["delayed"]) == ["kalman_smoother", "matern_smoother", "wiener_fir"]


# --- the search -----------------------------------------------------------------------

A_STAR, B_STAR = 3.3, 6.7


class TwoBasins(Estimator):
    """velocity = y (1 + r(a, b)): a wide decoy basin around the defaults (r = 0.1 at
    its bottom) and the optimum (r = 0) at the end of a narrow valley at 30 degrees to the
    axes: what a coordinate search from the defaults does not solve."""

    name = "toy_two_basins"
    PARAMS = (
        Param("a", "float", 0.0, -0.99, 9.01, doc="shape"),
        Param("b", "float", 0.0, -0.99, 9.01, doc="shape"),
    )

    def _init_state(self, channels: int) -> None:
        pass

    def _step(self, y, steps):
        a, b = self.params["a"], self.params["b"]
        decoy = 0.1 + 0.05 * ((a - 0.5) ** 2 + (b - 0.5) ** 2)
        c, s = math.cos(math.pi / 6), math.sin(math.pi / 6)
        u, w = c * (a - A_STAR) + s * (b - B_STAR), -s * (a - A_STAR) + c * (b - B_STAR)
        valley = 0.02 * u * u + 5.0 * w * w
        return y.copy(), y * (1 + min(decoy, valley)), np.zeros_like(y)


@pytest.fixture
def two_basins():
    estimators.register(TwoBasins)
    try:
        yield TwoBasins.name
    finally:
        estimators.unregister(TwoBasins.name)


def test_the_search_finds_the_optimum_past_a_decoy_basin_and_along_a_valley(two_basins):
    t = np.arange(2000) * H
    y = 1.0 + np.sin(2 * np.pi * t)
    obj = tune.Objective(y, H, y, "velocity", t >= 0, two_basins)
    res = tune.tune_method(obj, tune.search_bounds(two_basins, H, len(y), 0))
    assert abs(res.params["a"] - A_STAR) < 0.02 and abs(res.params["b"] - B_STAR) < 0.02, res
    assert res.evaluations == obj.evaluations > 32 and res.wall_s > 0
    assert res.edges == []


def test_a_single_window_is_searched_whole_and_finds_the_exact_optimum():
    t, y, v = _sine(sigma=0.05)
    obj = tune.Objective(y, H, v, "velocity", t >= 1, "three_point")
    res = tune.tune_method(obj, tune.search_bounds("three_point", H, len(y), 1000))
    brute = min(range(1, 1001), key=lambda n: obj({"H_samples": n}))
    assert res.params["H_samples"] == brute


def test_a_value_on_the_edge_of_the_box_is_reported_with_how_to_widen_it():
    t, y, v = _sine(sigma=0.001)  # the optimum is H ~ 12 samples
    bounds = tune.search_bounds("backward", H, len(y), 1000, overrides={"H_samples": (1, 5)})
    assert bounds[0].low == 1 and bounds[0].high == 5
    res = tune.tune_method(tune.Objective(y, H, v, "velocity", t >= 1, "backward"), bounds)
    assert res.params["H_samples"] == 5
    assert res.edges == [
        "at the upper bound of H_samples (5): widen the box with --bounds "
        "backward.H_samples=LOW:HIGH (the estimator allows [1, 1e+06])"
    ]
    with pytest.raises(ValueError, match=r"within the estimator's range \[1, 1e\+06\]"):
        tune.search_bounds("backward", H, len(y), 1000, overrides={"H_samples": (0, 5)})
    with pytest.raises(ValueError, match="has no nope"):
        tune.search_bounds("backward", H, len(y), 1000, overrides={"nope": (1, 2)})


def test_an_edge_is_judged_relative_to_the_box_not_in_absolute_units():
    """A measurement variance in a box of 1e-14 .. 1e-8 m^2: 2e-11 is inside it, not on
    its lower edge (an absolute tolerance of 1e-9 would put it there)."""
    r = tune.Bounds("r", "float", 1e-14, 1e-8, limit_low=1e-20, limit_high=1.0)
    assert r.edge(2e-11) is None
    assert r.edge(1e-14) == "lower" and r.edge(1e-8) == "upper"
    shape = tune.Bounds("beta", "linear", -1.0, 9.0)
    assert shape.edge(-1.0) == "lower" and shape.edge(-0.999) is None
    window = tune.Bounds("T_samples", "window", 10, 400)
    assert window.edge(10) == "lower" and window.edge(11) is None and window.edge(400) == "upper"


def test_a_dead_estimate_is_never_chosen():
    # noise so large that an estimate of ~0 (a tiny observer bandwidth) has the least MSE
    t, y, v = _sine(sigma=0.5, f=3.0, amp=0.01)
    obj = tune.Objective(y, H, v, "velocity", t >= 1, "high_gain_observer")

    def raw_mse(w):
        e = obj.error({"omega0": w})
        return float(np.mean(e * e))

    assert raw_mse(0.05) < min(raw_mse(w) for w in (1.0, 10.0, 100.0, 1000.0))
    assert obj({"omega0": 0.05}) == math.inf and obj.dead == 1
    res = tune.tune_method(obj, tune.search_bounds("high_gain_observer", H, len(y), 1000))
    # no setting of this box explains 5 % of the target: none is chosen, every candidate
    # is accounted for, and the config leaves the method out
    assert not res.found and res.dead == obj.dead > 1
    assert obj.dead + obj.not_finite + obj.invalid == obj.evaluations
    text = tune.config_toml([res], "x")
    assert "high_gain_observer: no setting explains" in text and "[methods." not in text


# --- the truth-free reference's window --------------------------------------------------


@pytest.mark.parametrize("sigma", [0.001, 0.01, 0.1])
def test_the_window_chosen_from_the_data_is_near_the_best(sigma):
    t, y, v = _sine(sigma=sigma, f=1.0)
    assert reference_window.noise_std(y) == pytest.approx(sigma, rel=0.06)
    chosen, grid = reference_window.choose_window(y, H)
    sel = t >= 1

    def true_mse(w):
        vs, _, _ = smoothed.offline(y, H, w)
        m = sel & np.isfinite(vs)
        return float(np.mean((vs[m] - v[m]) ** 2))

    best = min(true_mse(g[0]) for g in grid)
    assert true_mse(chosen) <= 1.25 * best, (chosen, sigma)


def test_the_window_grows_with_the_noise():
    windows = [reference_window.choose_window(_sine(sigma=s)[1], H)[0] for s in (1e-3, 1e-2, 1e-1)]
    assert windows == sorted(windows) and windows[0] < windows[-1]


# --- delayed estimators -----------------------------------------------------------------


def test_the_delay_coordinate_gives_the_jacobi_estimator_exactly_that_delay():
    for T, D in ((100, 0), (100, 25), (101, 50), (60, 60)):
        p = tune.estimator_params({"T_samples": T, "N": 2, tune.DELAY: D})
        est = estimators.create("algebraic", H, **p)
        assert est.delay == pytest.approx(D * H, abs=1e-15)
        assert tune.delay_samples("algebraic", H, {"T_samples": T, "N": 2, tune.DELAY: D}) == D


def test_a_delayed_estimate_is_scored_against_the_target_that_much_earlier():
    # on a parabola the N = 2 exact-moment Jacobi estimate is exact at its delayed point
    t = np.arange(3000) * H
    y = 0.3 * t**2 - 0.2 * t
    v = 0.6 * t - 0.2
    obj = tune.Objective(y, H, v, "velocity", t >= 1, "algebraic", max_lag=50)
    p = {"T_samples": 200, "N": 2, "kernel": "exact", "alpha": 0.0, "beta": 0.0, tune.DELAY: 40}
    assert np.max(np.abs(obj.error(p))) < 1e-9
    late = estimators.differentiate(y, H, "algebraic", **tune.estimator_params(p)).velocity
    assert np.max(np.abs(late[1000:] - v[1000:])) > 0.02  # unshifted, it is 40 ms late


def test_max_delay_buys_a_lower_error_within_the_budget():
    t, y, v = _sine(sigma=0.05)
    sel = t >= 1
    causal = tune.tune_method(
        tune.Objective(y, H, v, "velocity", sel, "algebraic"),
        tune.search_bounds("algebraic", H, len(y), 1000),
    )
    for method in ("algebraic", "kalman_smoother"):
        obj = tune.Objective(y, H, v, "velocity", sel, method, max_lag=50)
        res = tune.tune_method(obj, tune.search_bounds(method, H, len(y), 1000, 0.05))
        assert 0 < res.delay_s <= 0.05 + 1e-12
        assert res.mse < 0.75 * causal.mse, (method, res.mse, causal.mse)
        estimators.create(method, H, **res.settings)  # a setting the estimator accepts


def _late(r, h=H) -> int:
    """The picked setting's delay as the service counts it: whole samples, rounded."""
    return round(estimators.create(r.method, h, **r.settings).delay / h)


def test_no_delay_budget_means_every_pick_runs_on_time(tmp_path):
    """`tune` without --max-delay (a budget of 0): every picked estimator's delay,
    rounded to samples as the service rounds it, is 0 at h (the algebraic's theta < 1
    is such a delay; the config the tuner writes then loads into on-time estimators).
    With a budget of 50 ms a delayed pick is allowed, within it."""
    t, y, v = _sine(n=2500, sigma=0.01)
    sel = t >= 0.5
    on_time = tune.tune_all(y, H, v, "velocity", sel, estimators.expand(["all"]))
    assert {r.method for r in on_time} >= {"algebraic"} and all(r.found for r in on_time)
    assert [(r.method, _late(r)) for r in on_time] == [(r.method, 0) for r in on_time]
    assert all(r.delay_s == 0 for r in on_time)
    (tmp_path / "tuned.toml").write_text(tune.config_toml(on_time, "x"))
    cfg = load(tmp_path / "tuned.toml")
    for m in cfg.methods:
        assert round(estimators.create(m.method, H, **m.params).delay / H) == 0, m
    # the check itself: a late setting is refused without a budget, scored with one
    theta = {"T_samples": 100, "theta": 0.5}  # 25 samples late
    refused = tune.Objective(y, H, v, "velocity", sel, "algebraic")
    assert refused(theta) == math.inf and refused.invalid == 1
    assert math.isfinite(tune.Objective(y, H, v, "velocity", sel, "algebraic", max_lag=50)(theta))
    late = tune.tune_all(y, H, v, "velocity", sel, ["algebraic", "kalman_smoother"], 0.05)
    assert max(_late(r) for r in late) > 0
    assert all(0 <= _late(r) <= 50 and r.delay_s == _late(r) * H for r in late)


# --- the command ------------------------------------------------------------------------


def test_tune_command_with_a_delay_budget_and_bounds(tmp_path, capsys):
    from service.cli import main

    out = tmp_path / "tuned.toml"
    argv = ["tune", "--duration", "4", "--steady-start", "1", "--methods", "backward"]
    argv += ["algebraic", "kalman_smoother", "wiener_fir", "--max-delay", "0.02"]
    code = main([*argv, "--bounds", "backward.H_samples=1:3", "--out", str(out)])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "estimates up to 0.02 s late" in printed.out
    assert "at the upper bound of H_samples (3): widen the box with --bounds" in printed.out
    assert "ms late" in printed.out and "runs in" in printed.out
    cfg = load(out)
    by_name = {m.name: m.params for m in cfg.methods}
    assert by_name["backward"]["H_samples"] == 3
    assert 0 <= by_name["kalman_smoother"]["lag_samples"] <= 20
    assert -1.0 <= by_name["algebraic"]["theta"] <= 1.0
    fir = by_name["wiener_fir"]  # fitted taps: a TOML array the estimator takes back
    assert fir["lag_samples"] == 20 and len(fir["weights"]) > 20
    assert "cross-validated over 5 blocks of time" in printed.out
    estimators.create("wiener_fir", 1e-3, **fir)


def test_tune_command_refuses_bad_bounds(tmp_path, capsys):
    from service.cli import main

    for spec, msg in (
        ("backward.H_samples=5", "expected [METHOD.]PARAM=LOW:HIGH"),
        ("nobody.H_samples=1:5", "nobody is not a tuned method"),
        ("zeta=1:5", "no tuned method has zeta"),
    ):
        argv = ["tune", "--duration", "4", "--steady-start", "1", "--methods", "backward"]
        code = main([*argv, "--bounds", spec, "--out", str(tmp_path / "t.toml")])
        err = capsys.readouterr().err
        assert code == 2 and "derivscope: error: " in err and msg in err, (spec, err)
        assert not (tmp_path / "t.toml").exists()


def test_bench_tune_prints_a_row_and_the_summary():
    pytest.importorskip("pynumdiff")
    # (run in the test's process: its JSON lines are checked, not a Python start)
    proc = derivscope_main(
        *("bench", "tune", "--json", "--problems", "sine", "--noise-levels", "0.01"),
        "--no-pynumdiff",
    )
    assert proc.returncode == 0, proc.stderr
    row, summary = (json.loads(line) for line in proc.stdout.splitlines())
    assert row["problem"] == "sine" and row["noise"] == 0.01
    assert set(row["methods"]) == set(estimators.causal_methods())
    assert row["delayed_mse"] < row["best_causal_mse"]
    assert row["delayed_mse"] == min(row["delayed_methods"].values())
    assert set(row["delayed_methods"]) == {
        "algebraic",
        "kalman_smoother",
        "matern_smoother",
        "wiener_fir",
    }
    assert 0 < row["wiener_fir_next_run_mse"] < 2 * row["delayed_methods"]["wiener_fir"]
    lp = row["local_polynomial_at_max_delay"]
    assert lp["mse"] < row["best_causal_mse"] and lp["degree"] in range(1, 9)
    assert 0 < row["truth_free_ratio"] <= 1.5
    assert summary["truth_free_ratio_worst"] == row["truth_free_ratio"]
    # the same figures as `--markdown` prints them: the problems', the methods' tables
    md = io.StringIO()
    bench_tune.report([row, summary], Format.MARKDOWN, with_pynumdiff=False, out=md)
    problems, methods, figures = tables(md.getvalue())
    (p,) = problems
    assert (p["problem"], p["noise"]) == ("sine", "0.01")
    assert float(p["best causal (derivscope)"]) == pytest.approx(row["best_causal_mse"], rel=2e-3)
    assert p["truth-free pick: true MSE / best"].endswith(f"({row['truth_free_pick']})")
    assert [m["method"] for m in methods] == list(row["methods"])
    for m in methods:
        f = row["methods"][m["method"]]
        assert m["sine 0.01"] == f"{f['mse_truth']:.3g} (x{f['ratio']:.3f})"
    assert {r["figure"]: r["value"] for r in figures}["truth_free_target_met"] == "true"


@pytest.mark.parametrize(("past", "future", "degree"), [(30, 10, 2), (100, 50, 5), (7, 7, 3)])
def test_the_delay_budget_bound_is_the_least_squares_slope(past, future, degree):
    """The bench's local-polynomial bound: the slope at j = 0 of the least-squares
    polynomial through y[k - past .. k + future] (scipy's Savgol coefficients at that
    position), exact on polynomials of its degree."""
    from scipy.signal import savgol_coeffs

    from service.bench.tune import local_polynomial_weights

    dt = 1e-3
    w = local_polynomial_weights(past, future, degree, dt)
    ref = savgol_coeffs(past + future + 1, degree, deriv=1, delta=dt, pos=past, use="dot")
    # (scipy's unscaled fit is the less exact one: its weights sum to 2e-5 1/s, not 0)
    np.testing.assert_allclose(w, ref, rtol=0, atol=1e-5 * np.abs(ref).max())
    t = np.arange(-past, future + 1) * dt
    for k in range(degree + 1):  # exact on every monomial t^k of its degree: k 0^(k-1)
        scale = np.abs(w) @ np.abs(t) ** k  # the sum's own size
        assert w @ t**k == pytest.approx(1.0 if k == 1 else 0.0, abs=1e-12 * scale)


@pytest.mark.parametrize(
    ("method", "extra", "after"),
    [
        ("kalman", {"form": "alpha_beta_gamma"}, 0),
        ("kalman_smoother", {"lag_samples": 25}, 25),  # (after its warm-up)
        ("kalman", {"form": "kalman"}, 1000),  # once P0 = diag(r, 1, 100) is forgotten
    ],
)
def test_a_ratio_only_method_depends_on_the_ratio_alone(method, extra, after):
    """What lets the tuner fix ``r``: scaling ``q`` and ``r`` together (x1e4) leaves the
    estimate unchanged (exactly up to rounding for the steady-state gains)."""
    assert estimators.method_class(method).ratio_only == ("q", "r")
    _, y, _ = _sine(n=3000, sigma=1e-3)
    a = estimators.differentiate(y, H, method, q=1e3, r=1e-6, **extra)
    b = estimators.differentiate(y, H, method, q=1e7, r=1e-2, **extra)
    for q in estimators.QUANTITIES:
        x, z = getattr(a, q)[after:], getattr(b, q)[after:]
        np.testing.assert_allclose(z, x, rtol=0, atol=1e-8 * np.abs(x).max())


def test_the_tuner_fixes_r_at_the_datas_noise_and_searches_q_over_the_whole_ratio():
    t, y, v = _sine(sigma=0.01)
    noise_var = reference_window.noise_std(y) ** 2
    (res,) = tune.tune_all(y, H, v, "velocity", t >= 1.0, ["kalman"])
    assert res.params["r"] == noise_var and res.found
    assert not any("r " in note or "of r" in note for note in res.edges), res.edges
    box = {b.name: b for b in tune.search_bounds("kalman", H, len(y), 1000, noise_var=noise_var)}
    assert set(box) == {"q", "form"}
    q_box = box["q"]
    assert (q_box.name, q_box.low, q_box.high) == ("q", 1e-6, 1e6)  # the 12 decades of q / r
    # the tuned q is the best of a fine sweep of q at that r (the 1-D search finds it)
    sweep = [
        tune.Objective(y, H, v, "velocity", t >= 1.0, "kalman")({**res.params, "q": q})
        for q in res.params["q"] * np.logspace(-1, 1, 9)
    ]
    assert res.mse <= min(sweep) * (1 + 1e-9)
    # asked for by --bounds, r is searched again (within the user's interval)
    (both,) = tune.tune_all(
        y, H, v, "velocity", t >= 1.0, ["kalman"], bounds=["kalman.r=1e-6:1e-2"]
    )
    assert 1e-6 <= both.params["r"] <= 1e-2 and both.params["r"] != noise_var
