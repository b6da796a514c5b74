"""`derivscope status`: the members of a service group, their rigs and load."""

from __future__ import annotations

import argparse

from ..core.config import ServiceConfig
from .options import (
    add_answer_timeout,
    add_command,
    add_group_argument,
    add_zenoh_arguments,
    default,
)


def add_parser(subparsers) -> None:
    p = add_command(
        subparsers, "status", run, "the members of a service group, their rigs and load"
    )
    add_group_argument(p)
    p.add_argument("--json", action="store_true", help="the members' status objects")
    p.add_argument(
        "--rigs",
        action="store_true",
        help="also one line per rig: nominal h, recent steps (min/median/max), lost samples, "
        "method restarts",
    )
    add_answer_timeout(p, 2.0)
    add_zenoh_arguments(p, listen=False)


def run(args: argparse.Namespace) -> int:
    from ..core import status_client

    args.group = args.group or default(ServiceConfig, "group")
    return status_client.run(args)
