"""`derivscope export c`: a method with its parameters (or every method of a tuner's
output) as dependency-free C99, with golden vectors and the program that checks the C
against them (service/lab/export_c)."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from .arg_types import positive
from .options import UsageError, add_command

TYPES = ("double", "float")
DEFAULT_SECONDS = 2.0  # s of each golden recording (longer where a warm-up needs it)
# the tuner's header states its period: "... h = 0.001 s ..."
_TUNED_H = re.compile(r"\bh = ([0-9.eE+-]+) s\b")


def add_parser(subparsers) -> None:
    p = add_command(
        subparsers,
        "export",
        _no_target,
        "write a tuned differentiator as code for a controller",
    )
    sub = p.add_subparsers(dest="target", metavar="TARGET", help="the language: c")
    c = sub.add_parser(
        "c",
        allow_abbrev=False,
        help="dependency-free C99 (math.h only), with golden vectors and a check program",
        description="Write METHOD with its parameters (or every method of --tuned FILE) as "
        "a C99 header and source, the library's estimates of a simulated rig recording "
        "(golden vectors) and a program that checks the C against them.",
    )
    c.add_argument(
        "spec",
        nargs="*",
        metavar="METHOD [P=V ...]",
        help="a registry method and its parameters (e.g. backward H_samples=50)",
    )
    c.add_argument("--tuned", default=None, metavar="FILE", help="every method of a tune output")
    c.add_argument(
        "--h",
        type=positive(float),
        default=None,
        metavar="S",
        help="sampling period, s (required with METHOD; with --tuned, the file's own)",
    )
    c.add_argument("--out", required=True, metavar="DIR", help="folder to write the files in")
    c.add_argument("--name", default=None, help="the C prefix and file stem (default: METHOD)")
    c.add_argument("--type", choices=TYPES, default="double", help="scalar type (%(default)s)")
    c.add_argument(
        "--seconds",
        type=positive(float),
        default=DEFAULT_SECONDS,
        help="s of each golden recording (%(default)g; longer where the warm-up needs it)",
    )
    c.add_argument(
        "--check",
        action="store_true",
        help="also compile each check program with cc here and run it",
    )
    c.set_defaults(run=run, usage_error=c.error)


def _no_target(args: argparse.Namespace) -> int:
    raise UsageError("give the target language: derivscope export c ...")


def tuned_h(text: str) -> float | None:
    """The period (s) a tune output's header states, None if it states none."""
    for line in text.splitlines():
        if not line.startswith("#"):
            break
        m = _TUNED_H.search(line)
        if m:
            return float(m.group(1))
    return None


def _requests(args: argparse.Namespace):
    """``(name, method, params, tuned)`` for each method to export, and ``h``."""
    from ..core.config import load, parse_params

    if args.tuned is None:
        if not args.spec:
            raise UsageError("give a METHOD [P=V ...] or --tuned FILE")
        if args.h is None:
            raise UsageError("--h S is required with METHOD (the sampling period, s)")
        method, params = args.spec[0], parse_params(args.spec[1:], f"{args.spec[0]}: ")
        return [(args.name or method, method, params, None)], args.h
    if args.spec:
        raise UsageError(f"--tuned exports the file's methods: not also {args.spec[0]}")
    if args.name:
        raise UsageError("--name names one method: with --tuned each is named by its table")
    path = Path(args.tuned)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ValueError(f"--tuned {path}: no such file") from None
    h_file = tuned_h(text)
    if h_file is None and args.h is None:
        raise ValueError(f"--tuned {path} does not state its h: give --h S")
    if h_file is not None and args.h is not None and abs(args.h - h_file) > 1e-9 * h_file:
        raise ValueError(
            f"--tuned {path} was tuned at h = {h_file:g} s, not --h {args.h:g} s: its "
            "parameters hold at its own period (tune again at this h)"
        )
    h = h_file if h_file is not None else args.h
    cfg = load(path)
    if not cfg.methods:
        raise ValueError(f"--tuned {path}: no [methods] tables")
    first = next((line[1:].strip() for line in text.splitlines() if line.startswith("#")), "")
    tuned = f"yes, {first} ({path.name})" if first else f"yes ({path.name})"
    return [(m.name.replace("-", "_"), m.method, m.params, tuned) for m in cfg.methods], h


def run(args: argparse.Namespace) -> int:
    from ..lab import export_c
    from ..lab.export_c import files

    requests, h = _requests(args)
    exported, skipped = [], []
    for name, method, params, tuned in requests:
        why = export_c.refusal(method)
        if why is not None and args.tuned is not None:
            skipped.append(f"{name} ({method}): {why}")
            continue
        try:
            exported.append(export_c.export(method, h, params, name, args.type, tuned))
        except export_c.Refused as exc:
            if args.tuned is None:
                raise
            skipped.append(f"{name}: {exc}")
        except ValueError as exc:
            where = f"[methods.{name}] of {args.tuned}: " if args.tuned else ""
            raise ValueError(f"{where}{exc}") from None
    for line in skipped:
        print(f"derivscope: not exported: {line}", file=sys.stderr)
    if not exported:
        raise ValueError(f"--tuned {args.tuned}: no method of it can be exported in {args.type}")
    out = Path(args.out)
    written = []
    for exp in exported:
        w = files.write(exp, out, args.seconds)
        written.append(w)
        print(
            f"wrote {w.header}, {w.source.name}, {w.check.name}, "
            f"{', '.join(v.name for v in w.vectors)}: {exp.method}, {exp.ctype}, state "
            f"{exp.state_bytes} bytes, {exp.macs_per_sample} multiply-adds per sample"
        )
    print(
        "check on the target (or here): cc -std=c99 -O2 NAME.c NAME_check.c -lm -o "
        "NAME_check && ./NAME_check (in the folder; exits 1 beyond the tolerance)"
    )
    if not args.check:
        return 0
    program = files.build_checks(written, out, files.STRICT_CFLAGS)
    failed = 0
    for w in written:
        r = files.run_check(program, w)
        print(r.output.rstrip())
        failed += not r.ok
    return 1 if failed else 0
