"""`derivscope convert`: a recording the service made, as an MCAP file."""

from __future__ import annotations

import argparse
import sys

from .options import add_command


def add_parser(subparsers) -> None:
    p = add_command(
        subparsers, "convert", run, "a Rerun recording (.rrd) as an MCAP file (Foxglove's channels)"
    )
    p.add_argument("recording", metavar="RUN.rrd", help="a recording made by serve or demo")
    p.add_argument(
        "--mcap", required=True, metavar="RUN.mcap", help="the MCAP file to write (overwritten)"
    )


def run(args: argparse.Namespace) -> int:
    from ..core.recording.convert import rrd_to_mcap

    try:
        rrd_to_mcap(args.recording, args.mcap, say=lambda m: print(m, file=sys.stderr))
    except OSError as exc:
        raise ValueError(f"--mcap {args.mcap}: {exc.strerror or exc}") from None
    return 0
