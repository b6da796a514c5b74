"""`derivscope demo`: the embedded run, its recording read back, its table recomputed."""

from __future__ import annotations

import numpy as np
import pytest

import estimators
from plant.sources import SimulatedRig
from service.core.config import ServiceConfig
from service.live import demo

from . import rrd
from .procs import derivscope_main


def test_demo_records_exactly_what_offline_computation_gives(tmp_path):
    out = tmp_path / "d.rrd"
    cfg = ServiceConfig(steady_start=2.0)
    res = demo.run(SimulatedRig(duration=4.0, seed=11), cfg, rrd=out, log=lambda m: None)
    assert res.complete and res.status["samples_in"] == 4000
    assert sum(res.status["rejected"].values()) == 0
    offline = [b for bs in SimulatedRig(duration=4.0, seed=11).batches(10) for b in bs]
    y = np.concatenate([b.y for b in offline])
    tv = np.concatenate([b.truth.v for b in offline])
    rv = np.concatenate([b.analytic.v for b in offline])
    t = np.arange(4000) * 1e-3
    data = rrd.scalars(out)
    tm, ym = data["/rig/rig0/position/measured"]
    np.testing.assert_array_equal(ym, y)
    np.testing.assert_allclose(tm, t, atol=1e-9)
    for m in estimators.study_methods():
        est = estimators.differentiate(y, 1e-3, m)
        tt, vv = data[f"/rig/rig0/velocity/{m}"]
        ok = np.isfinite(est.velocity)  # NaN warm-up samples are not logged
        np.testing.assert_allclose(
            vv, est.velocity[ok], rtol=0, atol=1e-12 * np.nanmax(np.abs(est.velocity))
        )
        np.testing.assert_allclose(tt, t[ok], atol=1e-9)
        te, ee = data[f"/rig/rig0/error/velocity/{m}"]
        np.testing.assert_allclose(ee, (est.velocity - tv)[ok], atol=1e-12)
        # the table's steady-state figures: the study's MSE and STD over [2, 4] s
        for ref, arr in (("truth", tv), ("analytic", rv)):
            e = (est.velocity - arr)[t >= 2.0]
            st = res.metrics["rig0"][m]["velocity"][ref]["steady"]
            assert st["mse"] == pytest.approx(np.mean(e**2), rel=1e-9)
            assert st["std"] == pytest.approx(np.std(e), rel=1e-9)
    assert "/rig/rig0/metrics/std/acceleration/algebraic" in data
    summary = rrd.texts(out, "TextDocument:text")["/rig/rig0/summary"]
    assert "| backward |" in summary[-1] and "**" in summary[-1]
    assert rrd.verify(out).returncode == 0


def test_demo_command_prints_the_table(tmp_path):
    out = tmp_path / "demo.rrd"
    # (run in the test's process: its table and file are checked, not a Python start)
    proc = derivscope_main("demo", "--duration", "6", "--rrd", str(out))
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    assert "velocity error over [5, 6] s" in text and "acceleration error over [5, 6] s" in text
    for m in estimators.study_methods():
        assert text.count(f"\n{m} ") == 2
    assert f"derivscope view {out}" in text and out.stat().st_size > 10_000
