"""Command-line pieces shared by several commands: option groups, the sample source and
the service configuration they describe, and a signal-safe stop flag."""

from __future__ import annotations

import argparse
import sys

from .core.feedback import FEEDBACK_TRUTH, parse_feedback


def control_h_arg(text: str) -> float | str:
    """``--control-h``: the control period in s, or ``same`` (the controller runs at the
    sampling period ``h``: the coupled experiment)."""
    if text.strip().lower() == "same":
        return "same"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds or 'same', got {text!r}") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"control period must be > 0 s, got {text!r}")
    return value


def add_plant_arguments(g) -> None:
    """The simulated bench: ``--rig-config``, ``--control-law``, ``--control-h`` and the
    sensor; a flag given overrides the rig file's value."""
    from plant.params import CONTROL_LAWS
    from plant.simulation import CONTROL_H

    g.add_argument(
        "--rig-config",
        default=None,
        metavar="FILE",
        help="a rig description (TOML; `derivscope rig --print-config` writes the default)",
    )
    g.add_argument(
        "--control-law",
        choices=CONTROL_LAWS,
        default=None,
        help="the plant's position controller (adaptive_twisting, the study's, default; "
        "twisting: fixed gains; plestan2010)",
    )
    g.add_argument(
        "--control-h",
        type=control_h_arg,
        default=None,
        metavar="S|same",
        help=f"the plant's control period, s ({CONTROL_H:g}); h must be a multiple of it; "
        "'same': the controller runs at h",
    )
    g.add_argument("--noise", type=float, default=None, help="sensor noise STD, m (5e-6)")
    g.add_argument("--bias", type=float, default=None, help="sensor bias, m (0)")
    g.add_argument("--bits", type=int, default=None, help="sensor ADC bits over the stroke (16)")


def rig_description(args: argparse.Namespace, path: str | None = None):
    """The bench ``path`` (or ``--rig-config``, or the default) describes, with the
    command line's flags applied over it."""
    import dataclasses

    from plant import rig_file

    path = path or getattr(args, "rig_config", None)
    d = rig_file.load(path) if path else rig_file.RigDescription()
    sensor = {  # a flag is checked as the file's key is: same unit, same range
        key: rig_file.checked("sensor", key, v, f"{flag}: ")
        for flag, key in (("--noise", "noise_std"), ("--bias", "bias"), ("--bits", "bits"))
        if (v := getattr(args, flag[2:], None)) is not None
    }
    if sensor:
        d = dataclasses.replace(d, sensor=dataclasses.replace(d.sensor, **sensor))
    law = getattr(args, "control_law", None)
    if law is not None:
        d = dataclasses.replace(d, controller=dataclasses.replace(d.controller, law=law))
    ch = getattr(args, "control_h", None)
    if ch is not None:
        if ch != "same":
            ch = rig_file.checked(None, "control_h", ch, "--control-h: ")
        d = dataclasses.replace(d, control_h=None if ch == "same" else ch)
    d.sensor.validate()
    d.controller.validate()
    return d


def check_periods(h: float, bench):
    """``bench`` if a stream at ``h`` fits its control period; else the error names the
    rig file (if any)."""
    from plant.simulation import control_steps

    if not (isinstance(h, int | float) and 0 < h < float("inf")):
        return bench  # the source names a bad h itself
    try:
        control_steps(h, bench.control_h if bench.control_h is not None else h)
    except ValueError as exc:
        raise ValueError(f"{bench.source}: {exc}" if bench.source else str(exc)) from None
    return bench


def rig_count_and_files(args: argparse.Namespace) -> tuple[int, list[str]]:
    """``--rigs N`` or ``--rigs FILE ...`` (one rig per description file)."""
    items = [str(x) for x in (args.rigs if isinstance(args.rigs, list) else [args.rigs])]
    if len(items) == 1 and items[0].lstrip("-").isdigit():
        n = int(items[0])
        if not 1 <= n <= 1000:
            raise ValueError(f"--rigs must be in [1, 1000], got {n}")
        return n, []
    if any(x.lstrip("-").isdigit() for x in items):
        raise ValueError("--rigs takes a number of rigs or rig description files, not both")
    if len(items) > 1000:
        raise ValueError(f"--rigs: at most 1000 rig files, got {len(items)}")
    return len(items), items


