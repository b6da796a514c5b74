"""The live commands: `derivscope rig`, `serve` and `demo` (parsed in service/cli.py)."""

from __future__ import annotations

import argparse
import json
import os
import sys

from ..core.stop_signal import stop_signal
from ..options import make_source, service_config


def rig(args: argparse.Namespace) -> int:
    from plant.publisher import check_pacing, publish

    from ..core import zenoh_session

    if args.print_config:
        from plant.rig_file import default_text

        sys.stdout.write(default_text())
        return 0
    source = make_source(args)
    check_pacing(args.batch, args.speed)  # before any session or signal handler
    stop = stop_signal()
    piped = args.source == "stdin"
    if piped:  # samples leave as they arrive: the input paces the stream
        source.stop = stop
        args.speed = 0.0
    say = lambda m: print(f"derivscope rig: {m}", file=sys.stderr, flush=True)  # noqa: E731
    session = zenoh_session.open_session(zenoh_session.config_from_args(args), say)
    say(f"{len(source.rig_ids)} rig(s); Zenoh {zenoh_session.endpoints_text(args)}")
    try:
        wait = float("inf") if args.wait is None else args.wait
        stats = publish(source, session, batch=args.batch, speed=args.speed, stop=stop, wait=wait)
    finally:
        session.close()
    print(
        f"published {stats.samples} samples x {len(source.rig_ids)} rig(s) in "
        f"{stats.messages} messages over {stats.elapsed:.2f} s "
        f"(worst lag {stats.max_lag * 1e3:.1f} ms"
        + (
            f"; {stats.unseen} samples published while no service received them)"
            if stats.unseen
            else ")"
        ),
        file=sys.stderr,
    )
    if piped:
        print(f"input: {source.summary()}", file=sys.stderr)
    return 0


def serve(args: argparse.Namespace) -> int:
    from ..core import messages, zenoh_session
    from ..core.config import log_interval
    from ..core.line_log import LineLog
    from ..core.recording.process import RecorderProcess
    from .service import Service

    cfg = service_config(args)  # (checked here, before any member starts)
    if args.prometheus is not None:
        from .prometheus import parse_address

        parse_address(args.prometheus)  # a bad address is an error before anything starts
        if args.workers is not None:
            raise ValueError("--prometheus serves one member: start members with their own")
    if args.workers is not None:
        from . import workers

        return workers.run(args)
    stop = stop_signal()
    live = args.viewer is not None or args.serve is not None
    sinks = {
        "rrd": args.rrd,
        "connect": args.viewer,
        "serve": args.serve is not None,
        "serve_port": args.serve or 9876,
        "bind": args.bind,
        "recording_id": args.recording_id,
    }
    # the recording runs in its own process: Rerun never holds the worker's GIL; live
    # viewers scroll over the last --live-window s, a file alone opens on its range
    recorder = RecorderProcess(
        sinks,
        [m.name for m in cfg.methods],
        log_interval(cfg, live),
        cfg.record_rate,
        live_window=args.live_window if live else None,
        cpu=args.recording_cpu,
    )
    log = LineLog()  # stderr from its own thread: a pipe nobody reads never stops the worker
    say_zenoh = lambda m: log(f"derivscope serve: {m}")  # noqa: E731
    session = zenoh_session.open_session(zenoh_session.config_from_args(args), say_zenoh)
    interval = args.status_interval
    if interval is None:
        interval = 5.0 if sys.stderr.isatty() else 30.0
    conf = zenoh_session.config_from_args(args)
    connects = bool(json.loads(conf.get_json("connect/endpoints") or "[]"))
    service = Service(cfg, session, recorder, log=log, status_interval=interval, connects=connects)
    try:
        service.start()
    except ValueError:
        recorder.close()
        session.close()
        log.close()
        raise
    metrics_server = None
    if args.prometheus is not None:
        from .prometheus import serve_metrics

        try:
            metrics_server = serve_metrics(service, args.prometheus)
        except OSError as exc:
            service.stop()
            session.close()
            log.close()
            raise ValueError(f"--prometheus {args.prometheus}: {exc}") from None
        host, port = metrics_server.server_address[:2]
        log(f"derivscope serve: Prometheus metrics on http://{host}:{port}/metrics")
    rate = f"{cfg.record_rate:g} Hz" if cfg.record_rate else "every sample"
    log(
        f"derivscope serve: {', '.join(service.method_names)}; member {cfg.name} of group "
        f"{cfg.group} ({len(service.membership.members)} member(s) now); Zenoh "
        f"{zenoh_session.endpoints_text(args)}; status on "
        f"{messages.status_key(cfg.name, cfg.group)}; queue {cfg.queue_messages} messages / "
        f"{cfg.queue_bytes} bytes; recording {rate}. Ctrl-C to stop."
    )
    try:
        if args.member_of:  # a member of `serve --workers`: stop if the supervisor died
            while not stop.wait(1.0) and os.getppid() == args.member_of:
                pass
        else:
            stop.wait()
    finally:
        if metrics_server is not None:
            metrics_server.shutdown()
            metrics_server.server_close()
        service.stop(drain_timeout=args.drain_timeout)
        session.close()
        log(service.status_line())
        log.close()
    return 0


def demo(args: argparse.Namespace) -> int:
    from . import demo as demo_run

    cfg = service_config(args)
    source = make_source(args)
    stop = stop_signal()  # SIGINT/SIGTERM: stop publishing, still sum up
    result = demo_run.run(source, cfg, rrd=args.rrd, batch=args.batch, speed=args.speed, stop=stop)
    end = (source.total or 0) * source.h
    print(demo_run.table(result.metrics, cfg.steady_start, end))
    if result.loops:
        print(demo_run.loop_table(result.loops))
    s = result.status
    lat = s["latency_ms"] or {"p50": float("nan"), "p99": float("nan")}
    note = " (mostly queueing: --speed 0 publishes flat out)" if args.speed == 0 else ""
    print(
        f"\n{s['samples_in']} samples in {s['messages_in']} messages, {s['estimates_out']} "
        f"method estimates out, rejected {sum(s['rejected'].values())}, latency p50 "
        f"{lat['p50']:.2f} ms p99 {lat['p99']:.2f} ms{note}"
    )
    print(f"recording: {result.path}\nopen it with: derivscope view {result.path}")
    if stop.is_set():
        print("(stopped by a signal before the end of the source)")
        return 0
    return 0 if result.complete else 1


def router(args: argparse.Namespace) -> int:
    from . import router as router_run

    return router_run.run(args)


def status(args: argparse.Namespace) -> int:
    from ..core import status_client

    return status_client.run(args)
