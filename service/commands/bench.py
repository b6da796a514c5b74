"""`derivscope bench estimators|rig|service|tune|loop-tune|jitter|attack|export|recovery`:
each benchmark a sub-command with its own options (checked at parse time), its figures as a
text table, JSON lines (``--json``) or a markdown table (``--markdown``). The benches
themselves live in service/bench."""

from __future__ import annotations

import argparse
import dataclasses

from ..bench.report import Format, add_format_options
from ..bench.settings import (
    ATTACKS,
    NOISE_LEVELS,
    PROBLEMS,
    AttackBench,
    EstimatorsBench,
    ExportBench,
    JitterBench,
    LoopTuneBench,
    OfflineBench,
    RigBench,
    ServiceBench,
    TuneBench,
)
from .arg_types import at_least, between, port, positive, retire


def _words(values) -> str:
    return " ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in values)


def feedback_word(text: str) -> str:
    """One word of ``--feedback METHOD [P=V ...]`` (a quoted spec with spaces in it is
    refused: the method and each parameter are separate words, as in `rig`)."""
    if len(text.split()) > 1:
        words = " ".join(text.split())
        raise argparse.ArgumentTypeError(
            f"give the method and its parameters as separate words: --feedback {words}"
        )
    return text


def _estimators_parser(sub) -> None:
    d = EstimatorsBench()
    p = sub.add_parser(
        "estimators", allow_abbrev=False, help="throughput of every registered method"
    )
    p.add_argument(
        "--methods",
        nargs="+",
        default=list(d.methods),
        metavar="NAME",
        help=f"methods to run: names, all, study, delayed (default {_words(d.methods)})",
    )
    p.add_argument(
        "--samples",
        type=at_least(10_000, int),
        default=d.samples,
        help="one channel's batch length (default %(default)s)",
    )
    p.add_argument(
        "--repeat", type=positive(int), default=d.repeat, help="best of N (default %(default)s)"
    )
    add_format_options(p)


def _rig_parser(sub) -> None:
    d = RigBench()
    p = sub.add_parser(
        "rig", allow_abbrev=False, help="the simulation's speed as a multiple of real time"
    )
    p.add_argument(
        "--rigs",
        type=positive(int),
        nargs="+",
        default=list(d.rigs),
        metavar="N",
        help=f"rig counts, one run each (default {_words(d.rigs)})",
    )
    p.add_argument(
        "--seconds",
        type=positive(float),
        default=d.seconds,
        help=f"simulated s per run (default {d.seconds:g})",
    )
    p.add_argument(
        "--feedback",
        nargs="+",
        type=feedback_word,
        default=None,
        metavar=("METHOD", "P=V"),
        help="close the loop through the sensor and this differentiator at the control "
        "period, as `rig --feedback` (e.g. backward H=0.005)",
    )
    add_format_options(p)


def _service_parser(sub) -> None:
    d, off = ServiceBench(), OfflineBench()
    p = sub.add_parser(
        "service", allow_abbrev=False, help="the live service end to end (or the worker alone)"
    )
    p.add_argument(
        "--offline",
        action="store_true",
        help="the worker alone, without Zenoh or processes (with --seconds only)",
    )
    p.add_argument(
        "--seconds",
        type=positive(float),
        default=None,
        help=f"--offline: s of one 1 kHz rig's stream (default {off.seconds:g})",
    )
    g = p.add_argument_group("the live service (not with --offline)")
    g.add_argument(
        "--rigs",
        type=positive(int),
        nargs="+",
        default=None,
        metavar="N",
        help=f"the steps, rigs each (default {_words(d.steps)})",
    )
    g.add_argument(
        "--step-seconds",
        type=positive(float),
        default=None,
        help=f"s per step (default {d.step_seconds:g})",
    )
    g.add_argument(
        "--overload",
        type=positive(int),
        default=None,
        metavar="RIGS",
        help="only the overload run: RIGS rigs for --overload-seconds",
    )
    g.add_argument(
        "--overload-seconds",
        type=positive(float),
        default=None,
        help=f"the overload run, s (default {d.overload_seconds:g}: the RSS growth is also "
        "given over the last 60 s)",
    )
    g.add_argument(
        "--latency-only",
        action="store_const",
        const=True,
        default=None,
        help="only the latency run: one rig at batch 1 for --step-seconds (at least 20 s), "
        "its row with the service's own latency beside it",
    )
    g.add_argument(
        "--workers",
        type=at_least(1, int),
        default=None,
        metavar="N",
        help="each step a group: serve --workers N (a router and N members), after a "
        "kill -9 handover run",
    )
    g.add_argument("--out", default=None, help="folder for recordings and logs (a temp dir)")
    g.add_argument("--plot", default=None, metavar="PNG", help="a latency and CPU figure")
    for sink, what in (("foxglove", "a Foxglove WebSocket server"), ("mcap", "an MCAP file")):
        g.add_argument(
            f"--{sink}",
            action="store_const",
            const=True,
            default=None,
            help=f"serve --{sink} too: {what} beside the Rerun recording",
        )
    add_format_options(p)


