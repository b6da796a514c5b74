"""`derivscope bench rig`: simulation speed as a multiple of real time (its rows;
`derivscope bench rig` prints them)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from .sources import SimulatedRig


def run(
    rig_counts: list[int],
    seconds: float = 5.0,
    h: float = 1e-3,
    feedback: Callable[[], tuple[str, Any]] | None = None,
) -> list[dict]:
    """Simulate ``seconds`` of each rig count (sensor included); best of 3 runs.
    ``feedback`` makes ``(spec, estimator)`` for a closed loop (one each run: the loop
    then steps at the control period through the sensor and the estimator)."""

    def source(duration: float, rigs: int) -> SimulatedRig:
        spec, est = feedback() if feedback is not None else (None, None)
        return SimulatedRig(h=h, duration=duration, rigs=rigs, feedback_name=spec, feedback=est)

    source(0.01, 1).read(10)  # compile
    rows = []
    for rigs in rig_counts:
        best = float("inf")
        for _ in range(3):
            src = source(seconds, rigs)
            t0 = time.perf_counter()
            for _ in src.batches(1000):
                pass
            best = min(best, time.perf_counter() - t0)
        rows.append(
            {
                "rigs": rigs,
                "feedback": src.feedback_name,
                "h": h,
                "substep": src.sim.substep,
                "simulated_s": seconds,
                "wall_s": best,
                "x_realtime": seconds / best,
            }
        )
    return rows
