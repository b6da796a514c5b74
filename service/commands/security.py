"""`derivscope security init DIR`: a secured deployment's certificates and configs."""

from __future__ import annotations

import argparse

from .options import add_command


def add_parser(subparsers) -> None:
    p = add_command(
        subparsers,
        "security",
        run,
        "write a secured deployment: a CA, a certificate and a Zenoh config per identity",
    )
    p.add_argument("action", choices=["init"], help="init: write DIR")
    p.add_argument("dir", metavar="DIR", help="the folder to write (made if missing)")
    p.add_argument("--rigs", nargs="+", default=[], metavar="NAME", help="the rigs' identities")
    p.add_argument(
        "--members", nargs="+", required=True, metavar="NAME", help="the service members'"
    )
    p.add_argument("--viewers", nargs="*", default=[], metavar="NAME", help="the viewers'")
    p.add_argument(
        "--connect",
        default=None,
        metavar="ENDPOINT",
        help="where rigs, viewers and the other members connect (default: the first member)",
    )
    p.add_argument(
        "--port",
        type=int,
        default=7447,
        help="the first member's TLS port on 127.0.0.1 (the next ones count up; %(default)s)",
    )


def run(args: argparse.Namespace) -> int:
    from ..core import security

    ids = security.Identities(tuple(args.rigs), tuple(args.members), tuple(args.viewers))
    written = security.init(args.dir, ids, args.connect, args.port)
    for path in written:
        print(path)
    print(
        f"wrote a CA and {len(written)} identities to {args.dir}: run each with "
        "--zenoh-config DIR/<name>.json5 (keep the .key files private; ca.key signs new ones)"
    )
    return 0
