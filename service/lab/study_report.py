"""What `derivscope study` writes: CSVs, PNG figures, a Rerun recording, summary.md."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from plant.wire import PositionBatch as Batch
from plant.wire import Signals
from viewer import style

from ..core.config import ServiceConfig, figures_interval, log_interval
from ..core.pipeline import ALL_REFERENCES, QUANTITIES, RigPipeline
from ..core.recording.rerun_writer import RerunRecorder, open_recording
from .study import RunSpec, Traces

UNITS = {"velocity": "m/s", "acceleration": "m/s²"}


def _rgb(c: tuple[int, int, int]) -> tuple[float, float, float]:
    return tuple(x / 255 for x in c)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_metrics_vs_f(rows: list[dict], h: float, methods: list[str], path: Path) -> Path:
    """MSE and STD against f_eq (log scale), velocity and acceleration; solid = truth,
    dashed = analytic reference."""
    title = f"h = {h * 1e3:g} ms, steady state; solid: vs truth, dashed: vs analytic"
    return plot_metrics_vs(rows, "f_eq", {"h": h}, methods, path, "f_eq (Hz)", title)


def plot_metrics_vs(
    rows: list[dict],
    x: str,
    fixed: dict,
    methods: list[str],
    path: Path,
    xlabel: str,
    title: str,
) -> Path:
    """MSE and STD (log scale) against the rows' ``x`` over the rows matching ``fixed``
    (column -> value), velocity and acceleration; solid = truth, dashed = analytic."""
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), sharex=True)
    for j, q in enumerate(QUANTITIES):
        for i, stat in enumerate(("mse", "std")):
            ax = axes[i, j]
            for k, m in enumerate(methods):
                for ref, ls in (("truth", "-"), ("analytic", "--")):
                    sel = sorted(
                        (r[x], r[stat])
                        for r in rows
                        if all(r[c] == v for c, v in fixed.items())
                        and r["method"] == m
                        and r["quantity"] == q
                        and r["reference"] == ref
                    )
                    if sel:
                        f, v = zip(*sel, strict=True)
                        ax.plot(
                            f,
                            v,
                            ls,
                            marker="o",
                            ms=3,
                            color=_rgb(style.method_color(k)),
                            label=f"{m} vs {ref}",
                        )
            unit = UNITS[q] if stat == "std" else f"({UNITS[q]})²"
            ax.set_yscale("log")
            ax.set_title(f"{stat.upper()} of the {q} error ({unit})")
            ax.grid(True, which="both", alpha=0.3)
            if i == 1:
                ax.set_xlabel(xlabel)
    axes[0, 0].legend(fontsize=7, ncol=2)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_traces(
    tr: Traces,
    spec: RunSpec,
    methods: list[str],
    path: Path,
    window: tuple[float, float] = (10.0, 12.0),
) -> Path:
    """Velocity and acceleration of each method beside the truth and the reference."""
    plt = _plt()
    sel = (tr.t >= window[0]) & (tr.t <= window[1])
    fig, axes = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    for ax, q, key in ((axes[0], "velocity", "v"), (axes[1], "acceleration", "a")):
        ax.plot(
            tr.t[sel], tr.analytic[key][sel], color=_rgb(style.ANALYTIC), lw=3, label="analytic"
        )
        ax.plot(tr.t[sel], tr.truth[key][sel], color=_rgb(style.TRUTH), lw=2.5, label="truth")
        for k, m in enumerate(methods):
            ax.plot(
                tr.t[sel],
                getattr(tr.estimates[m], q)[sel],
                lw=1,
                color=_rgb(style.method_color(k)),
                label=m,
            )
        ax.set_ylabel(f"{q} ({UNITS[q]})")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8, ncol=3)
    axes[1].set_xlabel("t (s)")
    jitter = f", DAQ jitter {spec.jitter:g}" if spec.jitter else ""
    fig.suptitle(f"f_eq = {spec.f:g} Hz, h = {spec.h * 1e3:g} ms{jitter} ({spec.source})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def record_traces(traces: list[tuple[RunSpec, Traces]], config: ServiceConfig, path: Path) -> Path:
    """A Rerun recording of the kept runs (one 'rig' per run) with the dashboard."""
    from viewer.blueprint import attach_blueprint

    rec, _ = open_recording(rrd=path, say=lambda m: None)
    names = [m.name for m in config.methods]
    held = figures_interval(live=False)
    with RerunRecorder(rec, names, log_interval(config, False), figures_interval=held) as recorder:
        attach_blueprint(recorder)
        for spec, tr in traces:
            rig = spec.label
            pipe = RigPipeline(rig, config)
            n = max(1, round(0.05 / spec.h))  # 50 ms batches, as a live stream would send
            last_metrics = -math.inf
            for i in range(0, len(tr.t), n):
                s = slice(i, i + n)
                b = Batch(
                    rig,
                    i,
                    spec.h,
                    tr.t[s],
                    tr.y[s],
                    Signals(*(tr.analytic[k][s] for k in "yva")),
                    Signals(*(tr.truth[k][s] for k in "yva")),
                )
                res, _, _ = pipe.accept(b)
                recorder.add(res)
                if pipe.last_t - last_metrics >= 1.0 / config.metrics_rate:
                    last_metrics = pipe.last_t
                    table = pipe.rolling_table(res.primary)
                    recorder.add_metrics(rig, pipe.last_t, table, res.primary)
                recorder.maybe_flush(rig, pipe.last_t)
    return path


def _fmt(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{x:.3g}"


def summary_markdown(
    rows: list[dict],
    sens: list[dict],
    methods: list[str],
    hs: list[float],
    fs: list[float],
    start: float,
    duration: float,
    bench: str = "",
) -> str:
    """The tables of summary.md (``bench``: a line saying which bench and loop ran)."""
    return summary_header(start, duration, bench) + summary_tables(rows, sens, methods, hs, fs)


def summary_header(start: float, duration: float, bench: str = "") -> str:
    """summary.md's title and what its tables hold."""
    return (
        f"# derivscope study\n\nSteady state [{start:g}, {duration:g}] s; MSE in "
        "(m/s)² or (m/s²)², STD in m/s or m/s². Best of each row in bold.\n"
        + (f"\n{bench}\n" if bench else "")
    )


