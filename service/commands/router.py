"""`derivscope router`: a Zenoh router rigs and services connect to."""

from __future__ import annotations

import argparse

from .options import add_command, add_zenoh_arguments


def add_parser(subparsers) -> None:
    p = add_command(subparsers, "router", run, "a Zenoh router rigs and services connect to")
    add_zenoh_arguments(p, listen=True)


def run(args: argparse.Namespace) -> int:
    from ..live import router

    return router.run(args)
