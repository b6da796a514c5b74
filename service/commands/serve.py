"""`derivscope serve`: the estimator service, Zenoh in, Zenoh and Rerun out.

A start that fails on the user's input (a Zenoh config, a port taken, a member name in
use) says why and exits 2 with nothing left running: the Zenoh session is opened and the
Rerun server's port checked before the recording process starts, and every resource is
held in one :class:`contextlib.ExitStack`, closed in reverse order on the way out.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys

from ..core.config import ServiceConfig
from .arg_types import (
    at_least,
    http_address,
    listen_address,
    port,
    positive,
    retire,
    service_setting,
)
from .options import (
    LIVE_WINDOW,
    UsageError,
    add_command,
    add_group_argument,
    add_service_arguments,
    add_zenoh_arguments,
    default,
    setting,
)

RERUN_PORT = 9876  # Rerun's own default gRPC port
FOXGLOVE_PORT = 8765  # the port the Foxglove app proposes for a WebSocket connection
PROMETHEUS_PORT = "9464"  # the port Prometheus exporters conventionally take
STATUS_INTERVAL_TTY = 5.0  # s between status lines on a terminal ...
STATUS_INTERVAL_PIPE = 30.0  # ... and into a file or a pipe
# s after a stop signal: a stop still running then writes every thread's stack to
# stderr (where it waits), once; the stop goes on
STOP_STACKS_AFTER = 20.0


def add_parser(subparsers) -> None:
    p = add_command(
        subparsers, "serve", run, "the estimator service: Zenoh in, Zenoh and Rerun out"
    )
    add_service_arguments(p)
    _add_sinks(p)
    p.add_argument(
        "--name",
        type=service_setting("name", str),
        default=None,
        help=f"this member's name in its group ({default(ServiceConfig, 'name')})",
    )
    _add_group(p)
    setting(p, "--max-rigs", "max_rigs", "cap on rigs served", int, metavar="N")
    setting(p, "--max-payload", "max_payload", "cap on a message, bytes", int, metavar="BYTES")
    _add_overload(p)
    p.add_argument(
        "--status-interval",
        type=at_least(0),
        default=None,
        metavar="S",
        help="seconds between status lines on stderr (0: none; default "
        f"{STATUS_INTERVAL_TTY:g} on a terminal, else {STATUS_INTERVAL_PIPE:g})",
    )
    add_zenoh_arguments(p, listen=True)


def _add_sinks(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("rerun sinks (combinable; default: a .rrd file)")
    g.add_argument("--rrd", default=None, metavar="FILE", help="write a recording")
    g.add_argument(
        "--viewer",
        default=None,
        metavar="URL",
        help=f"stream to a running viewer, e.g. rerun+http://127.0.0.1:{RERUN_PORT}/proxy",
    )
    g.add_argument(
        "--rerun-server",
        nargs="?",
        type=port(),
        const=RERUN_PORT,
        default=None,
        metavar="PORT",
        help="host a Rerun gRPC server viewers can join late (port %(const)s)",
    )
    retire(p, "--serve", "renamed, use --rerun-server [PORT]")
    g.add_argument("--bind", default="127.0.0.1", help="address --rerun-server binds (%(default)s)")
    g.add_argument(
        "--prometheus",
        nargs="?",
        type=http_address,
        const=PROMETHEUS_PORT,
        default=None,
        metavar="[HOST:]PORT",
        help="serve the status as Prometheus metrics on http://HOST:PORT/metrics "
        "(127.0.0.1:%(const)s)",
    )
    f = p.add_argument_group("foxglove sinks (combinable with the Rerun sinks)")
    f.add_argument(
        "--foxglove",
        nargs="?",
        type=listen_address,
        const=listen_address(str(FOXGLOVE_PORT)),
        default=None,
        metavar="[HOST:]PORT",
        help="host a Foxglove WebSocket server the Foxglove app connects to "
        f"(127.0.0.1:{FOXGLOVE_PORT})",
    )
    f.add_argument("--mcap", default=None, metavar="FILE", help="write an MCAP file")
    g.add_argument(
        "--live-window",
        type=positive(float),
        default=LIVE_WINDOW,
        metavar="S",
        help="s of sample time a live viewer shows (%(default)g)",
    )


def _add_group(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("service group (rigs shared among members, one owner each)")
    add_group_argument(g, "the group this service joins")
    g.add_argument(
        "--workers",
        nargs="?",
        type=at_least(0, int),
        const=0,
        default=None,
        metavar="N",
        help="start N members of the group here, behind one router (N or 0: one per core)",
    )
    g.add_argument(
        "--recording-id",
        default=None,
        metavar="ID",
        help="the Rerun recording id (default: a new one each start); a restarted service "
        "given its previous id records into a new file that continues the same run",
    )
    g.add_argument("--member-of", type=int, default=None, help=argparse.SUPPRESS)


def _add_overload(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("overload (the intake queue is bounded; past it messages are shed)")
    setting(g, "--queue-messages", "queue_messages", "queue bound, messages", int, metavar="N")
    setting(g, "--queue-bytes", "queue_bytes", "queue bound, bytes", int, metavar="BYTES")
    g.add_argument(
        "--drain-timeout",
        type=at_least(0),
        default=5.0,
        metavar="S",
        help="s spent on the backlog at SIGTERM before shedding the rest (%(default)g)",
    )
    setting(
        g,
        "--record-rate",
        "record_rate",
        "samples per s of sample time recorded to Rerun (0: all; Zenoh gets all)",
        metavar="HZ",
    )
    g.add_argument(
        "--recording-cpu",
        choices=["idle", "fair"],
        default="idle",
        help="the recording process's CPU share (%(default)s): idle, SCHED_IDLE (only what "
        "the live path leaves; Linux); fair, nice 10 (a share even on a busy machine)",
    )
    setting(
        g,
        "--history",
        "history",
        "s of each rig's estimates and metrics kept on Zenoh for a late listener (0: none)",
        metavar="S",
    )
    setting(
        g,
        "--max-gather",
        "max_gather",
        "longest pass interval of a busy worker, s (0: never gather)",
        metavar="S",
    )


def check(args: argparse.Namespace) -> None:
    """The options that cannot work together."""
    if args.workers is None:
        return
    if args.rerun_server is not None:
        raise UsageError(
            "--rerun-server hosts one gRPC server: with --workers give each member's viewer "
            "with --viewer URL (one recording id), or open the member files with "
            "derivscope view"
        )
    if args.prometheus is not None:
        raise UsageError("--prometheus serves one member: with --workers start members apart")
    if args.foxglove is not None or args.mcap is not None:
        raise UsageError(
            "--foxglove and --mcap record one member: with --workers start members apart"
        )


def run(args: argparse.Namespace) -> int:
    check(args)
    from .options import service_config

    cfg = service_config(args)  # (checked here, before any member starts)
    if args.workers is not None:
        from ..live import workers

        return workers.run(args)
    from ..core.line_log import LineLog
    from ..core.stop_signal import stop_signal

    stop = stop_signal()
    if stop.is_set():  # SIGINT/SIGTERM during start-up: nothing to start, nothing to stop
        return 0
    # stderr from its own thread: a pipe nobody reads never stops the worker
    with contextlib.closing(LineLog()) as log:
        with _running(args, cfg, log) as service:
            _say_started(args, cfg, service, log)
            if args.member_of:  # a member of `serve --workers`: stop if the supervisor died
                while not stop.wait(1.0) and os.getppid() == args.member_of:
                    pass
            else:
                stop.wait()
            watchdog = _stop_watchdog()
        watchdog.cancel()
        log(service.status_line())
    return 0


def _stop_watchdog():
    """A timer that, should the stop take more than :data:`STOP_STACKS_AFTER` s, says so
    and writes the stack of every thread to stderr, from its own thread (a pipe nobody
    reads blocks only it); ``cancel()`` once stopped."""
    import faulthandler
    import threading

    def dump() -> None:
        sys.stderr.write(
            f"derivscope serve: still stopping after {STOP_STACKS_AFTER:g} s; every thread:\n"
        )
        sys.stderr.flush()
        faulthandler.dump_traceback(sys.stderr, all_threads=True)

    timer = threading.Timer(STOP_STACKS_AFTER, dump)
    timer.daemon = True
    timer.start()
    return timer


@contextlib.contextmanager
def _running(args: argparse.Namespace, cfg, log):
    """The started service; on the way out (or a failed start) its metrics endpoint, the
    service (which closes its recording) and the session are closed, in that order."""
    import json

    from ..core import zenoh_session
    from ..live.service import Service

    conf = zenoh_session.config_from_args(args)  # a missing or broken --zenoh-config
    zenoh_session.serving(conf)
    connects = bool(json.loads(conf.get_json("connect/endpoints") or "[]"))
    interval = args.status_interval
    if interval is None:
        interval = STATUS_INTERVAL_TTY if sys.stderr.isatty() else STATUS_INTERVAL_PIPE
    with contextlib.ExitStack() as stack:
        say = lambda m: log(f"derivscope serve: {m}")  # noqa: E731
        session = zenoh_session.open_session(conf, say)  # a --listen port taken
        stack.callback(session.close)
        _check_rerun_port(args)
        _check_foxglove(args)
        recorder = _recorder(args, cfg)  # the recording process starts only now
        service = Service(
            cfg, session, recorder, log=log, status_interval=interval, connects=connects
        )
        stack.callback(service.stop, drain_timeout=args.drain_timeout)
        service.start()  # a member name taken
        if args.prometheus is not None:
            stack.enter_context(_metrics_endpoint(service, args.prometheus, log))
        yield service


def _check_rerun_port(args: argparse.Namespace) -> None:
    """ValueError when ``--rerun-server``'s port is taken (before the recording process
    that would host it starts)."""
    import socket

    if args.rerun_server is None:
        return
    with socket.socket(socket.AF_INET6 if ":" in args.bind else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((args.bind, args.rerun_server))
        except OSError as exc:
            raise ValueError(
                f"--rerun-server {args.rerun_server} on {args.bind}: {exc.strerror or exc}"
            ) from None


def _check_foxglove(args: argparse.Namespace) -> None:
    """ValueError when ``--foxglove``'s port is taken or ``--mcap``'s file cannot be
    written (before the recording process that would open them starts)."""
    import socket
    from pathlib import Path

    if args.foxglove is not None:
        host, number = args.foxglove
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((host, number))
            except OSError as exc:
                raise ValueError(f"--foxglove {host}:{number}: {exc.strerror or exc}") from None
    if args.mcap is not None:
        path = Path(args.mcap)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with path.open("ab"):
                pass
        except OSError as exc:
            raise ValueError(f"--mcap {path}: {exc.strerror or exc}") from None


def _recorder(args: argparse.Namespace, cfg):
    """The recording process: Rerun never holds the worker's GIL; live viewers scroll
    over the last --live-window s, a file alone opens on its whole range."""
    from ..core.config import log_interval
    from ..core.recording.process import RecorderProcess

    live = args.viewer is not None or args.rerun_server is not None
    sinks = {
        "rrd": args.rrd,
        "connect": args.viewer,
        "serve": args.rerun_server is not None,
        "serve_port": args.rerun_server or RERUN_PORT,
        "bind": args.bind,
        "recording_id": args.recording_id,
    }
    return RecorderProcess(
        sinks,
        [m.name for m in cfg.methods],
        log_interval(cfg, live),
        cfg.record_rate,
        live_window=args.live_window if live else None,
        cpu=args.recording_cpu,
        foxglove=_foxglove_sinks(args),
    )


def _foxglove_sinks(args: argparse.Namespace) -> dict | None:
    """:class:`~service.core.recording.foxglove_writer.FoxgloveSinks`' keywords (None:
    neither --foxglove nor --mcap)."""
    if args.foxglove is None and args.mcap is None:
        return None
    return {"server": args.foxglove, "mcap": args.mcap}


@contextlib.contextmanager
def _metrics_endpoint(service, address: str, log):
    """``serve --prometheus``: the status as Prometheus metrics, until the way out."""
    from ..live.prometheus import serve_metrics

    try:
        server = serve_metrics(service, address)
    except OSError as exc:
        raise ValueError(f"--prometheus {address}: {exc}") from None
    host, bound = server.server_address[:2]
    log(f"derivscope serve: Prometheus metrics on http://{host}:{bound}/metrics")
    try:
        yield server
    finally:
        server.shutdown()
        server.server_close()


def _say_started(args: argparse.Namespace, cfg, service, log) -> None:
    from ..core import messages, zenoh_session

    rate = f"{cfg.record_rate:g} Hz" if cfg.record_rate else "every sample"
    log(
        f"derivscope serve: {', '.join(service.method_names)}; member {cfg.name} of group "
        f"{cfg.group} ({len(service.membership.members)} member(s) now); Zenoh "
        f"{zenoh_session.endpoints_text(args)}; status on "
        f"{messages.status_key(cfg.name, cfg.group)}; queue {cfg.queue_messages} messages / "
        f"{cfg.queue_bytes} bytes; recording {rate}. Ctrl-C to stop."
    )