def summary_tables(
    rows: list[dict],
    sens: list[dict],
    methods: list[str],
    hs: list[float],
    fs: list[float],
    label: str = "",
) -> str:
    """The error tables of one set of runs (``label`` ends each heading, e.g. a jitter)."""
    idx = {(r["h"], r["f_eq"], r["method"], r["quantity"], r["reference"]): r for r in rows}
    refs = [ref for ref in ALL_REFERENCES if any(r["reference"] == ref for r in rows)]
    out = []
    for h in hs:
        for q in QUANTITIES:
            for ref in refs:
                out.append(f"\n## {q} error vs {ref}, h = {h * 1e3:g} ms{label}: MSE (STD)\n")
                out.append("| f_eq (Hz) | " + " | ".join(methods) + " |")
                out.append("|---" * (len(methods) + 1) + "|")
                for f in fs:
                    cells = [idx.get((h, f, m, q, ref)) for m in methods]
                    vals = [c["mse"] if c else math.nan for c in cells]
                    best = np.nanmin(vals) if np.isfinite(vals).any() else None
                    txt = []
                    for c, v in zip(cells, vals, strict=True):
                        t = f"{_fmt(v)} ({_fmt(c['std'])})" if c else "-"
                        txt.append(f"**{t}**" if best is not None and v == best else t)
                    out.append(f"| {f:g} | " + " | ".join(txt) + " |")
    if sens:
        out.append(f"\n## Sensitivity to h{label}: change from 1 ms to 5 ms, % (MSE / STD)\n")
        for q in QUANTITIES:
            for ref in refs:
                out.append(f"\n### {q} vs {ref}\n")
                out.append("| f_eq (Hz) | " + " | ".join(methods) + " |")
                out.append("|---" * (len(methods) + 1) + "|")
                by = {
                    (s["method"], s["f_eq"]): s
                    for s in sens
                    if s["quantity"] == q and s["reference"] == ref
                }
                for f in fs:
                    cells = []
                    for m in methods:
                        s = by.get((m, f))
                        cells.append(
                            f"{s['mse_change_pct']:+.0f} / {s['std_change_pct']:+.0f}" if s else "-"
                        )
                    out.append(f"| {f:g} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def jitter_markdown(change: list[dict], methods: list[str], hs: list[float]) -> str:
    """The jitter axis: each method's change from the lowest jitter, % (MSE / STD)."""
    if not change:
        return ""
    base = change[0]["jitter_base"]
    out = [
        f"\n## Sensitivity to the DAQ's jitter: change from jitter {base:g}, % (MSE / STD)\n",
        "Each sampling step h (1 + F u), u uniform in [-1, 1]; the methods step on the "
        "samples' own times.\n",
    ]
    by = {
        (c["h"], c["quantity"], c["reference"], c["f_eq"], c["jitter"], c["method"]): c
        for c in change
    }
    conditions = sorted({(c["f_eq"], c["jitter"]) for c in change})
    for h in hs:
        for q in QUANTITIES:
            for ref in ("analytic", "truth"):
                out.append(f"\n### {q} vs {ref}, h = {h * 1e3:g} ms\n")
                out.append("| f_eq (Hz) | jitter | " + " | ".join(methods) + " |")
                out.append("|---" * (len(methods) + 2) + "|")
                for f, j in conditions:
                    cells = []
                    for m in methods:
                        c = by.get((h, q, ref, f, j, m))
                        cells.append(
                            f"{c['mse_change_pct']:+.0f} / {c['std_change_pct']:+.0f}" if c else "-"
                        )
                    out.append(f"| {f:g} | {j:g} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


AGREEMENT_COLUMNS = ("h", "f_eq", "quantity", "methods", "spearman", "same_best", "mse_ratio")


def agreement(rows: list[dict]) -> list[dict]:
    """How well the smoothed reference stands in for the truth, per condition and
    quantity: Spearman's rank correlation of the methods' MSE against each, whether
    both name the same best method, and the median ratio of their MSE figures."""
    from scipy.stats import spearmanr

    idx = {(r["h"], r["f_eq"], r["method"], r["quantity"], r["reference"]): r["mse"] for r in rows}
    out = []
    for h, f, q in sorted({(r["h"], r["f_eq"], r["quantity"]) for r in rows}):
        ms = sorted({r["method"] for r in rows if (r["h"], r["f_eq"], r["quantity"]) == (h, f, q)})
        truth = np.array([idx.get((h, f, m, q, "truth"), np.nan) for m in ms])
        fit = np.array([idx.get((h, f, m, q, "smoothed"), np.nan) for m in ms])
        ok = np.isfinite(truth) & np.isfinite(fit)
        if ok.sum() < 3:
            continue
        rho = float(spearmanr(truth[ok], fit[ok]).statistic)
        best = np.argmin(np.where(ok, truth, np.inf)) == np.argmin(np.where(ok, fit, np.inf))
        ratio = float(np.median(fit[ok] / truth[ok]))
        out.append(
            {
                "h": h,
                "f_eq": f,
                "quantity": q,
                "methods": int(ok.sum()),
                "spearman": rho,
                "same_best": bool(best),
                "mse_ratio": ratio,
            }
        )
    return out


def agreement_markdown(rows: list[dict]) -> str:
    """Spearman's rho (velocity / acceleration) per h and f_eq, with the MSE ratio."""
    by = {(r["h"], r["f_eq"], r["quantity"]): r for r in rows}
    hs = sorted({r["h"] for r in rows})
    fs = sorted({r["f_eq"] for r in rows})
    lines = [
        "| f_eq (Hz) | "
        + " | ".join(f"h = {h * 1e3:g} ms: rho v / a (MSE ratio v / a)" for h in hs)
        + " |",
        "|---" * (len(hs) + 1) + "|",
    ]
    for f in fs:
        cells = []
        for h in hs:
            v, a = by.get((h, f, "velocity")), by.get((h, f, "acceleration"))
            if not (v and a):
                cells.append("-")
                continue
            cells.append(
                f"{v['spearman']:.2f} / {a['spearman']:.2f} "
                f"({v['mse_ratio']:.2f} / {a['mse_ratio']:.2f})"
            )
        lines.append(f"| {f:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
