"""`derivscope bench tune`: the tuner on PyNumDiff's own test problems, against
PyNumDiff's own optimiser.

Problems: ``pynumdiff.utils.simulate``'s ``sine``, ``triangle`` and ``pop_dyn`` at
``dt = 1 ms`` for 4 s (simulated at 0.1 ms, seed 1) with white noise of std 0.01 and
0.1; every figure is the velocity MSE against the problem's true derivative over
``[1, 4]`` s. Per problem:

- every causal method tuned against the truth (``mse_truth``) and truth-free, against
  the smoothed reference with its window chosen from the data (``mse_truth_free``: the
  true MSE of that pick), and their ratio;
- ``truth_free_ratio``: the method and setting that score best truth-free, its true MSE
  over the best truth-tuned MSE of any method (the target: <= 1.5);
- ``delayed_mse``: the best with ``--max-delay 0.05`` (the delayed Jacobi family, the
  fixed-lag Kalman smoother, the Matérn smoother bank and the fitted Wiener FIR, scored
  against the truth 0..50 ms
  back; the FIR's MSE cross-validated over blocks of time, each method's in
  ``delayed_methods``), and ``wiener_fir_next_run_mse``: the FIR's taps on the same
  motion with fresh noise (seed 2), data they were not fitted to;
- PyNumDiff's optimiser (``pynumdiff.optimize``, truth given, its own defaults and search
  spaces, ``padding`` 1 s at each end) on a forward Kalman filter of its constant-
  derivative models (causal) and on its RTS smoother and Savitzky-Golay method
  (non-causal); each best setting scored over ``[1, 4]`` s like ours (the target:
  ``delayed_mse`` within 3x of the non-causal best on the smooth problems), and its tuned
  RTS smoother held to the same 50 ms of future data (``pynumdiff_rts_at_max_delay_mse``:
  what a model-based smoother can do with that delay), and the best least-squares
  polynomial fit through the past and the same 50 ms of the future
  (``local_polynomial_at_max_delay_mse``: what any window method can do with it).

``pynumdiff`` is a test-only dependency (the ``test`` extra).
"""

from __future__ import annotations

import json
import math
import statistics
import sys
import time
import warnings

import numpy as np

import estimators

from ..core import smoothed
from ..lab import reference_window, tune
from . import settings
from .report import FIGURES, Column, Format, Table, as_figures, cell, render

DT, DURATION, START = 1e-3, 4.0, 1.0
PROBLEMS = [(p, s) for p in settings.PROBLEMS for s in settings.NOISE_LEVELS]
SMOOTH = ("sine", "pop_dyn")
MAX_DELAY = 0.05  # s
DELAYED = ("algebraic", "kalman_smoother", "matern_smoother", "wiener_fir")
SEED, NEXT_RUN_SEED = 1, 2  # the problem's noise; a second run of the same motion


def problem(name: str, noise: float, seed: int = SEED) -> tuple[np.ndarray, np.ndarray]:
    """``(y, v)``: PyNumDiff's noisy signal and true derivative."""
    from pynumdiff.utils import simulate

    y, _, v = getattr(simulate, name)(
        duration=DURATION, noise_parameters=(0, noise), dt=DT, simdt=DT / 10, random_seed=seed
    )
    return np.asarray(y, float), np.asarray(v, float)


def _tune_all(y, target, sel, methods, max_delay=0.0) -> list[tune.TuneResult]:
    return tune.tune_all(y, DT, target, "velocity", sel, list(methods), max_delay)


