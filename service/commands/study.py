"""`derivscope study`: the study's comparison protocol on the simulated rig (or, with
``--feedback``, the same grid with the rig's loop closed through each differentiator);
``--jitter F [F ...]`` adds the DAQ's jitter as an axis of the grid."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .arg_types import at_least
from .options import (
    DAQ_FLAGS,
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
    p.add_argument(
        "--front",
        action="store_true",
        help="with --feedback: sweep each method's main parameter (window or scale) over the "
        "tuner's box instead of the grid; writes loop_front.csv (pooled over --f) and "
        "loop_front.png, RMS tracking against valve activity, a curve per method",
    )
    p.add_argument(
        "--tuned",
        default=None,
        metavar="FILE",
        help="with --feedback all: each method at its setting in FILE (a tune --feedback "
        "TOML) rather than the study's",
    )
    add_plant_arguments(p.add_argument_group("the simulated bench"), jitter_axis=True)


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
    from .options import estimators_check, service_config
    from .sources import check_periods, rig_description

    cfg = service_config(args)
    check_steady_state(args.duration, cfg.steady_start)
    feedbacks = feedback_specs(args.feedback) if args.feedback else None
    if (args.front or args.tuned) and not feedbacks:
        raise UsageError("--front and --tuned are the closed-loop study's: add --feedback")
    if args.tuned and feedbacks != ["all"]:
        raise UsageError("--tuned FILE gives every method its setting: --feedback all with it")
    if feedbacks and args.source != "rig":
        raise UsageError("--feedback closes the simulated rig's loop: --source rig only")
    daq_flags = [f"--{f.replace('_', '-')}" for f in DAQ_FLAGS if getattr(args, f) is not None]
    if args.jitter and len(set(args.jitter)) < len(args.jitter):
        raise UsageError(f"--jitter {' '.join(f'{j:g}' for j in args.jitter)}: each value once")
    if feedbacks and daq_flags:
        raise UsageError(
            f"{', '.join(daq_flags)}: the closed-loop study's figures come from the control "
            "loop, which the DAQ does not change; leave the DAQ's options out of --feedback"
        )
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
    import dataclasses
    import time

    from ..lab import study as study_mod

    jitters = args.jitter or [bench.daq.jitter]  # the bench's own without the axis
    benches = [
        dataclasses.replace(bench, daq=dataclasses.replace(bench.daq, jitter=j)) for j in jitters
    ]
    specs = [
        study_mod.RunSpec(
            h=h,
            f=f,
            duration=args.duration,
            start=cfg.steady_start,
            seed=args.seed,
            source=args.source,
            methods=cfg.methods,
            bench=b,
            smoothed_window=cfg.smoothed_window,
        )
        for h in args.h
        for b in benches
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
    """The grid's tables, figures, recording and summary; the files written. With a
    jitter axis the rows say their jitter, the figures of a jitter other than 0 are
    named after it, and jitter.csv holds each method's change along the axis."""
    from ..lab import study as study_mod
    from ..lab import study_report as report

    axis = args.jitter is not None
    names = [m.name for m in cfg.methods]
    groups = study_mod.by_jitter(rows)
    columns = study_mod.JITTER_METRIC_COLUMNS if axis else study_mod.METRIC_COLUMNS
    files = [study_mod.write_csv(out / "metrics.csv", rows, columns)]
    sens = {
        j: study_mod.sensitivity(g, min(args.h), max(args.h)) if len(args.h) > 1 else []
        for j, g in groups.items()
    }
    for j, part in sens.items():
        for row in part:
            row["jitter"] = j
    if any(sens.values()):
        columns = study_mod.JITTER_SENSITIVITY_COLUMNS if axis else study_mod.SENSITIVITY_COLUMNS
        every = [row for part in sens.values() for row in part]
        files.append(study_mod.write_csv(out / "sensitivity.csv", every, columns))
    change = study_mod.jitter_change(rows) if len(groups) > 1 else []
    if change:
        files.append(study_mod.write_csv(out / "jitter.csv", change, study_mod.JITTER_COLUMNS))
    # the smoothed reference is scored on the perfect clock only: one jitter's rows at most
    agree = report.agreement(next((g for g in groups.values() if _smoothed(g)), []))
    if agree:
        files.append(study_mod.write_csv(out / "agreement.csv", agree, report.AGREEMENT_COLUMNS))
    for j, g in groups.items():
        for h in args.h:
            path = out / f"metrics_vs_f_h{h * 1e3:g}ms{_tail(j)}.png"
            files.append(report.plot_metrics_vs_f(g, h, names, path))
    if len(groups) > 1:
        trace_f = min(args.f, key=lambda f: abs(f - TRACE_F))
        for h in args.h:
            path = out / f"metrics_vs_jitter_h{h * 1e3:g}ms.png"
            title = (
                f"h = {h * 1e3:g} ms, f_eq = {trace_f:g} Hz; solid: vs truth, dashed: vs analytic"
            )
            fixed = {"h": h, "f_eq": trace_f}
            files.append(
                report.plot_metrics_vs(rows, "jitter", fixed, names, path, "jitter F", title)
            )
    for spec, tr in traces:
        path = out / f"traces_f{spec.f:g}_h{spec.h * 1e3:g}ms{_tail(spec.jitter)}.png"
        files.append(report.plot_traces(tr, spec, names, path))
    files.append(report.record_traces(traces, cfg, out / "study.rrd"))
    loop = "at h (coupled)" if bench.control_h is None else f"at {bench.control_h * 1e3:g} ms"
    about = (
        f"Bench: {bench.source or 'the default rig'}; controller {bench.controller.law}, "
        f"control loop {loop}; source {args.source}."
    )
    md = report.summary_header(cfg.steady_start, args.duration, about)
    for j, g in groups.items():
        label = f", jitter {j:g}" if axis else ""
        md += report.summary_tables(g, sens[j], names, args.h, args.f, label)
    md += report.jitter_markdown(change, names, args.h)
    if agree:
        md += (
            f"\n## The smoothed reference against the truth (W = {cfg.smoothed_window:g} s)\n\n"
            "Spearman's rank correlation of the methods' MSE against the smoothed reference "
            "and against the truth, velocity / acceleration (median MSE ratio smoothed / "
            "truth):\n\n" + report.agreement_markdown(agree) + "\n"
        )
    (out / "summary.md").write_text(md)
    return [*files, out / "summary.md"]


