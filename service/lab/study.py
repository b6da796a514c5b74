"""`derivscope study`: the study's protocol (method notes, section 5) on the simulated rig.

For every ``h`` and ``f_eq`` (and, as an axis of its own, every DAQ jitter ``F``): a
seeded run, every method at its settings (window parameters held in samples, as in the
study) stepping on the samples' own times, MSE and STD of the velocity and acceleration
errors over ``[start, duration]`` against the analytic reference and the truth (and the
smoothed reference, on the perfect clock). Runs go to a pool of processes (one per core).
"""

from __future__ import annotations

import csv
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import estimators
from plant.params import DaqParams
from plant.rig_file import RigDescription
from plant.sources import ReferenceSource, simulated_rig

from ..core import smoothed
from ..core.config import MethodConfig
from ..core.metrics import mse_std
from ..core.pipeline import QUANTITIES
from .parallel import run_each

METRIC_COLUMNS = ("h", "f_eq", "method", "quantity", "reference", "mse", "std")
SENSITIVITY_COLUMNS = (
    "method",
    "f_eq",
    "quantity",
    "reference",
    "mse_1ms",
    "mse_5ms",
    "mse_change_pct",
    "std_1ms",
    "std_5ms",
    "std_change_pct",
)
# a study with a jitter axis: each row says its jitter, and how much of the steady state
# the method estimated (a method that needs steps of h restarts at every other step)
JITTER_METRIC_COLUMNS = ("h", "jitter", *METRIC_COLUMNS[1:], "estimated")
JITTER_SENSITIVITY_COLUMNS = ("jitter", *SENSITIVITY_COLUMNS)
JITTER_COLUMNS = (
    "h",
    "f_eq",
    "method",
    "quantity",
    "reference",
    "jitter_base",
    "jitter",
    "mse_base",
    "mse",
    "mse_change_pct",
    "std_base",
    "std",
    "std_change_pct",
)
DEFAULT_F = tuple(round(0.1 * k, 1) for k in range(1, 11))
DEFAULT_H = (1e-3, 5e-3)


def check_steady(duration: float, start: float) -> None:
    """ValueError unless a run of ``duration`` s has a steady state to score after
    ``start`` s (scored over ``[start, duration]``: an empty interval has no MSE)."""
    if not duration > start:
        raise ValueError(
            f"the run's duration ({duration:g} s) must be longer than the steady start "
            f"({start:g} s): nothing would be scored over [{start:g}, {duration:g}] s"
        )


@dataclass(frozen=True)
class RunSpec:
    h: float
    f: float
    duration: float = 20.0
    start: float = 5.0
    seed: int = 0
    source: str = "rig"  # or "reference": the analytic reference through the sensor
    methods: tuple[MethodConfig, ...] = ()
    bench: RigDescription = field(default_factory=RigDescription)  # plant, loop, sensor, DAQ
    smoothed_window: float = smoothed.WINDOW  # s: the smoothed reference's fit

    @property
    def jitter(self) -> float:
        """The DAQ's jitter ``F`` (1): each sampling step ``h (1 + F u)``."""
        return self.bench.daq.jitter

    @property
    def label(self) -> str:
        """The run's name: ``h1ms_f0.5`` (``_jitter0.1`` off the perfect clock's steps)."""
        tail = f"_jitter{self.jitter:g}" if self.jitter else ""
        return f"h{self.h * 1e3:g}ms_f{self.f:g}{tail}"


@dataclass
class Traces:
    """One run's samples and every method's estimates (SI units)."""

    t: np.ndarray
    y: np.ndarray
    analytic: dict[str, np.ndarray]  # y, v, a of the reference trajectory
    truth: dict[str, np.ndarray]
    estimates: dict[str, estimators.Estimate] = field(default_factory=dict)


def simulate(spec: RunSpec) -> Traces:
    """The run's samples, from the simulated rig or the reference through the sensor,
    at the bench's DAQ's instants (its lost samples left out)."""
    kw = dict(h=spec.h, f=spec.f, duration=spec.duration, seed=spec.seed)
    if spec.source == "rig":
        src = simulated_rig(spec.bench, **kw)
    else:
        src = ReferenceSource(**kw, sensor=spec.bench.sensor, daq=spec.bench.daq)
    batches = src.read(src.total)  # the whole run: one message per run of consecutive seq

    def joined(group: str | None, name: str) -> np.ndarray:
        return np.concatenate([getattr(getattr(b, group) if group else b, name) for b in batches])

    def signals(group: str) -> dict[str, np.ndarray]:
        return {q: joined(group, q) for q in "yva"}

    return Traces(joined(None, "t"), joined(None, "y"), signals("analytic"), signals("truth"))


def estimate(tr: Traces, h: float, methods: tuple[MethodConfig, ...]) -> Traces:
    """Every method over the run, stepping on the samples' own times ``tr.t``."""
    for m in methods:
        tr.estimates[m.name] = estimators.create(m.method, h, **m.params).update(tr.y, tr.t)
    return tr


