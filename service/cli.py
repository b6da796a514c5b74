"""The `derivscope` command line: parsing and dispatch only; each command's body lives
with its job (service/live, service/lab, service/bench, viewer)."""

from __future__ import annotations

import argparse
import importlib
import sys

from .options import add_plant_arguments, add_service_arguments, add_source_arguments
from .options import make_source as make_source  # re-exported for tests and tools


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="derivscope", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    from .commands import bench

    bench.add_parser(sub)
    sub.choices["bench"].set_defaults(func="service.commands.bench:run")

    from .core.zenoh_session import SERVICE_ENDPOINT, add_arguments

    r = sub.add_parser("rig", help="stream a (simulated or replayed) rig over Zenoh")
    r.add_argument(
        "--print-config",
        action="store_true",
        help="write the full default rig description (TOML, a comment per key) and exit",
    )
    add_source_arguments(r)
    r.add_argument("--batch", type=int, default=10, help="samples per message (default 10)")
    r.add_argument("--speed", type=float, default=1.0, help="x real time; 0 = flat out")
    r.add_argument(
        "--wait",
        type=float,
        default=None,
        help="seconds to wait for a subscriber before the first sample (default: until one)",
    )
    r.add_argument("--json", action="store_true", help="a JSON summary line on stdout at exit")
    add_arguments(r, listen=[], connect=[SERVICE_ENDPOINT])
    r.set_defaults(func="service.live.commands:rig")

    s = sub.add_parser("serve", help="the estimator service: Zenoh in, Zenoh and Rerun out")
    add_service_arguments(s)
    g = s.add_argument_group("rerun sinks (combinable; default: a .rrd file)")
    g.add_argument("--rrd", default=None, metavar="FILE", help="write a recording")
    g.add_argument(
        "--viewer",
        default=None,
        metavar="URL",
        help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    g.add_argument(
        "--serve",
        nargs="?",
        type=int,
        const=9876,
        default=None,
        metavar="PORT",
        help="host a gRPC server viewers can join late (default port 9876)",
    )
    g.add_argument("--bind", default="127.0.0.1", help="address --serve binds (127.0.0.1)")
    g.add_argument(
        "--prometheus",
        nargs="?",
        const="9464",
        default=None,
        metavar="[HOST:]PORT",
        help="serve the status as Prometheus metrics on http://HOST:PORT/metrics (127.0.0.1:9464)",
    )
    g.add_argument(
        "--live-window", type=float, default=10.0, help="s of sample time a live viewer shows (10)"
    )
    s.add_argument("--name", default=None, help="this member's name in its group (derivscope)")
    g = s.add_argument_group("service group (rigs shared among members, one owner each)")
    g.add_argument("--group", default=None, help="the group this service joins (derivscope)")
    g.add_argument(
        "--workers",
        nargs="?",
        type=int,
        const=0,
        default=None,
        metavar="N",
        help="start N members of the group here, behind one router (N: the number of cores)",
    )
    g.add_argument("--recording-id", default=None, help=argparse.SUPPRESS)  # set by --workers
    g.add_argument("--member-of", type=int, default=None, help=argparse.SUPPRESS)
    s.add_argument("--max-rigs", type=int, default=None, help="cap on rigs served (64)")
    s.add_argument("--max-payload", type=int, default=None, help="cap on a message, bytes")
    g = s.add_argument_group("overload (the intake queue is bounded; past it messages are shed)")
    g.add_argument("--queue-messages", type=int, default=None, help="queue bound, messages (8192)")
    g.add_argument("--queue-bytes", type=int, default=None, help="queue bound, bytes (64 MiB)")
    g.add_argument(
        "--drain-timeout",
        type=float,
        default=5.0,
        help="s spent on the backlog at SIGTERM before shedding the rest (5)",
    )
    g.add_argument(
        "--record-rate",
        type=float,
        default=None,
        metavar="HZ",
        help="samples per s of sample time recorded to Rerun (0: all; Zenoh gets all)",
    )
    g.add_argument(
        "--recording-cpu",
        choices=["idle", "fair"],
        default="idle",
        help="the recording process's CPU share: idle (SCHED_IDLE: only what the live "
        "path leaves; Linux) or fair (nice 10: a share even on a busy machine) (idle)",
    )
    g.add_argument(
        "--max-gather",
        type=float,
        default=None,
        metavar="S",
        help="longest pass interval of a busy worker, s (0.16; 0: never gather)",
    )
    s.add_argument(
        "--status-interval",
        type=float,
        default=None,
        help="seconds between status lines on stderr (0: none)",
    )
    add_arguments(s, listen=[SERVICE_ENDPOINT], connect=[])
    s.set_defaults(func="service.live.commands:serve")

    ro = sub.add_parser("router", help="a Zenoh router rigs and services connect to")
    add_arguments(ro, listen=[SERVICE_ENDPOINT], connect=[])
    ro.set_defaults(func="service.live.commands:router")

    so = sub.add_parser("status", help="the members of a service group, their rigs and load")
    so.add_argument("--group", default="derivscope", help="the group to ask (derivscope)")
    so.add_argument("--json", action="store_true", help="the members' status objects")
    so.add_argument("--timeout", type=float, default=2.0, help="s to wait for answers (2)")
    add_arguments(so, listen=[], connect=[SERVICE_ENDPOINT])
    so.set_defaults(func="service.live.commands:status")

    va = sub.add_parser("variant", help="add, remove or list method variants while serving")
    va.add_argument("op", choices=["add", "remove", "list"])
    va.add_argument(
        "spec", nargs="*", metavar="ARG", help="add: NAME METHOD [PARAM=VALUE ...]; remove: NAME"
    )
    va.add_argument("--group", default="derivscope", help="the group to ask (derivscope)")
    va.add_argument("--timeout", type=float, default=5.0, help="s to wait for answers (5)")
    add_arguments(va, listen=[], connect=[SERVICE_ENDPOINT])
    va.set_defaults(func="service.live.variants:run")

    d = sub.add_parser("demo", help="rig + service on loopback, a recording and a summary")
    add_source_arguments(d)
    add_service_arguments(d)
    d.add_argument("--rrd", default="demo.rrd", help="recording to write (demo.rrd)")
    d.add_argument("--batch", type=int, default=10, help="samples per message (10)")
    d.add_argument("--speed", type=float, default=0.0, help="x real time; 0 = flat out")
    d.set_defaults(func="service.live.commands:demo")

    v = sub.add_parser("view", help="open a recording or a live stream with the dashboard")
    v.add_argument(
        "target",
        nargs="*",
        default=None,
        help="FILE.rrd ... (a group's run.rrd: its member files) or a rerun+http URL",
    )
    v.add_argument(
        "--connect",
        default=None,
        metavar="URL",
        help="join a serving service, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    v.add_argument("--web", action="store_true", help="serve the web viewer instead")
    v.add_argument("--web-port", type=int, default=None, help="web viewer port (free one)")
    v.add_argument("--bind", default="127.0.0.1", help="address the web viewer binds")
    v.add_argument(
        "--live-window",
        type=float,
        default=None,
        help=f"scrolling window of a live view, s (live default {10.0:g})",
    )
    v.add_argument(
        "--save-blueprint",
        default=None,
        metavar="FILE.rbl",
        help="write the dashboard blueprint and exit",
    )
    v.add_argument("--rigs", nargs="+", default=None, help="rigs for --save-blueprint")
    v.set_defaults(func="viewer.view:main")

    st = sub.add_parser("study", help="the study's comparison protocol on the simulated rig")
    add_service_arguments(st)
    st.add_argument("--out", default="study", help="output folder (study/)")
    st.add_argument("--h", type=float, nargs="+", default=[1e-3, 5e-3], help="s (1e-3 5e-3)")
    st.add_argument(
        "--f",
        type=float,
        nargs="+",
        default=[round(0.1 * k, 1) for k in range(1, 11)],
        help="Hz (0.1 .. 1.0)",
    )
    st.add_argument("--duration", type=float, default=20.0, help="s per run (20)")
    st.add_argument("--seed", type=int, default=0)
    st.add_argument(
        "--source",
        choices=["rig", "reference"],
        default="rig",
        help="reference: no dynamics, separates estimation from tracking error",
    )
    st.add_argument("--workers", type=int, default=None, help="processes (one per core)")
    st.add_argument(
        "--feedback",
        nargs="+",
        default=None,
        metavar="all|SPEC",
        help="the closed-loop study instead: the grid with each feedback in the loop "
        "('all': the true state and every --methods method at its settings; or specs "
        "such as truth 'backward H=0.005'); writes loop.csv, loop_h*.png, loop.md",
    )
    add_plant_arguments(st.add_argument_group("the simulated bench"))
    st.set_defaults(func="service.lab.commands:study")

    tu = sub.add_parser("tune", help="search each method's parameters for the least MSE")
    add_source_arguments(tu)
    tu.add_argument("--quantity", choices=["velocity", "acceleration"], default="velocity")
    tu.add_argument(
        "--reference",
        choices=["auto", "truth", "analytic", "smoothed"],
        default="auto",
        help="auto: truth, else analytic, else smoothed (the position's own zero-phase fit)",
    )
    tu.add_argument(
        "--smoothed-window",
        type=_window_or_auto,
        default="auto",
        help="s, the smoothed reference's Savitzky-Golay window, or auto (the default: "
        "chosen from the data by its noise and bias, see the README)",
    )
    tu.add_argument(
        "--max-delay",
        type=float,
        default=0.0,
        metavar="S",
        help="s: estimates may be this late (the delayed Jacobi family and the smoothers, "
        "--methods delayed, take part, scored against the target that much earlier; 0)",
    )
    tu.add_argument(
        "--bounds",
        action="append",
        default=None,
        metavar="[METHOD.]PARAM=LOW:HIGH",
        help="widen or narrow a searched interval (the tuner's names, e.g. "
        "algebraic.T_samples=50:2000 or beta=-0.5:20); repeatable",
    )
    tu.add_argument("--start", type=float, default=5.0, help="score from, s (5)")
    tu.add_argument("--methods", nargs="+", default=None, help="names, study, all (default)")
    tu.add_argument("--out", default="tuned.toml", help="config file to write (tuned.toml)")
    tu.set_defaults(func="service.lab.commands:tune")

    an = sub.add_parser("analyze", help="frequency response, delay, noise gain, ranking")
    add_service_arguments(an)
    an.add_argument("--h", type=float, default=1e-3, help="sampling period, s (1e-3)")
    an.add_argument("--f", type=float, default=0.5, help="operating frequency, Hz (0.5)")
    add_plant_arguments(an.add_argument_group("the simulated bench"))
    an.add_argument("--fmin", type=float, default=0.05, help="Hz (0.05)")
    an.add_argument("--fmax", type=float, default=200.0, help="Hz (200, capped below Nyquist)")
    an.add_argument("--duration", type=float, default=20.0, help="rig run, s (20)")
    an.add_argument("--seed", type=int, default=0)
    an.add_argument("--rank-by", choices=["velocity", "acceleration"], default="velocity")
    an.add_argument("--out", default="analysis", help="output folder (analysis/)")
    an.set_defaults(func="service.lab.commands:analyze")
    return p


def _window_or_auto(text: str):
    return text if text == "auto" else float(text)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `derivscope` console script."""
    raw = sys.argv[1:] if argv is None else argv
    stop = None
    if raw and raw[0] in ("rig", "serve", "demo", "view", "router"):
        from .core.stop_signal import stop_signal

        stop = stop_signal()  # before any heavy import: a signal during start-up is not lost
    args = build_parser().parse_args(argv)
    args.stop = stop
    args.argv = list(raw)
    module, _, name = args.func.partition(":")
    func = getattr(importlib.import_module(module), name)
    try:
        return int(func(args) or 0)
    except ValueError as exc:
        print(f"derivscope: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
