"""The `derivscope` command line: parsing and dispatch only (each command's options and
body live in its module of :mod:`service.commands`)."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# One OpenBLAS thread unless the environment says otherwise, set before numpy loads: the
# estimators' matrices are small (a few states' Riccati solves and fits), a second thread
# gains nothing on them, and its spinning waits took as much CPU again on 2 cores
# (`derivscope bench tune`: 57 s wall and 59 s CPU with OpenBLAS's default, 31 s and 23 s
# with one thread).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

DESCRIPTION = (
    "derivscope streams the position of an electropneumatic rig (simulated, replayed or "
    "piped in) over Zenoh, estimates its velocity and acceleration with a bank of "
    "numerical differentiators, scores them against the truth, and shows it all live "
    "in Rerun."
)
EPILOG = "`derivscope COMMAND --help` gives a command's options."
# the order `derivscope --help` lists them in
COMMANDS = (
    "bench",
    "rig",
    "serve",
    "router",
    "status",
    "variant",
    "demo",
    "view",
    "convert",
    "study",
    "tune",
    "analyze",
    "export",
    "security",
)
# commands that run until SIGINT/SIGTERM: their stop flag is installed before any import
STOPPED_BY_SIGNAL = ("rig", "serve", "demo", "view", "router")


class _Version(argparse.Action):
    """``--version``: the installed package's version (read only when asked)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, **kwargs) -> None:
        kwargs.update(nargs=0, default=argparse.SUPPRESS)
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:  # noqa: ARG002
        from importlib.metadata import PackageNotFoundError, version

        try:
            text = version("derivscope")
        except PackageNotFoundError:
            text = "unknown (not installed: pip install -e .)"
        print(f"derivscope {text}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="derivscope", description=DESCRIPTION, epilog=EPILOG, allow_abbrev=False
    )
    p.add_argument("--version", action=_Version, help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        importlib.import_module(f"service.commands.{name}").add_parser(sub)
    return p


def _exit_code(exc: SystemExit) -> int:
    if exc.code is None:
        return 0
    return exc.code if isinstance(exc.code, int) else 1


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `derivscope` console script; the exit status (2: usage)."""
    from .commands.options import UsageError

    raw = sys.argv[1:] if argv is None else list(argv)
    stop = None
    if raw and raw[0] in STOPPED_BY_SIGNAL:
        from .core.stop_signal import stop_signal

        stop = stop_signal()  # before any heavy import: a signal during start-up is not lost
    try:
        args = build_parser().parse_args(raw)
    except SystemExit as exc:  # --help, --version, a usage error (argparse said why)
        return _exit_code(exc)
    args.stop = stop
    args.argv = raw
    try:
        return int(args.run(args) or 0)
    except UsageError as exc:  # options that cannot work together: the command's usage
        return _usage_error(args, str(exc))
    except ValueError as exc:
        print(f"derivscope: error: {exc}", file=sys.stderr)
        return 2


def _usage_error(args: argparse.Namespace, message: str) -> int:
    """The command's usage and ``message`` on stderr (argparse's ``error``); 2."""
    try:
        args.usage_error(message)
    except SystemExit as exc:
        return _exit_code(exc)
    return 2


if __name__ == "__main__":
    sys.exit(main())
