"""The handover run of `derivscope bench service --workers`: two members of a group
behind a router, ``rigs`` rigs; one member killed (SIGKILL) mid-run. Per rig it owned:
the time from the kill to the survivor's first estimate, and the samples between the
dead member's last estimate and the survivor's first (lost); then the rigs estimated by
more than one member after the handover (there should be none)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from pathlib import Path

import numpy as np

from ..core import messages, ownership, status_client, zenoh_session
from .launch import derivscope, logged, start_rigs

HANDOVER_RIGS = 20
GROUP, KILLED, SURVIVOR = "benchho", "member-a", "member-b"

Seen = dict[str, list[tuple[float, str, int, int]]]  # rig: (arrival, member, seq, samples)


def _member_cmd(name: str, port: int, out: Path) -> list[str]:
    return derivscope(
        "serve",
        *("--group", GROUP, "--name", name, "--status-interval", "0"),
        *("--rrd", str(out / f"handover_{name}.rrd")),
        *("--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0"),
    )


def _group_up(stack: contextlib.ExitStack, port: int, out: Path) -> tuple[dict, object]:
    """A router and the two members on ``stack``, and a session that sees both."""
    router = derivscope("router", "--listen", f"tcp/127.0.0.1:{port}")
    stack.enter_context(logged(router, out, "handover_router"))
    procs = {
        n: stack.enter_context(logged(_member_cmd(n, port, out), out, n))
        for n in (KILLED, SURVIVOR)
    }
    conf = zenoh_session.make_config(None, [f"tcp/127.0.0.1:{port}"])
    session = stack.enter_context(contextlib.closing(zenoh_session.open_session(conf)))
    zenoh_session.wait_connected(session, 10.0)
    deadline = time.monotonic() + 60
    while len(status_client.query(session, GROUP, 1.0)) < 2:
        if time.monotonic() > deadline:
            raise RuntimeError("the two members did not come up")
        time.sleep(0.3)
    return procs, session


def _collect(stack: contextlib.ExitStack, session, seen: Seen) -> None:
    """Every estimates message of every rig into ``seen`` (arrival time, member, seq,
    samples), until ``stack`` closes."""

    def on_estimate(sample) -> None:
        m = json.loads(sample.payload.to_bytes())
        seen.setdefault(m["rig"], []).append(
            (time.monotonic(), m["service"], m["seq"], len(m["t"]))
        )

    sub = session.declare_subscriber(messages.estimates_key("*"), on_estimate)
    stack.callback(sub.undeclare)


def _figures(seen: Seen, t_kill: float, rigs: int) -> dict:
    """The row: per moved rig, time to the survivor's first estimate and samples lost."""
    moved = [r for r in seen if ownership.owner({KILLED, SURVIVOR}, r) == KILLED]
    times, lost, twice = [], [], 0
    for r in sorted(seen):
        rows = seen[r]
        if r in moved:
            old = [x for x in rows if x[1] == KILLED and x[0] <= t_kill + 1.0]
            new = [x for x in rows if x[1] == SURVIVOR]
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


def run_handover(rigs: int, out: Path, before: float = 6.0, after: float = 6.0) -> dict:
    """The run of the module's docstring: the kill ``before`` s after the first
    estimate, the rigs publishing ``after`` s more (and 2 s of margin)."""
    port = zenoh_session.free_port()
    seen: Seen = {}
    with contextlib.ExitStack() as stack:
        procs, session = _group_up(stack, port, out)
        _collect(stack, session, seen)
        seconds = before + after + 2.0
        pubs = start_rigs(stack, port, rigs, seconds, out, "handover")
        t_start = time.monotonic()
        while not seen and time.monotonic() - t_start < 30:
            time.sleep(0.05)
        time.sleep(before)
        t_kill = time.monotonic()
        os.killpg(procs[KILLED].pid, signal.SIGKILL)
        for p in pubs:
            p.proc.communicate(timeout=seconds + 60)
        time.sleep(1.0)
    return _figures(seen, t_kill, rigs)
