"""`derivscope tune`: search each method's parameters for the least MSE against a
reference, and write a config `derivscope serve --config` loads."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..core.config import ServiceConfig
from .arg_types import at_least, positive, retire, window_or_auto
from .options import (
    Given,
    UsageError,
    add_command,
    add_source_arguments,
    check_steady_state,
    default,
)

LOOP_SEEDS = (0, 1)  # the loop objective's sensor seeds
LOOP_DURATION, LOOP_START = 10.0, 4.0  # s: a loop candidate's run and its steady start


def add_parser(subparsers) -> None:
    p = add_command(subparsers, "tune", run, "search each method's parameters for the least MSE")
    add_source_arguments(p, endless=False, rig_feedback=False, many_f=True)
    _add_loop_arguments(p)
    p.add_argument(
        "--quantity",
        choices=["velocity", "acceleration"],
        default="velocity",
        help="the derivative whose MSE is minimised (%(default)s)",
    )
    p.add_argument(
        "--reference",
        choices=["auto", "truth", "analytic", "smoothed"],
        default="auto",
        help="auto (the default): truth, else analytic, else smoothed (the position's own "
        "zero-phase fit)",
    )
    p.add_argument(
        "--smoothed-window",
        type=window_or_auto,
        default="auto",
        metavar="S|auto",
        help="s, the smoothed reference's Savitzky-Golay window, or auto (the default: "
        "chosen from the data by its noise and bias)",
    )
    p.add_argument(
        "--max-delay",
        type=at_least(0),
        default=0.0,
        metavar="S",
        help="s: estimates may be this late (the delayed Jacobi family and the smoothers, "
        "--methods delayed, take part, scored against the target that much earlier; "
        "%(default)g: causal estimates only)",
    )
    p.add_argument(
        "--bounds",
        action="append",
        default=None,
        metavar="[METHOD.]PARAM=LOW:HIGH",
        help="widen or narrow a searched interval (the tuner's names, e.g. "
        "algebraic.T_samples=50:2000 or beta=-0.5:20); repeatable",
    )
    p.add_argument(
        "--steady-start",
        type=at_least(0),
        default=default(ServiceConfig, "steady_start"),
        action=Given,
        metavar="S",
        help=f"score from this sample time, s (%(default)g; --feedback: {LOOP_START:g})",
    )
    retire(p, "--start", "renamed, use --steady-start")
    p.add_argument(
        "--methods",
        nargs="+",
        default=None,
        metavar="NAME",
        help="registry names and the words study, all (every causal method: the default), "
        "delayed (the smoothers and the delayed Jacobi family; added by default with "
        "--max-delay > 0)",
    )
    p.add_argument("--out", default="tuned.toml", help="config file to write (%(default)s)")


def _add_loop_arguments(p) -> None:
    """``--feedback`` (the loop objective) and its options."""
    g = p.add_argument_group("closed-loop tuning (--feedback)")
    g.add_argument(
        "--feedback",
        nargs="*",
        default=None,
        metavar="",
        help="tune each method for the simulated rig's closed loop instead (the controller on "
        "the method's estimate): least RMS tracking error over the steady state of runs at "
        "each --f and --seeds, a lost loop invalid; takes no method (the methods are "
        f"--methods); runs of --duration s (default {LOOP_DURATION:g}) from --steady-start",
    )
    g.add_argument(
        "--seeds",
        type=at_least(0, int),
        nargs="+",
        default=list(LOOP_SEEDS),
        metavar="N",
        help=f"--feedback: the sensor seeds each candidate runs at "
        f"({' '.join(map(str, LOOP_SEEDS))})",
    )
    g.add_argument(
        "--max-valve-tv",
        type=positive(float),
        default=None,
        metavar="V_PER_S",
        help="--feedback: a candidate whose valve activity (the command's total variation "
        "per s, mean over its runs) exceeds this is invalid (none)",
    )
    g.add_argument(
        "--valve-weight",
        type=at_least(0),
        default=0.0,
        metavar="W",
        help="--feedback: minimise RMS tracking (mm) + W x valve activity (V/s) (%(default)g)",
    )
    g.add_argument(
        "--workers",
        type=at_least(1, int),
        default=None,
        metavar="N",
        help="--feedback: processes running candidates (default: one per core)",
    )


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..lab import tune as tune_mod

    if args.feedback is not None:
        return _run_loop(args)
    if len(args.f) > 1:
        raise UsageError(
            f"--f {' '.join(f'{f:g}' for f in args.f)}: one frequency (several with --feedback)"
        )
    args.f = args.f[0]
    if not args.file and args.source in ("rig", "reference"):
        check_steady_state(args.duration, args.steady_start)
    b, what = _samples(args)
    _check_uniform(b, what)
    target, ref_text, ref = _target(args, b, what)
    start = min(args.steady_start, b.t[-1] / 2)
    sel = (b.t >= start) & np.isfinite(target)  # (the smoothed fit stops D before the end)
    methods = _methods(args, ref)
    results = tune_mod.tune_all(
        b.y, b.h, target, args.quantity, sel, methods, args.max_delay, args.bounds
    )
    delay = f", estimates up to {args.max_delay:g} s late" if args.max_delay else ""
    unit = "(m/s)^2" if args.quantity == "velocity" else "(m/s^2)^2"
    print(
        f"{args.quantity} MSE vs {ref_text} over [{start:g}, {b.t[-1] + b.h:g}] s, {what}, "
        f"h = {b.h:g} s{delay} ({unit})"
    )
    _print_results(results)
    header = (
        f"derivscope tune: {args.quantity} MSE vs {ref_text}, {what}, h = {b.h:g} s{delay}\n"
        "load with: derivscope serve --config THIS_FILE"
    )
    Path(args.out).write_text(tune_mod.config_toml(results, header))
    print(f"wrote {args.out} (derivscope serve --config {args.out})")
    return 0


def _samples(args: argparse.Namespace):
    """The whole run to tune on (one batch) and what it is, for the report."""
    from .sources import make_source

    if args.file:  # a recording, whatever --source says (laid out as the log options say)
        args.source = "replay"
        what = f"recording {args.file}"
    else:
        from plant.params import DaqParams

        args.rigs, args.rig_id = 1, None
        if make_source(args).daq != DaqParams():  # the tuner's objective steps on h
            raise UsageError(
                "tune runs on a stream sampled every h: no --jitter, --drop or pauses "
                "(nor a [daq] table in the rig file)"
            )
        what = f"{args.source} at f = {args.f:g} Hz"
    src = make_source(args)
    return src.read(src.total)[0], what


UNIFORM_TOLERANCE = 1e-3  # relative: the tuner takes a recording whose steps are h to this


def _check_uniform(b, what: str) -> None:
    """The tuner scores on a uniform grid (its windows, its truth-free reference): a
    recording from a free-running DAQ is refused, saying what to do instead."""
    import numpy as np

    steps = np.diff(b.t)
    if len(steps) and np.abs(steps - b.h).max() > UNIFORM_TOLERANCE * b.h:
        raise ValueError(
            f"the {what} is not uniformly sampled (steps {steps.min() * 1e3:.4g} to "
            f"{steps.max() * 1e3:.4g} ms around h = {b.h * 1e3:.4g} ms): tune searches on a "
            "uniform grid only; such a log is estimated live as it is (rig --source replay "
            "with serve), or tune on a uniformly sampled run of the same bench"
        )


def _target(args: argparse.Namespace, b, what: str):
    """The reference the MSE is taken against: ``(signal, its description, its name)``."""
    key = "v" if args.quantity == "velocity" else "a"
    signals = {"truth": b.truth, "analytic": b.analytic}
    ref = args.reference
    if ref == "auto":
        ref = "truth" if b.truth is not None else "analytic" if b.analytic else "smoothed"
    if ref != "smoothed":
        if signals[ref] is None:
            raise ValueError(f"--reference {ref}: the {what} has no {ref} signal (use smoothed)")
        return getattr(signals[ref], key), ref, ref
    from ..core import smoothed
    from ..lab import reference_window

    window = args.smoothed_window
    if window == "auto":
        deriv = 1 if args.quantity == "velocity" else 2
        window, _ = reference_window.choose_window(b.y, b.h, deriv)
        text = f"smoothed (W = {window:.3g} s, chosen from the data)"
    else:
        text = f"smoothed (W = {float(window):.3g} s)"
    v_s, a_s, _ = smoothed.offline(b.y, b.h, float(window))  # the service's own
    return (v_s if args.quantity == "velocity" else a_s), text, ref


def _methods(args: argparse.Namespace, ref: str) -> list[str]:
    """The methods to tune: ``--methods``, else every causal one (and the delayed ones
    with a delay budget); a fitted method never against the smoothed reference."""
    import estimators

    names = args.methods or (["all", "delayed"] if args.max_delay > 0 else ["all"])
    methods = estimators.expand(names)
    fitted = [m for m in methods if estimators.method_class(m).fitted]
    if ref == "smoothed" and fitted:  # its taps would learn the reference, noise and all
        if set(fitted) & set(args.methods or []):
            raise UsageError(
                f"{', '.join(fitted)} is fitted to its target: against the smoothed "
                "reference it would learn that filter itself; fit it against --reference "
                "truth or analytic (a simulated or instrumented run)"
            )
        methods = [m for m in methods if m not in fitted]
        print(f"({', '.join(fitted)} left out: fitted, it needs a truth or analytic reference)")
    return methods


def _print_results(results) -> None:
    from ..lab import tune as tune_mod

    print(f"{'method':26} {'study MSE':>11} {'best MSE':>11}  best settings (study settings)")
    for r in results:
        late = f", {r.delay_s * 1e3:g} ms late" if r.delay_s else ""
        best = f"{r.mse:11.4e}" if r.found else f"{'none':>11}"
        print(
            f"{r.method:26} {r.default_mse:11.4e} {best}  {tune_mod.param_text(r.settings)}"
            f"{late} ({tune_mod.param_text(r.default_params)}; {r.evaluations} runs, "
            f"{r.wall_s:.1f} s)"
        )
        if not r.found:
            print("    no setting in the box explains the target: left out of the config")
        for note in r.edges:
            print(f"    {note}")
    runs = sum(r.evaluations for r in results)
    wall = sum(r.wall_s for r in results)
    dead = sum(r.dead for r in results)
    print(
        f"{runs} runs in {wall:.1f} s; {dead} dead candidate(s) rejected (R^2 < "
        f"{tune_mod.DEAD_R2:.0%} or an output that barely moves)"
    )


def _run_loop(args: argparse.Namespace) -> int:
    """``tune --feedback``: each method searched for the closed loop (``lab.loop_tune``).

    The rigs' ``--feedback METHOD [P=V ...]`` of ``rig`` and ``demo`` names one loop to
    run; here the loop's method is what is searched, so ``--feedback`` takes no method
    and a rig file's ``feedback`` key is refused."""
    import estimators

    from ..lab import loop_tune
    from .sources import rig_description

    if args.feedback:
        raise UsageError(
            f"--feedback {' '.join(args.feedback)}: tune --feedback takes no method (it "
            "searches each --methods method for the loop); run one setting's loop with "
            "rig --feedback METHOD P=V"
        )
    if args.file or args.source != "rig":
        raise UsageError("--feedback tunes on the simulated rig's loop: --source rig, no --file")
    duration = args.duration if getattr(args, "duration_given", False) else LOOP_DURATION
    start = args.steady_start if getattr(args, "steady_start_given", False) else LOOP_START
    check_steady_state(duration, start)
    bench = rig_description(args)
    if bench.feedback:
        raise UsageError(
            f"{bench.source}: feedback = {bench.feedback!r}: tune --feedback searches the "
            "loop's method itself; leave the rig file's feedback out"
        )
    if not bench.control_h:
        raise UsageError("--feedback: the loop runs at a control period; not --control-h same")
    goal = loop_tune.LoopGoal(
        tuple(args.f),
        tuple(dict.fromkeys(args.seeds)),
        duration,
        start,
        args.max_valve_tv,
        args.valve_weight,
    )
    methods = estimators.expand(args.methods or ["all"])
    fitted = [m for m in methods if estimators.method_class(m).fitted]
    if fitted and args.methods and set(fitted) & set(args.methods):
        raise UsageError(
            f"{', '.join(fitted)}: fitted to an open-loop target; tune it without --feedback"
        )
    methods = [m for m in methods if m not in fitted]
    print(goal.describe())
    results = loop_tune.tune_loop(methods, bench, goal, args.bounds, args.workers, progress=print)
    Path(args.out).write_text(loop_tune.loop_toml(results, bench))
    print(f"wrote {args.out} (derivscope serve --config {args.out}; rig --feedback as above)")
    return 0
