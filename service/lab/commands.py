"""The lab commands: `derivscope study`, `tune` and `analyze` (parsed in service/cli.py)."""

from __future__ import annotations

import argparse
import sys

from ..options import (
    check_periods,
    estimators_check,
    make_source,
    rig_description,
    service_config,
)


def study(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from . import study as study_mod
    from . import study_report

    cfg = service_config(args)
    for h in args.h:
        for m in cfg.methods:  # every method must run at every h of the grid
            estimators_check(m, h)
    bench = rig_description(args)
    if args.source == "rig":
        for h in args.h:  # every h of the grid must fit the control period, before any run
            check_periods(h, bench)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.feedback:
        return _loop_study(args, cfg, bench, out)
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
    trace_f = min(args.f, key=lambda f: abs(f - 0.5))
    t0 = time.perf_counter()
    rows, traces = study_mod.run_grid(specs, keep=lambda s: s.f == trace_f, workers=args.workers)
    t_grid = time.perf_counter() - t0
    names = [m.name for m in cfg.methods]
    files = [study_mod.write_csv(out / "metrics.csv", rows, study_mod.METRIC_COLUMNS)]
    sens = study_mod.sensitivity(rows, min(args.h), max(args.h)) if len(args.h) > 1 else []
    if sens:
        files.append(
            study_mod.write_csv(out / "sensitivity.csv", sens, study_mod.SENSITIVITY_COLUMNS)
        )
    agree = study_report.agreement(rows)
    if agree:
        files.append(
            study_mod.write_csv(out / "agreement.csv", agree, study_report.AGREEMENT_COLUMNS)
        )
    for h in args.h:
        files.append(
            study_report.plot_metrics_vs_f(rows, h, names, out / f"metrics_vs_f_h{h * 1e3:g}ms.png")
        )
    for spec, tr in traces:
        files.append(
            study_report.plot_traces(
                tr, spec, names, out / f"traces_f{spec.f:g}_h{spec.h * 1e3:g}ms.png"
            )
        )
    files.append(study_report.record_traces(traces, cfg, out / "study.rrd"))
    loop = "at h (coupled)" if bench.control_h is None else f"at {bench.control_h * 1e3:g} ms"
    about = (
        f"Bench: {bench.source or 'the default rig'}; controller {bench.controller.law}, "
        f"control loop {loop}; source {args.source}."
    )
    md = study_report.summary_markdown(
        rows, sens, names, args.h, args.f, cfg.steady_start, args.duration, about
    )
    if agree:
        md += (
            f"\n## The smoothed reference against the truth (W = {cfg.smoothed_window:g} s)\n\n"
            "Spearman's rank correlation of the methods' MSE against the smoothed reference "
            "and against the truth, velocity / acceleration (median MSE ratio smoothed / "
            "truth):\n\n" + study_report.agreement_markdown(agree) + "\n"
        )
    (out / "summary.md").write_text(md)
    files.append(out / "summary.md")
    print(f"{len(specs)} runs in {t_grid:.1f} s ({args.workers or 'all'} workers); wrote:")
    for f in files:
        print(f"  {f}")
    return 0


def _loop_study(args: argparse.Namespace, cfg, bench, out) -> int:
    """``study --feedback``: the grid with the loop closed (see ``lab.loop_study``)."""
    import time

    from . import loop_study, study

    if args.source != "rig":
        raise ValueError("--feedback closes the simulated rig's loop: --source rig only")
    specs = [" ".join([m.method, *(f"{k}={v}" for k, v in m.params.items())]) for m in cfg.methods]
    feedbacks = loop_study.feedback_list(args.feedback, specs)
    t0 = time.perf_counter()
    rows = loop_study.run_loop_grid(
        args.h, args.f, feedbacks, bench, args.duration, cfg.steady_start, args.seed, args.workers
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


def tune(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    import estimators

    from . import reference_window
    from . import tune as tune_mod

    if args.file:
        from plant.sources import ReplaySource

        src = ReplaySource(path=args.file)
        what = f"recording {args.file}"
    else:
        args.rigs, args.rig_id = 1, None
        src = make_source(args)
        what = f"{args.source} at f = {args.f:g} Hz"
    b = src.read(src.total)[0]
    h, t = b.h, b.t
    key = "v" if args.quantity == "velocity" else "a"
    signals = {"truth": b.truth, "analytic": b.analytic}
    ref = args.reference
    if ref == "auto":
        ref = "truth" if b.truth is not None else "analytic" if b.analytic else "smoothed"
    ref_text = ref
    if ref == "smoothed":
        from ..core import smoothed

        window = args.smoothed_window
        if window == "auto":
            deriv = 1 if args.quantity == "velocity" else 2
            window, _ = reference_window.choose_window(b.y, h, deriv)
            ref_text = f"smoothed (W = {window:.3g} s, chosen from the data)"
        else:
            ref_text = f"smoothed (W = {float(window):.3g} s)"
        v_s, a_s, _ = smoothed.offline(b.y, h, float(window))  # the service's own
        target = v_s if args.quantity == "velocity" else a_s
    elif signals[ref] is None:
        raise ValueError(f"--reference {ref}: the {what} has no {ref} signal (use smoothed)")
    else:
        target = getattr(signals[ref], key)
    start = min(args.start, t[-1] / 2)
    sel = (t >= start) & np.isfinite(target)  # (the smoothed fit stops D before the end)
    names = args.methods or (["all", "delayed"] if args.max_delay > 0 else ["all"])
    methods = estimators.expand(names)
    fitted = [m for m in methods if estimators.method_class(m).fitted]
    if ref == "smoothed" and fitted:  # its taps would learn the reference, noise and all
        if set(fitted) & set(args.methods or []):
            raise ValueError(
                f"{', '.join(fitted)} is fitted to its target: against the smoothed "
                "reference it would learn that filter itself; fit it against --reference "
                "truth or analytic (a simulated or instrumented run)"
            )
        methods = [m for m in methods if m not in fitted]
        print(f"({', '.join(fitted)} left out: fitted, it needs a truth or analytic reference)")
    results = tune_mod.tune_all(
        b.y, h, target, args.quantity, sel, methods, args.max_delay, args.bounds
    )
    dead = sum(r.dead for r in results)
    unit = "(m/s)^2" if args.quantity == "velocity" else "(m/s^2)^2"
    delay = f", estimates up to {args.max_delay:g} s late" if args.max_delay else ""
    print(
        f"{args.quantity} MSE vs {ref_text} over [{start:g}, {t[-1] + h:g}] s, {what}, "
        f"h = {h:g} s{delay} ({unit})"
    )
    print(f"{'method':26} {'study MSE':>11} {'best MSE':>11}  best settings (study settings)")
    for r in results:
        late = f", {r.delay_s * 1e3:g} ms late" if r.delay_s else ""
        best = f"{r.mse:11.4e}" if r.found else f"{'none':>11}"
        print(
            f"{r.method:26} {r.default_mse:11.4e} {best}  {tune_mod.param_text(r.settings)}"
            f"{late} ({tune_mod.param_text(r.default_params)}; {r.evaluations} runs, "
            f"{r.wall_s:.1f} s)"
        )
        if not r.found:
            print("    no setting in the box explains the target: left out of the config")
        for note in r.edges:
            print(f"    {note}")
    runs = sum(r.evaluations for r in results)
    wall = sum(r.wall_s for r in results)
    print(
        f"{runs} runs in {wall:.1f} s; {dead} dead candidate(s) rejected (R^2 < "
        f"{tune_mod.DEAD_R2:.0%} or an output that barely moves)"
    )
    header = (
        f"derivscope tune: {args.quantity} MSE vs {ref_text}, {what}, h = {h:g} s{delay}\n"
        "load with: derivscope serve --config THIS_FILE"
    )
    Path(args.out).write_text(tune_mod.config_toml(results, header))
    print(f"wrote {args.out} (derivscope serve --config {args.out})")
    return 0


def analyze(args: argparse.Namespace) -> int:
    import csv
    from pathlib import Path

    import numpy as np

    from . import analyze as analyze_mod
    from . import study as study_mod

    if not args.methods and not args.config:
        args.methods = ["all"]  # the analysis ranks every registered method by default
    cfg = service_config(args)
    for m in cfg.methods:
        estimators_check(m, args.h)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    nyq = 0.5 / args.h
    freqs = np.geomspace(args.fmin, min(args.fmax, 0.9 * nyq), 60)
    resp = [analyze_mod.response(m, args.h, freqs, args.f) for m in cfg.methods]
    spec = study_mod.RunSpec(
        h=args.h,
        f=args.f,
        duration=args.duration,
        start=cfg.steady_start,
        seed=args.seed,
        methods=cfg.methods,
        bench=check_periods(args.h, rig_description(args)),
    )
    _, rig_rows, _ = study_mod.run_one(spec)
    mse = {(r["method"], r["quantity"], r["reference"]): r["mse"] for r in rig_rows}
    rows = []
    for r in resp:
        name = r["velocity"].method
        row = {"method": name, "linear": not r["velocity"].measured}
        for q in analyze_mod.QUANTITIES:
            row[f"{q}_cutoff_hz"] = r[q].cutoff()
            row[f"{q}_peak_db"] = r[q].peak_db()
            row[f"{q}_group_delay_s"] = r[q].group_delay(args.f)
            row[f"{q}_noise_gain"] = r[q].noise_gain
            for ref in ("truth", "analytic"):
                row[f"{q}_mse_{ref}"] = mse[(name, q, ref)]
        rows.append(row)
    rows.sort(key=lambda x: x[f"{args.rank_by}_mse_truth"])
    with (out / "analysis.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    analyze_mod.plot(resp, out / "response.png", [m.name for m in cfg.methods])
    print(
        f"operating point: f = {args.f:g} Hz, h = {args.h:g} s; ranked by {args.rank_by} "
        "MSE vs truth on the rig; delay = group delay at f relative to the ideal "
        "differentiator; noise = output STD per unit input noise STD"
    )
    head = f"{'#':>2} {'method':26}" + "".join(
        f" {q[:3] + '. ' + k:>14}"
        for q in analyze_mod.QUANTITIES
        for k in ("fc (Hz)", "delay (ms)", "noise", "MSE truth")
    )
    print(head)
    for i, r in enumerate(rows, 1):
        cells = ""
        for q in analyze_mod.QUANTITIES:
            cells += (
                f" {r[q + '_cutoff_hz']:14.3g} {r[q + '_group_delay_s'] * 1e3:14.3g}"
                f" {r[q + '_noise_gain']:14.3g} {r[q + '_mse_truth']:14.3e}"
            )
        tag = "" if r["linear"] else " *"
        print(f"{i:>2} {r['method'] + tag:26}{cells}")
    print("* nonlinear: measured on 0.04 m sines and 5 um noise (amplitude-dependent)")
    print(f"wrote {out / 'analysis.csv'} and {out / 'response.png'}")
    return 0
