"""`derivscope bench recovery`: nothing lost across restarts and handovers, measured.

Ten rigs at 1 kHz in real time, each with its history (``rig --history``), behind a
router; a session of the bench's own on the router's endpoint counts every estimate
per (rig, seq) and times it against the arrival of the same sample's position message.
Scenarios: ``sigterm_restart`` (`serve` stopped with SIGTERM, started again after 5 s),
``kill9_restart`` (the same with SIGKILL), ``group_kill9`` (`serve --workers 2`, one
member killed with SIGKILL; the supervisor starts it again). One row each, then a
``rig_rss`` row: the RSS of a rig process with and without its history.

- ``catch_up_s``: from the restart (the kill, in a group) until every rig that was
  behind has an estimate again within :data:`LIVE_LAG` s of its sample's arrival.
- ``latency_p99_ms_during_catch_up``: over the rigs that were not behind (a group's
  survivor's own rigs; none after a restart of the only service), sample arrival to
  estimate arrival, for estimates that arrived during the catch-up.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import psutil
import zenoh

from plant import wire

from ..core import messages, zenoh_session
from ..core.processes import rss_mb
from .launch import derivscope, logged, samples_published, start_rigs
from .report import Column, Format, Table

RIGS = 10
BEFORE = 5.0  # s of estimates before the stop or kill
OUTAGE = 5.0  # s a stopped service stays down
AFTER = 15.0  # s the rigs publish after the restart
LIVE_LAG = 0.1  # s: an estimate this close to its sample's arrival is live
RSS_SECONDS = 34.0  # s a rig publishes for the RSS row (its 30 s history full)
HISTORY_S = 30.0  # s, the rigs' history (the `rig --history` default)
SCENARIOS = ("sigterm_restart", "kill9_restart", "group_kill9")

COLUMNS = [
    Column("scenario", "scenario"),
    Column("rigs", "rigs"),
    Column("samples_sent", "samples_sent"),
    Column("samples_estimated_once", "samples_estimated_once"),
    Column("samples_lost", "samples_lost"),
    Column("samples_estimated_twice", "samples_estimated_twice"),
    Column("catch_up_s", "catch_up_s", ".2f"),
    Column("latency_p99_ms_during_catch_up", "latency_p99_ms_during_catch_up", ".1f"),
]
RSS_COLUMNS = [
    Column("scenario", "scenario"),
    Column("rigs", "rigs"),
    Column("history_s", "history_s", "g"),
    Column("rss_mb_with_history", "rss_mb_with_history", ".1f"),
    Column("rss_mb_without_history", "rss_mb_without_history", ".1f"),
    Column("history_mb_per_rig", "history_mb_per_rig", ".2f"),
]


class Watch(contextlib.AbstractContextManager):
    """The bench's session: per rig, how often each seq was estimated, when each
    position message arrived (by its last seq) and each estimate's arrival, member
    and lag behind its sample (s)."""

    def __init__(self, port: int) -> None:
        conf = zenoh_session.make_config(None, [f"tcp/127.0.0.1:{port}"])
        self.session = zenoh_session.open_session(conf)
        self.lock = threading.Lock()
        self.times: dict[str, Counter] = {}
        self.arrived: dict[str, dict[int, float]] = {}
        self.events: list[tuple[float, str, str, float]] = []  # (at, rig, member, lag)
        self.subs = [
            self.session.declare_subscriber(messages.estimates_key("*"), self._on_estimates),
            self.session.declare_subscriber(wire.position_key("*"), self._on_position),
        ]

    def _on_position(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        rig = wire.rig_from_key(str(sample.key_expr))
        b = wire.decode_position(sample.payload.to_bytes(), rig, 1 << 20)
        with self.lock:
            self.arrived.setdefault(rig, {})[b.seq + len(b) - 1] = now

    def _on_estimates(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        m = json.loads(sample.payload.to_bytes())
        rig, seq, n = m["rig"], int(m["seq"]), len(m["t"])
        with self.lock:
            self.times.setdefault(rig, Counter()).update(range(seq, seq + n))
            at = self.arrived.get(rig, {}).get(seq + n - 1)
            lag = float("nan") if at is None else now - at
            self.events.append((now, rig, str(m.get("service", "")), lag))

    def estimated(self) -> int:
        with self.lock:
            return sum(len(c) for c in self.times.values())

    def served(self, group: str = "*") -> int:
        """Members answering a status query."""
        replies = self.session.get(f"derivscope/service/{group}/member/*/status", timeout=2)
        return sum(r.ok is not None for r in replies)

    def settle(self, timeout: float = 30.0, quiet: float = 2.0) -> None:
        """Until no new (rig, seq) was estimated for ``quiet`` s (at most ``timeout``)."""
        deadline, last, since = time.monotonic() + timeout, -1, time.monotonic()
        while time.monotonic() < deadline:
            n = self.estimated()
            if n != last:
                last, since = n, time.monotonic()
            elif time.monotonic() - since >= quiet:
                return
            time.sleep(0.2)

    def close(self) -> None:
        for s in self.subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        self.session.close()

    def __exit__(self, *exc) -> None:
        self.close()


def _wait(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise RuntimeError(f"bench recovery: {what} within {timeout:g} s")
        time.sleep(0.2)


def _row(
    scenario: str, watch: Watch, sent: int, t0: float, behind: set[str], ahead: set[str]
) -> dict:
    """The scenario's figures (module docstring) from what ``watch`` saw."""
    per_rig = sent // RIGS
    with watch.lock:
        times = {r: dict(c) for r, c in watch.times.items()}
        events = list(watch.events)
    rigs = [f"rig{i}" for i in range(RIGS)]
    once = sum(sum(1 for s in range(per_rig) if times.get(r, {}).get(s) == 1) for r in rigs)
    lost = sum(sum(1 for s in range(per_rig) if s not in times.get(r, {})) for r in rigs)
    twice = sum(sum(1 for k in times.get(r, {}).values() if k > 1) for r in rigs)
    live_at = {}
    for at, rig, _, lag in events:
        if at > t0 and rig in behind and rig not in live_at and lag <= LIVE_LAG:
            live_at[rig] = at
    caught = max(live_at.values()) - t0 if len(live_at) == len(behind) else float("nan")
    end = t0 + (caught if np.isfinite(caught) else AFTER)
    lags = [lag for at, rig, _, lag in events if rig in ahead and t0 <= at <= end]
    lags = [x for x in lags if np.isfinite(x)]
    return {
        "scenario": scenario,
        "rigs": RIGS,
        "samples_sent": sent,
        "samples_estimated_once": once,
        "samples_lost": lost,
        "samples_estimated_twice": twice,
        "catch_up_s": round(caught, 3) if np.isfinite(caught) else None,
        "latency_p99_ms_during_catch_up": round(float(np.percentile(lags, 99)) * 1e3, 1)
        if lags
        else None,
    }


