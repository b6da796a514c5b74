"""`derivscope bench estimators`: throughput of every registered method.

Figures are best-of-``repeat`` wall times on this machine; ``numpy_copy`` of the same
arrays is printed as a memory-bandwidth yardstick so every figure also reads as a ratio.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import numpy as np

import estimators

from .report import Column, Format, render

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


MIN_SAMPLES = 10_000  # the stream's chunks start after 5000 samples of warm-up
WARM = 5000


def _batch_rows(label, method, params, arrays, copy_rate, repeat) -> list[dict]:
    """``method`` over each whole array (best of ``repeat``), as a multiple of a copy."""
    rows = []
    for arr, ch in arrays:
        dt = _best(lambda a=arr: estimators.differentiate(a, H, method, **params), repeat)
        rate = arr.size / dt
        row = {"method": label, "mode": "batch", "channels": ch, "samples_per_s": rate}
        rows.append(row | {"vs_copy": rate / copy_rate[ch]})
    return rows


def _stream_row(label, method, params, y, repeat) -> dict:
    """``method`` fed 10-sample chunks after ``WARM`` samples (best of ``repeat``)."""
    est = estimators.create(method, H, **params)
    est.update(y[:WARM])
    chunks = [y[i : i + 10] for i in range(WARM, min(WARM + 20_000, len(y) - 9), 10)]
    dt = _best(lambda: [est.update(x) for x in chunks], repeat)
    return {
        "method": label,
        "mode": "stream",
        "channels": 1,
        "samples_per_s": 10 * len(chunks) / dt,
        "us_per_chunk": dt / len(chunks) * 1e6,
    }


def _loop_row(label, method, params, y) -> dict:
    """``method`` fed one sample a call from Python, over ``WARM`` samples."""
    est = estimators.create(method, H, **params)
    singles = [y[i : i + 1] for i in range(WARM)]
    dt = _best(lambda: [est.update(x) for x in singles], 1)
    rate = len(singles) / dt
    return {"method": label, "mode": "python_loop", "channels": 1, "samples_per_s": rate}


def run(
    methods: list[str] | None = None,
    samples: int = 1_000_000,
    channels: int = 64,
    repeat: int = 5,
) -> list[dict]:
    """Measure and return one row per (method, mode, channels): batches of ``samples``
    (one channel) and of ``channels`` channels of ``samples / channels`` (at least 1000),
    the stream in 10-sample chunks, the per-sample Python loop."""
    if samples < MIN_SAMPLES:
        raise ValueError(f"samples must be >= {MIN_SAMPLES}, got {samples}")
    cases = list(_cases(estimators.expand(methods or ["all"])))
    for _, method, _ in cases:
        estimators.method_class(method)  # an unknown name: said before any measurement
    rng = np.random.default_rng(0)
    y1 = 0.04 * np.sin(np.arange(samples) * H) + 1e-5 * rng.standard_normal(samples)
    per_ch = max(samples // channels, 1000)
    yc = np.repeat(y1[:per_ch, None], channels, axis=1)
    arrays = ((y1, 1), (yc, channels))
    rows = []
    for arr, label in arrays:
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
    for label, method, params in cases:
        estimators.differentiate(y1[:WARM], H, method, **params)  # compile / warm up
        rows += _batch_rows(label, method, params, arrays, copy_rate, repeat)
        rows.append(_stream_row(label, method, params, y1, repeat))
        rows.append(_loop_row(label, method, params, y1))
    return rows


def by_method(rows: list[dict]) -> list[dict]:
    """One row per method of :func:`run`'s rows: its batch rates at 1 and at many
    channels, its stream's cost per 10-sample chunk, its per-sample loop's rate."""
    out: dict[str, dict] = {}
    for r in rows:
        m = out.setdefault(r["method"], {"method": r["method"]})
        if r["mode"] == "batch":
            m["batch_1" if r["channels"] == 1 else "batch_n"] = r["samples_per_s"] / 1e6
            m["channels"] = max(m.get("channels", 1), r["channels"])
        elif r["mode"] == "stream":
            m["us_per_chunk"] = r["us_per_chunk"]
        else:
            m["loop"] = r["samples_per_s"] / 1e6
    return list(out.values())


def columns(rows: list[dict]) -> list[Column]:
    """The table of :func:`by_method`'s rows."""
    many = max((r.get("channels", 1) for r in rows), default=1)
    return [
        Column("method", "method"),
        Column("batch 1 ch (M samples/s)", "batch_1", ".1f"),
        Column(f"batch {many} ch (M samples/s)", "batch_n", ".1f"),
        Column("stream (us per 10 samples)", "us_per_chunk", ".1f"),
        Column("Python loop (M samples/s)", "loop", ".2f"),
    ]


def report(rows: list[dict], fmt: Format) -> str:
    """JSON lines of :func:`run`'s rows, or their table by method."""
    if fmt == Format.JSON:
        return render(rows, [], fmt)
    table = by_method(rows)
    return render(table, columns(table), fmt)
