"""`derivscope bench rig`: simulation speed as a multiple of real time."""

from __future__ import annotations

import json
import time

from .sources import SimulatedRig


def run(rig_counts: list[int], seconds: float = 5.0, h: float = 1e-3) -> list[dict]:
    """Simulate ``seconds`` of each rig count (sensor included); best of 3 runs."""
    SimulatedRig(h=h, duration=0.01).read(10)  # compile
    rows = []
    for rigs in rig_counts:
        best = float("inf")
        for _ in range(3):
            src = SimulatedRig(h=h, duration=seconds, rigs=rigs)
            t0 = time.perf_counter()
            for _ in src.batches(1000):
                pass
            best = min(best, time.perf_counter() - t0)
        rows.append(
            {
                "rigs": rigs,
                "h": h,
                "substep": src.sim.substep,
                "simulated_s": seconds,
                "wall_s": best,
                "x_realtime": seconds / best,
            }
        )
    return rows


def report(rows: list[dict], as_json: bool) -> str:
    if as_json:
        return "\n".join(json.dumps(r) for r in rows)
    lines = [f"{'rigs':>5} {'h (ms)':>7} {'substep (ms)':>13} {'x real time':>12}"]
    for r in rows:
        lines.append(
            f"{r['rigs']:>5} {r['h'] * 1e3:7.3f} {r['substep'] * 1e3:13.3f} {r['x_realtime']:12.1f}"
        )
    return "\n".join(lines)
