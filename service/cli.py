"""The `derivscope` command line: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import signal
import sys
import threading


def _bench(args: argparse.Namespace) -> int:
    if args.what == "estimators":
        from . import bench_estimators

        rows = bench_estimators.run(args.methods, samples=args.samples, repeat=args.repeat)
        print(bench_estimators.report(rows, args.json))
    elif args.what == "service":
        from . import bench_service

        rows = bench_service.run(seconds=args.seconds)
        print(bench_service.report(rows, args.json))
    else:
        from plant import bench

        rows = bench.run(rig_counts=args.rigs, seconds=args.seconds)
        print(bench.report(rows, args.json))
    return 0


def _stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (so commands flush and close, then exit)."""
    stop = threading.Event()

    def handler(signum, frame):  # noqa: ARG001
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def make_source(args: argparse.Namespace):
    """The sample source the rig options describe."""
    from plant import sources

    duration = None if args.duration is None or args.duration <= 0 else args.duration
    if args.source == "replay":
        if not args.file:
            raise ValueError("--source replay needs --file FILE (.csv or .parquet)")
        return sources.ReplaySource(path=args.file, rig_id=args.rig_id)
    if not 1 <= args.rigs <= 1000:
        raise ValueError(f"--rigs must be in [1, 1000], got {args.rigs}")
    from plant.params import SensorParams

    sensor = SensorParams(bits=args.bits, noise_std=args.noise, bias=args.bias)
    cls = sources.SimulatedRig if args.source == "rig" else sources.ReferenceSource
    return cls(h=args.h, f=args.f, A=args.amplitude, duration=duration, seed=args.seed,
               rigs=args.rigs, sensor=sensor)  # fmt: skip


def add_source_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("source")
    g.add_argument("--source", choices=["rig", "reference", "replay"], default="rig")
    g.add_argument("--file", default=None, help="replay: a .csv or .parquet recording")
    g.add_argument("--rig-id", default=None, help="replay: rig id (default: the file's stem)")
    g.add_argument("--h", type=float, default=1e-3, help="sampling period, s (default 0.001)")
    g.add_argument("--f", type=float, default=0.5, help="reference frequency, Hz (default 0.5)")
    g.add_argument("--duration", type=float, default=20.0, help="s; 0 = endless (default 20)")
    g.add_argument("--seed", type=int, default=0, help="sensor noise seed (rig i: seed + i)")
    g.add_argument("--rigs", type=int, default=1, help="number of rigs rig0..rig{N-1}")
    g.add_argument("--amplitude", type=float, default=0.04, help="reference amplitude, m (0.04)")
    g.add_argument("--noise", type=float, default=5e-6, help="sensor noise STD, m (5e-6)")
    g.add_argument("--bias", type=float, default=0.0, help="sensor bias, m (0)")
    g.add_argument("--bits", type=int, default=16, help="sensor ADC bits over the stroke (16)")


def _rig(args: argparse.Namespace) -> int:
    from plant.publisher import check_pacing, publish

    from . import zenoh_session

    source = make_source(args)
    check_pacing(args.batch, args.speed)  # before any session or signal handler
    stop = _stop_on_signals()
    session = zenoh_session.open_session(zenoh_session.config_from_args(args))
    try:
        wait = float("inf") if args.wait is None else args.wait
        stats = publish(source, session, batch=args.batch, speed=args.speed, stop=stop, wait=wait)
    finally:
        session.close()
    print(
        f"published {stats.samples} samples x {len(source.rig_ids)} rig(s) in "
        f"{stats.messages} messages over {stats.elapsed:.2f} s "
        f"(worst lag {stats.max_lag * 1e3:.1f} ms)",
        file=sys.stderr,
    )
    return 0


def _service_config(args: argparse.Namespace):
    from . import config

    return config.load(
        args.config, methods=args.methods, params=args.param, name=getattr(args, "name", None),
        max_rigs=getattr(args, "max_rigs", None), max_payload=getattr(args, "max_payload", None),
        metrics_window=args.window, steady_start=args.steady_start,
        metrics_rate=args.metrics_rate, log_interval=args.log_interval,
    )  # fmt: skip


