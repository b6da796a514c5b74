"""`derivscope study`: the study's comparison protocol on the simulated rig (or, with
``--feedback``, the same grid with the rig's loop closed through each differentiator)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .arg_types import at_least
from .options import (
    UsageError,
    add_command,
    add_duration_argument,
    add_frequency_argument,
    add_period_argument,
    add_plant_arguments,
    add_seed_argument,
    add_service_arguments,
    check_steady_state,
)

H_GRID = [1e-3, 5e-3]  # s: the study's sampling periods
F_GRID = [round(0.1 * k, 1) for k in range(1, 11)]  # Hz: its operating frequencies
TRACE_F = 0.5  # Hz: the runs whose traces are plotted (the nearest on the grid)


def add_parser(subparsers) -> None:
    p = add_command(
        subparsers, "study", run, "the study's comparison protocol on the simulated rig"
    )
    add_service_arguments(p)
    p.add_argument("--out", default="study", help="output folder (%(default)s/)")
    add_period_argument(p, H_GRID)
    add_frequency_argument(p, F_GRID)
    add_duration_argument(p, "s per run")
    add_seed_argument(p)
    p.add_argument(
        "--source",
        choices=["rig", "reference"],
        default="rig",
        help="rig: the simulated bench (%(default)s); reference: no dynamics, separates "
        "estimation from tracking error",
    )
    p.add_argument(
        "--workers",
        type=at_least(1, int),
        default=None,
        metavar="N",
        help="processes (default: one per core)",
    )
    p.add_argument(
        "--feedback",
        action="append",
        nargs="+",
        default=None,
        metavar=("METHOD", "P=V"),
        help="the closed-loop study instead: the grid with this feedback in the loop, "
        "repeatable (--feedback truth --feedback backward H=0.005); 'all': the true state "
        "and every --methods method at its settings; writes loop.csv, loop_h*.png, loop.md",
    )
    add_plant_arguments(p.add_argument_group("the simulated bench"))


def feedback_specs(groups: list[list[str]]) -> list[str]:
    """``--feedback`` as given (one list of words per use) -> one spec per use."""
    for words in groups:
        if any(len(w.split()) > 1 for w in words):
            raise UsageError(
                f"--feedback {' '.join(repr(w) for w in words)}: one feedback per --feedback, "
                "its parameters as separate words (--feedback backward H=0.005)"
            )
    return [" ".join(words) for words in groups]


def run(args: argparse.Namespace) -> int:
    from .options import check_periods, estimators_check, rig_description, service_config

    cfg = service_config(args)
    check_steady_state(args.duration, cfg.steady_start)
    feedbacks = feedback_specs(args.feedback) if args.feedback else None
    if feedbacks and args.source != "rig":
        raise UsageError("--feedback closes the simulated rig's loop: --source rig only")
    for h in args.h:
        for m in cfg.methods:  # every method must run at every h of the grid
            estimators_check(m, h)
    bench = rig_description(args)
    if args.source == "rig":
        for h in args.h:  # every h of the grid must fit the control period, before any run
            check_periods(h, bench)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if feedbacks:
        return _loop_study(args, cfg, bench, out, feedbacks)
    return _grid_study(args, cfg, bench, out)


def _grid_study(args: argparse.Namespace, cfg, bench, out: Path) -> int:
    import time

    from ..lab import study as study_mod

    specs = [
        study_mod.RunSpec(
            h=h,
            f=f,
            duration=args.duration,
            start=cfg.steady_start,
            seed=args.seed,
            source=args.source,
            methods=cfg.methods,
            bench=bench,
            smoothed_window=cfg.smoothed_window,
        )
        for h in args.h
        for f in args.f
    ]
    trace_f = min(args.f, key=lambda f: abs(f - TRACE_F))
    t0 = time.perf_counter()
    rows, traces = study_mod.run_grid(specs, keep=lambda s: s.f == trace_f, workers=args.workers)
    took = time.perf_counter() - t0
    files = _write_grid(args, cfg, bench, out, rows, traces)
    print(f"{len(specs)} runs in {took:.1f} s ({args.workers or 'all'} workers); wrote:")
    for f in files:
        print(f"  {f}")
    return 0


def _write_grid(args: argparse.Namespace, cfg, bench, out: Path, rows, traces) -> list[Path]:
    """The grid's tables, figures, recording and summary; the files written."""
    from ..lab import study as study_mod
    from ..lab import study_report as report

    names = [m.name for m in cfg.methods]
    files = [study_mod.write_csv(out / "metrics.csv", rows, study_mod.METRIC_COLUMNS)]
    sens = study_mod.sensitivity(rows, min(args.h), max(args.h)) if len(args.h) > 1 else []
    if sens:
        files.append(
            study_mod.write_csv(out / "sensitivity.csv", sens, study_mod.SENSITIVITY_COLUMNS)
        )
    agree = report.agreement(rows)
    if agree:
        files.append(study_mod.write_csv(out / "agreement.csv", agree, report.AGREEMENT_COLUMNS))
    for h in args.h:
        path = out / f"metrics_vs_f_h{h * 1e3:g}ms.png"
        files.append(report.plot_metrics_vs_f(rows, h, names, path))
    for spec, tr in traces:
        path = out / f"traces_f{spec.f:g}_h{spec.h * 1e3:g}ms.png"
        files.append(report.plot_traces(tr, spec, names, path))
    files.append(report.record_traces(traces, cfg, out / "study.rrd"))
    loop = "at h (coupled)" if bench.control_h is None else f"at {bench.control_h * 1e3:g} ms"
    about = (
        f"Bench: {bench.source or 'the default rig'}; controller {bench.controller.law}, "
        f"control loop {loop}; source {args.source}."
    )
    md = report.summary_markdown(
        rows, sens, names, args.h, args.f, cfg.steady_start, args.duration, about
    )
    if agree:
        md += (
            f"\n## The smoothed reference against the truth (W = {cfg.smoothed_window:g} s)\n\n"
            "Spearman's rank correlation of the methods' MSE against the smoothed reference "
            "and against the truth, velocity / acceleration (median MSE ratio smoothed / "
            "truth):\n\n" + report.agreement_markdown(agree) + "\n"
        )
    (out / "summary.md").write_text(md)
    return [*files, out / "summary.md"]


