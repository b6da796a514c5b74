"""`derivscope bench estimators|rig|service|tune` (parsed in service/cli.py)."""

from __future__ import annotations

import argparse


def bench(args: argparse.Namespace) -> int:
    if args.what == "estimators":
        from . import estimators as bench_estimators

        rows = bench_estimators.run(args.methods, samples=args.samples, repeat=args.repeat)
        print(bench_estimators.report(rows, args.json))
    elif args.what == "service" and args.offline:
        from . import offline

        rows = offline.run(seconds=args.seconds)
        print(offline.report(rows, args.json))
    elif args.what == "service":
        from . import live

        return live.main(args)
    elif args.what == "tune":
        from . import tune

        return tune.main(args)
    else:
        from plant import bench as plant_bench
        from plant.simulation import CONTROL_H

        from ..core.feedback import parse_feedback

        feedback = None
        if args.feedback:
            parse_feedback(args.feedback, CONTROL_H)  # a bad spec: said before the runs

            def feedback():
                return parse_feedback(args.feedback, CONTROL_H)

        rows = plant_bench.run(args.rigs or [1, 20], args.seconds, feedback=feedback)
        print(plant_bench.report(rows, args.json))
    return 0
