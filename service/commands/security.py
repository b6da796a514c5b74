"""`derivscope security init|add DIR`: a secured deployment's certificates and configs."""

from __future__ import annotations

import argparse

from .options import UsageError, add_command


def add_parser(subparsers) -> None:
    p = add_command(
        subparsers,
        "security",
        run,
        "write a secured deployment: a CA, a certificate and a Zenoh config per identity",
    )
    p.add_argument(
        "action",
        choices=["init", "add"],
        help="init: write a new deployment in DIR; add: add identities to the one in DIR "
        "(signed by its CA; the members' configs are written again: restart them)",
    )
    p.add_argument("dir", metavar="DIR", help="the folder to write (made if missing)")
    p.add_argument("--rigs", nargs="+", default=[], metavar="NAME", help="the rigs' identities")
    p.add_argument(
        "--members", nargs="+", default=[], metavar="NAME", help="the service members' (init: 1+)"
    )
    p.add_argument("--viewers", nargs="*", default=[], metavar="NAME", help="the viewers'")
    p.add_argument(
        "--connect",
        default=None,
        metavar="ENDPOINT",
        help="init: where rigs, viewers and the other members connect (default: the first member)",
    )
    p.add_argument(
        "--port",
        type=int,
        default=None,
        help="init: the first member's TLS port on 127.0.0.1 (the next ones count up; 7447)",
    )


def run(args: argparse.Namespace) -> int:
    from ..core import security

    names = (tuple(args.rigs), tuple(args.members), tuple(args.viewers))
    if args.action == "init":
        ids = security.Identities(*names)
        port = security.FIRST_PORT if args.port is None else args.port
        written = security.init(args.dir, ids, args.connect, port)
        for path in written:
            print(path)
        print(
            f"wrote a CA and {len(written)} identities to {args.dir}: run each with "
            "--zenoh-config DIR/<name>.json5 (keep the .key files private; ca.key signs "
            "new ones: security add)"
        )
        return 0
    if args.connect is not None or args.port is not None:
        raise UsageError("--connect and --port are the deployment's own: init sets them")
    ids = security.Identities(*names, needs_member=False)
    written = security.add(args.dir, ids)
    for path in written:
        print(path)
    added = sum(map(len, names))
    print(
        f"added {added} identities to {args.dir}; the members' access control names them: "
        "restart each member with its config"
    )
    return 0
