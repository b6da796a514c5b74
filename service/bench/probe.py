"""The latency probe of `derivscope bench service`: two roles, each its own process.

``publish``: one simulated rig at batch 1, real time, recording when each sample left
(``time.monotonic_ns``, one clock for every process of the machine). ``listen``: the
third process, recording when each sample's estimates (one message, every configured
method) arrived; it prints ``{"schema": READY_SCHEMA, ...}`` on stdout once subscribed.
Both write ``{seq: ns}`` as JSON on SIGTERM or at the end.

    python -m service.bench.probe publish --connect tcp/127.0.0.1:P --seconds 10 --out a.json
    python -m service.bench.probe listen --connect tcp/127.0.0.1:P --methods 4 --out b.json

A sample counts as estimated when messages carrying all ``--methods`` of it have come.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import orjson
import zenoh

from plant import wire
from plant.publisher import wait_for_subscribers
from plant.sources import SimulatedRig

from ..core import messages, zenoh_session
from ..core.stop_signal import StopSignal

RIG = "probe0"
READY_SCHEMA = "derivscope.bench_probe_ready/1"  # the listener's line on stdout once subscribed


def publish(args: argparse.Namespace, stop: StopSignal) -> dict[int, int]:
    session = zenoh_session.open_session(zenoh_session.make_config(None, args.connect))
    sent: dict[int, int] = {}
    try:
        src = SimulatedRig(h=1e-3, duration=args.seconds)
        src.rig_ids = [RIG]
        pub = session.declare_publisher(
            wire.position_key(RIG),
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        token = session.liveliness().declare_token(wire.alive_key(RIG))
        # simulated and encoded before the clock starts: the probe measures the path
        # through the service, so its own process only sleeps and puts (as a DAQ would)
        payloads = [(b.seq, wire.encode_position(b)) for (b,) in src.batches(1)]
        wait_for_subscribers([pub], 10.0, stop)
        start = time.monotonic()
        for seq, payload in payloads:
            if stop.is_set():
                break
            delay = start + seq * src.h - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
            sent[seq] = time.monotonic_ns()
            pub.put(payload)
        token.undeclare()
        pub.undeclare()
    finally:
        session.close()
    return sent


def listen(args: argparse.Namespace, stop: StopSignal) -> dict[int, int]:
    session = zenoh_session.open_session(zenoh_session.make_config(None, args.connect))
    seen: dict[int, int] = {}
    done: dict[int, int] = {}

    def on_estimate(sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        msg = orjson.loads(sample.payload.to_bytes())
        methods = len(msg["methods"])
        for seq in range(msg["seq"], msg["seq"] + len(msg["t"])):
            seen[seq] = seen.get(seq, 0) + methods
            if seen[seq] == args.methods:
                done[seq] = now

    # run in Zenoh's receiving thread (no hand-over to a Python thread): the probe
    # times the arrival, not a thread switch of its own
    sub = session.declare_subscriber(
        messages.estimates_key(RIG), zenoh.handlers.Callback(on_estimate, indirect=False)
    )
    print(json.dumps({"schema": READY_SCHEMA, "role": "listen"}), flush=True)
    try:
        stop.wait()
    finally:
        sub.undeclare()
        session.close()
    return done


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m service.bench.probe")
    p.add_argument("role", choices=["publish", "listen"])
    p.add_argument("--connect", nargs="+", required=True)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--methods", type=int, default=4)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    stop = StopSignal().install()
    times = publish(args, stop) if args.role == "publish" else listen(args, stop)
    with open(args.out, "w") as fh:
        json.dump({str(k): v for k, v in times.items()}, fh)
    return 0


if __name__ == "__main__":
    sys.exit(main())
