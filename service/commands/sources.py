"""The sample source a command's options describe (:func:`make_source`): the simulated
bench (:func:`rig_description`, its rig files and flags), the analytic reference, or a
real rig's log replayed or piped in."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from .arg_types import MAX_RIGS
from .options import DAQ_FLAGS, UsageError


def rig_description(args: argparse.Namespace, path: str | None = None):
    """The bench ``path`` (or ``--rig-config``, or the default) describes, with the
    command line's flags (checked at parse time) applied over it."""
    from plant import rig_file

    path = path or getattr(args, "rig_config", None)
    d = rig_file.load(path) if path else rig_file.RigDescription()
    sensor = {
        key: v
        for flag, key in (("noise", "noise_std"), ("bias", "bias"), ("bits", "bits"))
        if (v := getattr(args, flag, None)) is not None
    }
    if sensor:
        d = dataclasses.replace(d, sensor=dataclasses.replace(d.sensor, **sensor))
    daq = {
        key: v
        for flag, key in DAQ_FLAGS.items()
        if (v := getattr(args, flag, None)) is not None and not isinstance(v, list)
    }
    if daq:
        d = dataclasses.replace(d, daq=dataclasses.replace(d.daq, **daq))
        try:
            d.daq.validate()
        except ValueError as exc:  # a flag with the file's other key, or alone
            where = f" over {d.source}'s [daq]" if d.source else ""
            raise UsageError(f"--pause-every/--pause-length{where}: {exc}") from None
    law = getattr(args, "control_law", None)
    if law is not None:
        d = dataclasses.replace(d, controller=dataclasses.replace(d.controller, law=law))
    ch = getattr(args, "control_h", None)
    if ch is not None:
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
        return int(items[0]), []
    if any(x.lstrip("-").isdigit() for x in items):
        raise UsageError("--rigs takes a number of rigs or rig description files, not both")
    if len(items) > MAX_RIGS:
        raise UsageError(f"--rigs: at most {MAX_RIGS} rig files, got {len(items)}")
    return len(items), items


def make_source(args: argparse.Namespace):
    """The sample source the rig options describe."""
    from plant import sources

    duration = None if args.duration is None or args.duration <= 0 else args.duration
    given = [f"--{f.replace('_', '-')}" for f in DAQ_FLAGS if getattr(args, f, None) is not None]
    if given and args.source not in ("rig", "reference"):
        raise UsageError(
            f"{', '.join(given)}: the simulated DAQ's clock (--source rig or reference), "
            f"not --source {args.source}, whose samples bring their own times"
        )
    if args.source in ("replay", "stdin"):
        return _log_source(args)
    named = getattr(args, "rig_id", None)
    if named is not None and named != f"rig{getattr(args, 'first_rig', 0)}":
        raise UsageError(
            f"--rig-id {named}: it names a replayed or piped rig; --source {args.source}'s "
            "rigs are rig<N> from --first-rig N"
        )
    count, files = rig_count_and_files(args)
    if files and getattr(args, "rig_config", None):
        raise UsageError("--rig-config describes every rig: give it or --rigs FILE ..., not both")
    if files and args.source != "rig":
        raise UsageError(f"--rigs FILE ... describes simulated benches, not --source {args.source}")
    first = getattr(args, "first_rig", 0)
    common = dict(h=args.h, f=args.f, A=args.amplitude, duration=duration, seed=args.seed)
    if args.source == "reference":
        bench = rig_description(args)
        return sources.ReferenceSource(
            **common, rigs=count, sensor=bench.sensor, daq=bench.daq, first_rig=first
        )
    benches = [check_periods(args.h, rig_description(args, f)) for f in files or [None]]
    flag = getattr(args, "feedback", None)
    loops = [_loop(args.h, b, flag) for b in benches]
    if not files:
        return sources.simulated_rig(benches[0], **common, rigs=count, first_rig=first, **loops[0])
    return sources.Lab(
        [
            sources.simulated_rig(b, **common, rigs=1, first_rig=first + i, **loop)
            for i, (b, loop) in enumerate(zip(benches, loops, strict=True))
        ]
    )


def _loop(h: float, bench, flag: list[str] | None) -> dict:
    """The closed loop of a simulated ``bench``: the command line's ``--feedback`` words
    over the rig file's ``feedback``; ``{}`` for the idealised controller."""
    from ..core.feedback import parse_feedback

    spec, where = bench.feedback, f"{bench.source}: feedback: "
    if flag:
        spec, where = " ".join(flag), "--feedback: "
    if not spec:
        return {}
    control_h = bench.control_h if bench.control_h is not None else h
    name, est = parse_feedback(spec, control_h, where)
    return dict(feedback_name=name, feedback=est)


def _log_source(args: argparse.Namespace):
    """A real rig's log, replayed (``--file``) or piped in (stdin), as the log options
    describe it; ``--h`` only if given (else the source infers it)."""
    from plant.log_reader import Delimiter, LogLayout, Units

    layout = LogLayout(
        getattr(args, "columns", None),
        Delimiter(getattr(args, "delimiter", Delimiter.AUTO)),
        getattr(args, "units", Units()),
    )
    h = args.h if getattr(args, "h_given", False) else None
    command = getattr(args, "command", None) or "rig"
    say = lambda m: print(f"derivscope {command}: {m}", file=sys.stderr, flush=True)  # noqa: E731
    if args.source == "replay":
        from plant.sources import ReplaySource

        if not args.file:
            raise UsageError("--source replay needs --file FILE (a text table or .parquet)")
        return ReplaySource(path=args.file, rig_id=args.rig_id, h=h, layout=layout, log=say)
    from plant.pipe_source import PipeSource

    return PipeSource(h, getattr(args, "format", "csv"), args.rig_id, log=say, layout=layout)