def _serve(port: int, out: Path, name: str, *extra: str) -> list[str]:
    return derivscope(
        "serve",
        *("--name", name, "--status-interval", "0", "--rrd", str(out / f"{name}.rrd")),
        *extra,
    )


def run_restart(out: Path, kill: bool) -> dict:
    """One service behind a router, stopped (SIGTERM, or SIGKILL with ``kill``) after
    :data:`BEFORE` s of estimates and started again :data:`OUTAGE` s later."""
    scenario = "kill9_restart" if kill else "sigterm_restart"
    port = zenoh_session.free_port()
    ep = f"tcp/127.0.0.1:{port}"
    serve = _serve(port, out, scenario, "--connect", ep, "--listen", "tcp/127.0.0.1:0")
    with contextlib.ExitStack() as stack:
        stack.enter_context(logged(derivscope("router", "--listen", ep), out, f"{scenario}_router"))
        watch = stack.enter_context(Watch(port))
        with logged(serve, out, f"{scenario}_first") as first:
            _wait(lambda: watch.served() > 0, 60, "the service did not answer")
            pubs = start_rigs(stack, port, RIGS, BEFORE + OUTAGE + AFTER, out, scenario)
            _wait(lambda: watch.estimated() > 0, 60, "no estimate came")
            time.sleep(BEFORE)
            os.killpg(first.pid, signal.SIGKILL if kill else signal.SIGTERM)
            first.wait(60)
        time.sleep(OUTAGE)
        t0 = time.monotonic()
        with logged(serve, out, f"{scenario}_second") as second:
            for p in pubs:
                p.proc.wait(BEFORE + OUTAGE + AFTER + 60)
            watch.settle()
            second.send_signal(signal.SIGTERM)
            second.wait(60)
        sent = samples_published(pubs)
        rigs = {f"rig{i}" for i in range(RIGS)}
        return _row(scenario, watch, sent, t0, rigs, set())


