"""`derivscope router`: a Zenoh router (zenoh-python's router mode), loopback by default.

Rigs, services and viewers of a hall connect to it (``--connect``); routers of several
halls connect to each other. It routes only: data, liveliness tokens (the service
group's membership) and queries (status) pass through it.
"""

from __future__ import annotations

import argparse
import json
import sys

import zenoh

from ..core import zenoh_session

ROUTER_ENDPOINT = zenoh_session.SERVICE_ENDPOINT  # tcp/127.0.0.1:7447


def router_config(args: argparse.Namespace) -> zenoh.Config:
    """The command's Zenoh config (file, endpoints, loopback defaults) in router mode."""
    conf = zenoh_session.config_from_args(args)
    conf.insert_json5("mode", json.dumps("router"))
    zenoh_session.holds_bursts(conf)  # (it forwards the rigs' histories)
    return conf


def open_router(conf: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ValueError(f"cannot start the Zenoh router: {exc}") from None


def run(args: argparse.Namespace) -> int:
    stop = args.stop
    with open_router(router_config(args)):
        print(
            f"derivscope router: Zenoh {zenoh_session.endpoints_text(args)}; "
            "rigs and services connect with --connect. Ctrl-C to stop.",
            file=sys.stderr,
            flush=True,
        )
        stop.wait()
    return 0
