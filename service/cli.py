"""The `derivscope` command line: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import sys


def _bench(args: argparse.Namespace) -> int:
    if args.what == "estimators":
        from . import bench_estimators

        rows = bench_estimators.run(args.methods, samples=args.samples, repeat=args.repeat)
        print(bench_estimators.report(rows, args.json))
    else:
        from plant import bench

        rows = bench.run(rig_counts=args.rigs, seconds=args.seconds)
        print(bench.report(rows, args.json))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="derivscope", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    b = sub.add_parser("bench", help="measure throughput (prints figures)")
    b.add_argument("what", choices=["estimators", "rig"])
    b.add_argument("--json", action="store_true", help="one JSON object per line")
    b.add_argument("--methods", nargs="+", default=None, help="estimators: methods to run")
    b.add_argument("--samples", type=int, default=1_000_000, help="estimators: batch length")
    b.add_argument("--repeat", type=int, default=5, help="estimators: best of N")
    b.add_argument("--rigs", type=int, nargs="+", default=[1, 20], help="rig: rig counts")
    b.add_argument("--seconds", type=float, default=5.0, help="rig: simulated seconds")
    b.set_defaults(func=_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `derivscope` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:
        print(f"derivscope: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
