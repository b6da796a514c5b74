"""`derivscope study --feedback ... --front`: tracking against valve wear, per method.

Each method's main parameter (its first searched one: a window ``H``/``T`` in samples, a
scale ``L``/``q``) is swept over the tuner's box (``search_box.search_bounds`` at the
loop's period, ``FRONT_POINTS`` log-spaced values, windows rounded to whole samples), its
other parameters as the ``--feedback`` words give them; each setting runs the closed
loop at every ``--f`` (``loop_study.run_loop``), its figures pooled over them as the loop
tuner pools them (``loop_tune.loop_figures``: RMS of the runs' RMS tracking and
chattering, m; mean valve activity, V/s). ``stable`` is the loop tuner's validity: every
run held and the loop is not lost (RMS tracking within ``A / 4``). The true-state loop is
one point. ``loop_front.csv`` holds the rows; the figure is drawn from that file.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from plant.rig_file import RigDescription
from plant.simulation import PlantSimulation

from ..core.feedback import FEEDBACK_TRUTH
from .loop_study import LoopSpec, run_loop
from .loop_tune import LOST_SHARE, feedback_spec, loop_figures
from .parallel import run_each
from .search_box import BoundKind, search_bounds

FRONT_COLUMNS = ("method", "params", "rms_tracking", "rms_chattering", "valve_tv", "stable")
FRONT_POINTS = 16  # settings per method


def sweep(method: str, control_h: float, n: int, first: int, count: int = FRONT_POINTS):
    """``(name, values)``: the main parameter's tuner name and ``count`` log-spaced values
    over its box (windows: distinct whole samples)."""
    box = [
        b
        for b in search_bounds(method, control_h, n, first)
        if b.kind in (BoundKind.WINDOW, BoundKind.FLOAT)
    ]
    if not box:
        raise ValueError(f"--front: {method} has no window or scale to sweep")
    b = box[0]
    values = [b.at(k / (count - 1)) for k in range(count)]
    return b.name, list(dict.fromkeys(values))


def _others(method: str, spec: str, main: str) -> dict[str, str]:
    """The ``--feedback`` words' parameters but the swept one (either spelling)."""
    from ..core.config import parse_params

    params = parse_params(spec.split()[1:])
    plain = main.removesuffix("_samples")
    return {k: v for k, v in params.items() if k not in (main, plain, plain + "_samples")}


def front_rows(
    feedbacks: list[str],
    fs: list[float],
    bench: RigDescription,
    duration: float,
    start: float,
    seed: int = 0,
    workers: int | None = None,
) -> list[dict]:
    """Rows of :data:`FRONT_COLUMNS`: the true-state loop, then each method's sweep in
    the order of its values (see the module's docstring)."""
    ch = bench.control_h or 1e-3
    n, first = round(duration / ch), round(start / ch)
    settings: list[tuple[str, str]] = []  # (method, "METHOD P=V ...")
    for fb in feedbacks:
        method = fb.split()[0]
        if method == FEEDBACK_TRUTH:
            settings.append((FEEDBACK_TRUTH, FEEDBACK_TRUTH))
            continue
        name, values = sweep(method, ch, n, first)
        others = _others(method, fb, name)
        settings += [(method, feedback_spec(method, {**others, name: v})) for v in values]
    if FEEDBACK_TRUTH not in (m for m, _ in settings):
        settings.insert(0, (FEEDBACK_TRUTH, FEEDBACK_TRUTH))
    specs = [LoopSpec(ch, f, fb, duration, start, seed, bench) for _, fb in settings for f in fs]
    done = dict(run_each(run_loop, list(dict.fromkeys(specs)), workers))
    rows = []
    for method, fb in settings:
        fig = loop_figures([done[LoopSpec(ch, f, fb, duration, start, seed, bench)] for f in fs])
        fig["stable"] = fig["stable"] and fig["rms_tracking"] <= LOST_SHARE * PlantSimulation.A
        params = " ".join(fb.split()[1:])
        rows.append({"method": method, "params": params, **{k: fig[k] for k in FRONT_COLUMNS[2:]}})
    return rows


def write_front(path: Path, rows: list[dict]) -> Path:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FRONT_COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return path


def read_front(path: Path) -> list[dict]:
    """``loop_front.csv`` back as rows (numbers as floats, ``stable`` as a bool)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for k in FRONT_COLUMNS[2:5]:
            r[k] = float(r[k])
        r["stable"] = r["stable"] == "True"
    return rows


def pareto(rows: list[dict]) -> list[dict]:
    """The stable rows no other stable row beats on both RMS tracking and valve activity,
    by valve activity."""
    ok = [r for r in rows if r["stable"] and r["method"] != FEEDBACK_TRUTH]
    front = [
        r
        for r in ok
        if not any(
            o["rms_tracking"] <= r["rms_tracking"]
            and o["valve_tv"] <= r["valve_tv"]
            and (o["rms_tracking"], o["valve_tv"]) != (r["rms_tracking"], r["valve_tv"])
            for o in ok
        )
    ]
    return sorted(front, key=lambda r: r["valve_tv"])


def plot_front(csv_path: Path, png_path: Path) -> Path:
    """RMS tracking error (mm) against valve activity (V/s) from ``csv_path``: a curve
    per method through its stable settings, unstable ones as crosses, the true-state loop
    a star, the Pareto front of every method's stable settings dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_front(csv_path)
    fig, ax = plt.subplots(figsize=(8, 5.5))
    for method in dict.fromkeys(r["method"] for r in rows):
        rs = [r for r in rows if r["method"] == method]
        x = [r["valve_tv"] for r in rs]
        y = [r["rms_tracking"] * 1e3 for r in rs]
        if method == FEEDBACK_TRUTH:
            ax.plot(x, y, "*", color="k", ms=14, label="true state")
            continue
        ok = [r["stable"] for r in rs]
        (line,) = ax.plot(
            [v if s else math.nan for v, s in zip(x, ok, strict=True)],
            [v if s else math.nan for v, s in zip(y, ok, strict=True)],
            "o-",
            ms=4,
            label=method,
        )
        bad = [(a, b) for a, b, s in zip(x, y, ok, strict=True) if not s]
        if bad:
            ax.plot(*zip(*bad, strict=True), "x", color=line.get_color(), ms=8)
    front = pareto(rows)
    if front:
        ax.plot(
            [r["valve_tv"] for r in front],
            [r["rms_tracking"] * 1e3 for r in front],
            "--",
            color="0.3",
            lw=1,
            label="Pareto front",
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("valve activity (V/s, total variation of the command per s)")
    ax.set_ylabel("RMS tracking error (mm)")
    ax.set_title("Closed loop: tracking against valve wear (x: the loop failed)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return png_path


def front_markdown(rows: list[dict]) -> str:
    """The Pareto front's settings as a table (mm, V/s)."""
    lines = [
        "| method | setting | RMS tracking (mm) | valve activity (V/s) |",
        "|---|---|---|---|",
    ]
    for r in pareto(rows):
        lines.append(
            f"| {r['method']} | {r['params']} | {r['rms_tracking'] * 1e3:.2f} | "
            f"{r['valve_tv']:.0f} |"
        )
    return "\n".join(lines)
