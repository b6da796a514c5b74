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
from enum import StrEnum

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


@dataclass(frozen=True)
class GiveUp:
    """When a tuner's runs stop before their end: the candidate they belong to (``runs``
    runs in all, over every ``f`` and seed) is invalid as soon as one run is unstable,
    or as soon as the runs simulated so far already put its pooled RMS tracking over
    ``lost_rms`` (m) or its mean valve activity over ``max_valve_tv`` (V/s, None: no
    budget). Both figures only grow with more samples (sums of squares and of ``|du|``
    over the steady state, the other runs' at least 0), so a stop never changes a
    verdict, only spares the rest of the run."""

    runs: int
    lost_rms: float
    max_valve_tv: float | None = None


class Stop(StrEnum):
    """Why runs under a :class:`GiveUp` stopped early ("" in the rows: they ran out)."""

    UNSTABLE = "unstable"
    LOST = "lost"
    OVER_BUDGET = "over_budget"


@dataclass(frozen=True)
class LoopRuns:
    """``spec``'s loop once per sensor seed of ``seeds`` (``spec.seed`` ignored),
    simulated together, one rig per seed; ``give_up``: stop early (None: run out)."""

    spec: LoopSpec
    seeds: tuple[int, ...]
    give_up: GiveUp | None = None


BLOCK = 0.25  # s: the closed loop is simulated in blocks this long (a stop is checked after each)


def run_loop(spec: LoopSpec) -> dict:
    """One closed-loop run and its figures (see the module's docstring); ValueError if
    it ends before its steady start."""
    (row,), _ = run_loops(LoopRuns(spec, (spec.seed,)))
    return row


def run_loops(runs: LoopRuns) -> tuple[list[dict], str]:
    """The rows of ``runs`` (one per seed, each what :func:`run_loop` gives for that seed,
    bit for bit, while not stopped) and why they stopped (a :class:`Stop`, "" when they
    ran out). A stopped run's figures are those of the samples simulated."""
    spec, seeds, give_up = runs.spec, runs.seeds, runs.give_up
    check_steady(spec.duration, spec.start)
    b, ch, R = spec.bench, spec.control_h, len(seeds)
    sim = PlantSimulation(h=ch, f=spec.f, rig=b.rig, controller=b.controller, control_h=ch, rigs=R)
    n = round(spec.duration / ch)
    est, measure = None, None
    if spec.feedback != FEEDBACK_TRUTH:
        _, est = parse_feedback(spec.feedback, ch)
        measure = SensorArray([Sensor(b.sensor, s) for s in seeds]).measure
    u, e = np.empty((n, R)), np.empty((n, R))  # command (V), true tracking error (m)
    t = np.arange(n) * ch
    steady = t >= spec.start  # as LoopMetrics counts its steady state
    block = max(1, round(BLOCK / ch)) if give_up else n
    done, stopped = 0, ""
    while done < n and not stopped:
        m = min(block, n - done)
        if est is None:
            truth, ref, u[done : done + m] = sim.advance(m)
        else:
            truth, ref, _, loop = sim.advance_closed(m, measure, est)
            u[done : done + m] = loop.u
        e[done : done + m] = truth.y - ref.y
        done += m
        if give_up:
            stopped = _stop(give_up, sim, u[:done], e[:done], steady, ch)
    rows = []
    for r, why in enumerate(sim.unstable):
        fig = LoopMetrics(ch, window=1, steady_start=spec.start)
        fig.update(t[:done], u[:done, r], e[:done, r])
        figures = {name: f["steady"] for name, f in fig.figures().items()}
        rows.append(
            {
                "control_h": ch,
                "f_eq": spec.f,
                "feedback": spec.feedback,
                **{name: float("nan") if x is None else x for name, x in figures.items()},
                "stable": why is None,
                "condition": why or "",
            }
        )
    return rows, stopped


def _stop(give_up: GiveUp, sim, u: np.ndarray, e: np.ndarray, steady: np.ndarray, ch) -> str:
    """Why the runs simulated so far (``u`` V, ``e`` m, ``(k, R)``, the first ``k`` of
    a whole run's samples; ``steady``: which of them are in the steady state) can stop
    now (:class:`GiveUp`), "" while the verdict is open."""
    if any(why is not None for why in sim.unstable):
        return Stop.UNSTABLE
    k = len(e)
    whole = give_up.runs * int(steady.sum())  # steady samples of all the candidate's runs
    sq = float(np.sum(e[steady[:k]] ** 2))  # m^2, over these runs' steady samples so far
    margin = 1 + 1e-9  # the sums are rounded: stop only past the bound
    if sq > whole * give_up.lost_rms**2 * margin:
        return Stop.LOST
    budget = give_up.max_valve_tv
    if budget is None:
        return ""
    tv = float(np.sum(np.abs(np.diff(u, axis=0))[steady[1:k]]))  # V, |du| at steady samples
    return Stop.OVER_BUDGET if tv / ch > whole * budget * margin else ""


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
