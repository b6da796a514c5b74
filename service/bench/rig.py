"""`derivscope bench rig`: the simulation's speed as a multiple of real time (plant's
own bench), open or with the loop closed through the sensor and a differentiator."""

from __future__ import annotations

from .report import Column, Format, render

COLUMNS = [
    Column("rigs", "rigs"),
    Column("h (ms)", lambda r: r["h"] * 1e3, ".3f"),
    Column("substep (ms)", lambda r: r["substep"] * 1e3, ".3f"),
    Column("x real time", "x_realtime", ".1f"),
    Column("loop on", lambda r: r["feedback"] or "the true state (open)"),
]


def run(rig_counts: list[int], seconds: float, feedback: list[str] | None = None) -> list[dict]:
    """:func:`plant.bench.run` for each rig count; ``feedback`` (``METHOD [P=V ...]``,
    checked before the first run) closes each run's loop through a fresh estimator."""
    from plant import bench
    from plant.simulation import CONTROL_H

    from ..core.feedback import parse_feedback

    make = None
    if feedback:
        spec = " ".join(feedback)
        parse_feedback(spec, CONTROL_H)  # a bad spec: said before the runs

        def make():
            return parse_feedback(spec, CONTROL_H)

    return bench.run(rig_counts, seconds, feedback=make)


def report(rows: list[dict], fmt: Format) -> str:
    return render(rows, COLUMNS, fmt)
