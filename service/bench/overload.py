"""The overload run of `derivscope bench service --overload RIGS`: more rigs than the
service keeps up with, for minutes. Its resident memory every second (the service and
its recording process apart on stderr every 10 s), the messages it shed and counted,
the time from SIGTERM to its exit, and whether its recording still verifies."""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import time
from pathlib import Path

from ..core import zenoh_session
from ..core.kinds import RejectKind
from ..core.processes import process_group
from .launch import Publisher, logged, samples_published, serve_cmd, start_rigs, verify_rrd
from .status import StatusClient


def rss_by_process(pgid: int) -> dict[str, float]:
    """Resident memory of the service (the group leader) and of its other processes, MB."""
    out = {"service": 0.0, "others": 0.0}
    for pid in process_group(pgid):
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    out["service" if pid == pgid else "others"] += int(line.split()[1]) / 1024
    return out


def _watch(svc, status: StatusClient, pubs: list[Publisher], rigs: int):
    """While the publishers run: the service's RSS (MB) every second, and the index in
    it of the moment every rig is estimated and recorded (None if never)."""
    rss: list[float] = []
    warm = None
    t0 = time.monotonic()
    while any(p.running() for p in pubs):
        parts = rss_by_process(svc.pid)
        rss.append(parts["service"] + parts["others"])
        if warm is None and len(rss) % 2 == 0:
            st = status.get(timeout=2.0) or {}
            recorded = (st.get("recording") or {}).get("rigs") or 0
            if len(st.get("rigs", {})) >= rigs and recorded >= rigs:
                warm = len(rss) - 1
        if len(rss) % 10 == 1:
            trace = {k: round(v, 1) for k, v in parts.items()}
            trace["t_s"] = round(time.monotonic() - t0)
            print(json.dumps({"overload_rss_mb": trace}), file=sys.stderr, flush=True)
        time.sleep(1.0)
    return rss, warm


def _rss_figures(rss: list[float], warm: int | None) -> dict:
    """RSS at 10 s, when every rig was recorded, at the end, its peak and its growth."""
    nan = float("nan")
    at_warm = rss[warm] if warm is not None else nan
    return {
        "rss_mb_at_10s": round(rss[min(10, len(rss) - 1)] if rss else nan, 1),
        "all_rigs_recorded_at_s": warm,
        "rss_mb_all_rigs_recorded": round(at_warm, 1),
        "rss_mb_end": round(rss[-1], 1) if rss else None,
        "rss_mb_max": round(max(rss), 1) if rss else None,
        "rss_growth_mb_since_all_rigs_recorded": round(rss[-1] - at_warm, 1) if rss else None,
        "rss_window_s": len(rss) - 1 - warm if warm is not None else 0,
        "rss_growth_mb_last_60s": round(rss[-1] - rss[-61], 1) if len(rss) > 60 else None,
    }


def run_overload(rigs: int, seconds: float, out: Path) -> dict:
    """``rigs`` rigs for ``seconds``; the row of the module's docstring. The RSS growth
    is taken from the moment every rig is estimated and recorded (the status's ``rigs``
    and ``recording.rigs``: the per-rig state and the dashboard are built) to the end."""
    port = zenoh_session.free_port()
    rrd = out / f"overload_{rigs}.rrd"
    with logged(serve_cmd(port, rrd, "benchover", rigs=rigs), out, "benchover") as svc:
        with StatusClient(port, "benchover") as status:
            status.wait_up()
            with contextlib.ExitStack() as stack:
                pubs = start_rigs(stack, port, rigs, seconds, out, "benchover")
                rss, warm = _watch(svc, status, pubs, rigs)
                sent = samples_published(pubs)
            st = status.settle()
        t_stop = time.monotonic()
        svc.send_signal(signal.SIGTERM)
        svc.communicate(timeout=120)
        stop_s = time.monotonic() - t_stop
    rejected = st.get("rejected", {})
    return {
        "overload_rigs": rigs,
        "seconds": seconds,
        "shed_messages": rejected.get(RejectKind.OVERLOAD),
        "rejected": {k: v for k, v in rejected.items() if v},
        "samples_sent": sent,
        "samples_estimated": st.get("samples_in"),
        "queue_peak_messages": st.get("queue", {}).get("peak_messages"),
        "latency_p99_ms": (st.get("latency_ms") or {}).get("p99"),
        **_rss_figures(rss, warm),
        "sigterm_to_exit_s": round(stop_s, 2),
        "recording_dropped": (st.get("recording") or {}).get("dropped"),  # hand-over items
        "rrd_verified": verify_rrd(rrd),
    }
