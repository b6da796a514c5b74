"""The service's status (``derivscope.status``): a pure function of its state.

The worker takes a :func:`snapshot` every :data:`SNAPSHOT_INTERVAL` s (status queries
from other threads read the last one); :func:`live_status` adds what is read as it is
at the query (the queue, the latency ring, the uptime).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping

import numpy as np

from ..core import messages
from ..core.config import ServiceConfig
from ..core.kinds import RejectKind, RigState
from ..core.recording.interface import RecordingStats
from .group_tracker import GroupTracker
from .intake import Intake
from .ledger import Ledger
from .rig import Rig

SNAPSHOT_INTERVAL = 0.2  # s between status snapshots taken by the worker


class LatencyRing:
    """The last ``size`` latencies (s) in a ring; written by the worker only, read (as a
    copy) by status queries, so the worker never sorts anything."""

    def __init__(self, size: int) -> None:
        self.values = np.zeros(size)
        self.count = 0

    def add(self, now: float, arrival: float) -> None:
        self.values[self.count % len(self.values)] = now - arrival
        self.count += 1

    def percentiles_ms(self) -> dict | None:
        n = min(self.count, len(self.values))
        if n == 0:
            return None
        lat = self.values[:n].copy() * 1e3
        p50, p99 = np.percentile(lat, [50, 99])
        return {"p50": float(p50), "p99": float(p99), "n": int(n)}


def _named(counts: Mapping) -> dict[str, int]:
    """Counters by kind with plain string keys (a JSON encoder's keys must be ``str``)."""
    return {str(k): n for k, n in counts.items()}


def rig_status(rig: Rig, refused: Counter | None, handovers: int) -> dict:
    """One served rig: its stream, counters (``refused``: its messages refused before or
    without its pipeline), description, ownership history, loop and delays."""
    p = rig.pipe
    return {
        "state": p.state,
        "h": p.h,
        "steps": p.steps.summary(),  # s: min, median, max of the recent sampling steps
        "samples": p.samples,
        "lost_samples": p.lost,
        "samples_live": rig.samples_live,
        "samples_recovered": rig.samples_recovered,
        "samples_rewarmed": rig.samples_rewarmed,
        "samples_unrecovered": rig.samples_unrecovered,
        "messages": p.messages,
        "first_seq": p.first_seq,
        "next_seq": p.next_seq,
        "t": None if not np.isfinite(p.last_t) else p.last_t,
        "rejected": _named((refused or Counter()) + p.rejected),
        "unavailable_methods": dict(p.unavailable),
        "restarts": p.bank.restarts(),
        "info": p.info,
        "info_error": p.info_error,
        "handovers": handovers,
        "taken_over_from": rig.taken_from,
        "loop": p.loop_status(),
        "smoothed_delay_s": p.smoothed_delay(),
        "method_delays_s": p.delays_s(),
    }


def snapshot(
    config: ServiceConfig,
    rigs: Mapping[str, Rig],
    ledger: Ledger,
    group: GroupTracker,
    counts: Counter,
    *,
    worker: dict,
    samples_per_s: float,
    recording: RecordingStats | None,
) -> dict:
    """The status as the worker sees it now (``config``: the one running, variants in;
    ``worker``: its busy fraction and gathering; ``recording``: None without one)."""
    out = {
        name: rig_status(rig, ledger.by_rig.get(name), group.by_rig.get(name, 0))
        for name, rig in rigs.items()
    }
    for name, summary in getattr(rigs, "retired", {}).items():
        out.setdefault(name, summary)  # offline, its slot given to a new rig
    for name, c in ledger.by_rig.items():
        out.setdefault(name, {"state": RigState.REJECTED, "rejected": _named(c)})
    rejected = Counter(ledger.rejected)
    rejected[RejectKind.CALLBACK_ERROR] += ledger.callback_errors()
    listed = {str(k): rejected.get(k, 0) for k in messages.REJECT_KINDS}
    others = _named({k: v for k, v in rejected.items() if k not in messages.REJECT_KINDS})
    return {
        "schema": messages.STATUS_SCHEMA,
        "name": config.name,
        "group": config.group,
        "members": sorted(group.membership.members),
        "handovers": {"in": group.handovers["in"], "out": group.handovers["out"]},
        "not_owned_messages": group.not_owned,
        "samples_per_s": samples_per_s,
        "worker": worker,
        "methods": [m.name for m in config.methods],
        "rigs": out,
        "samples_in": counts["samples_in"],
        "messages_in": counts["messages_in"],
        "estimates_out": counts["estimates_out"],
        "metrics_out": counts["metrics_out"],
        "internal_errors": counts["internal_errors"],
        "rejected": listed | others,
        "recording": None
        if recording is None
        else {"dropped": recording.dropped, "rigs": recording.rigs, "cpu": recording.cpu},
    }


def live_status(
    snap: dict | None, intake: Intake, latency: LatencyRing, uptime: float, max_wait: float
) -> dict:
    """The last snapshot, plus the queue and the latencies as they are now."""
    out = dict(snap or {})
    n, nbytes = intake.size()
    out["uptime_s"] = uptime
    out["latency_ms"] = latency.percentiles_ms()
    out["queue"] = {
        "messages": n,
        "bytes": nbytes,
        "max_messages": intake.max_messages,
        "max_bytes": intake.max_bytes,
        "peak_messages": intake.peak_messages,
        "oldest_s": intake.oldest_age(),
        "max_wait_s": max_wait,
    }
    return out


def status_line(s: dict) -> str:
    """The one-line summary the service logs every ``--status-interval`` s."""
    online = sum(1 for r in s["rigs"].values() if r.get("state") == RigState.ONLINE)
    lat = s["latency_ms"]
    lat_txt = f"p50 {lat['p50']:.1f} ms p99 {lat['p99']:.1f} ms" if lat else "no latency yet"
    bad = sum(s["rejected"].values())
    q = s["queue"]
    return (
        f"[status] {online}/{len(s['rigs'])} rigs online, {s['samples_in']} samples, "
        f"{s['estimates_out']} estimates out, {bad} rejected "
        f"({s['rejected']['overload']} overload), {lat_txt}, queue {q['messages']} "
        f"(peak {q['peak_messages']}, longest wait {q['max_wait_s'] * 1e3:.0f} ms)"
    )
