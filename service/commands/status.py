"""`derivscope status`: the members of a service group, their rigs and load."""

from __future__ import annotations

import argparse

from ..core.config import ServiceConfig
from .arg_types import positive, service_setting
from .options import add_command, add_zenoh_arguments, default


def add_parser(subparsers) -> None:
    p = add_command(
        subparsers, "status", run, "the members of a service group, their rigs and load"
    )
    p.add_argument(
        "--group",
        type=service_setting("group", str),
        default=None,
        help=f"the group to ask ({default(ServiceConfig, 'group')})",
    )
    p.add_argument("--json", action="store_true", help="the members' status objects")
    p.add_argument(
        "--timeout",
        type=positive(float),
        default=2.0,
        metavar="S",
        help="s to wait for answers (%(default)g)",
    )
    add_zenoh_arguments(p, listen=False)


def run(args: argparse.Namespace) -> int:
    from ..core import status_client

    args.group = args.group or default(ServiceConfig, "group")
    return status_client.run(args)
