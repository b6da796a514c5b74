"""`derivscope bench jitter`: what a free-running DAQ costs each method, and what
ignoring its clock would cost.

On the default simulated rig (1 kHz nominal, the study's settings and 20 s run, MSE of
the velocity against the truth over the steady state ``[5, 20] s``), per jitter level
``F`` (each step ``h (1 + F u)``, ``u`` uniform in [-1, 1]; ``drop`` of the samples lost
at the non-zero levels):

* ``mse_uniform``: the method on the same rig sampled on a perfect clock;
* ``mse_jittered``: on the free-running DAQ's samples, the method stepping on their times;
* ``mse_naive``: the same samples treated as if they were on the nominal grid (the
  method never told the times: what a tool that assumes a fixed period computes).

``ratio = mse_jittered / mse_uniform`` and ``naive_ratio = mse_naive / mse_uniform``.
Target: ``ratio <= 1.3`` at ``F = 0.5`` for the :data:`TARGET_METHODS`.
"""

from __future__ import annotations

import numpy as np

import estimators

from .report import Column, Format, render
from .settings import JitterBench

TARGET_METHODS = ("backward", "three_point", "algebraic", "sliding_mode", "kalman")
TARGET_RATIO = 1.3
TARGET_JITTER = 0.5
H = 1e-3  # s, nominal
DURATION = 20.0  # s
STEADY_START = 5.0  # s

COLUMNS = [
    Column("method", "method"),
    Column("jitter", "jitter", "g"),
    Column("dropped", "dropped", ".2%"),
    Column("MSE uniform", "mse_uniform", ".3e"),
    Column("MSE own times", "mse_jittered", ".3e"),
    Column("ratio", "ratio", ".3f"),
    Column("MSE naive grid", "mse_naive", ".3e"),
    Column("naive ratio", "naive_ratio", ".3g"),
]


def stream(jitter: float, drop: float, seed: int, duration: float = DURATION):
    """``(t, y, v_true, dropped)`` of one simulated rig's whole run through a DAQ with
    ``jitter`` and ``drop`` (the default rig, sensor and controller); ``dropped`` the
    fraction of samples lost."""
    from plant.params import DaqParams
    from plant.sources import SimulatedRig

    daq = DaqParams(jitter=jitter, drop=drop)
    rig = SimulatedRig(h=H, duration=duration, seed=seed, daq=daq)
    parts = [b for batches in rig.batches(1000) for b in batches]
    t = np.concatenate([b.t for b in parts])
    y = np.concatenate([b.y for b in parts])
    v = np.concatenate([b.truth.v for b in parts])
    sent = parts[-1].seq + len(parts[-1]) - parts[0].seq
    return t, y, v, 1.0 - len(t) / sent


def _steady_mse(t: np.ndarray, est: np.ndarray, truth: np.ndarray) -> float:
    keep = (t >= STEADY_START) & np.isfinite(est)
    e = est[keep] - truth[keep]
    return float(np.mean(e * e)) if len(e) else float("nan")


def run(
    methods: list[str] | None = None,
    jitters: tuple[float, ...] = JitterBench.jitters,
    drop: float = JitterBench.drop,
    seed: int = 0,
) -> list[dict]:
    """One row per method and jitter level (the study's parameters for each method)."""
    names = estimators.expand(methods or ["all"])
    t0, y0, v0, _ = stream(0.0, 0.0, seed)
    uniform = {
        m: _steady_mse(t0, estimators.create(m, H).update(y0, t0).velocity, v0) for m in names
    }
    rows = []
    for jitter in jitters:
        lost = drop if jitter else 0.0
        t, y, v, dropped = stream(jitter, lost, seed)
        for m in names:
            own = estimators.create(m, H).update(y, t).velocity
            naive = estimators.create(m, H).update(y).velocity
            mu, mj, mn = uniform[m], _steady_mse(t, own, v), _steady_mse(t, naive, v)
            rows.append(
                {
                    "method": m,
                    "jitter": jitter,
                    "drop": lost,
                    "dropped": dropped,
                    "mse_uniform": mu,
                    "mse_jittered": mj,
                    "ratio": mj / mu,
                    "mse_naive": mn,
                    "naive_ratio": mn / mu,
                }
            )
    return rows


def target(rows: list[dict]) -> dict:
    """Whether ``ratio <= 1.3`` at jitter 0.5 for every target method."""
    at = {r["method"]: r["ratio"] for r in rows if r["jitter"] == TARGET_JITTER}
    ratios = {m: at.get(m) for m in TARGET_METHODS}
    met = all(r is not None and r <= TARGET_RATIO for r in ratios.values())
    return {"target": f"ratio <= {TARGET_RATIO:g} at jitter {TARGET_JITTER:g}", "met": met} | {
        "ratios": ratios
    }


def report(rows: list[dict], fmt: Format) -> str:
    return render(rows, COLUMNS, fmt)