def _member_pid(supervisor: int, name: str) -> int:
    """The pid of the `serve --workers` member called ``name``."""
    for child in psutil.Process(supervisor).children():
        cmd = child.cmdline()
        if "--name" in cmd and cmd[cmd.index("--name") + 1] == name:
            return child.pid
    raise RuntimeError(f"bench recovery: no member {name}")


def run_group(out: Path) -> dict:
    """`serve --workers 2` (its router on the bench's port); member ``-0`` killed with
    SIGKILL after :data:`BEFORE` s of estimates (its supervisor starts it again)."""
    port = zenoh_session.free_port()
    ep = f"tcp/127.0.0.1:{port}"
    base = "benchrec"
    serve = _serve(port, out, base, "--listen", ep, "--workers", "2")
    with contextlib.ExitStack() as stack:
        sup = stack.enter_context(logged(serve, out, "group_kill9"))
        watch = stack.enter_context(Watch(port))
        _wait(lambda: watch.served() >= 2, 90, "the two members did not answer")
        pubs = start_rigs(stack, port, RIGS, BEFORE + AFTER, out, "group_kill9")
        _wait(lambda: watch.estimated() > 0, 60, "no estimate came")
        time.sleep(BEFORE)
        victim = f"{base}-0"
        with watch.lock:
            behind = {rig for _, rig, member, _ in watch.events if member == victim}
        os.kill(_member_pid(sup.pid, victim), signal.SIGKILL)
        t0 = time.monotonic()
        for p in pubs:
            p.proc.wait(BEFORE + AFTER + 60)
        watch.settle()
        sent = samples_published(pubs)
        ahead = {f"rig{i}" for i in range(RIGS)} - behind
        return _row("group_kill9", watch, sent, t0, behind, ahead)


def run_rss(out: Path) -> dict:
    """Two rig processes of :data:`RIGS` rigs each, one with a :data:`HISTORY_S` s
    history and one without, publishing :data:`RSS_SECONDS` s to a plain subscriber
    through a router; each one's peak RSS (MB)."""
    port = zenoh_session.free_port()
    ep = f"tcp/127.0.0.1:{port}"
    peak = {}
    with contextlib.ExitStack() as stack:
        stack.enter_context(logged(derivscope("router", "--listen", ep), out, "rss_router"))
        stack.enter_context(Watch(port))
        procs = {}
        for history in (HISTORY_S, 0.0):
            cmd = derivscope(
                "rig",
                *("--rigs", str(RIGS), "--seed", "0", "--speed", "1", "--batch", "10"),
                *("--duration", f"{RSS_SECONDS:g}", "--wait", "20", "--connect", ep),
                *("--history", f"{history:g}"),
            )
            procs[history] = stack.enter_context(logged(cmd, out, f"rss_rig_h{history:g}"))
            peak[history] = 0.0
        while any(p.poll() is None for p in procs.values()):
            for history, p in procs.items():
                if p.poll() is None:
                    peak[history] = max(peak[history], rss_mb(p.pid))
            time.sleep(0.5)
    return {
        "scenario": "rig_rss",
        "rigs": RIGS,
        "history_s": HISTORY_S,
        "rss_mb_with_history": round(peak[HISTORY_S], 1),
        "rss_mb_without_history": round(peak[0.0], 1),
        "history_mb_per_rig": round((peak[HISTORY_S] - peak[0.0]) / RIGS, 2),
    }


def main(scenarios: tuple[str, ...], out: Path | None, fmt: Format) -> int:
    """Each scenario's row as it comes, then the RSS row; 1 if a target was missed."""
    with contextlib.ExitStack() as stack:
        if out is None:
            import tempfile

            out = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench-rec-")))
        out.mkdir(parents=True, exist_ok=True)
        table = Table(COLUMNS, fmt)
        rows = []
        for s in scenarios:
            row = run_group(out) if s == "group_kill9" else run_restart(out, s == "kill9_restart")
            table.add(row)
            rows.append(row)
        rss = run_rss(out)
        if fmt != Format.JSON:
            print()
        Table(RSS_COLUMNS, fmt).add(rss)
    return 0 if all(_met(r) for r in rows) else 1


def _met(row: dict) -> bool:
    """Targets: nothing lost, nothing twice, a restart live again within 5 s."""
    quick = row["scenario"] == "group_kill9" or (row["catch_up_s"] or 99.0) <= 5.0
    return row["samples_lost"] == 0 and row["samples_estimated_twice"] == 0 and quick
