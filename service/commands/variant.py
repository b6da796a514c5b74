"""`derivscope variant add|remove|list`: method variants of a running service group."""

from __future__ import annotations

import argparse
import sys

from ..core.config import ServiceConfig
from .options import (
    UsageError,
    add_answer_timeout,
    add_command,
    add_group_argument,
    add_zenoh_arguments,
    default,
)


def add_parser(subparsers) -> None:
    p = add_command(subparsers, "variant", run, "add, remove or list method variants while serving")
    p.add_argument(
        "op", choices=["add", "remove", "list"], help="add or remove a variant, or list them"
    )
    p.add_argument(
        "spec", nargs="*", metavar="ARG", help="add: NAME METHOD [PARAM=VALUE ...]; remove: NAME"
    )
    add_group_argument(p)
    add_answer_timeout(p, 5.0)
    add_zenoh_arguments(p, listen=False)


def request(op: str, spec: list[str]) -> dict:
    """The JSON request ``variant OP SPEC...`` describes (UsageError for a bad one)."""
    from ..core.config import parse_params

    if op == "list":
        if spec:
            raise UsageError("variant list takes no arguments")
        return {"op": "list"}
    if op == "remove":
        if len(spec) != 1:
            raise UsageError("variant remove NAME")
        return {"op": "remove", "name": spec[0]}
    if len(spec) < 2:
        raise UsageError("variant add NAME METHOD [PARAM=VALUE ...]")
    name, method, *assignments = spec
    return {"op": "add", "name": name, "method": method, "params": parse_params(assignments)}


def run(args: argparse.Namespace) -> int:
    import contextlib

    from estimators.params import shortened

    from ..core import zenoh_session
    from ..live.variants import ask

    req = request(args.op, args.spec)
    args.group = args.group or default(ServiceConfig, "group")
    conf = zenoh_session.config_from_args(args)
    with contextlib.closing(zenoh_session.open_session(conf)) as session:
        zenoh_session.wait_connected(session, args.timeout)
        answers = ask(session, args.group, req, args.timeout)
    if not answers:
        print(
            f"derivscope variant: no member of group {args.group!r} answered within "
            f"{args.timeout:g} s (is a service running, and is this connected to it?)",
            file=sys.stderr,
        )
        return 1
    ok = True
    for a in answers:
        if not a["ok"]:
            ok = False
            print(f"{a['member']}: refused: {a['error']}", file=sys.stderr)
            continue
        running = [
            f"{m['name']}" + (f" = {m['method']} {shortened(m['params'])}" if m["variant"] else "")
            for m in a["methods"]
        ]
        print(f"{a['member']}: {', '.join(running)}")
    return 0 if ok else 1
