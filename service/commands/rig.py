"""`derivscope rig`: stream a simulated, replayed or piped rig over Zenoh."""

from __future__ import annotations

import argparse
import json
import sys

from plant.params import DEFAULT_HISTORY

from ..core import messages
from .arg_types import at_least
from .options import add_command, add_pacing_arguments, add_source_arguments, add_zenoh_arguments

END_WAIT = 10.0  # s a rig at its end waits at most for its last samples to be estimated


def add_parser(subparsers) -> None:
    p = add_command(subparsers, "rig", run, "stream a (simulated or replayed) rig over Zenoh")
    p.add_argument(
        "--print-config",
        action="store_true",
        help="write the full default rig description (TOML, a comment per key) and exit",
    )
    add_source_arguments(p, endless=True)
    add_pacing_arguments(p, speed=1.0)
    p.add_argument(
        "--wait",
        type=at_least(0),
        default=None,
        metavar="S",
        help="seconds to wait for a subscriber before the first sample (default: until one)",
    )
    p.add_argument(
        "--history",
        type=at_least(0),
        default=None,
        metavar="S",
        help="seconds of messages each rig keeps on Zenoh for a service that starts late or "
        f"comes back (0: none; default: the rig file's `history`, else {DEFAULT_HISTORY:g}); "
        "see service/README.md#recovery",
    )
    p.add_argument(
        "--precompute",
        action="store_true",
        help="simulate (or read) and encode the whole stream before its first sample, then "
        "stream it from memory: publishing costs only sending (a load test's "
        "publishers leave the CPU to the service); needs a --duration",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="at exit, one JSON line on stdout: what was published "
        f"({messages.RIG_SUMMARY_SCHEMA})",
    )
    add_zenoh_arguments(p, listen=False)


def summary(stats, rig_ids: list[str]) -> dict:
    """What ``rig --json`` prints: the figures of the stderr line ``published ...``."""
    return {
        "schema": messages.RIG_SUMMARY_SCHEMA,
        "rigs": list(rig_ids),
        "samples_per_rig": stats.samples,
        "samples": stats.total,
        "messages": stats.messages,
        "seconds": stats.elapsed,
    }


def histories(args: argparse.Namespace, rig_ids: list[str]) -> float | dict[str, float]:
    """The s of messages each rig keeps: ``--history``, else each simulated rig's file's
    ``history`` (``--rigs FILE ...``: by rig; ``--rig-config``: every rig), else
    :data:`DEFAULT_HISTORY`."""
    from plant import rig_file

    from .sources import rig_count_and_files

    if args.history is not None:
        return args.history
    if args.source not in ("rig", "reference"):
        return DEFAULT_HISTORY
    files = rig_count_and_files(args)[1] or [getattr(args, "rig_config", None)]
    said = [rig_file.load(f).history if f else None for f in files]
    kept = [DEFAULT_HISTORY if s is None else s for s in said]
    if len(kept) == 1:
        return kept[0]
    return dict(zip(rig_ids, kept, strict=True))


def run(args: argparse.Namespace) -> int:
    import contextlib

    from plant.publisher import publish, rig_names

    from ..core import zenoh_session
    from ..core.progress import ProgressKeeper
    from ..core.stop_signal import stop_signal
    from .sources import make_source

    if args.print_config:
        from plant.rig_file import default_text

        sys.stdout.write(default_text())
        return 0
    source = make_source(args)
    stop = stop_signal()
    piped = args.source == "stdin"
    if args.precompute:
        source = _precomputed(source, args, piped)
    if piped:  # samples leave as they arrive: the input paces the stream
        source.stop = stop
        args.speed = 0.0
    say = lambda m: print(f"derivscope rig: {m}", file=sys.stderr, flush=True)  # noqa: E731
    history = histories(args, source.rig_ids)
    longest = max(history.values()) if isinstance(history, dict) else history
    conf = zenoh_session.config_from_args(args)
    if longest > 0:  # a history fetched by age needs the samples' timestamps
        zenoh_session.timestamped(conf)
        zenoh_session.holds_bursts(conf)
    with (
        contextlib.closing(zenoh_session.open_session(conf, say)) as session,
        ProgressKeeper(session, source.rig_ids) as keeper,
    ):

        def drain(ends: dict[str, int], asked: set[str], stop) -> None:
            behind = keeper.wait_for(ends, asked, END_WAIT, stop)
            if behind and not stop.is_set():
                say(
                    f"{rig_names(behind)}: not estimated to the end after {END_WAIT:g} s; "
                    "stopping anyway"
                )

        say(f"{len(source.rig_ids)} rig(s); Zenoh {zenoh_session.endpoints_text(args)}")
        wait = float("inf") if args.wait is None else args.wait
        stats = publish(
            source,
            session,
            batch=args.batch,
            speed=args.speed,
            stop=stop,
            wait=wait,
            history=history,
            drain=drain,
        )
    print(_published_line(stats, len(source.rig_ids)), file=sys.stderr)
    if piped:
        print(f"input: {source.summary()}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary(stats, source.rig_ids)), flush=True)
    return 0


def _precomputed(source, args: argparse.Namespace, piped: bool):
    """``source`` read to its end in blocks of ``--batch`` (UsageError: a piped or an
    endless stream has no end to read to)."""
    from plant.sources import Precomputed

    from .options import UsageError

    if piped or source.total is None:
        what = "piped samples" if piped else "an endless stream (--duration 0)"
        raise UsageError(f"--precompute reads the stream to its end: not {what}")
    return Precomputed(source, args.batch)


def _published_line(stats, rigs: int) -> str:
    unseen = (
        f"; {stats.unseen} samples published while no service received them" if stats.unseen else ""
    )
    if stats.total == stats.samples * rigs:
        count = f"{stats.samples} samples x {rigs} rig(s)"
    else:  # a DAQ that loses samples: the rigs differ
        count = f"{stats.total} samples of {rigs} rig(s) (at most {stats.samples} a rig)"
    return (
        f"published {count} in {stats.messages} messages "
        f"over {stats.elapsed:.2f} s (worst lag {stats.max_lag * 1e3:.1f} ms{unseen})"
    )