def add_service_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("estimators and metrics")
    g.add_argument("--config", default=None, metavar="FILE", help="TOML service config")
    g.add_argument(
        "--methods",
        nargs="+",
        default=None,
        help="methods to run: names, 'study' (the default) or 'all'",
    )
    g.add_argument(
        "--param", action="append", default=[], metavar="METHOD.PARAM=VALUE",
        help="a method parameter, e.g. sliding_mode.L=20 (repeatable)",
    )  # fmt: skip
    g.add_argument("--window", type=float, default=None, help="rolling metrics window, s (5)")
    g.add_argument(
        "--steady-start",
        "--start",
        dest="steady_start",
        type=float,
        default=None,
        help="steady state (metrics) from this sample time, s (5)",
    )
    g.add_argument(
        "--metrics-rate",
        type=float,
        default=None,
        help="metrics messages per s of sample time (10)",
    )
    g.add_argument(
        "--log-interval",
        type=float,
        default=None,
        help="s of sample time between Rerun batches (0.1)",
    )


def _serve(args: argparse.Namespace) -> int:
    from viewer.blueprint import attach_blueprint

    from . import zenoh_session
    from .app import Service
    from .recorder import Recorder, open_recording

    cfg = _service_config(args)
    stop = _stop_on_signals()
    rec, _ = open_recording(args.rrd, args.viewer, args.serve is not None,
                            serve_port=args.serve or 9876, bind=args.bind)  # fmt: skip
    recorder = Recorder(rec, [m.name for m in cfg.methods], cfg.log_interval)
    live = args.viewer is not None or args.serve is not None
    # live viewers scroll over the last --live-window s; a file alone opens on its range
    attach_blueprint(recorder, live_window=args.live_window if live else None)
    session = zenoh_session.open_session(zenoh_session.config_from_args(args))
    interval = args.status_interval
    if interval is None:
        interval = 5.0 if sys.stderr.isatty() else 30.0
    service = Service(cfg, session, recorder, status_interval=interval).start()
    print(
        f"derivscope serve: {', '.join(service.method_names)}; Zenoh "
        f"{zenoh_session.endpoints_text(args)}; status on "
        f"derivscope/service/{cfg.name}/status. Ctrl-C to stop.",
        file=sys.stderr,
    )
    try:
        stop.wait()
    finally:
        service.stop()
        session.close()
        print(service.status_line(), file=sys.stderr)
    return 0


def _demo(args: argparse.Namespace) -> int:
    from . import demo

    cfg = _service_config(args)
    source = make_source(args)
    result = demo.run(source, cfg, rrd=args.rrd, batch=args.batch, speed=args.speed)
    end = (source.total or 0) * source.h
    print(demo.table(result.metrics, cfg.steady_start, end))
    s = result.status
    lat = s["latency_ms"] or {"p50": float("nan"), "p99": float("nan")}
    note = " (mostly queueing: --speed 0 publishes flat out)" if args.speed == 0 else ""
    print(
        f"\n{s['samples_in']} samples in {s['messages_in']} messages, {s['estimates_out']} "
        f"estimate messages out, rejected {sum(s['rejected'].values())}, latency p50 "
        f"{lat['p50']:.2f} ms p99 {lat['p99']:.2f} ms{note}"
    )
    print(f"recording: {result.path}\nopen it with: derivscope view {result.path}")
    return 0 if result.complete else 1


def _view(args: argparse.Namespace) -> int:
    from viewer import view

    return view.main(args)