def metric_rows(spec: RunSpec, tr: Traces) -> list[dict]:
    """One row per method, quantity and reference: MSE and STD over ``[start, end]``
    (against the smoothed reference up to ``end - D``: its fit needs ``D`` samples after),
    and the share of those samples the method estimated; ValueError if the run ends
    before ``start``. The smoothed reference fits samples every ``h``: it is scored on a
    perfect clock only."""
    check_steady(spec.duration, spec.start)
    sel = tr.t >= spec.start - 1e-9 * spec.h
    targets = {"analytic": tr.analytic, "truth": tr.truth}
    if spec.bench.daq == DaqParams():
        v_s, a_s, _ = smoothed.offline(tr.y, spec.h, spec.smoothed_window)
        targets["smoothed"] = {"y": tr.y, "v": v_s, "a": a_s}
    rows = []
    for name, est in tr.estimates.items():
        for q in QUANTITIES:
            e_val = getattr(est, q)
            estimated = float(np.isfinite(e_val[sel]).mean())
            for ref, target in targets.items():
                mse, std = mse_std((e_val - target["v" if q == "velocity" else "a"])[sel])
                rows.append(
                    {
                        "h": spec.h,
                        "jitter": spec.jitter,
                        "f_eq": spec.f,
                        "method": name,
                        "quantity": q,
                        "reference": ref,
                        "mse": mse,
                        "std": std,
                        "estimated": estimated,
                    }
                )
    return rows


def run_one(spec: RunSpec, keep_traces: bool = False) -> tuple[RunSpec, list[dict], Traces | None]:
    tr = estimate(simulate(spec), spec.h, spec.methods)
    return spec, metric_rows(spec, tr), tr if keep_traces else None


def _run_kept(run: tuple[RunSpec, bool]):
    """``run_one(spec, keep)`` of one pair (a module-level function: it pickles)."""
    return run_one(*run)


def run_grid(
    specs: list[RunSpec],
    keep: Callable[[RunSpec], bool] = lambda s: False,
    workers: int | None = None,
    progress: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
) -> tuple[list[dict], list[tuple[RunSpec, Traces]]]:
    """Run every spec (in ``workers`` processes, default one per core), each checked
    for a steady state to score before the first runs."""
    for s in specs:
        check_steady(s.duration, s.start)
    rows: list[dict] = []
    traces: list[tuple[RunSpec, Traces]] = []
    t0 = time.perf_counter()
    runs = [(s, keep(s)) for s in specs]
    for k, (_, (spec, r, tr)) in enumerate(run_each(_run_kept, runs, workers), 1):
        rows += r
        if tr is not None:
            traces.append((spec, tr))
        jitter = f", jitter {spec.jitter:g}" if spec.jitter else ""
        progress(
            f"[{k}/{len(specs)}] h = {spec.h * 1e3:g} ms{jitter}, f = {spec.f:g} Hz "
            f"({time.perf_counter() - t0:.1f} s)"
        )
    order = {(s.h, s.jitter, s.f): i for i, s in enumerate(specs)}
    rows.sort(key=lambda r: order[(r["h"], r["jitter"], r["f_eq"])])
    traces.sort(key=lambda st: order[(st[0].h, st[0].jitter, st[0].f)])
    return rows, traces


def _change_pct(lo: float, hi: float) -> float:
    """``(hi - lo) / lo`` in % (NaN for ``lo = 0``)."""
    return (hi - lo) / lo * 100.0 if lo else float("nan")


def sensitivity(rows: list[dict], h_lo: float = 1e-3, h_hi: float = 5e-3) -> list[dict]:
    """Per method, f_eq, quantity, reference: ``(metric_5ms - metric_1ms) / metric_1ms`` in %."""
    idx = {(r["h"], r["f_eq"], r["method"], r["quantity"], r["reference"]): r for r in rows}
    out = []
    for (h, f, m, q, ref), lo in idx.items():
        if h != h_lo or (h_hi, f, m, q, ref) not in idx:
            continue
        hi = idx[(h_hi, f, m, q, ref)]
        row = {"method": m, "f_eq": f, "quantity": q, "reference": ref}
        for k in ("mse", "std"):
            row[f"{k}_1ms"], row[f"{k}_5ms"] = lo[k], hi[k]
            row[f"{k}_change_pct"] = _change_pct(lo[k], hi[k])
        out.append(row)
    return out


def by_jitter(rows: list[dict]) -> dict[float, list[dict]]:
    """The rows of each jitter of the grid, in increasing jitter."""
    return {j: [r for r in rows if r["jitter"] == j] for j in sorted({r["jitter"] for r in rows})}


def jitter_change(rows: list[dict]) -> list[dict]:
    """Per h, f_eq, method, quantity, reference and jitter ``F`` above the grid's lowest
    ``F_0`` (0: the perfect clock's steps): ``(metric_F - metric_F0) / metric_F0`` in %."""
    base = min(r["jitter"] for r in rows)
    key = lambda r: (r["h"], r["f_eq"], r["method"], r["quantity"], r["reference"])  # noqa: E731
    lows = {key(r): r for r in rows if r["jitter"] == base}
    out = []
    for r in rows:
        lo = lows.get(key(r))
        if r["jitter"] == base or lo is None:
            continue
        row = dict(zip(JITTER_COLUMNS[:5], key(r), strict=True))
        row.update(jitter_base=base, jitter=r["jitter"])
        for k in ("mse", "std"):
            row[f"{k}_base"], row[k] = lo[k], r[k]
            row[f"{k}_change_pct"] = _change_pct(lo[k], r[k])
        out.append(row)
    return out


def write_csv(path: Path, rows: list[dict], columns: tuple[str, ...]) -> Path:
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns))
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(r[k]) if isinstance(r[k], float) else r[k]) for k in columns})
    return path