def derivscope_figures(y: np.ndarray, v: np.ndarray, next_run: np.ndarray | None = None) -> dict:
    """Every tuning of the module's docstring on ``y`` (m) against ``v`` (m/s);
    ``next_run``: the same motion with fresh noise, to score the fitted FIR's taps on
    data they were not fitted to."""
    t = np.arange(len(y)) * DT
    sel = t >= START
    methods = estimators.causal_methods()
    t0 = time.perf_counter()
    by_truth = _tune_all(y, v, sel, methods)
    wall_truth = time.perf_counter() - t0
    t0 = time.perf_counter()
    window, _ = reference_window.choose_window(y, DT)
    v_s, _, _ = smoothed.offline(y, DT, window)
    free = _tune_all(y, v_s, sel & np.isfinite(v_s), methods)
    wall_free = time.perf_counter() - t0
    rows = {}
    for rt, rf in zip(by_truth, free, strict=True):
        true_of_pick = math.inf
        if rf.found:
            true_of_pick = tune.Objective(y, DT, v, "velocity", sel, rf.method)(rf.params)
        rows[rt.method] = {
            "mse_truth": rt.mse,
            "mse_truth_free": true_of_pick,
            "ratio": true_of_pick / rt.mse if rt.found else math.nan,
            "dead": rt.dead + rf.dead,
            "edges": rt.edges,
        }
    best = min(rows.values(), key=lambda r: r["mse_truth"])["mse_truth"]
    pick = min(free, key=lambda r: r.mse)
    t0 = time.perf_counter()
    delayed = _tune_all(y, v, sel, DELAYED, MAX_DELAY)
    wall_delayed = time.perf_counter() - t0
    d_best = min(delayed, key=lambda r: r.mse)
    fitted = next(r for r in delayed if r.method == "wiener_fir")
    next_run_mse = math.nan
    if next_run is not None and fitted.found:
        next_run_mse = tune.Objective(
            next_run, DT, v, "velocity", sel, fitted.method, max_lag=round(MAX_DELAY / DT)
        )(fitted.params)
    return {
        "methods": rows,
        "smoothed_window_s": window,
        "best_causal_mse": best,
        "truth_free_pick": pick.method,
        "truth_free_ratio": rows[pick.method]["mse_truth_free"] / best,
        "delayed_mse": d_best.mse,
        "delayed_pick": f"{d_best.method} {tune.param_text(d_best.settings)}",
        "delayed_delay_s": d_best.delay_s,
        "delayed_methods": {r.method: r.mse for r in delayed},
        "wiener_fir_next_run_mse": next_run_mse,
        "wall_s_truth": wall_truth,
        "wall_s_truth_free": wall_free,
        "wall_s_delayed": wall_delayed,
        "evaluations": sum(r.evaluations for r in by_truth + free + delayed),
    }


def forward_kalman(x, dt, order, log_qr_ratio):
    """PyNumDiff's constant-derivative model (as in its ``rtsdiff``) run as a forward
    filter only: the causal estimate it offers, ``(x_hat, dxdt_hat)``."""
    from pynumdiff import kalman_filter
    from scipy.linalg import expm

    q = 10 ** int(log_qr_ratio / 2)
    r = q / 10**log_qr_ratio
    A_c = np.diag(np.ones(order), 1)
    Q_c = np.zeros(A_c.shape)
    Q_c[-1, -1] = q
    M = np.block([[A_c, Q_c], [np.zeros(A_c.shape), -A_c.T]])
    eM = expm(M * dt)
    A_d = eM[: order + 1, : order + 1]
    Q_d = eM[: order + 1, order + 1 :] @ A_d.T
    C = np.zeros((1, order + 1))
    C[0, 0] = 1
    x0 = np.zeros(order + 1)
    x0[0] = x[0]
    _, post, _, _ = kalman_filter(x, x0, 100 * np.eye(order + 1), A_d, Q_d, C, np.array([[r]]))
    return post[:, 0], post[:, 1]


def pynumdiff_figures(y: np.ndarray, v: np.ndarray) -> dict:
    import pynumdiff
    from pynumdiff import optimize as pnd_opt

    space, bounds = pnd_opt.method_params_and_bounds[pynumdiff.rtsdiff]
    causal_space = {k: s for k, s in space.items() if k != "forwardbackward"}
    pnd_opt.method_params_and_bounds[forward_kalman] = (causal_space, bounds)
    t = np.arange(len(y)) * DT
    sel = t >= START
    pad = int(round(START / DT))
    out = {}
    t0 = time.perf_counter()
    for label, func in (
        ("forward_kalman", forward_kalman),
        ("rtsdiff", pynumdiff.rtsdiff),
        ("savgoldiff", pynumdiff.savgoldiff),
    ):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            params, _ = pnd_opt.optimize(func, y, DT, dxdt_truth=v, padding=pad)
            _, d = func(y, DT, **params)
        out[label] = {"mse": float(np.mean((d[sel] - v[sel]) ** 2)), "params": params}
    out["rtsdiff_at_max_delay"] = {"mse": fixed_lag_rts(y, v, out["rtsdiff"]["params"])}
    out["wall_s"] = time.perf_counter() - t0
    return out


def fixed_lag_rts(y: np.ndarray, v: np.ndarray, params: dict, points: int = 60) -> float:
    """PyNumDiff's RTS smoother held to the delay budget: the estimate of sample ``k``
    from the data up to ``k + MAX_DELAY / dt`` only (``rtsdiff`` on the truncated record,
    forward-backward off: it needs the record's end), at ``points`` samples spread over
    the scored interval; its model order as tuned, its ``log_qr_ratio`` the best of the
    tuned value +-6 in steps of 2 (a shorter lag wants another ratio). What a model-based
    smoother can do with that much of the future."""
    import pynumdiff

    lag = int(round(MAX_DELAY / DT))
    ks = np.linspace(int(round(START / DT)), len(y) - 1 - lag, points).astype(int)
    best = math.inf
    for step in range(-6, 7, 2):
        p = {"order": params["order"], "log_qr_ratio": params["log_qr_ratio"] + step}
        err = [pynumdiff.rtsdiff(y[: k + lag + 1], DT, **p)[1][k] - v[k] for k in ks]
        best = min(best, float(np.mean(np.square(err))))
    return best


