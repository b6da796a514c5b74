"""`derivscope demo`: a simulated rig and the service on loopback, a recording and a
summary."""

from __future__ import annotations

import argparse

from .options import (
    add_command,
    add_pacing_arguments,
    add_service_arguments,
    add_source_arguments,
    check_steady_state,
)


def add_parser(subparsers) -> None:
    p = add_command(subparsers, "demo", run, "rig + service on loopback, a recording and a summary")
    add_source_arguments(p, endless=True)
    add_service_arguments(p)
    p.add_argument("--rrd", default="demo.rrd", help="recording to write (%(default)s)")
    add_pacing_arguments(p, speed=0.0)


def run(args: argparse.Namespace) -> int:
    from ..core.stop_signal import stop_signal
    from ..live import demo as demo_run
    from .options import service_config
    from .sources import make_source

    cfg = service_config(args)
    if args.source in ("rig", "reference") and args.duration > 0:  # (0: until stopped)
        check_steady_state(args.duration, cfg.steady_start, "the error table would be empty")
    source = make_source(args)
    stop = stop_signal()  # SIGINT/SIGTERM: stop publishing, still sum up
    result = demo_run.run(source, cfg, rrd=args.rrd, batch=args.batch, speed=args.speed, stop=stop)
    # the end of the steady window: the last sample's own time (a log's pauses included)
    # and its nominal period
    rigs = result.status.get("rigs", {}).values()
    end = max((r["t"] + r["h"] for r in rigs if r.get("t") is not None and r.get("h")), default=0.0)
    print(demo_run.table(result.metrics, cfg.steady_start, end))
    if result.loops:
        print(demo_run.loop_table(result.loops))
    print("\n" + summary(result.status, flat_out=args.speed == 0))
    print(f"recording: {result.path}\nopen it with: derivscope view {result.path}")
    if stop.is_set():
        print("(stopped by a signal before the end of the source)")
        return 0
    return 0 if result.complete else 1


def summary(status: dict, flat_out: bool = False) -> str:
    """What the service did, in counts a user can check: samples and the position
    messages that carried them; estimates (samples x methods) and the estimates messages
    they left in (one per method set: position messages that queued together are
    estimated as one segment and leave as one message); rejections; latency."""
    s = status
    methods = len(s["methods"])
    out_messages = s["estimates_out"] // methods if methods else 0
    lat = s["latency_ms"] or {"p50": float("nan"), "p99": float("nan")}
    note = " (mostly queueing: --speed 0 publishes flat out)" if flat_out else ""
    return (
        f"{s['samples_in']} samples in {s['messages_in']} position messages; each sample "
        f"estimated by {methods} methods ({s['samples_in'] * methods} estimates), sent in "
        f"{out_messages} estimates messages (position messages that queued together are "
        f"estimated and sent as one); rejected {sum(s['rejected'].values())}; latency p50 "
        f"{lat['p50']:.2f} ms p99 {lat['p99']:.2f} ms{note}"
    )
