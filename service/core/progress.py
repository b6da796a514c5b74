"""How far each rig's samples were estimated, kept where it survives a service's death:
beside the rig.

Every estimates message a service publishes carries, in its Zenoh attachment, the seq
that would continue it and the service's group (:func:`attachment`). The rig's side
(:class:`ProgressKeeper`, run by ``derivscope rig``) reads only that attachment of the
estimates on its own rigs' keys and answers ``derivscope/rig/<rig>/progress?group=G``
(:func:`progress_key`) with the furthest seq estimated by that group and when it
learned it (unix s on the rig's clock, the clock its samples' Zenoh timestamps are on).
A service that starts, restarts or takes a dead member's rigs over asks it
(:func:`ask_progress`) and estimates each sample once: from that seq on.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import zenoh

from plant.wire import PREFIX, RIG_ID, rig_from_key

from .messages import estimates_key

PROGRESS_SCHEMA = "derivscope.progress/1"
ASK_TIMEOUT = 1.0  # s a service waits for the rigs' answers
SERVED_GRACE = 2.0  # s a rig at its end waits for a service to show it serves the rig


def progress_key(rig: str) -> str:
    """The rig side's answer of how far ``rig`` was estimated, per group."""
    return f"{PREFIX}/rig/{rig}/progress"


def attachment(next_seq: int, group: str) -> bytes:
    """The attachment of an estimates message: the seq after it and the group."""
    return f"{next_seq} {group}".encode()


def read_attachment(raw: bytes) -> tuple[int, str] | None:
    """``(next_seq, group)`` of an estimates attachment (None: not one)."""
    try:
        seq, group = raw.decode().split(" ", 1)
        return int(seq), group
    except (UnicodeDecodeError, ValueError):
        return None


@dataclass(frozen=True, slots=True)
class Progress:
    """Rig ``rig`` was estimated by ``group`` up to (not including) ``next_seq``; the rig
    learned it at ``at`` (unix s, the rig's clock)."""

    rig: str
    group: str
    next_seq: int
    at: float


class ProgressKeeper:
    """The rig side: follows the estimates of ``rigs`` (their attachments only) and
    answers progress queries. A context manager (entities undeclared on exit)."""

    def __init__(self, session: zenoh.Session, rigs: Iterable[str]) -> None:
        self.session = session
        self.rigs = list(rigs)
        self._lock = threading.Lock()
        self._by: dict[tuple[str, str], tuple[int, float]] = {}  # (rig, group) -> (seq, at)
        self._entities: list = []
        self.bad = 0  # estimates attachments that could not be read (or queries not answered)

    def __enter__(self) -> ProgressKeeper:
        for rig in self.rigs:
            self._entities.append(
                self.session.declare_subscriber(estimates_key(rig), self._on_estimates(rig))
            )
            self._entities.append(
                self.session.declare_queryable(progress_key(rig), self._on_query(rig))
            )
        return self

    def __exit__(self, *exc) -> None:
        for e in self._entities:
            with contextlib.suppress(Exception):
                e.undeclare()
        self._entities.clear()

    def _on_estimates(self, rig: str):
        def seen(sample: zenoh.Sample) -> None:
            try:
                att = sample.attachment
                read = read_attachment(att.to_bytes()) if att is not None else None
                if read is None:
                    return
                seq, group = read
                now = time.time()
                with self._lock:
                    known = self._by.get((rig, group))
                    if known is None or seq > known[0]:
                        self._by[(rig, group)] = (seq, now)
            except Exception:  # noqa: BLE001 - a callback must never raise into Zenoh
                self.bad += 1

        return seen

    def _on_query(self, rig: str):
        def answer(query: zenoh.Query) -> None:
            try:
                group = str(query.parameters.get("group") or "")
                with self._lock:
                    known = self._by.get((rig, group))
                if known is None:  # nothing of this rig estimated by that group: no answer
                    return
                msg = {
                    "schema": PROGRESS_SCHEMA,
                    "rig": rig,
                    "group": group,
                    "next_seq": known[0],
                    "at": known[1],
                }
                query.reply(progress_key(rig), json.dumps(msg).encode())
            except Exception:  # noqa: BLE001
                self.bad += 1

        return answer

    def get(self, rig: str, group: str) -> int | None:
        """The seq after the last estimated by ``group`` (None: none yet)."""
        with self._lock:
            known = self._by.get((rig, group))
        return None if known is None else known[0]

    def furthest(self, rig: str) -> int | None:
        """The seq after the last estimated by any group (None: none yet)."""
        with self._lock:
            seqs = [seq for (r, _), (seq, _) in self._by.items() if r == rig]
        return max(seqs, default=None)

    def wait_for(
        self,
        ends: dict[str, int],
        served: set[str],
        timeout: float,
        stop: threading.Event,
        grace: float = SERVED_GRACE,
    ) -> list[str]:
        """Wait until every rig of ``ends`` that a service serves (it estimated the rig,
        or asked what it is: ``served``, which may grow; a rig neither within ``grace``
        s has none) was estimated up to its end (``ends``: the seq after its last
        sample), at most ``timeout`` s or until ``stop``; the rigs still behind."""
        began = time.monotonic()
        while True:
            waited = time.monotonic() - began
            behind = []
            for rig, end in ends.items():
                got = self.furthest(rig)
                if got is not None and got >= end:
                    continue
                if got is None and rig not in served and waited >= grace:
                    continue  # nothing serves it
                behind.append(rig)
            if not behind or waited >= timeout or stop.wait(0.02):
                return behind


def _decode(payload: bytes) -> Progress | None:
    try:
        m = json.loads(payload)
        rig = str(m["rig"])
        if m.get("schema") != PROGRESS_SCHEMA or not RIG_ID.match(rig):
            return None
        return Progress(rig, str(m["group"]), int(m["next_seq"]), float(m["at"]))
    except (ValueError, KeyError, TypeError):
        return None


def ask_progress(
    session: zenoh.Session, group: str, rig: str = "*", timeout: float = ASK_TIMEOUT
) -> dict[str, Progress]:
    """How far every rig (or ``rig``) that keeps its progress was estimated by
    ``group``; rigs that do not answer (no keeper, nothing estimated) are absent."""
    out: dict[str, Progress] = {}
    for reply in _replies(session, f"{progress_key(rig)}?group={group}", timeout):
        p = _decode(reply)
        if p is not None and rig_from_key(progress_key(p.rig)) == p.rig and p.group == group:
            known = out.get(p.rig)
            if known is None or p.next_seq > known.next_seq:
                out[p.rig] = p
    return out


def _replies(session: zenoh.Session, selector: str, timeout: float) -> Iterator[bytes]:
    try:
        # every rig process's answer (the default target would take one queryable's)
        replies = session.get(
            selector,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
        )
        for reply in replies:
            if reply.ok is not None:
                yield reply.ok.payload.to_bytes()
    except zenoh.ZError:
        return