LP_DEGREES = range(1, 9)
LP_PAST = (25, 50, 75, 100, 150, 200, 300, 400, 500, 700, 1000)  # samples


def local_polynomial_weights(past: int, future: int, degree: int, dt: float) -> np.ndarray:
    """FIR weights ``w[j]``, ``j = -past..future``, of the least-squares polynomial of
    ``degree`` through the samples ``y[k + j]``, differentiated at ``j = 0``:
    ``v_hat(k) = sum_j w[j] y[k + j]`` (1/s). Offsets are scaled to about [-1, 1]
    before the fit (the Vandermonde matrix stays well conditioned to degree 8)."""
    j = np.arange(-past, future + 1, dtype=float)
    scale = (past + future) / 2
    basis = np.vander(j / scale, degree + 1, increasing=True)
    return np.linalg.pinv(basis)[1] / (scale * dt)


def local_polynomial_at_max_delay(y: np.ndarray, v: np.ndarray) -> dict:
    """The best one-sided-ish local polynomial fit held to the delay budget: the slope at
    sample ``k`` of the least-squares polynomial through ``y[k - past .. k + lag]``
    (``lag = MAX_DELAY / dt``), the best over ``LP_DEGREES`` x ``LP_PAST`` with the truth
    given, scored at every sample of ``[START, end - lag]``. The optimal unbiased linear
    estimator for a locally polynomial signal with that much of the future: a bound on
    what any window method (Savitzky-Golay, the Jacobi family) can reach with the budget."""
    lag = int(round(MAX_DELAY / DT))
    ks = np.arange(int(round(START / DT)), len(y) - lag)
    best = {"mse": math.inf}
    for degree in LP_DEGREES:
        for past in LP_PAST:
            w = local_polynomial_weights(past, lag, degree, DT)
            # c[i] = sum_m w[m] y[i + m], the estimate of sample k = i + past
            c = np.convolve(y, w[::-1], mode="valid")
            ok = ks[ks >= past]
            mse = float(np.mean((c[ok - past] - v[ok]) ** 2)) if ok.size == ks.size else math.inf
            if mse < best["mse"]:
                best = {"mse": mse, "degree": degree, "past_s": past * DT}
    return best


def run(problems=PROBLEMS, with_pynumdiff: bool = True):
    """Yield one row per problem, then the summary."""
    rows = []
    for name, noise in problems:
        y, v = problem(name, noise)
        next_run, _ = problem(name, noise, NEXT_RUN_SEED)
        row = {"problem": name, "noise": noise, **derivscope_figures(y, v, next_run)}
        lp = local_polynomial_at_max_delay(y, v)
        row["local_polynomial_at_max_delay_mse"] = lp["mse"]
        row["local_polynomial_at_max_delay"] = lp
        if with_pynumdiff:
            p = pynumdiff_figures(y, v)
            row["pynumdiff_causal_mse"] = p["forward_kalman"]["mse"]
            row["pynumdiff_noncausal_mse"] = min(p["rtsdiff"]["mse"], p["savgoldiff"]["mse"])
            row["pynumdiff"] = {
                k: p[k] for k in ("forward_kalman", "rtsdiff", "savgoldiff", "rtsdiff_at_max_delay")
            }
            row["pynumdiff_rts_at_max_delay_mse"] = p["rtsdiff_at_max_delay"]["mse"]
            row["pynumdiff_wall_s"] = p["wall_s"]
            row["delayed_vs_noncausal"] = row["delayed_mse"] / row["pynumdiff_noncausal_mse"]
            row["local_polynomial_vs_noncausal"] = lp["mse"] / row["pynumdiff_noncausal_mse"]
            row["causal_vs_pynumdiff_causal"] = row["best_causal_mse"] / row["pynumdiff_causal_mse"]
        rows.append(row)
        yield row
    ratios = [r["truth_free_ratio"] for r in rows]
    per_method = [
        m["ratio"] for r in rows for m in r["methods"].values() if math.isfinite(m["ratio"])
    ]
    summary = {
        "truth_free_ratio_median": statistics.median(ratios),
        "truth_free_ratio_worst": max(ratios),
        "per_method_ratio_median": statistics.median(per_method),
        "per_method_ratio_worst": max(per_method),
        "truth_free_target_met": max(ratios) <= 1.5,
    }
    if with_pynumdiff:
        smooth = [r["delayed_vs_noncausal"] for r in rows if r["problem"] in SMOOTH]
        summary["delayed_vs_noncausal_smooth_worst"] = max(smooth)
        summary["delayed_target_met"] = max(smooth) <= 3.0
        bound = [r["local_polynomial_vs_noncausal"] for r in rows if r["problem"] in SMOOTH]
        summary["local_polynomial_vs_noncausal_smooth_worst"] = max(bound)
    yield summary