def _study(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from plant.params import SensorParams

    from . import study, study_report

    cfg = _service_config(args)
    for h in args.h:
        for m in cfg.methods:  # every method must run at every h of the grid
            estimators_check(m, h)
    sensor = SensorParams(bits=args.bits, noise_std=args.noise)
    sensor.validate()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    specs = [
        study.RunSpec(h=h, f=f, duration=args.duration, start=cfg.steady_start, seed=args.seed,
                      source=args.source, methods=cfg.methods, sensor=sensor)
        for h in args.h for f in args.f
    ]  # fmt: skip
    trace_f = min(args.f, key=lambda f: abs(f - 0.5))
    t0 = time.perf_counter()
    rows, traces = study.run_grid(specs, keep=lambda s: s.f == trace_f, workers=args.workers)
    t_grid = time.perf_counter() - t0
    names = [m.name for m in cfg.methods]
    files = [study.write_csv(out / "metrics.csv", rows, study.METRIC_COLUMNS)]
    sens = study.sensitivity(rows, min(args.h), max(args.h)) if len(args.h) > 1 else []
    if sens:
        files.append(study.write_csv(out / "sensitivity.csv", sens, study.SENSITIVITY_COLUMNS))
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
    md = study_report.summary_markdown(rows, sens, names, args.h, args.f, cfg.steady_start,
                                       args.duration)  # fmt: skip
    (out / "summary.md").write_text(md)
    files.append(out / "summary.md")
    print(f"{len(specs)} runs in {t_grid:.1f} s ({args.workers or 'all'} workers); wrote:")
    for f in files:
        print(f"  {f}")
    return 0


def _tune(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    import estimators

    from . import tune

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
    signals = {"truth": b.truth, "analytic": b.reference}
    ref = args.reference
    if ref == "auto":
        ref = "truth" if b.truth is not None else "analytic" if b.reference else "smoother"
    if ref == "smoother":
        target = tune.smoother_target(b.y, h, args.quantity, args.smoother_window)
    elif signals[ref] is None:
        raise ValueError(f"--reference {ref}: the {what} has no {ref} signal (use smoother)")
    else:
        target = getattr(signals[ref], key)
    start = min(args.start, t[-1] / 2)
    sel = t >= start
    methods = estimators.expand(args.methods or ["all"])
    results = []
    for m in methods:
        obj = tune.Objective(b.y, h, target, args.quantity, sel, m)
        bounds = tune.search_bounds(m, h, len(t), int(np.argmax(sel)))
        results.append(tune.tune_method(obj, bounds))
    unit = "(m/s)^2" if args.quantity == "velocity" else "(m/s^2)^2"
    print(f"{args.quantity} MSE vs {ref} over [{start:g}, {t[-1] + h:g}] s, {what}, "
          f"h = {h:g} s ({unit})")  # fmt: skip
    print(f"{'method':26} {'study MSE':>11} {'best MSE':>11}  best settings (study settings)")
    for r in results:
        print(f"{r.method:26} {r.default_mse:11.4e} {r.mse:11.4e}  {tune.param_text(r.params)} "
              f"({tune.param_text(r.default_params)}; {r.evaluations} runs)")  # fmt: skip
    header = (f"derivscope tune: {args.quantity} MSE vs {ref}, {what}, h = {h:g} s\n"
              "load with: derivscope serve --config THIS_FILE")  # fmt: skip
    Path(args.out).write_text(tune.config_toml(results, header))
    print(f"wrote {args.out} (derivscope serve --config {args.out})")
    return 0


def _analyze(args: argparse.Namespace) -> int:
    import csv
    from pathlib import Path

    import numpy as np

    from . import analyze, study

    if not args.methods and not args.config:
        args.methods = ["all"]  # the analysis ranks every registered method by default
    cfg = _service_config(args)
    for m in cfg.methods:
        estimators_check(m, args.h)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    nyq = 0.5 / args.h
    freqs = np.geomspace(args.fmin, min(args.fmax, 0.9 * nyq), 60)
    resp = [analyze.response(m, args.h, freqs, args.f) for m in cfg.methods]
    spec = study.RunSpec(h=args.h, f=args.f, duration=args.duration, start=cfg.steady_start,
                         seed=args.seed, methods=cfg.methods)  # fmt: skip
    _, rig_rows, _ = study.run_one(spec)
    mse = {(r["method"], r["quantity"], r["reference"]): r["mse"] for r in rig_rows}
    rows = []
    for r in resp:
        name = r["velocity"].method
        row = {"method": name, "linear": not r["velocity"].measured}
        for q in analyze.QUANTITIES:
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
    analyze.plot(resp, out / "response.png", [m.name for m in cfg.methods])
    print(f"operating point: f = {args.f:g} Hz, h = {args.h:g} s; ranked by {args.rank_by} "
          "MSE vs truth on the rig; delay = group delay at f relative to the ideal "
          "differentiator; noise = output STD per unit input noise STD")  # fmt: skip
    head = f"{'#':>2} {'method':26}" + "".join(
        f" {q[:3] + '. ' + k:>14}" for q in analyze.QUANTITIES
        for k in ("fc (Hz)", "delay (ms)", "noise", "MSE truth"))  # fmt: skip
    print(head)
    for i, r in enumerate(rows, 1):
        cells = ""
        for q in analyze.QUANTITIES:
            cells += (f" {r[q + '_cutoff_hz']:14.3g} {r[q + '_group_delay_s'] * 1e3:14.3g}"
                      f" {r[q + '_noise_gain']:14.3g} {r[q + '_mse_truth']:14.3e}")  # fmt: skip
        tag = "" if r["linear"] else " *"
        print(f"{i:>2} {r['method'] + tag:26}{cells}")
    print("* nonlinear: measured on 0.04 m sines and 5 um noise (amplitude-dependent)")
    print(f"wrote {out / 'analysis.csv'} and {out / 'response.png'}")
    return 0


def estimators_check(m, h: float) -> None:
    import estimators

    try:
        estimators.create(m.method, h, **m.params)
    except ValueError as exc:
        raise ValueError(f"method {m.name!r} at h = {h:g} s: {exc}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="derivscope", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    b = sub.add_parser("bench", help="measure throughput (prints figures)")
    b.add_argument("what", choices=["estimators", "rig", "service"])
    b.add_argument("--json", action="store_true", help="one JSON object per line")
    b.add_argument("--methods", nargs="+", default=None, help="estimators: methods to run")
    b.add_argument("--samples", type=int, default=1_000_000, help="estimators: batch length")
    b.add_argument("--repeat", type=int, default=5, help="estimators: best of N")
    b.add_argument("--rigs", type=int, nargs="+", default=[1, 20], help="rig: rig counts")
    b.add_argument("--seconds", type=float, default=5.0, help="rig, service: seconds")
    b.set_defaults(func=_bench)

    from .zenoh_session import SERVICE_ENDPOINT, add_arguments

    r = sub.add_parser("rig", help="stream a (simulated or replayed) rig over Zenoh")
    add_source_arguments(r)
    r.add_argument("--batch", type=int, default=10, help="samples per message (default 10)")
    r.add_argument("--speed", type=float, default=1.0, help="x real time; 0 = flat out")
    r.add_argument(
        "--wait", type=float, default=None,
        help="seconds to wait for a subscriber before the first sample (default: until one)",
    )  # fmt: skip
    add_arguments(r, listen=[], connect=[SERVICE_ENDPOINT])
    r.set_defaults(func=_rig)

    s = sub.add_parser("serve", help="the estimator service: Zenoh in, Zenoh and Rerun out")
    add_service_arguments(s)
    g = s.add_argument_group("rerun sinks (combinable; default: a .rrd file)")
    g.add_argument("--rrd", default=None, metavar="FILE", help="write a recording")
    g.add_argument(
        "--viewer",
        default=None,
        metavar="URL",
        help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    g.add_argument(
        "--serve",
        nargs="?",
        type=int,
        const=9876,
        default=None,
        metavar="PORT",
        help="host a gRPC server viewers can join late (default port 9876)",
    )
    g.add_argument("--bind", default="127.0.0.1", help="address --serve binds (127.0.0.1)")
    g.add_argument(
        "--live-window", type=float, default=10.0, help="s of sample time a live viewer shows (10)"
    )
    s.add_argument("--name", default=None, help="service name in the status key")
    s.add_argument("--max-rigs", type=int, default=None, help="cap on rigs served (64)")
    s.add_argument("--max-payload", type=int, default=None, help="cap on a message, bytes")
    s.add_argument(
        "--status-interval",
        type=float,
        default=None,
        help="seconds between status lines on stderr (0: none)",
    )
    add_arguments(s, listen=[SERVICE_ENDPOINT], connect=[])
    s.set_defaults(func=_serve)

    d = sub.add_parser("demo", help="rig + service on loopback, a recording and a summary")
    add_source_arguments(d)
    add_service_arguments(d)
    d.add_argument("--rrd", default="demo.rrd", help="recording to write (demo.rrd)")
    d.add_argument("--batch", type=int, default=10, help="samples per message (10)")
    d.add_argument("--speed", type=float, default=0.0, help="x real time; 0 = flat out")
    d.set_defaults(func=_demo)

    v = sub.add_parser("view", help="open a recording or a live stream with the dashboard")
    v.add_argument("target", nargs="?", default=None, help="FILE.rrd or a rerun+http URL")
    v.add_argument(
        "--connect",
        default=None,
        metavar="URL",
        help="join a serving service, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    v.add_argument("--web", action="store_true", help="serve the web viewer instead")
    v.add_argument("--web-port", type=int, default=None, help="web viewer port (free one)")
    v.add_argument("--bind", default="127.0.0.1", help="address the web viewer binds")
    v.add_argument(
        "--live-window",
        type=float,
        default=None,
        help=f"scrolling window of a live view, s (live default {10.0:g})",
    )
    v.add_argument(
        "--save-blueprint",
        default=None,
        metavar="FILE.rbl",
        help="write the dashboard blueprint and exit",
    )
    v.add_argument("--rigs", nargs="+", default=None, help="rigs for --save-blueprint")
    v.set_defaults(func=_view)

    st = sub.add_parser("study", help="the study's comparison protocol on the simulated rig")
    add_service_arguments(st)
    st.add_argument("--out", default="study", help="output folder (study/)")
    st.add_argument("--h", type=float, nargs="+", default=[1e-3, 5e-3], help="s (1e-3 5e-3)")
    st.add_argument("--f", type=float, nargs="+", default=[round(0.1 * k, 1) for k in
                    range(1, 11)], help="Hz (0.1 .. 1.0)")  # fmt: skip
    st.add_argument("--duration", type=float, default=20.0, help="s per run (20)")
    st.add_argument("--seed", type=int, default=0)
    st.add_argument(
        "--source",
        choices=["rig", "reference"],
        default="rig",
        help="reference: no dynamics, separates estimation from tracking error",
    )
    st.add_argument("--workers", type=int, default=None, help="processes (one per core)")
    st.add_argument("--noise", type=float, default=5e-6, help="sensor noise STD, m (5e-6)")
    st.add_argument("--bits", type=int, default=16, help="sensor ADC bits over the stroke (16)")
    st.set_defaults(func=_study)

    tu = sub.add_parser("tune", help="search each method's parameters for the least MSE")
    add_source_arguments(tu)
    tu.add_argument("--quantity", choices=["velocity", "acceleration"], default="velocity")
    tu.add_argument(
        "--reference",
        choices=["auto", "truth", "analytic", "smoother"],
        default="auto",
        help="auto: truth, else analytic, else smoother",
    )
    tu.add_argument(
        "--smoother-window",
        type=float,
        default=0.1,
        help="s, the non-causal Savitzky-Golay reference's window (0.1)",
    )
    tu.add_argument("--start", type=float, default=5.0, help="score from, s (5)")
    tu.add_argument("--methods", nargs="+", default=None, help="names, study, all (default)")
    tu.add_argument("--out", default="tuned.toml", help="config file to write (tuned.toml)")
    tu.set_defaults(func=_tune)

    an = sub.add_parser("analyze", help="frequency response, delay, noise gain, ranking")
    add_service_arguments(an)
    an.add_argument("--h", type=float, default=1e-3, help="sampling period, s (1e-3)")
    an.add_argument("--f", type=float, default=0.5, help="operating frequency, Hz (0.5)")
    an.add_argument("--fmin", type=float, default=0.05, help="Hz (0.05)")
    an.add_argument("--fmax", type=float, default=200.0, help="Hz (200, capped below Nyquist)")
    an.add_argument("--duration", type=float, default=20.0, help="rig run, s (20)")
    an.add_argument("--seed", type=int, default=0)
    an.add_argument("--rank-by", choices=["velocity", "acceleration"], default="velocity")
    an.add_argument("--out", default="analysis", help="output folder (analysis/)")
    an.set_defaults(func=_analyze)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `derivscope` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:
        print(f"derivscope: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
