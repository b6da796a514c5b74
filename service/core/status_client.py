"""`derivscope status`: every member of a service group, from one Zenoh query of
``derivscope/service/<group>/**``, as a table or as the members' status objects."""

from __future__ import annotations

import argparse
import json
import sys

import zenoh

from . import messages, zenoh_session
from .kinds import RigState


def query(session: zenoh.Session, group: str, timeout: float = 2.0) -> list[dict]:
    """The status object of every member that answered within ``timeout`` s, by name."""
    answers = zenoh_session.ask_members(
        session,
        group,
        messages.group_status_keys(group),
        lambda name: messages.status_key(name, group),
        "name",
        timeout,
    )
    return [st for st in answers if st.get("schema") == messages.STATUS_SCHEMA]


def _ms(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def table(group: str, members: list[dict]) -> str:
    """One line per member, then the group's totals."""
    head = (
        f"{'member':24} {'rigs':>5} {'online':>6} {'samples/s':>10} {'rejected':>8} "
        f"{'p50 ms':>7} {'p99 ms':>7} {'handovers in/out':>16} {'queue':>6}"
    )
    lines = [f"group {group}: {len(members)} member(s)", head]
    total_rigs = total_rate = total_bad = 0
    for st in members:
        rigs = {k: r for k, r in st.get("rigs", {}).items() if r.get("state") != RigState.REJECTED}
        online = sum(1 for r in rigs.values() if r.get("state") == RigState.ONLINE)
        lat = st.get("latency_ms") or {}
        ho = st.get("handovers") or {}
        bad = sum((st.get("rejected") or {}).values())
        rate = float(st.get("samples_per_s") or 0.0)
        total_rigs += len(rigs)
        total_rate += rate
        total_bad += bad
        queued = (st.get("queue") or {}).get("messages", 0)
        lines.append(
            f"{str(st.get('name')):24} {len(rigs):>5} {online:>6} {rate:>10.0f} {bad:>8} "
            f"{_ms(lat.get('p50')):>7} {_ms(lat.get('p99')):>7} "
            f"{ho.get('in', 0):>8}/{ho.get('out', 0):<7} {queued:>6}"
        )
    lines.append(f"{'total':24} {total_rigs:>5} {'':>6} {total_rate:>10.0f} {total_bad:>8}")
    return "\n".join(lines)


def _steps_ms(r: dict) -> str:
    st = r.get("steps")
    if not st:
        return "-"
    return f"{st['min'] * 1e3:.3g}/{st['median'] * 1e3:.3g}/{st['max'] * 1e3:.3g}"


def rig_table(members: list[dict]) -> str:
    """One line per served rig: its nominal ``h`` next to its recent steps (min/median/
    max, ms), samples, samples lost and method restarts (pauses)."""
    head = (
        f"{'rig':20} {'member':16} {'state':8} {'h ms':>7} {'steps ms min/med/max':>22} "
        f"{'samples':>9} {'lost':>6} {'restarts':>8}"
    )
    lines = [head]
    for st in members:
        for name, r in sorted((st.get("rigs") or {}).items()):
            if r.get("state") == RigState.REJECTED:
                continue
            h = r.get("h")
            restarts = sum(x.get("count", 0) for x in (r.get("restarts") or {}).values())
            lines.append(
                f"{name:20} {str(st.get('name')):16} {str(r.get('state')):8} "
                f"{'-' if h is None else f'{h * 1e3:.4g}':>7} {_steps_ms(r):>22} "
                f"{r.get('samples', 0):>9} {r.get('lost_samples', 0):>6} {restarts:>8}"
            )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    session = zenoh_session.open_session(zenoh_session.config_from_args(args))
    try:
        zenoh_session.wait_connected(session, args.timeout)
        members = query(session, args.group, args.timeout)
    finally:
        session.close()
    if args.json:
        print(json.dumps({"group": args.group, "members": members}))
    else:
        print(table(args.group, members))
        if getattr(args, "rigs", False):
            print(rig_table(members))
    if not members:
        print(
            f"derivscope status: no member of group {args.group!r} answered within "
            f"{args.timeout:g} s (is a service running, and is this connected to it?)",
            file=sys.stderr,
        )
        return 1
    return 0
