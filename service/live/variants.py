"""`derivscope variant add|remove|list`: method variants of a running service group.

A variant is one more estimator every member runs on every rig from its next batch on,
published, scored and recorded like a configured method (and removed the same way).
The request goes to every member's ``derivscope/service/<group>/member/<name>/variants``
queryable; each member checks it as ``serve --param`` would and answers for itself. A
member present (by its token) that did not answer is asked again with the same request
``id``: a member that applied it already gives its first answer again.
"""

from __future__ import annotations

import argparse
import json
import sys
import uuid

from estimators.params import shortened

from ..core import messages, zenoh_session


def request(args: argparse.Namespace) -> dict:
    """The JSON request the command line describes (ValueError for a bad one)."""
    from ..core.config import parse_params

    if args.op == "list":
        if args.spec:
            raise ValueError("variant list takes no arguments")
        return {"op": "list"}
    if args.op == "remove":
        if len(args.spec) != 1:
            raise ValueError("variant remove NAME")
        return {"op": "remove", "name": args.spec[0]}
    if len(args.spec) < 2:
        raise ValueError("variant add NAME METHOD [PARAM=VALUE ...]")
    name, method, *assignments = args.spec
    return {"op": "add", "name": name, "method": method, "params": parse_params(assignments)}


def ask(session, group: str, req: dict, timeout: float) -> list[dict]:
    """Every member's answer to ``req`` (each answers for itself), by member name."""
    req = {**req, "id": req.get("id") or uuid.uuid4().hex}  # a member asked twice applies once
    return zenoh_session.ask_members(
        session,
        group,
        messages.group_variants_keys(group),
        lambda name: messages.variants_key(name, group),
        "member",
        timeout,
        json.dumps(req).encode(),
    )


def run(args: argparse.Namespace) -> int:
    req = request(args)
    session = zenoh_session.open_session(zenoh_session.config_from_args(args))
    try:
        zenoh_session.wait_connected(session, args.timeout)
        answers = ask(session, args.group, req, args.timeout)
    finally:
        session.close()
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
