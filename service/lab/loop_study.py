"""`derivscope study --feedback`: the protocol's grid with the loop closed.

For every reference frequency ``f_eq`` and every feedback (the true state, the
idealised case, or a differentiator fed the sensor's samples at the control period), a
seeded closed-loop run; over the steady state ``[start, duration]``:

* ``rms_tracking`` (m): ``sqrt(mean (y - y_ref)^2)``, true position against the reference;
* ``rms_chattering`` (m): the same of ``y - y_ref`` through a causal 2nd-order
  Butterworth high-pass at 5 Hz, run from the start of the run;
* ``valve_tv`` (V/s): ``sum |u_i - u_(i-1)| / T``, the command's total variation per s;

computed by the live service's own :class:`~service.core.metrics.LoopMetrics` (its
steady figures), so a study row and a rig's live status mean the same; the live ``e``
is the measured position's (sensor noise in it), the study's the true position's.
* ``stable`` and ``condition``: whether the loop held (an end stop hit, or the
  reference lost, is named with its time).

The loop runs at the control period, so it does not depend on the stream's ``h`` unless
the controller runs at ``h`` (``--control-h same``): each distinct run is simulated once
and its row given for every ``h`` it stands for.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field

import numpy as np

from plant.rig_file import RigDescription
from plant.sensor import Sensor, SensorArray
from plant.simulation import PlantSimulation

from ..core.feedback import FEEDBACK_TRUTH, parse_feedback
from ..core.metrics import LoopMetrics
from .parallel import run_each
from .study import check_steady

LOOP_COLUMNS = (
    "h",
    "control_h",
    "f_eq",
    "feedback",
    "rms_tracking",
    "rms_chattering",
    "valve_tv",
    "stable",
    "condition",
)


@dataclass(frozen=True)
class LoopSpec:
    control_h: float  # s: the loop's period (the stream is sampled at it here)
    f: float  # Hz
    feedback: str  # "truth" or "METHOD P=V ..."
    duration: float = 20.0
    start: float = 5.0
    seed: int = 0
    bench: RigDescription = field(default_factory=RigDescription)


def run_loop(spec: LoopSpec) -> dict:
    """One closed-loop run and its figures (see the module's docstring); ValueError if
    it ends before its steady start."""
    check_steady(spec.duration, spec.start)
    b, ch = spec.bench, spec.control_h
    sim = PlantSimulation(h=ch, f=spec.f, rig=b.rig, controller=b.controller, control_h=ch)
    n = round(spec.duration / ch)
    if spec.feedback == FEEDBACK_TRUTH:
        truth, ref, u = sim.advance(n)
    else:
        _, est = parse_feedback(spec.feedback, ch)
        sensor = SensorArray([Sensor(b.sensor, spec.seed)])
        truth, ref, _, loop = sim.advance_closed(n, sensor.measure, est)
        u = loop.u
    figures = LoopMetrics(ch, window=1, steady_start=spec.start)
    figures.update(np.arange(n) * ch, u[:, 0], truth.y[:, 0] - ref.y[:, 0])
    steady = {name: f["steady"] for name, f in figures.figures().items()}
    why = sim.unstable[0]
    return {
        "control_h": ch,
        "f_eq": spec.f,
        "feedback": spec.feedback,
        **{name: float("nan") if x is None else x for name, x in steady.items()},
        "stable": why is None,
        "condition": why or "",
    }


def run_loop_grid(
    hs: list[float],
    fs: list[float],
    feedbacks: list[str],
    bench: RigDescription,
    duration: float,
    start: float,
    seed: int = 0,
    workers: int | None = None,
    progress=lambda m: print(m, file=sys.stderr),
) -> list[dict]:
    """Rows of :data:`LOOP_COLUMNS`, ``h`` x ``f`` x feedback (each distinct loop once)."""
    check_steady(duration, start)
    for fb in feedbacks:  # every spec is checked before the first run
        for h in hs:
            parse_feedback(fb, bench.control_h or h, f"--feedback {fb!r}: ")
    loop_h = {h: bench.control_h or h for h in hs}
    specs = list(
        dict.fromkeys(
            LoopSpec(loop_h[h], f, fb, duration, start, seed, bench)
            for h in hs
            for f in fs
            for fb in feedbacks
        )
    )
    results: dict[LoopSpec, dict] = {}
    for k, (spec, row) in enumerate(run_each(run_loop, specs, workers), 1):
        results[spec] = row
        state = "holds" if row["stable"] else row["condition"]
        progress(
            f"[{k}/{len(specs)}] loop on {spec.feedback} at f = {spec.f:g} Hz, "
            f"control_h = {spec.control_h * 1e3:g} ms: {state}"
        )
    rows = []
    for h in hs:
        for f in fs:
            for fb in feedbacks:
                row = results[LoopSpec(loop_h[h], f, fb, duration, start, seed, bench)]
                rows.append({"h": h, **row})
    return rows


def feedback_list(choice: list[str], study_specs: list[str]) -> list[str]:
    """``all`` (or ``study``): the true state and every configured method at its
    settings; else the given specs, each ``"METHOD P=V ..."`` or ``truth``."""
    if len(choice) == 1 and choice[0] in ("all", "study"):
        return [FEEDBACK_TRUTH, *study_specs]
    return list(dict.fromkeys(" ".join(c.split()) for c in choice))


def loop_markdown(rows: list[dict], h: float) -> str:
    """RMS tracking error (mm) per feedback (rows) and f_eq (columns) at ``h``; a failed
    loop shows as ``unstable``."""
    sel = [r for r in rows if r["h"] == h]
    fs = sorted({r["f_eq"] for r in sel})
    fbs = list(dict.fromkeys(r["feedback"] for r in sel))
    cell = {(r["feedback"], r["f_eq"]): r for r in sel}
    lines = [
        "| feedback | " + " | ".join(f"{f:g} Hz" for f in fs) + " |",
        "|---" * (len(fs) + 1) + "|",
    ]
    for fb in fbs:
        vals = []
        for f in fs:
            r = cell[(fb, f)]
            vals.append(f"{r['rms_tracking'] * 1e3:.2f}" if r["stable"] else "unstable")
        lines.append(f"| {fb} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def plot_loop(rows: list[dict], h: float, path) -> object:
    """RMS tracking error and valve activity against f_eq, a line per feedback; failed
    loops drawn as crosses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sel = [r for r in rows if r["h"] == h]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    keys = (
        ("rms_tracking", 1e3, "RMS tracking error (mm)"),
        ("rms_chattering", 1e3, "RMS chattering above 5 Hz (mm)"),
        ("valve_tv", 1.0, "valve activity (V/s)"),
    )
    for fb in dict.fromkeys(r["feedback"] for r in sel):
        rs = sorted((r for r in sel if r["feedback"] == fb), key=lambda r: r["f_eq"])
        for ax, (key, scale, label) in zip(axes, keys, strict=True):
            f = np.array([r["f_eq"] for r in rs])
            v = np.array([r[key] * scale for r in rs])
            ok = np.array([r["stable"] for r in rs])
            (line,) = ax.plot(f, np.where(ok, v, np.nan), "o-", label=fb)
            ax.plot(f[~ok], v[~ok], "x", color=line.get_color(), ms=9)
            ax.set_xlabel("f_eq (Hz)")
            ax.set_ylabel(label)
            ax.set_yscale("log")
    control = sel[0]["control_h"] * 1e3 if sel else 0
    fig.suptitle(f"Closed loop at control_h = {control:g} ms (x: the loop failed)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
