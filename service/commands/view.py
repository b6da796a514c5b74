"""`derivscope view`: open a recording or a live stream with the dashboard."""

from __future__ import annotations

import argparse

from .arg_types import port, positive, retire
from .options import LIVE_WINDOW, add_command


def add_parser(subparsers) -> None:
    p = add_command(subparsers, "view", run, "open a recording or a live stream with the dashboard")
    p.add_argument(
        "target",
        nargs="*",
        default=None,
        help="FILE.rrd ... (a group's run.rrd: its member files) or the rerun+http URL of "
        "a serving service, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    retire(
        p,
        "--connect",
        "retired (--connect is the Zenoh option of the other commands): give the Rerun URL "
        "as the target, e.g. derivscope view rerun+http://127.0.0.1:9876/proxy",
    )
    p.add_argument("--web", action="store_true", help="serve the web viewer instead")
    p.add_argument(
        "--web-port", type=port(), default=None, help="web viewer port (default: a free one)"
    )
    p.add_argument("--bind", default="127.0.0.1", help="address the web viewer binds (%(default)s)")
    p.add_argument(
        "--live-window",
        type=positive(float),
        default=None,
        help=f"scrolling window of a live view, s ({LIVE_WINDOW:g}; a recording opens on "
        "its whole range)",
    )
    p.add_argument(
        "--save-blueprint",
        default=None,
        metavar="FILE.rbl",
        help="write the dashboard blueprint and exit",
    )
    p.add_argument(
        "--rigs",
        nargs="+",
        default=None,
        help="rigs for --save-blueprint and --foxglove-layout (a recording's, else rig0)",
    )
    p.add_argument(
        "--foxglove-layout",
        default=None,
        metavar="FILE.json",
        help="write a Foxglove layout with the dashboard's views and exit",
    )
    p.add_argument(
        "--methods",
        nargs="+",
        default=None,
        metavar="NAME",
        help="--foxglove-layout: the service's methods, in its order (default study); the "
        "words study, all, delayed as for serve",
    )


def run(args: argparse.Namespace) -> int:
    import estimators
    from viewer import view

    if args.foxglove_layout is not None:
        args.methods = estimators.expand(args.methods or ["study"])
    elif args.methods is not None:
        raise ValueError("view --methods names the methods of --foxglove-layout")
    if args.live_window is None and any("://" in t for t in args.target or []):
        args.live_window = LIVE_WINDOW
    return view.main(args)