def _loop_study(args: argparse.Namespace, cfg, bench, out: Path, feedbacks: list[str]) -> int:
    """``study --feedback``: the grid with the loop closed (see ``lab.loop_study``)."""
    import time

    from ..lab import loop_study, study

    specs = [" ".join([m.method, *(f"{k}={v}" for k, v in m.params.items())]) for m in cfg.methods]
    t0 = time.perf_counter()
    rows = loop_study.run_loop_grid(
        args.h,
        args.f,
        loop_study.feedback_list(feedbacks, specs),
        bench,
        args.duration,
        cfg.steady_start,
        args.seed,
        args.workers,
    )
    took = time.perf_counter() - t0
    files = [study.write_csv(out / "loop.csv", rows, loop_study.LOOP_COLUMNS)]
    md = [
        f"# Closed loop: RMS tracking error (mm) over [{cfg.steady_start:g}, {args.duration:g}] s",
        "",
        f"Bench: {bench.source or 'the default rig'}; controller {bench.controller.law}.",
    ]
    for h in args.h:
        files.append(loop_study.plot_loop(rows, h, out / f"loop_h{h * 1e3:g}ms.png"))
        ch = bench.control_h or h
        md += ["", f"h = {h * 1e3:g} ms, control_h = {ch * 1e3:g} ms:", ""]
        md.append(loop_study.loop_markdown(rows, h))
    failed = [r for r in rows if not r["stable"]]
    for r in failed:
        print(
            f"loop on {r['feedback']} at f = {r['f_eq']:g} Hz, h = {r['h'] * 1e3:g} ms: "
            f"{r['condition']}",
            file=sys.stderr,
        )
    (out / "loop.md").write_text("\n".join(md) + "\n")
    files.append(out / "loop.md")
    print("\n".join(md))
    n_runs = len({(r["control_h"], r["f_eq"], r["feedback"]) for r in rows})
    print(f"\n{n_runs} closed-loop runs in {took:.1f} s, {len(failed)} row(s) unstable; wrote:")
    for f in files:
        print(f"  {f}")
    return 0
