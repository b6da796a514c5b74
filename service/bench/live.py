"""`derivscope bench service`: the live service end to end, on loopback, in real time.

Each step starts `derivscope serve` (default methods, metrics, Zenoh publication and a
Rerun file sink) and rig publishers (`derivscope rig`, 1 kHz, batch 10, real time) as
separate processes, runs them for ``--step-seconds`` and prints one JSON line:

``rigs, samples_sent, samples_estimated, dropped, backlog_s, latency_p50_ms,
latency_p99_ms, service_cpu, rss_mb, rrd_kb_per_rig_s``

then a final line ``{"rigs_sustained", "dropped", "latency_p50_ms", "latency_p99_ms"}``:
the largest step with nothing dropped and a backlog under 1 s, and the latency of one
rig at batch 1 from publication in the rig's process to the arrival of the last
method's estimate in a third process. ``--overload RIGS`` runs only the overload check:
RIGS rigs for ``--overload-seconds``, RSS sampled every second, the shed messages
counted, the recording verified.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from viewer.recording_files import member_files

from ..core import messages, ownership, status_client, zenoh_session
from ..core.processes import cpu_seconds, process_group, rss_mb, running

STEPS = (1, 5, 10, 20, 30, 50, 60, 80, 100)
BATCH = 10
H = 1e-3
RIGS_PER_PUBLISHER = 30
_PUBLISHED = re.compile(r"published (\d+) samples x (\d+) rig")


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "service.cli", *args]


class _Status:
    """The bench's own Zenoh session, querying the service's status (one member's, or
    with ``group`` every member's, merged by :func:`merge`)."""

    def __init__(self, port: int, name: str, group: str | None = None, workers: int = 1) -> None:
        conf = zenoh_session.make_config(None, [f"tcp/127.0.0.1:{port}"])
        self.session = zenoh_session.open_session(conf)
        self.key = messages.status_key(name)
        self.group, self.workers = group, workers

    def get(self, timeout: float = 5.0) -> dict | None:
        if self.group is not None:
            members = status_client.query(self.session, self.group, min(timeout, 2.0))
            return merge(members) if len(members) >= self.workers else None
        for reply in self.session.get(self.key, timeout=timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return None

    def wait_up(self, timeout: float = 60.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self.get(timeout=1.0)
            if st is not None:
                return st
            time.sleep(0.2)
        raise RuntimeError("the service did not answer its status")

    def close(self) -> None:
        self.session.close()


def merge(members: list[dict]) -> dict:
    """One status for a group: counts summed, the queue's peak as the worst member's
    backlog in seconds (``backlog_s``), latency percentiles the worst member's."""
    out = {
        "members": len(members),
        "methods": members[0]["methods"] if members else [],
        "samples_in": sum(m.get("samples_in", 0) for m in members),
        "rejected": {},
        "rigs": {},
        "queue": {"messages": sum(m["queue"]["messages"] for m in members)},
    }
    backlog, p50, p99 = 0.0, [], []
    for m in members:
        for k, v in m.get("rejected", {}).items():
            out["rejected"][k] = out["rejected"].get(k, 0) + v
        out["rigs"].update(m.get("rigs", {}))
        served = max(1, len(m.get("rigs", {})))
        backlog = max(backlog, m["queue"]["peak_messages"] / (served / (BATCH * H)))
        if m.get("latency_ms"):
            p50.append(m["latency_ms"]["p50"])
            p99.append(m["latency_ms"]["p99"])
    out["backlog_s"] = backlog
    out["latency_ms"] = {"p50": max(p50), "p99": max(p99)} if p50 else None
    return out


def _log(out: Path, name: str) -> dict:
    """A service's stderr to ``out/<name>.log`` (a pipe the bench does not read while the
    step runs would fill)."""
    return {"stderr": (out / f"{name}.log").open("w")}


def _serve_cmd(
    port: int, rrd: Path, name: str, extra: tuple[str, ...] = (), rigs: int = 1, workers: int = 0
) -> list[str]:
    return _cmd(
        "serve",
        "--rrd",
        str(rrd),
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--name",
        name,
        "--status-interval",
        "0",
        "--max-rigs",
        str(max(64, rigs)),
        *extra,
        *(["--workers", str(workers)] if workers else []),
    )


def _rig_cmds(port: int, rigs: int, seconds: float, batch: int) -> list[list[str]]:
    out = []
    for first in range(0, rigs, RIGS_PER_PUBLISHER):
        n = min(RIGS_PER_PUBLISHER, rigs - first)
        out.append(
            _cmd(
                "rig",
                "--rigs",
                str(n),
                "--first-rig",
                str(first),
                "--seed",
                "0",
                "--speed",
                "1",
                "--duration",
                f"{seconds:g}",
                "--batch",
                str(batch),
                "--wait",
                "20",
                "--connect",
                f"tcp/127.0.0.1:{port}",
            )
        )
    return out


def _samples_published(procs: list[subprocess.Popen]) -> int:
    """Samples the finished `derivscope rig` processes say they published (all rigs)."""
    sent = 0
    for p in procs:
        _, err = p.communicate(timeout=30)
        m = _PUBLISHED.search(err)
        sent += int(m.group(1)) * int(m.group(2)) if m else 0
    return sent


def _verify(rrd: Path) -> bool:
    """``rerun rrd verify`` (its launcher starts a child: run it as a group)."""
    rerun = Path(sys.executable).with_name("rerun")
    exe = str(rerun) if rerun.exists() else shutil.which("rerun") or "rerun"
    with tempfile.TemporaryDirectory() as home:
        env = dict(os.environ, HOME=home, RERUN_ANALYTICS="false")
        with running([exe, "rrd", "verify", str(rrd)], env=env) as proc:
            try:
                proc.communicate(timeout=300)
            except subprocess.TimeoutExpired:
                return False
            return proc.returncode == 0


def run_step(rigs: int, seconds: float, out: Path, batch: int = BATCH, workers: int = 0) -> dict:
    """One step: ``rigs`` rigs at 1 kHz for ``seconds``; the JSON row. With ``workers``,
    `serve --workers` (a router and that many members; CPU and RSS are the group's)."""
    port = zenoh_session.free_port()
    name = f"bench{rigs}"
    rrd = out / f"step_{rigs}.rrd"
    with running(_serve_cmd(port, rrd, name, rigs=rigs, workers=workers), **_log(out, name)) as svc:
        status = _Status(port, name, "derivscope" if workers else None, max(1, workers))
        try:
            status.wait_up()
            rss, cpu0, t0 = [], None, None
            pubs = [running(c) for c in _rig_cmds(port, rigs, seconds, batch)]
            with contextlib.ExitStack() as stack:
                procs = [stack.enter_context(p) for p in pubs]
                while any(p.poll() is None for p in procs):
                    if cpu0 is None:
                        st = status.get(timeout=1.0) or {}
                        if st.get("samples_in", 0) > 0:  # the stream is on: measure from here
                            cpu0, t0 = cpu_seconds(svc.pid), time.monotonic()
                    rss.append(rss_mb(svc.pid))
                    time.sleep(0.5)
                cpu = (cpu_seconds(svc.pid) - (cpu0 or 0.0)) / (time.monotonic() - (t0 or 1.0))
                sent = _samples_published(procs)
            final = _settle(status)
        finally:
            status.close()
        svc.send_signal(signal.SIGTERM)
        svc.communicate(timeout=60)
    estimated = int(final.get("samples_in", 0))
    lat = final.get("latency_ms") or {"p50": float("nan"), "p99": float("nan")}
    rate = rigs / (batch * H)  # messages per second
    if workers:
        files = member_files(rrd)
        size = sum(f.stat().st_size for f in files)
        backlog = final["backlog_s"]
        for f in files:
            f.unlink(missing_ok=True)
    else:
        size = rrd.stat().st_size
        backlog = final["queue"]["peak_messages"] / rate
    if sent > estimated:  # say where the samples went (stderr: the rows keep their keys)
        short = {
            r: (x.get("first_seq"), x.get("samples"), x.get("rejected"))
            for r, x in final.get("rigs", {}).items()
            if x.get("samples") != sent // rigs or x.get("rejected")
        }
        why = {k: v for k, v in final.get("rejected", {}).items() if v}
        print(
            json.dumps(
                {"rigs": rigs, "rejected": why, "short_rigs": dict(list(short.items())[:10])}
            ),
            file=sys.stderr,
            flush=True,
        )
    lost = (final.get("recording") or {}).get("dropped")
    if lost:  # the recording yields the CPU to the live path (stderr: the rows keep their keys)
        print(json.dumps({"rigs": rigs, "recording_dropped": lost}), file=sys.stderr, flush=True)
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
        "rss_mb": round(max(rss) if rss else float("nan"), 1),
        "rrd_kb_per_rig_s": round(size / 1024 / (rigs * seconds), 1),
    }


def _settle(status: _Status, timeout: float = 15.0, quiet: float = 2.0) -> dict:
    """The status once the service has processed everything: its queue empty and its
    counts (samples estimated, messages rejected) unchanged for ``quiet`` s. (The queue
    is empty as soon as the worker has taken a pass's messages, and a pass under
    overload can take most of a second: one unchanged reading is not enough.)"""

    def counts(st: dict) -> tuple:
        return st.get("samples_in"), sum((st.get("rejected") or {}).values())

    last, since, deadline = None, 0.0, time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = status.get() or {}
        now = time.monotonic()
        if last is None or counts(st) != counts(last):
            since = now
        elif now - since >= quiet and st.get("queue", {}).get("messages", 1) == 0:
            return st
        last = st
        time.sleep(0.25)
    return last or {}


def steal_ticks() -> tuple[int, int]:
    """(stolen, all) CPU ticks of this machine so far (/proc/stat): on a virtual machine
    the host's other guests take ``stolen``, and latency tails follow it."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    return fields[7] if len(fields) > 7 else 0, sum(fields)


def run_latency(seconds: float, out: Path) -> dict:
    """One rig at batch 1: publication (rig process) -> last method's estimate (third)."""
    steal0, all0 = steal_ticks()
    port = zenoh_session.free_port()
    connect = f"tcp/127.0.0.1:{port}"
    sent_f, recv_f = out / "latency_sent.json", out / "latency_recv.json"
    probe = [sys.executable, "-m", "service.bench.probe"]
    with running(_serve_cmd(port, out / "latency.rrd", "benchlat"), **_log(out, "benchlat")) as svc:
        status = _Status(port, "benchlat")
        try:
            status.wait_up()
            methods = len(status.get()["methods"])
            listen = [*probe, "listen", "--connect", connect, "--methods", str(methods)]
            with running([*listen, "--out", str(recv_f)]) as lis:
                lis.stderr.readline()  # "listening"
                time.sleep(1.0)  # its subscription has propagated
                pub = [*probe, "publish", "--connect", connect, "--seconds", f"{seconds:g}"]
                with running([*pub, "--out", str(sent_f)]) as p:
                    p.communicate(timeout=seconds + 60)
                time.sleep(1.0)
                lis.send_signal(signal.SIGTERM)
                lis.communicate(timeout=30)
            inside = (status.get() or {}).get("latency_ms") or {}
        finally:
            status.close()
        svc.send_signal(signal.SIGTERM)
        svc.communicate(timeout=60)
    sent = {int(k): v for k, v in json.loads(sent_f.read_text()).items()}
    recv = {int(k): v for k, v in json.loads(recv_f.read_text()).items()}
    steal1, all1 = steal_ticks()
    warm = 1000  # the first second: sessions and routes settle
    lat = np.array([recv[s] - sent[s] for s in sent if s >= warm and s in recv]) / 1e6
    missing = sum(1 for s in sent if s >= warm and s not in recv)
    return {
        "latency_p50_ms": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
        "latency_p99_ms": round(float(np.percentile(lat, 99)), 3) if lat.size else None,
        "latency_samples": int(lat.size),
        "service_p50_ms": inside.get("p50"),  # arrival -> published, inside the service
        "service_p99_ms": inside.get("p99"),
        "latency_missing": missing,
        "cpu_stolen_by_host": round((steal1 - steal0) / max(1, all1 - all0), 3),
    }


HANDOVER_RIGS = 20


def run_handover(rigs: int, out: Path, before: float = 6.0, after: float = 6.0) -> dict:
    """Two members of a group behind a router, ``rigs`` rigs; kill -9 one member after
    ``before`` s. Per rig it owned: time from the kill to the survivor's first estimate,
    and the samples between the last estimate of the dead member and the survivor's
    first (lost). Then: rigs estimated by more than one member after the handover."""
    port = zenoh_session.free_port()
    grp, a, b = "benchho", "member-a", "member-b"
    router_cmd = _cmd("router", "--listen", f"tcp/127.0.0.1:{port}")
    connect = ["--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0"]

    def member(name: str) -> list[str]:
        return _cmd(
            "serve",
            "--group",
            grp,
            "--name",
            name,
            "--status-interval",
            "0",
            "--rrd",
            str(out / f"handover_{name}.rrd"),
            *connect,
        )

    seen: dict[str, list[tuple[float, str, int, int]]] = {}
    with contextlib.ExitStack() as stack:
        stack.enter_context(running(router_cmd, **_log(out, "handover_router")))
        procs = {n: stack.enter_context(running(member(n), **_log(out, n))) for n in (a, b)}
        conf = zenoh_session.make_config(None, [f"tcp/127.0.0.1:{port}"])
        session = stack.enter_context(contextlib.closing(zenoh_session.open_session(conf)))
        zenoh_session.wait_connected(session, 10.0)
        deadline = time.monotonic() + 60
        while len(status_client.query(session, grp, 1.0)) < 2:
            if time.monotonic() > deadline:
                raise RuntimeError("the two members did not come up")
            time.sleep(0.3)

        def on_estimate(sample) -> None:
            m = json.loads(sample.payload.to_bytes())
            seen.setdefault(m["rig"], []).append(
                (time.monotonic(), m["service"], m["seq"], len(m["t"]))
            )

        sub = session.declare_subscriber(messages.estimates_key("*"), on_estimate)
        stack.callback(sub.undeclare)
        seconds = before + after + 2.0
        pubs = [stack.enter_context(running(c)) for c in _rig_cmds(port, rigs, seconds, BATCH)]
        t_start = time.monotonic()
        while not seen and time.monotonic() - t_start < 30:
            time.sleep(0.05)
        time.sleep(before)
        t_kill = time.monotonic()
        os.killpg(procs[a].pid, signal.SIGKILL)
        for p in pubs:
            p.communicate(timeout=seconds + 60)
        time.sleep(1.0)
    moved = [r for r in seen if ownership.owner({a, b}, r) == a]
    times, lost, twice = [], [], 0
    for r in sorted(seen):
        rows = seen[r]
        if r in moved:
            old = [x for x in rows if x[1] == a and x[0] <= t_kill + 1.0]
            new = [x for x in rows if x[1] == b]
            if not new:
                times.append(float("inf"))
                continue
            last_end = max(x[2] + x[3] for x in old) if old else new[0][2]
            times.append(new[0][0] - t_kill)
            lost.append(max(0, new[0][2] - last_end))
        later = {x[1] for x in rows if x[0] > t_kill + 2.0}
        twice += len(later) > 1
    return {
        "handover_rigs": rigs,
        "rigs_moved": len(moved),
        "time_to_estimate_s_max": round(max(times), 3) if times else None,
        "time_to_estimate_s_mean": round(float(np.mean(times)), 3) if times else None,
        "samples_lost_total": int(sum(lost)),
        "samples_lost_max_per_rig": int(max(lost)) if lost else 0,
        "rigs_estimated_twice_after": twice,
    }


def _rss_by_process(pgid: int) -> dict[str, float]:
    """Resident memory of the service (the group leader) and of its other processes, MB."""
    out = {"service": 0.0, "others": 0.0}
    for pid in process_group(pgid):
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    out["service" if pid == pgid else "others"] += int(line.split()[1]) / 1024
    return out


def run_overload(rigs: int, seconds: float, out: Path) -> dict:
    """``rigs`` rigs for ``seconds``: RSS every second, shed messages, recording verified.

    The RSS growth is taken from the moment every rig is estimated and recorded (the
    status's ``rigs`` and ``recording.rigs``: the per-rig state and the dashboard are
    built) to the end of the run; the RSS at 10 s and the peak are printed too. Every
    10 s a line on stderr gives the service's and its recording process's RSS apart.
    """
    port = zenoh_session.free_port()
    rrd = out / f"overload_{rigs}.rrd"
    with running(_serve_cmd(port, rrd, "benchover", rigs=rigs), **_log(out, "benchover")) as svc:
        status = _Status(port, "benchover")
        try:
            status.wait_up()
            rss: list[float] = []
            with contextlib.ExitStack() as stack:
                procs = [
                    stack.enter_context(running(c)) for c in _rig_cmds(port, rigs, seconds, BATCH)
                ]
                t0 = time.monotonic()
                warm = None  # index in ``rss`` when every rig is estimated and recorded
                while any(p.poll() is None for p in procs):
                    parts = _rss_by_process(svc.pid)
                    rss.append(parts["service"] + parts["others"])
                    if warm is None and len(rss) % 2 == 0:
                        now = status.get(timeout=2.0) or {}
                        recorded = (now.get("recording") or {}).get("rigs") or 0
                        if len(now.get("rigs", {})) >= rigs and recorded >= rigs:
                            warm = len(rss) - 1
                    if len(rss) % 10 == 1:
                        trace = {k: round(v, 1) for k, v in parts.items()}
                        trace["t_s"] = round(time.monotonic() - t0)
                        print(json.dumps({"overload_rss_mb": trace}), file=sys.stderr, flush=True)
                    time.sleep(1.0)
                sent = _samples_published(procs)
                st = _settle(status)
        finally:
            status.close()
        t_stop = time.monotonic()
        svc.send_signal(signal.SIGTERM)
        svc.communicate(timeout=120)
        stop_s = time.monotonic() - t_stop
    ten = rss[min(10, len(rss) - 1)] if rss else float("nan")
    at_warm = rss[warm] if warm is not None else float("nan")
    return {
        "overload_rigs": rigs,
        "seconds": seconds,
        "shed_messages": st.get("rejected", {}).get("overload"),
        "rejected": {k: v for k, v in st.get("rejected", {}).items() if v},
        "samples_sent": sent,
        "samples_estimated": st.get("samples_in"),
        "queue_peak_messages": st.get("queue", {}).get("peak_messages"),
        "latency_p99_ms": (st.get("latency_ms") or {}).get("p99"),
        "rss_mb_at_10s": round(ten, 1),
        "all_rigs_recorded_at_s": warm,
        "rss_mb_all_rigs_recorded": round(at_warm, 1),
        "rss_mb_end": round(rss[-1], 1) if rss else None,
        "rss_mb_max": round(max(rss), 1) if rss else None,
        "rss_growth_mb_since_all_rigs_recorded": round(rss[-1] - at_warm, 1),
        "rss_window_s": len(rss) - 1 - warm if warm is not None else 0,
        "rss_growth_mb_last_60s": round(rss[-1] - rss[-61], 1) if len(rss) > 60 else None,
        "sigterm_to_exit_s": round(stop_s, 2),
        "recording_dropped": (st.get("recording") or {}).get("dropped"),  # hand-over items
        "rrd_verified": _verify(rrd),
    }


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


def main(args: argparse.Namespace) -> int:
    out_arg = getattr(args, "out", None)
    tmp = None if out_arg else tempfile.TemporaryDirectory(prefix="derivscope-bench-")
    out = Path(out_arg or tmp.name)
    out.mkdir(parents=True, exist_ok=True)
    try:
        if args.overload:
            print(json.dumps(run_overload(args.overload, args.overload_seconds, out)), flush=True)
            return 0
        # the latency run first, on a quiet machine (after the 100-rig step the disk is
        # still writing its recording back)
        lat = run_latency(max(20.0, args.step_seconds), out)
        sustained = 0
        rows = []
        workers = args.workers or 0
        if workers:
            print(json.dumps(run_handover(HANDOVER_RIGS, out)), file=sys.stderr, flush=True)
        for rigs in args.rigs or STEPS:
            row = run_step(rigs, args.step_seconds, out, workers=workers)
            rows.append(row)
            print(json.dumps(row), flush=True)
            if row["dropped"] == 0 and row["backlog_s"] < 1.0:
                sustained = max(sustained, rigs)
            (out / f"step_{rigs}.rrd").unlink(missing_ok=True)
        at = [r for r in rows if r["rigs"] == sustained] or rows[:1]  # else the first step
        final = ({"workers": workers} if workers else {}) | {
            "rigs_sustained": sustained,
            "dropped": at[0]["dropped"],
            "latency_p50_ms": lat["latency_p50_ms"],
            "latency_p99_ms": lat["latency_p99_ms"],
        }
        print(json.dumps(final), flush=True)
        print(json.dumps(lat), file=sys.stderr)
        if getattr(args, "plot", None):
            plot(rows, final, Path(args.plot))
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0
