"""The latency run of `derivscope bench service`: one rig at batch 1, from the sample's
publication in the rig's process to the arrival of its estimates (every method) in a
third process (the probe, ``probe.py``), with the host's CPU steal over the run."""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import numpy as np

from ..core import zenoh_session
from ..core.processes import running
from .launch import logged, serve_cmd
from .probe import READY_SCHEMA
from .status import StatusClient

WARM = 1000  # samples: the first second, while sessions and routes settle, is not counted
PROBE = [sys.executable, "-m", "service.bench.probe"]


def steal_ticks() -> tuple[int, int]:
    """(stolen, all) CPU ticks of this machine so far (/proc/stat): on a virtual machine
    the host's other guests take ``stolen``, and latency tails follow it."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    return fields[7] if len(fields) > 7 else 0, sum(fields)


def _wait_ready(proc) -> None:
    """Until the listener says it is subscribed (its first stdout line)."""
    line = proc.stdout.readline()
    try:
        ready = json.loads(line).get("schema") == READY_SCHEMA
    except (ValueError, AttributeError):
        ready = False
    if not ready:
        raise RuntimeError(f"the latency probe's listener did not start ({line.strip()!r})")


def _probe(connect: str, methods: int, seconds: float, sent_f: Path, recv_f: Path) -> None:
    """The listener, then the publisher for ``seconds``; both write their times."""
    listen = [*PROBE, "listen", "--connect", connect, "--methods", str(methods)]
    with running([*listen, "--out", str(recv_f)]) as lis:
        _wait_ready(lis)
        time.sleep(1.0)  # its subscription has propagated
        pub = [*PROBE, "publish", "--connect", connect, "--seconds", f"{seconds:g}"]
        with running([*pub, "--out", str(sent_f)]) as p:
            p.communicate(timeout=seconds + 60)
        time.sleep(1.0)
        lis.send_signal(signal.SIGTERM)
        lis.communicate(timeout=30)


def _times(path: Path) -> dict[int, int]:
    return {int(k): v for k, v in json.loads(path.read_text()).items()}


def run_latency(seconds: float, out: Path, sinks: tuple[str, ...] = ()) -> dict:
    """One rig at batch 1 for ``seconds``: publication (rig process) -> last method's
    estimate (third process), percentiles in ms; the service's own (arrival ->
    published) beside them."""
    steal0, all0 = steal_ticks()
    port = zenoh_session.free_port()
    sent_f, recv_f = out / "latency_sent.json", out / "latency_recv.json"
    cmd = serve_cmd(port, out / "latency.rrd", "benchlat", sinks)
    with logged(cmd, out, "benchlat") as svc:
        with StatusClient(port, "benchlat") as status:
            methods = len(status.wait_up()["methods"])
            _probe(f"tcp/127.0.0.1:{port}", methods, seconds, sent_f, recv_f)
            inside = (status.get() or {}).get("latency_ms") or {}
        svc.send_signal(signal.SIGTERM)
        svc.communicate(timeout=60)
    sent, recv = _times(sent_f), _times(recv_f)
    steal1, all1 = steal_ticks()
    lat = np.array([recv[s] - sent[s] for s in sent if s >= WARM and s in recv]) / 1e6
    missing = sum(1 for s in sent if s >= WARM and s not in recv)
    return {
        "latency_p50_ms": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
        "latency_p99_ms": round(float(np.percentile(lat, 99)), 3) if lat.size else None,
        "latency_samples": int(lat.size),
        "service_p50_ms": inside.get("p50"),  # arrival -> published, inside the service
        "service_p99_ms": inside.get("p99"),
        "latency_missing": missing,
        "cpu_stolen_by_host": round((steal1 - steal0) / max(1, all1 - all0), 3),
    }
