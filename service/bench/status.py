"""The bench's view of a running service: its status queries (one member's, or every
member's of a group, merged), and the status once the service has settled."""

from __future__ import annotations

import contextlib
import json
import time

from ..core import messages, status_client, zenoh_session

BATCH = 10  # samples per message the bench's rigs send
H = 1e-3  # s, their sampling period
WORKER_COUNTS = ("passes", "busy_s", "saturated_s")  # the worker's running totals a step reads


class StatusClient(contextlib.AbstractContextManager):
    """The bench's own Zenoh session on ``port``, asking the status of member ``name``,
    or with ``group`` of every member (merged by :func:`merge`, once ``workers`` of
    them answer)."""

    def __init__(self, port: int, name: str, group: str | None = None, workers: int = 1) -> None:
        conf = zenoh_session.make_config(None, [f"tcp/127.0.0.1:{port}"])
        self.session = zenoh_session.open_session(conf)
        self.key = messages.status_key(name)
        self.group, self.workers = group, workers

    def get(self, timeout: float = 5.0) -> dict | None:
        """The status (None if nobody answered within ``timeout`` s)."""
        if self.group is not None:
            members = status_client.query(self.session, self.group, min(timeout, 2.0))
            return merge(members) if len(members) >= self.workers else None
        for reply in self.session.get(self.key, timeout=timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return None

    def wait_up(self, timeout: float = 60.0) -> dict:
        """The first status the service answers (RuntimeError after ``timeout`` s)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self.get(timeout=1.0)
            if st is not None:
                return st
            time.sleep(0.2)
        raise RuntimeError("the service did not answer its status")

    def settle(self, timeout: float = 15.0, quiet: float = 2.0) -> dict:
        """The status once the service has processed everything: its queue empty and
        its counts (samples estimated, messages rejected) unchanged for ``quiet`` s. (The
        queue is empty as soon as the worker has taken a pass's messages, and a pass
        under overload can take most of a second: one unchanged reading is not enough.)"""

        def counts(st: dict) -> tuple:
            return st.get("samples_in"), sum((st.get("rejected") or {}).values())

        last, since, deadline = None, 0.0, time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self.get() or {}
            t = time.monotonic()
            if last is None or counts(st) != counts(last):
                since = t
            elif t - since >= quiet and st.get("queue", {}).get("messages", 1) == 0:
                return st
            last = st
            time.sleep(0.25)
        return last or {}

    def close(self) -> None:
        self.session.close()

    def __exit__(self, *exc) -> None:
        self.close()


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
        "worker": {
            k: sum((m.get("worker") or {}).get(k, 0) for m in members) for k in WORKER_COUNTS
        },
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