def make_source(args: argparse.Namespace):
    """The sample source the rig options describe."""
    from plant import sources

    duration = None if args.duration is None or args.duration <= 0 else args.duration
    if args.source == "replay":
        if not args.file:
            raise ValueError("--source replay needs --file FILE (.csv or .parquet)")
        return sources.ReplaySource(path=args.file, rig_id=args.rig_id)
    if args.source == "stdin":
        from plant.pipe_source import PipeSource

        say = lambda m: print(f"derivscope rig: {m}", file=sys.stderr, flush=True)  # noqa: E731
        return PipeSource(args.h, getattr(args, "format", "csv"), args.rig_id, log=say)
    count, files = rig_count_and_files(args)
    if files and getattr(args, "rig_config", None):
        raise ValueError("--rig-config describes every rig: give it or --rigs FILE ..., not both")
    if files and args.source != "rig":
        raise ValueError(f"--rigs FILE ... describes simulated benches, not --source {args.source}")
    first = getattr(args, "first_rig", 0)
    common = dict(h=args.h, f=args.f, A=args.amplitude, duration=duration, seed=args.seed)
    if args.source == "reference":
        sensor = rig_description(args).sensor
        return sources.ReferenceSource(**common, rigs=count, sensor=sensor, first_rig=first)

    benches = [check_periods(args.h, rig_description(args, f)) for f in files or [None]]
    flag = getattr(args, "feedback", None)

    def rigs(bench, n: int, first_rig: int):
        spec, where = bench.feedback, f"{bench.source}: feedback: "
        if flag:  # the command line's over the file's
            spec, where = " ".join(flag), "--feedback: "
        loop = {}
        if spec:
            control_h = bench.control_h if bench.control_h is not None else args.h
            name, est = parse_feedback(spec, control_h, where)
            loop = dict(feedback_name=name, feedback=est)
        return sources.simulated_rig(bench, **common, rigs=n, first_rig=first_rig, **loop)

    if not files:
        return rigs(benches[0], count, first)
    return sources.Lab([rigs(b, 1, first + i) for i, b in enumerate(benches)])


def add_source_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("source")
    g.add_argument("--source", choices=["rig", "reference", "replay", "stdin"], default="rig")
    g.add_argument(
        "--format",
        choices=["csv", "jsonl"],
        default="csv",
        help="stdin: csv with a header (t,y[,analytic_y,...]) or one JSON object a line",
    )
    g.add_argument("--file", default=None, help="replay: a .csv or .parquet recording")
    g.add_argument("--rig-id", default=None, help="replay, stdin: rig id (the file's stem; stdin)")
    g.add_argument("--h", type=float, default=1e-3, help="sampling period, s (default 0.001)")
    g.add_argument("--f", type=float, default=0.5, help="reference frequency, Hz (default 0.5)")
    g.add_argument("--duration", type=float, default=20.0, help="s; 0 = endless (default 20)")
    g.add_argument("--seed", type=int, default=0, help="sensor noise seed (rig i: seed + i)")
    g.add_argument(
        "--rigs",
        nargs="+",
        default=["1"],
        metavar="N|FILE",
        help="number of rigs rig0..rig{N-1}, or rig description files (one rig each)",
    )
    g.add_argument("--first-rig", type=int, default=0, help="number of the first rig (rig{K}..; 0)")
    g.add_argument("--amplitude", type=float, default=0.04, help="reference amplitude, m (0.04)")
    g.add_argument(
        "--feedback",
        nargs="+",
        default=None,
        metavar="METHOD [P=V]",
        help="close the rig's position loop through the sensor and this differentiator "
        "(e.g. sliding_mode L=20) at the control period, and publish what the loop did; "
        f"'{FEEDBACK_TRUTH}': the true-state controller (the idealised case, the default) "
        "with its loop published",
    )
    add_plant_arguments(g)


def service_config(args: argparse.Namespace):
    """The :class:`~service.core.config.ServiceConfig` the options describe."""
    from .core import config

    return config.load(
        args.config,
        methods=args.methods,
        params=args.param,
        name=getattr(args, "name", None),
        group=getattr(args, "group", None),
        max_rigs=getattr(args, "max_rigs", None),
        max_payload=getattr(args, "max_payload", None),
        queue_messages=getattr(args, "queue_messages", None),
        queue_bytes=getattr(args, "queue_bytes", None),
        record_rate=getattr(args, "record_rate", None),
        max_gather=getattr(args, "max_gather", None),
        smoothed_window=getattr(args, "smoothed_window", None),
        metrics_window=args.window,
        steady_start=args.steady_start,
        metrics_rate=args.metrics_rate,
        log_interval=args.log_interval,
    )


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
        "--param",
        action="append",
        default=[],
        metavar="METHOD.PARAM=VALUE",
        help="a method parameter, e.g. sliding_mode.L=20 (repeatable)",
    )
    g.add_argument("--window", type=float, default=None, help="rolling metrics window, s (5)")
    g.add_argument(
        "--smoothed-window",
        type=float,
        default=None,
        metavar="S",
        help="the smoothed reference's zero-phase fit window, s (0.02; its delay is half)",
    )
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
        help="s of sample time between Rerun batches (0.1; raised with many rigs)",
    )


def estimators_check(m, h: float) -> None:
    """ValueError naming the method when it cannot run at ``h``."""
    import estimators

    try:
        estimators.create(m.method, h, **m.params)
    except ValueError as exc:
        raise ValueError(f"method {m.name!r} at h = {h:g} s: {exc}") from None