def _tail(jitter: float) -> str:
    """A file name's mark of a jitter other than 0 (``_jitter0.1``)."""
    return f"_jitter{jitter:g}" if jitter else ""


def _smoothed(rows: list[dict]) -> bool:
    return any(r["reference"] == "smoothed" for r in rows)


def _loop_study(args: argparse.Namespace, cfg, bench, out: Path, feedbacks: list[str]) -> int:
    """``study --feedback``: the grid with the loop closed (see ``lab.loop_study``)."""
    import time

    from ..lab import loop_study, study

    specs = [" ".join([m.method, *(f"{k}={v}" for k, v in m.params.items())]) for m in cfg.methods]
    if args.tuned:
        from ..lab.loop_tune import tuned_feedbacks

        specs = tuned_feedbacks(args.tuned)
    if args.front:
        return _front(args, cfg, bench, out, loop_study.feedback_list(feedbacks, specs))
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


def _front(args: argparse.Namespace, cfg, bench, out: Path, feedbacks: list[str]) -> int:
    """``study --feedback ... --front``: each method's sweep (see ``lab.loop_front``)."""
    import time

    from ..lab import loop_front

    t0 = time.perf_counter()
    rows = loop_front.front_rows(
        feedbacks, args.f, bench, args.duration, cfg.steady_start, args.seed, args.workers
    )
    took = time.perf_counter() - t0
    csv_path = loop_front.write_front(out / "loop_front.csv", rows)
    png = loop_front.plot_front(csv_path, out / "loop_front.png")
    print(f"Pareto front over f = {', '.join(f'{f:g}' for f in args.f)} Hz:\n")
    print(loop_front.front_markdown(rows))
    failed = sum(not r["stable"] for r in rows)
    print(f"\n{len(rows)} settings in {took:.1f} s, {failed} unstable; wrote:")
    print(f"  {csv_path}\n  {png}")
    return 0
