"""`derivscope analyze`: each method's frequency response, delay and noise gain, and its
rank by MSE on the simulated rig."""

from __future__ import annotations

import argparse
from pathlib import Path

from .arg_types import positive
from .options import (
    UsageError,
    add_command,
    add_duration_argument,
    add_frequency_argument,
    add_period_argument,
    add_plant_arguments,
    add_seed_argument,
    add_service_arguments,
    check_steady_state,
)

FREQUENCIES = 60  # points of the frequency response, log-spaced over [--fmin, --fmax]
NYQUIST_SHARE = 0.9  # the response stops at this share of the Nyquist frequency


def add_parser(subparsers) -> None:
    p = add_command(subparsers, "analyze", run, "frequency response, delay, noise gain, ranking")
    add_service_arguments(p, methods="all")
    add_period_argument(p)
    add_frequency_argument(p, what="operating frequency")
    add_plant_arguments(p.add_argument_group("the simulated bench"))
    p.add_argument(
        "--fmin",
        type=positive(float),
        default=0.05,
        metavar="HZ",
        help="lowest frequency, Hz (%(default)g)",
    )
    p.add_argument(
        "--fmax",
        type=positive(float),
        default=200.0,
        metavar="HZ",
        help=f"highest frequency, Hz (%(default)g, capped at {NYQUIST_SHARE:g} x Nyquist)",
    )
    add_duration_argument(p, "rig run, s")
    add_seed_argument(p)
    p.add_argument(
        "--rank-by",
        choices=["velocity", "acceleration"],
        default="velocity",
        help="the derivative whose MSE ranks the methods (%(default)s)",
    )
    p.add_argument("--out", default="analysis", help="output folder (%(default)s/)")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..lab import analyze as analyze_mod
    from ..lab import study as study_mod
    from .options import estimators_check, service_config
    from .sources import check_periods, rig_description

    fmax = min(args.fmax, NYQUIST_SHARE * 0.5 / args.h)
    if args.fmin >= fmax:
        raise UsageError(
            f"--fmin {args.fmin:g} Hz must be below --fmax {fmax:g} Hz (at most "
            f"{NYQUIST_SHARE:g} x the Nyquist frequency of --h {args.h:g} s)"
        )
    if not args.methods and not args.config:
        args.methods = ["all"]  # the analysis ranks every registered method by default
    cfg = service_config(args)
    check_steady_state(args.duration, cfg.steady_start, "no method could be ranked")
    for m in cfg.methods:
        estimators_check(m, args.h)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    freqs = np.geomspace(args.fmin, fmax, FREQUENCIES)
    resp = [analyze_mod.response(m, args.h, freqs, args.f) for m in cfg.methods]
    spec = study_mod.RunSpec(
        h=args.h,
        f=args.f,
        duration=args.duration,
        start=cfg.steady_start,
        seed=args.seed,
        methods=cfg.methods,
        bench=check_periods(args.h, rig_description(args)),
    )
    _, rig_rows, _ = study_mod.run_one(spec)
    rows = _rows(args, resp, rig_rows)
    _write_csv(out / "analysis.csv", rows)
    analyze_mod.plot(resp, out / "response.png", [m.name for m in cfg.methods])
    _print_table(args, rows)
    print(f"wrote {out / 'analysis.csv'} and {out / 'response.png'}")
    return 0


def _rows(args: argparse.Namespace, resp, rig_rows) -> list[dict]:
    """One row per method: its response figures and MSEs, ranked by ``--rank-by``."""
    from ..lab.analyze import QUANTITIES

    mse = {(r["method"], r["quantity"], r["reference"]): r["mse"] for r in rig_rows}
    rows = []
    for r in resp:
        name = r["velocity"].method
        row = {"method": name, "linear": not r["velocity"].measured}
        for q in QUANTITIES:
            row[f"{q}_cutoff_hz"] = r[q].cutoff()
            row[f"{q}_peak_db"] = r[q].peak_db()
            row[f"{q}_group_delay_s"] = r[q].group_delay(args.f)
            row[f"{q}_noise_gain"] = r[q].noise_gain
            for ref in ("truth", "analytic"):
                row[f"{q}_mse_{ref}"] = mse[(name, q, ref)]
        rows.append(row)
    rows.sort(key=lambda x: x[f"{args.rank_by}_mse_truth"])
    return rows


def _write_csv(path: Path, rows: list[dict]) -> None:
    import csv

    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _print_table(args: argparse.Namespace, rows: list[dict]) -> None:
    from ..lab.analyze import QUANTITIES

    print(
        f"operating point: f = {args.f:g} Hz, h = {args.h:g} s; ranked by {args.rank_by} "
        "MSE vs truth on the rig; delay = group delay at f relative to the ideal "
        "differentiator; noise = output STD per unit input noise STD"
    )
    head = f"{'#':>2} {'method':26}" + "".join(
        f" {q[:3] + '. ' + k:>14}"
        for q in QUANTITIES
        for k in ("fc (Hz)", "delay (ms)", "noise", "MSE truth")
    )
    print(head)
    for i, r in enumerate(rows, 1):
        cells = ""
        for q in QUANTITIES:
            cells += (
                f" {r[q + '_cutoff_hz']:14.3g} {r[q + '_group_delay_s'] * 1e3:14.3g}"
                f" {r[q + '_noise_gain']:14.3g} {r[q + '_mse_truth']:14.3e}"
            )
        tag = "" if r["linear"] else " *"
        print(f"{i:>2} {r['method'] + tag:26}{cells}")
    print("* nonlinear: measured on 0.04 m sines and 5 um noise (amplitude-dependent)")
