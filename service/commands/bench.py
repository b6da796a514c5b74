"""`derivscope bench estimators|rig|service|tune`: measure throughput (prints figures).

A stand-in that keeps the benches' one flat parser until their own command module (one
sub-command each, with only its own options) replaces it.
"""

from __future__ import annotations

import argparse

from .options import add_command


def add_parser(subparsers) -> None:
    b = add_command(subparsers, "bench", run, "measure throughput (prints figures)")
    b.add_argument(
        "what", choices=["estimators", "rig", "service", "tune"], help="the bench to run"
    )
    b.add_argument("--json", action="store_true", help="one JSON object per line")
    b.add_argument("--methods", nargs="+", default=None, help="estimators: methods to run")
    b.add_argument(
        "--samples", type=int, default=1_000_000, help="estimators: batch length (%(default)s)"
    )
    b.add_argument("--repeat", type=int, default=5, help="estimators: best of N (%(default)s)")
    b.add_argument(
        "--rigs",
        type=int,
        nargs="+",
        default=None,
        help="rig: rig counts (1 20); service: the steps (1 5 10 20 30 50 60 80 100)",
    )
    b.add_argument(
        "--seconds", type=float, default=5.0, help="rig, service --offline: seconds (%(default)g)"
    )
    b.add_argument(
        "--feedback",
        metavar="SPEC",
        help="rig: the loop closed through the sensor and this differentiator "
        "(e.g. 'backward H=0.005')",
    )
    b.add_argument(
        "--offline", action="store_true", help="service: the worker alone, without Zenoh"
    )
    b.add_argument(
        "--step-seconds", type=float, default=20.0, help="service: seconds per step (20)"
    )
    b.add_argument(
        "--overload",
        type=int,
        default=None,
        metavar="RIGS",
        help="service: only the overload run, RIGS rigs for --overload-seconds",
    )
    b.add_argument(
        "--overload-seconds",
        type=float,
        default=120.0,
        help="service: overload run, s (120: RSS growth is also given over the last 60 s)",
    )
    b.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="service: serve --workers N (a router and N members), plus a kill -9 handover run",
    )
    b.add_argument("--out", default=None, help="service: folder for the recordings (a temp dir)")
    b.add_argument("--plot", default=None, metavar="PNG", help="service: latency and CPU figure")
    b.add_argument(
        "--problems",
        nargs="+",
        choices=["sine", "triangle", "pop_dyn"],
        default=None,
        help="tune: PyNumDiff's problems to run (all three, each at noise 0.01 and 0.1)",
    )
    b.add_argument(
        "--noise",
        type=float,
        nargs="+",
        choices=[0.01, 0.1],
        default=None,
        help="tune: the noise levels to run (0.01 0.1)",
    )
    b.add_argument(
        "--no-pynumdiff", action="store_true", help="tune: skip PyNumDiff's own optimiser"
    )


def run(args: argparse.Namespace) -> int:
    from ..bench.commands import bench

    return bench(args)
