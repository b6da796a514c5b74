"""`derivscope bench estimators`: throughput of every registered method.

Figures are best-of-``repeat`` wall times on this machine; ``numpy_copy`` of the same
arrays is printed as a memory-bandwidth yardstick so every figure also reads as a ratio.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator

import numpy as np

import estimators

H = 1e-3


def _best(fn: Callable[[], object], repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _cases(methods: list[str]) -> Iterator[tuple[str, str, dict]]:
    for m in methods:
        yield m, m, {}
        if m == "algebraic":
            yield "algebraic[T=2000h]", m, {"T_samples": 2000}
        if m == "sliding_mode":
            yield "sliding_mode[implicit]", m, {"discretization": "implicit"}


def run(
    methods: list[str] | None = None,
    samples: int = 1_000_000,
    channels: int = 64,
    repeat: int = 5,
) -> list[dict]:
    """Measure and return one row per (method, mode, channels)."""
    rng = np.random.default_rng(0)
    y1 = 0.04 * np.sin(np.arange(samples) * H) + 1e-5 * rng.standard_normal(samples)
    per_ch = max(samples // channels, 1000)
    yc = np.repeat(y1[:per_ch, None], channels, axis=1)
    rows = []
    for arr, label in ((y1, 1), (yc, channels)):
        dt = _best(lambda a=arr: np.copy(a), repeat)
        rows.append(
            {
                "method": "numpy_copy",
                "mode": "batch",
                "channels": label,
                "samples_per_s": arr.size / dt,
            }
        )
    copy_rate = {r["channels"]: r["samples_per_s"] for r in rows}
    for label, method, params in _cases(estimators.expand(methods or ["all"])):
        estimators.differentiate(y1[:5000], H, method, **params)  # compile / warm up
        for arr, ch in ((y1, 1), (yc, channels)):
            dt = _best(
                lambda a=arr, m=method, p=params: estimators.differentiate(a, H, m, **p), repeat
            )
            rows.append(
                {
                    "method": label,
                    "mode": "batch",
                    "channels": ch,
                    "samples_per_s": arr.size / dt,
                    "vs_copy": arr.size / dt / copy_rate[ch],
                }
            )
        est = estimators.create(method, H, **params)
        est.update(y1[:5000])
        chunks = [y1[i : i + 10] for i in range(5000, 25000, 10)]
        dt = _best(lambda e=est, c=chunks: [e.update(x) for x in c], repeat)
        rows.append(
            {
                "method": label,
                "mode": "stream",
                "channels": 1,
                "samples_per_s": 10 * len(chunks) / dt,
                "us_per_chunk": dt / len(chunks) * 1e6,
            }
        )
        est = estimators.create(method, H, **params)
        singles = [y1[i : i + 1] for i in range(5000)]
        dt = _best(lambda e=est, s=singles: [e.update(x) for x in s], 1)
        rows.append(
            {
                "method": label,
                "mode": "python_loop",
                "channels": 1,
                "samples_per_s": len(singles) / dt,
            }
        )
    return rows


def report(rows: list[dict], as_json: bool) -> str:
    """Render rows as JSON lines or a table (with batch / python-loop speed-up)."""
    if as_json:
        return "\n".join(json.dumps(r) for r in rows)
    loop = {r["method"]: r["samples_per_s"] for r in rows if r["mode"] == "python_loop"}
    lines = [
        f"{'method':24} {'mode':12} {'ch':>3} {'Msamples/s':>11} {'us/chunk':>9} {'ratio':>10}"
    ]
    for r in rows:
        us = f"{r['us_per_chunk']:9.1f}" if "us_per_chunk" in r else " " * 9
        if r["mode"] == "batch" and r["method"] != "numpy_copy":
            ratio = f"{r['vs_copy']:.3f}xcopy"
        elif r["mode"] == "stream":
            ratio = f"{r['samples_per_s'] / loop[r['method']]:.0f}xloop"
        else:
            ratio = ""
        lines.append(
            f"{r['method']:24} {r['mode']:12} {r['channels']:>3} "
            f"{r['samples_per_s'] / 1e6:11.2f} {us} {ratio:>10}"
        )
    return "\n".join(lines)