def _tune_parser(sub) -> None:
    p = sub.add_parser(
        "tune", allow_abbrev=False, help="the tuner on PyNumDiff's problems, against its optimiser"
    )
    p.add_argument(
        "--problems",
        nargs="+",
        choices=PROBLEMS,
        default=list(PROBLEMS),
        metavar="NAME",
        help=f"PyNumDiff's problems to run: {_words(PROBLEMS)} (default all)",
    )
    p.add_argument(
        "--noise-levels",
        type=float,
        nargs="+",
        choices=NOISE_LEVELS,
        default=list(NOISE_LEVELS),
        metavar="STD",
        help=f"the std of the problems' white noise: PyNumDiff's levels {_words(NOISE_LEVELS)} "
        "(default both)",
    )
    retire(
        p,
        "--noise",
        "use --noise-levels (PyNumDiff's noise levels; --noise is metres of sensor noise "
        "elsewhere)",
    )
    p.add_argument(
        "--no-pynumdiff", action="store_true", help="skip PyNumDiff's own optimiser (faster)"
    )
    add_format_options(p)


def _loop_tune_parser(sub) -> None:
    d = LoopTuneBench()
    p = sub.add_parser(
        "loop-tune",
        allow_abbrev=False,
        help="each method tuned for the closed loop, its pick against the hand-picked and "
        "the true-state loop",
    )
    p.add_argument(
        "--methods",
        nargs="+",
        default=list(d.methods),
        metavar="NAME",
        help=f"registry names (default {_words(d.methods)})",
    )
    p.add_argument(
        "--workers",
        type=at_least(1, int),
        default=None,
        metavar="N",
        help="processes running candidates (default: one per core)",
    )
    add_format_options(p)


def _jitter_parser(sub) -> None:
    d = JitterBench()
    p = sub.add_parser(
        "jitter",
        allow_abbrev=False,
        help="each method on a free-running DAQ's samples against a perfect clock's",
    )
    p.add_argument(
        "--methods",
        nargs="+",
        default=list(d.methods),
        metavar="NAME",
        help=f"methods to run: names, all, study (default {_words(d.methods)}: every causal one)",
    )
    p.add_argument(
        "--jitter",
        type=between(0.0, 0.99),
        nargs="+",
        default=list(d.jitters),
        metavar="F",
        help=f"jitter levels, each step h (1 + F u) (default {_words(d.jitters)}; "
        f"{d.drop * 100:g} %% of the samples dropped at the non-zero ones)",
    )
    p.add_argument("--seed", type=int, default=d.seed, help="the rig's seed (default %(default)s)")
    add_format_options(p)


def _attack_parser(sub) -> None:
    d = AttackBench()
    p = sub.add_parser(
        "attack",
        allow_abbrev=False,
        help="a real service and a good rig against one hostile peer at a time",
    )
    p.add_argument(
        "--attacks",
        nargs="+",
        choices=ATTACKS,
        default=list(d.attacks),
        metavar="NAME",
        help=f"the attacks, one after the other (default {_words(d.attacks)})",
    )
    p.add_argument(
        "--seconds",
        type=positive(float),
        default=d.seconds,
        help="each attack's length, s (default %(default)s)",
    )
    p.add_argument(
        "--port",
        type=port(),
        default=d.port,
        help="the first service's port on 127.0.0.1 (each attack the next; default %(default)s)",
    )
    add_format_options(p)


def _export_parser(sub) -> None:
    d = ExportBench()
    p = sub.add_parser(
        "export",
        allow_abbrev=False,
        help="every exportable method as C: its difference from the library, time, size",
    )
    p.add_argument(
        "--types",
        nargs="+",
        choices=("double", "float"),
        default=list(d.types),
        help=f"the C types (default {_words(d.types)})",
    )
    p.add_argument(
        "--seconds",
        type=positive(float),
        default=d.seconds,
        help="s of each simulated rig recording (default %(default)g)",
    )
    add_format_options(p)


def _recovery_parser(sub) -> None:
    from ..bench.recovery import SCENARIOS

    p = sub.add_parser(
        "recovery",
        allow_abbrev=False,
        help="10 rigs with their histories through service restarts and a group kill -9: "
        "samples lost, estimated twice, catch-up time",
    )
    p.add_argument(
        "--scenarios",
        nargs="+",
        choices=SCENARIOS,
        default=list(SCENARIOS),
        metavar="NAME",
        help=f"the scenarios, one after the other (default {_words(SCENARIOS)})",
    )
    p.add_argument("--out", default=None, help="folder for recordings and logs (a temp dir)")
    add_format_options(p)


