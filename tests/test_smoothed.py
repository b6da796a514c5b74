"""The smoothed reference: a zero-phase fit of the position, a delay later."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import estimators
from plant.sources import SimulatedRig
from service.core import smoothed
from service.core.config import ServiceConfig
from service.core.metrics import mse_std
from service.core.pipeline import RigPipeline

from .procs import loaded_by


def test_the_fit_is_exact_on_a_cubic_and_streams_as_it_computes_offline():
    h, window = 1e-3, 0.051
    t = np.arange(3000) * h
    y = 0.2 + 0.3 * t - 0.5 * t**2 + 0.7 * t**3
    v_true, a_true = 0.3 - t + 2.1 * t**2, -1.0 + 4.2 * t
    v, a, d = smoothed.offline(y, h, window)
    assert d == 25 and np.isnan(v[:d]).all() and np.isnan(v[-d:]).all()
    assert np.isfinite(v[d:-d]).all()  # a fit needs D samples on each side
    ok = np.isfinite(v)
    np.testing.assert_allclose(v[ok], v_true[ok], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a[ok], a_true[ok], rtol=0, atol=1e-6)
    ref = smoothed.SmoothedReference(h, window)
    parts = [ref.update(y[i:j]) for i, j in ((0, 1), (1, 8), (8, 1000), (1000, 3000))]
    v_live = np.concatenate([p[0] for p in parts])  # sample k's fit comes out at k + d
    a_live = np.concatenate([p[1] for p in parts])
    assert np.isnan(v_live[: 2 * d]).all()  # sample k's fit is out at k + D, from k = D on
    np.testing.assert_allclose(v_live[2 * d :], v[d:-d], rtol=0, atol=1e-12)
    np.testing.assert_allclose(a_live[2 * d :], a[d:-d], rtol=0, atol=1e-9)


def test_the_live_scores_against_it_equal_the_offline_ones():
    """Rolling and steady MSE/STD against the smoothed reference, streamed in messages
    of 10, equal brute force over the same pairs (estimate of sample k, fit at k)."""
    cfg = ServiceConfig(steady_start=1.0, metrics_window=1.0)
    src = SimulatedRig(duration=4.0, seed=5)
    batches = [b for (b,) in src.batches(10)]
    pipe = RigPipeline("rig0", cfg)
    for b in batches:
        pipe.accept(dataclasses.replace(b, analytic=None, truth=None))  # a real bench
    y = np.concatenate([b.y for b in batches])
    t = np.concatenate([b.t for b in batches])
    v_s, a_s, d = smoothed.offline(y, 1e-3, cfg.smoothed_window)
    got = pipe.metrics()
    assert pipe.smoothed_delay() == pytest.approx(d * 1e-3)
    for m in cfg.methods:
        est = estimators.differentiate(y, 1e-3, m.method, **m.params)
        for q, fit in (("velocity", v_s), ("acceleration", a_s)):
            e = getattr(est, q) - fit
            steady = got[m.name][q]["smoothed"]["steady"]
            mse, std = mse_std(e[t >= 1.0])
            assert steady["mse"] == pytest.approx(mse, rel=1e-9)
            assert steady["std"] == pytest.approx(std, rel=1e-9)
            assert steady["n"] == np.isfinite(e[t >= 1.0]).sum()
            rolling = got[m.name][q]["smoothed"]["rolling"]
            last = e[np.isfinite(fit)][-1000:]  # the window: the last 1000 scored samples
            assert rolling["mse"] == pytest.approx(mse_std(last)[0], rel=1e-9)
    assert np.isnan(got["backward"]["velocity"]["analytic"]["steady"]["mse"])  # (it has none)
    assert np.isnan(got["backward"]["velocity"]["truth"]["steady"]["mse"])


def test_on_the_simulated_rig_the_smoothed_reference_ranks_the_methods_as_the_truth():
    """At the study's 0.5 Hz point, the methods' velocity MSE against the smoothed
    reference orders them as against the truth (the README table covers the grid)."""
    cfg = ServiceConfig(steady_start=5.0)
    src = SimulatedRig(duration=15.0, seed=0)
    (b,) = src.read(src.total)
    v_s, _, _ = smoothed.offline(b.y, 1e-3, cfg.smoothed_window)
    sel = b.t >= 5.0
    vs_truth, vs_fit = [], []
    for m in cfg.methods:
        v = estimators.differentiate(b.y, 1e-3, m.method, **m.params).velocity
        vs_truth.append(mse_std((v - b.truth.v)[sel])[0])
        vs_fit.append(mse_std((v - v_s)[sel])[0])
    assert np.argsort(vs_truth).tolist() == np.argsort(vs_fit).tolist()
    fit_err = mse_std((v_s - b.truth.v)[sel])[0]
    assert fit_err < 0.2 * min(vs_truth)  # the reference itself is far better than any method


def test_a_bench_with_only_its_position_is_scored_and_its_dashboard_shows_it(tmp_path):
    """A recording of t and y alone, replayed through the embedded service (real Zenoh
    sessions): every method has smoothed figures, and the dashboard's table says so."""
    import pandas as pd

    from plant.sources import ReplaySource
    from service.live import demo

    from . import rrd

    (b,) = SimulatedRig(duration=4.0, seed=1).read(4000)
    path = tmp_path / "bench.csv"
    pd.DataFrame({"t": b.t, "y": b.y}).to_csv(path, index=False)
    cfg = ServiceConfig(steady_start=1.0)
    res = demo.run(ReplaySource(path=path), cfg, rrd=tmp_path / "b.rrd", log=lambda m: None)
    assert res.complete
    for m in cfg.methods:
        steady = res.metrics["bench"][m.name]["velocity"]["smoothed"]["steady"]
        assert steady["n"] > 2500 and 0 < steady["mse"] < 1e-2
        assert res.metrics["bench"][m.name]["velocity"]["truth"]["steady"]["n"] == 0
    tables = rrd.texts(tmp_path / "b.rrd", "TextDocument:text")["/rig/bench/summary"]
    assert tables and "Rolling error vs smoothed" in tables[-1]


