"""One step of `derivscope bench service`: ``rigs`` rigs at 1 kHz, batch 10, real time,
into one `derivscope serve` (or a group of ``workers``) for ``seconds``; its row of
figures (samples sent and estimated, backlog, latency, CPU, memory, recording size)."""

from __future__ import annotations

import contextlib
import json
import math
import signal
import sys
import time
from pathlib import Path

from viewer.recording_files import member_files

from ..core import zenoh_session
from ..core.processes import cpu_seconds, rss_mb
from .launch import Publisher, logged, samples_published, serve_cmd, start_rigs
from .status import BATCH, WORKER_COUNTS, H, StatusClient

GROUP = "derivscope"  # the group `serve --workers` forms


def _worker(st: dict | None) -> tuple | None:
    """The worker's :data:`WORKER_COUNTS` in a status (a group's merged: every member's
    summed); None without them."""
    worker = (st.get("worker") or {}) if st else {}
    counts = tuple(worker.get(k) for k in WORKER_COUNTS)
    return None if None in counts else counts


def _watch(
    svc, status: StatusClient, pubs: list[Publisher], rigs: int, members: int = 1
) -> tuple[float, list[float], dict]:
    """While the publishers run: the service's CPU (cores, from the moment every one of
    the ``rigs`` streams, each publisher having simulated its stream first, or else from
    its first estimated sample, to the publishers' end), its RSS (MB) every 0.5 s, and
    over the same time its worker's passes per s, the fraction of the time it worked and
    the fraction it gathered past the latency bound (saturated; a group: the mean over
    its ``members``)."""
    rss, first, every = [], None, None  # (cpu s, monotonic s, worker counts) marks
    while any(p.running() for p in pubs):
        if every is None:
            st = status.get(timeout=1.0) or {}
            mark = (cpu_seconds(svc.pid), time.monotonic(), _worker(st))
            if first is None and st.get("samples_in", 0) > 0:
                first = mark
            if len(st.get("rigs") or {}) >= rigs:  # every stream is on: measure from here
                every = mark
        rss.append(rss_mb(svc.pid))
        time.sleep(0.5)
    # (a step in which some rig never streamed: from the first sample; none: NaN)
    cpu0, t0, counts0 = every or first or (math.nan, time.monotonic(), None)
    elapsed = max(1e-9, time.monotonic() - t0)
    cpu = (cpu_seconds(svc.pid) - cpu0) / elapsed
    counts1 = _worker(status.get(timeout=1.0))
    worker = dict.fromkeys(("passes_per_s", "worker_busy", "saturated"))
    if counts0 is not None and counts1 is not None:
        passes, busy, saturated = (b - a for a, b in zip(counts0, counts1, strict=True))
        worker["passes_per_s"] = round(passes / elapsed, 1)
        worker["worker_busy"] = round(busy / elapsed / members, 3)
        worker["saturated"] = round(saturated / elapsed / members, 3)
    return cpu, rss, worker


def _recording(rrd: Path, final: dict, rigs: int, workers: int) -> tuple[int, float]:
    """The recording's size (bytes; a group's member files, removed) and the backlog
    (s of data: a group's merged, one service's queue peak over its messages per s)."""
    if not workers:
        return rrd.stat().st_size, final["queue"]["peak_messages"] / (rigs / (BATCH * H))
    files = member_files(rrd)
    size = sum(f.stat().st_size for f in files)
    for f in files:
        f.unlink(missing_ok=True)
    return size, final["backlog_s"]


def _say_losses(rigs: int, sent: int, final: dict) -> None:
    """On stderr (the rows keep their keys): where samples went when fewer were
    estimated than sent, and recording hand-over items dropped."""
    if sent > int(final.get("samples_in", 0)):
        short = {
            r: (x.get("first_seq"), x.get("samples"), x.get("rejected"))
            for r, x in final.get("rigs", {}).items()
            if x.get("samples") != sent // rigs or x.get("rejected")
        }
        why = {k: v for k, v in final.get("rejected", {}).items() if v}
        line = {"rigs": rigs, "rejected": why, "short_rigs": dict(list(short.items())[:10])}
        print(json.dumps(line), file=sys.stderr, flush=True)
    lost = (final.get("recording") or {}).get("dropped")
    if lost:  # the recording yields the CPU to the live path
        print(json.dumps({"rigs": rigs, "recording_dropped": lost}), file=sys.stderr, flush=True)


def run_step(
    rigs: int, seconds: float, out: Path, workers: int = 0, sinks: tuple[str, ...] = ()
) -> dict:
    """One step: ``rigs`` rigs at 1 kHz for ``seconds``; the row. With ``workers``,
    `serve --workers` (a router and that many members; CPU and RSS are the group's)."""
    port = zenoh_session.free_port()
    name = f"bench{rigs}"
    rrd = out / f"step_{rigs}.rrd"
    cmd = serve_cmd(port, rrd, name, sinks, rigs=rigs, workers=workers)
    with logged(cmd, out, name) as svc:
        group = GROUP if workers else None
        with StatusClient(port, name, group, max(1, workers)) as status:
            status.wait_up()
            with contextlib.ExitStack() as stack:
                pubs = start_rigs(stack, port, rigs, seconds, out, name, precompute=True)
                cpu, rss, worker = _watch(svc, status, pubs, rigs, max(1, workers))
                sent = samples_published(pubs)
            final = status.settle()
        svc.send_signal(signal.SIGTERM)
        svc.communicate(timeout=60)
    estimated = int(final.get("samples_in", 0))
    lat = final.get("latency_ms") or {"p50": float("nan"), "p99": float("nan")}
    size, backlog = _recording(rrd, final, rigs, workers)
    _say_losses(rigs, sent, final)
    row = {"workers": workers} if workers else {}
    return row | {
        "rigs": rigs,
        "samples_sent": sent,
        "samples_estimated": estimated,
        "dropped": max(0, sent - estimated),
        "backlog_s": round(backlog, 4),
        "latency_p50_ms": round(lat["p50"], 3),
        "latency_p99_ms": round(lat["p99"], 3),
        "service_cpu": round(cpu, 3),
        "passes_per_s": worker["passes_per_s"],
        "worker_busy": worker["worker_busy"],
        "saturated": worker["saturated"],
        "rss_mb": round(max(rss) if rss else float("nan"), 1),
        "rrd_kb_per_rig_s": round(size / 1024 / (rigs * seconds), 1),
    }
