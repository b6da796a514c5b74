"""`derivscope bench loop-tune`: each method tuned for the closed loop
(``lab.loop_tune``), its pick checked on the study's protocol.

On the default bench, per method: the loop tuner at ``f`` (runs of ``duration`` s scored
from ``start`` s, ``seeds``), then the pick on the study's protocol (20 s, steady state
``[5, 20] s``) over ``protocol_seeds``: seeds none of the tuning's (the pick is checked
out of sample, its figure not the optimist's one it was chosen on), the same for the
pick, the hand-picked setting and the true state (common random numbers: the ratios
compare settings on the same sensor noise). The figures are pooled over those seeds as
the tuner pools its runs (``loop_tune.loop_figures``):

* ``feedback``: the pick as ``rig --feedback`` words;
* ``rms_tracking_mm``, ``valve_tv`` (V/s): the pick's loop at ``f``;
* ``vs_truth = rms_tracking / rms_tracking(true-state loop)`` at ``f``;
* ``vs_hand_picked = rms_tracking / rms_tracking(hand-picked setting)`` at ``f`` (the
  manual's, :data:`~.settings.HAND_PICKED`; none for a method without one), with the
  hand-picked setting's ``hand_picked_mm`` and ``hand_picked_valve_tv``, and
  ``valve_vs_hand_picked``, the pick's valve activity over the hand-picked one's (the
  price of a lower ``vs_hand_picked``, when above 1);
* ``stable_all_f``: the pick holds the loop at every ``check_fs`` (the study's 0.1-1 Hz)
  and every seed;
* ``tune_s``: the tuning's wall time (``workers`` processes: the figure depends on the
  cores free), and the ``candidates`` it ran (what the time is spent on, whatever the
  machine's load).

Targets: every pick ``stable_all_f`` and ``vs_hand_picked <= 1``; the best pick at or
below the best hand-picked figure; each tuning under 2 minutes.
"""

from __future__ import annotations

import os

from .report import Column, Format, render
from .settings import HAND_PICKED, LoopTuneBench

TUNE_S_TARGET = 120.0  # s per method

COLUMNS = [
    Column("method", "method"),
    Column("pick", "params"),
    Column("RMS tracking (mm)", "rms_tracking_mm", ".3f"),
    Column("vs truth", "vs_truth", ".2f"),
    Column("vs hand-picked", "vs_hand_picked", ".3f"),
    Column("hand-picked (mm)", "hand_picked_mm", ".3f"),
    Column("valve (V/s)", "valve_tv", ".0f"),
    Column("hand-picked valve (V/s)", "hand_picked_valve_tv", ".0f"),
    Column("valve vs hand-picked", "valve_vs_hand_picked", ".2f"),
    Column("stable 0.1-1 Hz", "stable_all_f"),
    Column("tune (s)", "tune_s", ".1f"),
]


def run(bench: LoopTuneBench, progress=lambda m: None) -> list[dict]:
    """One row per method of ``bench`` (the module's docstring)."""
    from plant.rig_file import RigDescription

    from ..lab import loop_tune
    from ..lab.loop_study import LoopRuns, LoopSpec, run_loops
    from ..lab.parallel import run_each

    rig = RigDescription()
    goal = loop_tune.LoopGoal((bench.f,), bench.seeds, bench.duration, bench.start)
    workers = bench.workers or None
    results = loop_tune.tune_loop(list(bench.methods), rig, goal, None, workers, progress)

    def protocol(feedback: str, f: float) -> LoopRuns:
        spec = LoopSpec(
            rig.control_h or 1e-3, f, feedback, bench.protocol_duration, bench.protocol_start
        )
        return LoopRuns(spec, bench.protocol_seeds)

    tasks = {protocol("truth", bench.f)}
    tasks |= {protocol(fb, bench.f) for m, fb in HAND_PICKED.items() if m in bench.methods}
    tasks |= {protocol(r.feedback, f) for r in results if r.found for f in bench.check_fs}
    ran = run_each(run_loops, sorted(tasks, key=repr), workers)
    figures = {task: loop_tune.loop_figures(rows) for task, (rows, _) in ran}
    truth = figures[protocol("truth", bench.f)]
    cores = workers or os.cpu_count() or 1  # the processes candidates ran in (Workers')
    rows = []
    for r in results:
        hand = HAND_PICKED.get(r.method)
        hand_fig = figures[protocol(hand, bench.f)] if hand else None
        row = {
            "method": r.method,
            "params": loop_tune.param_text(r.result.settings),
            "workers": cores,
            "candidates": r.result.evaluations,
        }
        if not r.found:
            rows.append({**row, "params": None, "stable_all_f": False, "tune_s": r.result.wall_s})
            continue
        pick = figures[protocol(r.feedback, bench.f)]
        held = all(figures[protocol(r.feedback, f)]["stable"] for f in bench.check_fs)
        hand_ok = hand_fig is not None and hand_fig["stable"]
        rows.append(
            {
                **row,
                "feedback": r.feedback,
                "rms_tracking_mm": pick["rms_tracking"] * 1e3,
                "vs_truth": pick["rms_tracking"] / truth["rms_tracking"],
                "vs_hand_picked": pick["rms_tracking"] / hand_fig["rms_tracking"]
                if hand_ok
                else None,
                "valve_tv": pick["valve_tv"],
                "hand_picked": hand,
                "hand_picked_mm": hand_fig["rms_tracking"] * 1e3 if hand_ok else None,
                "hand_picked_valve_tv": hand_fig["valve_tv"] if hand_fig else None,
                "valve_vs_hand_picked": pick["valve_tv"] / hand_fig["valve_tv"]
                if hand_ok
                else None,
                "stable_all_f": held,
                "tune_s": r.result.wall_s,
            }
        )
    return rows


def target(rows: list[dict], bench: LoopTuneBench) -> dict:
    """Whether the targets hold (module docstring), and the best pick."""
    found = [r for r in rows if r.get("rms_tracking_mm") is not None]
    best = min(found, key=lambda r: r["rms_tracking_mm"], default=None)
    hand_best = min(
        (r["rms_tracking_mm"] / r["vs_hand_picked"] for r in found if r.get("vs_hand_picked")),
        default=None,
    )
    return {
        "stable_all_f": all(r["stable_all_f"] for r in rows),
        "vs_hand_picked": all(
            r["vs_hand_picked"] <= 1 for r in found if r.get("vs_hand_picked") is not None
        ),
        "best": best and best["method"],
        "best_mm": best and best["rms_tracking_mm"],
        "best_hand_picked_mm": hand_best,
        "tune_s": all(r["tune_s"] <= TUNE_S_TARGET for r in rows),
    }


def report(rows: list[dict], fmt: Format) -> str:
    return render(rows, COLUMNS, fmt)


def main(bench: LoopTuneBench, fmt: Format) -> int:
    import sys

    rows = run(bench, lambda m: print(m, file=sys.stderr, flush=True))
    print(report(rows, fmt))
    if fmt == Format.TEXT:
        t = target(rows, bench)
        print(", ".join(f"{k} {v}" for k, v in t.items()))
    return 0