def problem_columns(with_pynumdiff: bool) -> list[Column]:
    """The table of the problems' rows (one per problem), PyNumDiff's columns if run."""
    ms = f"{MAX_DELAY * 1e3:g} ms"
    ours = [
        Column("problem", "problem"),
        Column("noise", "noise", "g"),
        Column("smoothed window (s)", "smoothed_window_s", ".3f"),
        Column("best causal (derivscope)", "best_causal_mse", ".3g"),
        Column(
            "truth-free pick: true MSE / best",
            lambda r: f"{cell(r['truth_free_ratio'], '.3f')} ({r['truth_free_pick']})",
        ),
        Column(
            f"delayed <= {ms} (derivscope)",
            lambda r: f"{cell(r['delayed_mse'], '.3g')} ({r['delayed_pick'].split()[0]})",
        ),
        Column(f"best local polynomial, {ms}", "local_polynomial_at_max_delay_mse", ".3g"),
    ]
    if not with_pynumdiff:
        return ours
    return [
        *ours[:4],
        Column("PyNumDiff forward Kalman", "pynumdiff_causal_mse", ".3g"),
        *ours[4:],
        Column(f"PyNumDiff RTS held to {ms}", "pynumdiff_rts_at_max_delay_mse", ".3g"),
        Column(
            "PyNumDiff non-causal best",
            lambda r: f"{cell(r['pynumdiff_noncausal_mse'], '.3g')} ({_noncausal_pick(r)})",
        ),
        Column("delayed / non-causal", "delayed_vs_noncausal", ".2f"),
        Column(
            "wall s: derivscope / PyNumDiff",
            lambda r: f"{_derivscope_wall(r):.0f} / {cell(r['pynumdiff_wall_s'], '.0f')}",
        ),
    ]


def _noncausal_pick(row: dict) -> str:
    p = row["pynumdiff"]
    return min(("rtsdiff", "savgoldiff"), key=lambda k: _or_inf(p[k]["mse"]))


def _or_inf(x: float | None) -> float:
    """A figure for comparison: none (JSON's null) or NaN as infinity."""
    return math.inf if x is None or not math.isfinite(x) else x


def _derivscope_wall(row: dict) -> float:
    return row["wall_s_truth"] + row["wall_s_truth_free"] + row["wall_s_delayed"]


def method_table(rows: list[dict]) -> tuple[list[dict], list[Column]]:
    """Per method (rows) and problem (columns): the truth-tuned MSE and, in brackets,
    the truth-free pick's true MSE over it (``dead``: no setting explains the target)."""
    names = list(dict.fromkeys(m for r in rows for m in r["methods"]))
    out = []
    for m in names:
        line = {"method": m}
        for r in rows:
            f = r["methods"].get(m)
            live = f is not None and math.isfinite(_or_inf(f["mse_truth"]))
            text = f"{f['mse_truth']:.3g} (x{cell(f['ratio'], '.3f')})" if live else "dead"
            line[f"{r['problem']} {r['noise']:g}"] = text
        out.append(line)
    heads = [f"{r['problem']} {r['noise']:g}" for r in rows]
    return out, [Column("method", "method"), *(Column(h, h) for h in heads)]


def report(rows, fmt: Format, with_pynumdiff: bool, out=None) -> None:
    """Print the rows of :func:`run` as they come: JSON lines (non-finite figures as
    null), or the problems' table, then the methods' table and the summary."""
    out = out or sys.stdout
    problems = Table(problem_columns(with_pynumdiff), fmt, out)
    done = []
    for row in rows:
        if fmt == Format.JSON:
            print(json.dumps(_finite(row)), file=out, flush=True)
        elif "problem" in row:
            problems.add(row)
            done.append(row)
        else:
            table, columns = method_table(done)
            print("", render(table, columns, fmt), "", sep="\n", file=out)
            print(render(as_figures(row), FIGURES, fmt), file=out, flush=True)


def _finite(x):
    """``x`` for JSON: a method with no live setting (an infinite MSE) becomes null."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    return x


def main(bench: settings.TuneBench, fmt: Format) -> int:
    """The problems and noise levels ``bench`` names, each row printed as it comes."""
    chosen = [(p, s) for p, s in PROBLEMS if p in bench.problems and s in bench.noise_levels]
    report(run(chosen, with_pynumdiff=bench.pynumdiff), fmt, bench.pynumdiff)
    return 0