def add_parser(subparsers) -> None:
    """Register `bench` and its sub-commands on ``subparsers``."""
    b = subparsers.add_parser(
        "bench", allow_abbrev=False, help="measure throughput and latency (prints figures)"
    )
    sub = b.add_subparsers(dest="bench", required=True, metavar="BENCH", help="the benchmark")
    _estimators_parser(sub)
    _rig_parser(sub)
    _service_parser(sub)
    _tune_parser(sub)
    _loop_tune_parser(sub)
    _jitter_parser(sub)
    _attack_parser(sub)
    _export_parser(sub)
    _recovery_parser(sub)
    b.set_defaults(run=run)


LIVE_ONLY = (
    *("rigs", "step_seconds", "overload", "overload_seconds", "workers", "out", "plot"),
    *("latency_only", "foxglove", "mcap"),
)


def _service_bench(args: argparse.Namespace) -> ServiceBench | OfflineBench:
    """The service bench the options ask for; ValueError for options of the other mode."""
    flag = lambda name: "--" + name.replace("_", "-")  # noqa: E731
    given = [flag(k) for k in LIVE_ONLY if getattr(args, k) is not None]
    if args.offline:
        if given:
            raise ValueError(f"bench service --offline runs the worker alone: not {given[0]}")
        return OfflineBench(**({"seconds": args.seconds} if args.seconds else {}))
    if args.seconds is not None:
        raise ValueError("bench service --seconds is --offline's (the steps: --step-seconds)")
    if args.overload is not None and (args.rigs or args.workers or args.plot):
        raise ValueError("bench service --overload is one run: not with --rigs/--workers/--plot")
    if args.latency_only and (args.overload or args.rigs or args.workers or args.plot):
        raise ValueError(
            "bench service --latency-only is one run: not with --overload/--rigs/--workers/--plot"
        )
    set_ = {k: getattr(args, k) for k in LIVE_ONLY if getattr(args, k) is not None}
    if "rigs" in set_:
        set_["steps"] = tuple(set_.pop("rigs"))
    return dataclasses.replace(ServiceBench(), **set_)


def run(args: argparse.Namespace) -> int:
    """The sub-command's bench, its figures on stdout in ``args.format``."""
    fmt = Format(args.format)
    if args.bench == "estimators":
        from ..bench import estimators

        d = EstimatorsBench()
        rows = estimators.run(args.methods, args.samples, d.channels, args.repeat)
        print(estimators.report(rows, fmt))
    elif args.bench == "rig":
        from ..bench import rig

        print(rig.report(rig.run(args.rigs, args.seconds, args.feedback), fmt))
    elif args.bench == "service":
        bench = _service_bench(args)
        if isinstance(bench, OfflineBench):
            from ..bench import offline

            print(offline.report(offline.run(seconds=bench.seconds), fmt))
        else:
            from ..bench import live

            return live.main(bench, fmt)
    elif args.bench == "attack":
        from ..bench import attack

        rows = attack.run(args.attacks, args.seconds, args.port)
        print(attack.report(rows, fmt))
        if fmt is Format.TEXT:
            t = attack.target(rows)
            skipped = f" (not measured: {', '.join(t['skipped'])})" if t["skipped"] else ""
            print(
                f"targets kept >= 0.99, RSS <= 100 MB, recovered <= 2 s: "
                f"{'met' if t['met'] else 'NOT met'}{skipped}"
            )
    elif args.bench == "export":
        from ..bench import export

        bench = ExportBench(tuple(args.types), args.seconds)
        rows = export.run(bench)
        print(export.report(rows, fmt))
        if fmt is Format.TEXT:
            t = export.target(rows)
            missed = f" (missed: {', '.join(t['missed'])})" if t["missed"] else ""
            print(f"target {t['target']}: {'met' if t['met'] else 'NOT met'}{missed}")
            if t["not_offered"]:
                print(f"not offered (export refuses them): {', '.join(t['not_offered'])}")
    elif args.bench == "jitter":
        from ..bench import jitter

        rows = jitter.run(args.methods, tuple(args.jitter), JitterBench().drop, args.seed)
        print(jitter.report(rows, fmt))
        if fmt is Format.TEXT:
            t = jitter.target(rows)
            print(f"target {t['target']}: {'met' if t['met'] else 'NOT met'}")
    elif args.bench == "recovery":
        from pathlib import Path

        from ..bench import recovery

        out = Path(args.out) if args.out else None
        return recovery.main(tuple(args.scenarios), out, fmt)
    elif args.bench == "loop-tune":
        from ..bench import loop_tune

        bench = LoopTuneBench(methods=tuple(args.methods), workers=args.workers or 0)
        return loop_tune.main(bench, fmt)
    else:
        from ..bench import tune

        bench = TuneBench(tuple(args.problems), tuple(args.noise_levels), not args.no_pynumdiff)
        return tune.main(bench, fmt)
    return 0
