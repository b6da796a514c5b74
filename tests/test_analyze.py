"""`derivscope analyze`: exact figures for linear methods, measured ones for the rest."""

from __future__ import annotations

import csv

import numpy as np
import pytest

import estimators
from service.core.config import MethodConfig
from service.lab import analyze

from .procs import derivscope_main

FREQS = np.geomspace(0.05, 100, 40)


def test_backward_difference_response_is_the_closed_form():
    h, H = 1e-3, 0.1
    r = analyze.response(MethodConfig("backward", "backward"), h, FREQS)
    w = 2 * np.pi * FREQS
    D = (1 - np.exp(-1j * w * H)) / H
    np.testing.assert_allclose(r["velocity"].G, D / (1j * w), rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(r["acceleration"].G, D**2 / (1j * w) ** 2, rtol=1e-9, atol=1e-10)
    assert r["velocity"].noise_gain == pytest.approx(np.sqrt(2) / H, rel=1e-12)
    assert r["acceleration"].noise_gain == pytest.approx(np.sqrt(6) / H**2, rel=1e-12)
    assert r["velocity"].group_delay(0.5) == pytest.approx(H / 2, rel=1e-4)
    assert r["acceleration"].group_delay(0.5) == pytest.approx(H, rel=1e-4)
    # the -3 dB point of |sinc(w H / 2)|: w H / 2 = 1.39156
    assert r["velocity"].cutoff() == pytest.approx(2 * 1.39156 / H / (2 * np.pi), rel=0.02)


def test_noise_gain_of_linear_methods_matches_a_noise_run():
    h = 1e-3
    y = np.random.default_rng(3).standard_normal(200_000)
    for name in ("three_point", "algebraic", "high_gain_observer"):
        r = analyze.response(MethodConfig(name, name), h, FREQS)
        out = estimators.differentiate(y, h, name)
        measured = np.nanstd(out.velocity[20_000:])
        assert measured == pytest.approx(r["velocity"].noise_gain, rel=0.02), name


def test_nonlinear_methods_are_measured_and_near_unity_in_band():
    r = analyze.response(MethodConfig("sliding_mode", "sliding_mode"), 1e-3, FREQS)
    v = r["velocity"]
    assert v.measured and v.noise_gain > 0
    band = (FREQS >= 0.1) & (FREQS <= 0.5)
    assert np.all(np.abs(20 * np.log10(np.abs(v.G[band]))) < 1.0)
    assert 0.5 < v.cutoff() < 3.0  # A w^3 = L: the differentiator's own limit near 1 Hz


def test_analyze_command_ranks_every_method(tmp_path):
    # (run in the test's process: its files and table are checked, not a Python start)
    proc = derivscope_main(
        "analyze", "--duration", "8", "--steady-start", "3", "--out", str(tmp_path)
    )
    assert proc.returncode == 0, proc.stderr
    with (tmp_path / "analysis.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {r["method"] for r in rows} == set(estimators.causal_methods())
    mse = [float(r["velocity_mse_truth"]) for r in rows]
    assert mse == sorted(mse)
    assert (tmp_path / "response.png").read_bytes()[:4] == b"\x89PNG"
    assert " 1 " in proc.stdout and "nonlinear" in proc.stdout