def _exact_taps(w: int, order: int, deriv: int) -> list:
    """The Savitzky-Golay taps (``delta = 1``) in exact rational arithmetic: the normal
    equations ``G g = e_deriv`` on the integer offsets, ``c_i = deriv! sum_k g_k x_i^k``."""
    import math
    from fractions import Fraction

    half = (w - 1) // 2
    xs = [Fraction(i - half) for i in range(w)]
    m = order + 1
    rows = [
        [sum(x ** (a + b) for x in xs) for b in range(m)] + [Fraction(a == deriv)] for a in range(m)
    ]
    for c in range(m):  # Gauss-Jordan (G is symmetric positive definite: no pivoting)
        rows[c] = [v / rows[c][c] for v in rows[c]]
        for r in range(m):
            if r != c:
                rows[r] = [v - rows[r][c] * p for v, p in zip(rows[r], rows[c], strict=True)]
    g = [rows[k][m] for k in range(m)]
    return [math.factorial(deriv) * sum(g[k] * x**k for k in range(m)) for x in xs]


@pytest.mark.parametrize(("w", "order", "deriv"), [(5, 3, 1), (21, 3, 2), (101, 3, 1), (401, 4, 2)])
def test_the_fits_taps_are_the_exact_least_squares_ones(w, order, deriv):
    """Within 1e-13 of the taps in exact arithmetic, at windows where scipy's own
    ``savgol_coeffs`` (a raw Vandermonde system) is off by up to 1e-8, and equal to it
    where that is well conditioned."""
    from scipy.signal import savgol_coeffs

    h = 1e-3
    want = np.array([float(c) for c in _exact_taps(w, order, deriv)]) / h**deriv
    got = smoothed.savgol_taps(w, order, deriv, h)
    scale = np.max(np.abs(want))
    assert np.max(np.abs(got - want)) <= 1e-13 * scale
    if w <= 21:
        ref = savgol_coeffs(w, order, deriv=deriv, delta=h, use="dot")
        assert np.max(np.abs(got - ref)) <= 1e-13 * scale


def test_a_service_starts_without_scipy_signal_or_pandas():
    """A service's import chain leaves out scipy.signal (most of a second at every start)
    and pandas: the smoothed reference computes its own taps."""
    imports = ("service.commands.serve", "service.live.service")
    assert loaded_by(imports, ("scipy.signal", "pandas")) == set()
