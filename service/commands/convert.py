"""`derivscope convert`: a recording the service made as an MCAP file, and the reverse."""

from __future__ import annotations

import argparse
import sys

from .options import UsageError, add_command


def add_parser(subparsers) -> None:
    p = add_command(
        subparsers,
        "convert",
        run,
        "a Rerun recording (.rrd) as an MCAP file with serve --mcap's channels, or the reverse",
    )
    p.add_argument(
        "recording", metavar="RUN.rrd|RUN.mcap", help="a recording made by serve (or demo)"
    )
    out = p.add_mutually_exclusive_group(required=True)
    out.add_argument("--mcap", metavar="RUN.mcap", help="the MCAP file to write, from a .rrd")
    out.add_argument("--rrd", metavar="RUN.rrd", help="the Rerun recording to write, from a .mcap")


def run(args: argparse.Namespace) -> int:
    from ..core.recording import convert

    say = lambda m: print(m, file=sys.stderr)  # noqa: E731
    target = args.mcap or args.rrd
    try:
        if args.mcap:
            convert.rrd_to_mcap(args.recording, args.mcap, say=say)
        elif args.recording.endswith(".rrd"):
            raise UsageError("convert --rrd reads an MCAP file (RUN.mcap)")
        else:
            convert.mcap_to_rrd(args.recording, args.rrd, say=say)
    except OSError as exc:
        option = "--mcap" if args.mcap else "--rrd"
        raise ValueError(f"{option} {target}: {exc.strerror or exc}") from None
    return 0
