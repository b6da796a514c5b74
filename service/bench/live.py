"""`derivscope bench service`: the live service end to end, on loopback, in real time.

Each step (``steps.py``) starts `derivscope serve` (default methods, metrics, Zenoh
publication and a Rerun file sink) and rig publishers (`derivscope rig --json`, 1 kHz,
batch 10, real time) as separate processes, runs them for ``--step-seconds`` and gives
one row:

``rigs, samples_sent, samples_estimated, dropped, backlog_s, latency_p50_ms,
latency_p99_ms, service_cpu, passes_per_s, worker_busy, saturated, rss_mb,
rrd_kb_per_rig_s`` (``worker_busy``: the fraction of the step the worker spent in its
passes; ``saturated``: the fraction it gathered input past the latency bound, so as not
to fall behind)

then a final row ``{"rigs_sustained", "dropped", "latency_p50_ms", "latency_p99_ms"}``:
the largest step with nothing dropped and a backlog under 1 s, and the latency of one
rig at batch 1 from publication in the rig's process to the arrival of the last
method's estimate in a third process (``latency.py``). With ``--workers N`` every step
runs a group of N and a kill -9 handover run comes first (``handover.py``, its row on
stderr). ``--overload RIGS`` runs only the overload check (``overload.py``),
``--latency-only`` only the latency run.

Every figure comes from structured output: the service's status queries, the rigs'
JSON summary lines, the probe's files.
"""

from __future__ import annotations

import contextlib
import json
import sys
import tempfile
from pathlib import Path

from .handover import HANDOVER_RIGS, run_handover
from .latency import run_latency
from .launch import sink_args
from .overload import run_overload
from .report import FIGURES, Column, Format, Table, as_figures, render
from .settings import ServiceBench
from .steps import run_step

STEP_KEYS = (
    "rigs",
    "samples_sent",
    "samples_estimated",
    "dropped",
    "backlog_s",
    "latency_p50_ms",
    "latency_p99_ms",
    "service_cpu",
    "passes_per_s",
    "worker_busy",
    "saturated",
    "rss_mb",
    "rrd_kb_per_rig_s",
)
FINAL_KEYS = ("rigs_sustained", "dropped", "latency_p50_ms", "latency_p99_ms")
SUSTAINED_BACKLOG_S = 1.0  # a step is sustained with nothing dropped and a backlog under this


def _columns(keys: tuple[str, ...], workers: int) -> list[Column]:
    return [Column(k, k) for k in (("workers",) if workers else ()) + keys]


def run(bench: ServiceBench, fmt: Format, out: Path) -> None:
    """The runs ``bench`` asks for, each row printed as it comes in ``fmt`` (``out``:
    the recordings and logs)."""
    if bench.overload:
        row = run_overload(bench.overload, bench.overload_seconds, out)
        print(render([row] if fmt == Format.JSON else as_figures(row), FIGURES, fmt))
        return
    # the latency run first, on a quiet machine (after the 100-rig step the disk is
    # still writing its recording back)
    sinks = lambda name: sink_args(out, name, bench.foxglove, bench.mcap)  # noqa: E731
    lat = run_latency(max(20.0, bench.step_seconds), out, sinks("benchlat"))
    if bench.latency_only:
        print(render([lat] if fmt == Format.JSON else as_figures(lat), FIGURES, fmt))
        return
    if bench.workers:
        print(json.dumps(run_handover(HANDOVER_RIGS, out)), file=sys.stderr, flush=True)
    rows = []
    table = Table(_columns(STEP_KEYS, bench.workers), fmt)
    for rigs in bench.steps:
        row = run_step(rigs, bench.step_seconds, out, bench.workers, sinks(f"bench{rigs}"))
        rows.append(row)
        table.add(row)
        (out / f"step_{rigs}.rrd").unlink(missing_ok=True)
        (out / f"bench{rigs}.mcap").unlink(missing_ok=True)
    final = summary(rows, lat, bench.workers)
    if fmt != Format.JSON:
        print()
    Table(_columns(FINAL_KEYS, bench.workers), fmt).add(final)
    print(json.dumps(lat), file=sys.stderr)
    if bench.plot:
        plot(rows, final, Path(bench.plot))


def summary(rows: list[dict], lat: dict, workers: int = 0) -> dict:
    """The final row: the largest sustained step, what it dropped, the batch-1 latency."""
    ok = [r["rigs"] for r in rows if r["dropped"] == 0 and r["backlog_s"] < SUSTAINED_BACKLOG_S]
    sustained = max(ok, default=0)
    at = [r for r in rows if r["rigs"] == sustained] or rows[:1]  # else the first step
    return ({"workers": workers} if workers else {}) | {
        "rigs_sustained": sustained,
        "dropped": at[0]["dropped"],
        "latency_p50_ms": lat["latency_p50_ms"],
        "latency_p99_ms": lat["latency_p99_ms"],
    }


def main(bench: ServiceBench, fmt: Format) -> int:
    """:func:`run` in ``bench.out`` (a temporary folder if None, removed after)."""
    if bench.out is None:
        place = tempfile.TemporaryDirectory(prefix="derivscope-bench-")
    else:
        place = contextlib.nullcontext(bench.out)
    with place as folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        run(bench, fmt, Path(folder))
    return 0


def plot(rows: list[dict], final: dict, path: Path) -> Path:
    """Latency (p50, p99) and service CPU against the number of rigs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rigs = [r["rigs"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    ax1.plot(rigs, [r["latency_p50_ms"] for r in rows], "o-", label="p50")
    ax1.plot(rigs, [r["latency_p99_ms"] for r in rows], "s-", label="p99")
    ax1.set_yscale("log")
    ax1.set_xlabel("rigs at 1 kHz, batch 10")
    ax1.set_ylabel("arrival -> estimates published (ms)")
    ax1.axvline(final["rigs_sustained"], color="grey", ls="--", lw=1, label="sustained")
    ax1.legend()
    ax1.grid(True, alpha=0.3)
    ax2.plot(rigs, [r["service_cpu"] for r in rows], "o-", color="tab:green")
    ax2.set_xlabel("rigs at 1 kHz, batch 10")
    ax2.set_ylabel("service CPU (cores, recorder included)")
    ax2.axvline(final["rigs_sustained"], color="grey", ls="--", lw=1)
    ax2.grid(True, alpha=0.3)
    fig.suptitle("derivscope bench service (2 cores, publishers on the same machine)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
