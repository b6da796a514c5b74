"""The estimator service: Zenoh in, every estimator on every rig, Zenoh and Rerun out.

Zenoh callbacks only hand messages to the bounded :class:`~.intake.Intake` (and count
their own failures: Zenoh swallows exceptions raised in callbacks). One worker thread
takes everything queued at once, decodes it, groups it by rig and runs each rig's
:class:`~.pipeline.RigPipeline` on its batches (merged into segments where nothing
resets between them), publishes the estimates and metrics, and only then hands the
results to the recorder (its own process in `serve`). When the service cannot keep up, the intake
sheds whole messages (rejection kind ``overload``): the rig's stream sees a counted gap
and its estimators restart cleanly.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import json
import sys
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable

import numpy as np
import zenoh

import estimators
from estimators.params import shortened
from plant import wire

from ..core import messages, zenoh_session
from ..core.config import MethodConfig, ServiceConfig
from ..core.kinds import ItemKind
from ..core.ownership import Membership, member_from_key, member_key, members_keys, owner
from ..core.pipeline import SMOOTHED, RigPipeline
from .intake import Intake, Item
from .prometheus import LatencyHistogram

ALIVE, INFO, MEMBERS = ItemKind.ALIVE, ItemKind.INFO, ItemKind.MEMBERS
SAMPLE, VARIANT = ItemKind.SAMPLE, ItemKind.VARIANT

WARN_CAP = 20  # warnings printed per (rig, kind) before they are only counted ...
WARN_CAP_TOTAL = 2000  # ... and in all: new names cannot dodge the cap
MAX_NAMES = 256  # names not served whose rejections are kept apart; the rest are summed
SHED_GRACE = 1.0  # s after a shed in which a gap in that rig's stream is ours (overload)


def shown(rig: str | None) -> str:
    """A rig name as printed: valid names as they are, anything else escaped (no NUL,
    no right-to-left override reaches a terminal or a log)."""
    if rig is None:
        return "?"
    return rig if wire.RIG_ID.match(rig) else ascii(rig)


JOIN_WAIT = 5.0  # s a member that connects out waits for its first peer before joining
JOIN_GRACE = 5.0  # s after start in which the first members seen were there before us
INFO_TIMEOUT = 2.0  # s a new rig has to answer what it is
MAX_VARIANTS = 16  # methods added while running, at most (beyond the configured ones)
VARIANT_ANSWERS_KEPT = 64  # answers of the last requests, by id (a request asked again)
SNAPSHOT_INTERVAL = 0.2  # s between status snapshots taken by the worker
SWITCH_INTERVAL = 0.0005  # s: the GIL hand-over the service asks for (default 5 ms)
# A busy worker hands the GIL to a waiting Zenoh callback only every SWITCH_INTERVAL, so
# under overload callbacks (one per message) would be capped near 2000/s; a worker that
# is behind (a take of YIELD_BACKLOG messages or more) yields after each rig, and every
# YIELD_EVERY decoded messages. Below that, yielding costs more than it gives.
YIELD_EVERY = 256
YIELD_BACKLOG = 1024
# A busy worker gathers input: a pass over a rig costs about the same for one message as
# for five (measured: 26 us per sample at one 10-sample message per pass, 8 us at five),
# so a worker busy more than BUSY_HIGH of the time starts its passes at most every
# ``gather`` s (each rig's messages merge into one segment): GATHER_MIN at first,
# doubled while still that busy (up to the config's ``max_gather``), halved when busy
# falls below BUSY_LOW, off below GATHER_MIN. Latency under that load grows by about
# gather / 2; a single rig never gathers.
GATHER_MIN = 0.02  # s
BUSY_HIGH, BUSY_LOW = 0.6, 0.15
BUSY_PERIOD = 0.5  # s over which the busy fraction is measured


def _named(counts: dict) -> dict[str, int]:
    """Counters by kind with plain string keys (a JSON encoder's keys must be ``str``)."""
    return {str(k): n for k, n in counts.items()}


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


class Service:
    """Subscribe to every rig's positions, estimate, publish, record.

    ``start()`` declares the Zenoh entities and starts the worker; ``stop()`` drains
    what arrived (for at most ``drain_timeout`` s; the rest is shed and counted),
    closes the recording and undeclares everything (the session stays the caller's
    to close). ``recorder`` is a :class:`~.recorder.RecorderProcess` or
    :class:`~.recorder.BackgroundRecorder` (anything with ``add``/``add_metrics``/
    ``warn``/``close``, and optionally ``commit``, called once per worker cycle).
    """

    def __init__(
        self,
        config: ServiceConfig,
        session: zenoh.Session,
        recorder=None,
        log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
        status_interval: float = 0.0,
        on_metrics: Callable[[str, dict], None] | None = None,
        connects: bool = False,
    ) -> None:
        self.config = config
        self.session = session
        self.recorder = recorder
        self.log = log
        self.status_interval = status_interval
        self.on_metrics = on_metrics
        self.connects = connects  # the session connects out (to a router or peers)
        self._started_alone = True  # no other member was known at start
        self._joined_members: frozenset[str] = frozenset()
        self._joined_at = time.monotonic()
        self.rigs: dict[str, RigPipeline] = {}
        self.rejected: Counter = Counter()
        self.rejected_by_rig: dict[str, Counter] = {}
        self.counts: Counter = Counter()
        self.latency = LatencyRing(20_000)  # s, arrival -> published
        self.latency_hist = LatencyHistogram()  # the same, all of them (serve --prometheus)
        self.intake = Intake(config.queue_messages, config.queue_bytes)
        self.max_wait = 0.0  # s, the longest a message waited in the queue
        self._warned: Counter = Counter()
        self._callback_errors = 0
        self._lock = threading.Lock()  # callback counters and the status snapshot
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._last_metrics: dict[str, float] = {}
        self._alive: dict[str, bool] = {}  # rig -> liveliness token present
        self._last_seen: dict[str, float] = {}  # rig -> wall time of its last message
        self._silent: set[str] = set()  # rigs offline because they went silent
        self._started = time.monotonic()
        self._worker: threading.Thread | None = None
        self._entities: list = []
        self._snapshot: dict | None = None
        self._drain_deadline = float("inf")
        self.gather = 0.0  # s: passes start at most this often (0: as input comes)
        self.busy = 0.0  # fraction of the last BUSY_PERIOD the worker spent working
        self.method_names = [m.name for m in config.methods]
        # the group: who owns which rig (read by callbacks), what the worker last acted on
        self.membership = Membership(config.group, config.name)
        self._members_acted: frozenset[str] = self.membership.members
        self._not_owned = 0  # messages of rigs another member owns (dropped by key)
        self._others: dict[str, float] = {}  # rig another member owns -> last seen (bounded)
        self._taken_from: dict[str, str] = {}  # rig -> member it was taken over from
        self.handovers: Counter = Counter()  # "in" / "out"
        self._failed_steps: set[str] = set()  # housekeeping steps that raised (logged once)
        self._handovers_by_rig: Counter = Counter()
        self._variant_answers: OrderedDict[str, tuple[bool, str | None]] = OrderedDict()
        # rig -> wall s until which its gaps are ours: shed before its pipeline existed
        self._shed_until: dict[str, float] = {}
        self._rate_mark = (time.monotonic(), 0)
        self._samples_per_s = 0.0
        self._rec_dropped_said, self._rec_said_at = 0, -np.inf
        self.configured = frozenset(m.name for m in config.methods)  # not variants

    # -- Zenoh side (callbacks: hand on only) ----------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            key = str(sample.key_expr)
            rig = key.split("/", 3)[2]  # derivscope/rig/<rig>/position: the subscription
            if not self.membership.owns(rig):  # another member's: dropped by key alone
                self._not_owned += 1
                if rig in self._others or len(self._others) < 4 * self.config.max_rigs:
                    self._others[rig] = time.monotonic()
                return
            payload = sample.payload.to_bytes()
            self.intake.put(Item(SAMPLE, key, payload, time.monotonic()))
        except Exception:  # noqa: BLE001 - a callback must never raise into Zenoh
            with self._lock:
                self._callback_errors += 1

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            alive = sample.kind == zenoh.SampleKind.PUT
            self.intake.put(Item(ALIVE, str(sample.key_expr), b"", time.monotonic(), alive))
        except Exception:  # noqa: BLE001
            with self._lock:
                self._callback_errors += 1

    def _ask_info_if_wanted(self, rig: str, pipe: RigPipeline) -> None:
        """A new rig, or a new run of one (its description was forgotten), is asked."""
        if pipe.info_wanted:
            pipe.info_wanted = False
            self._ask_info(rig)

    def _ask_info(self, rig: str) -> None:
        """Ask a rig what it is; the answer comes back through the intake."""
        try:
            self.session.get(wire.info_key(rig), self._on_info, timeout=INFO_TIMEOUT)
        except Exception as exc:  # noqa: BLE001 - no info is not an error of the stream
            self.log(f"[{rig}] could not ask what the rig is: {exc}")

    def _on_info(self, reply: zenoh.Reply) -> None:
        try:
            if reply.ok is not None:
                key = str(reply.ok.key_expr)
                self.intake.put(Item(INFO, key, reply.ok.payload.to_bytes(), time.monotonic()))
        except Exception:  # noqa: BLE001
            with self._lock:
                self._callback_errors += 1

    def _handle_info(self, rig: str | None, payload: bytes) -> None:
        """Keep a rig's description (status) and write it in its Rerun log."""
        pipe = self.rigs.get(rig) if rig else None
        if pipe is None:
            return
        try:
            pipe.info = wire.decode_info(payload, rig, wire.INFO_MAX_BYTES)
            pipe.info_error = None
        except wire.WireError as exc:
            pipe.info_error = str(exc)
            self.log(f"[{rig}] rig info refused ({exc.kind}): {exc}")
            return
        if self.recorder is not None:
            text = (
                "rig parameters (SI units): "
                + messages.encode_json(
                    {k: v for k, v in pipe.info.items() if k != "schema"}
                ).decode()
            )
            self.recorder.warn(rig, pipe.last_t, text, level="INFO")

    def _on_member(self, sample: zenoh.Sample) -> None:
        """A member's token came or went: ownership changes now (for the callbacks);
        the worker then hands over or takes over the rigs that moved, in order."""
        try:
            name = member_from_key(self.config.group, sample.key_expr)
            if name is None or name == self.config.name:
                return
            old, new = self.membership.change(name, sample.kind == zenoh.SampleKind.PUT)
            if old != new:
                self.intake.put(Item(MEMBERS, str(sample.key_expr), b"", time.monotonic()))
        except Exception:  # noqa: BLE001
            with self._lock:
                self._callback_errors += 1

    def _on_variants(self, query: zenoh.Query) -> None:
        """A variants request: the worker validates, applies and answers it (in order
        with the samples: a variant runs from the next batch on)."""
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b"{}"
            item = Item(VARIANT, str(query.key_expr), payload, time.monotonic(), request=query)
            if not self.intake.put(item):
                self._answer(query, False, "the service is overloaded or stopping: try again")
        except Exception:  # noqa: BLE001
            with self._lock:
                self._callback_errors += 1

    def _answer(self, query, ok: bool, error: str | None = None, req_id=None) -> None:
        if req_id is not None:  # asked again (its answer was lost): the same answer
            self._variant_answers[req_id] = (ok, error)
            while len(self._variant_answers) > VARIANT_ANSWERS_KEPT:
                self._variant_answers.popitem(last=False)
        reply = {
            "ok": ok,
            "error": error,
            "member": self.config.name,
            "methods": [
                {
                    "name": m.name,
                    "method": m.method,
                    "params": m.params,
                    "variant": m.name not in self.configured,
                }
                for m in self.config.methods
            ],
        }
        try:
            query.reply(
                messages.variants_key(self.config.name, self.config.group),
                messages.encode_json(reply),
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )
        except Exception as exc:  # noqa: BLE001 - the asker times out
            self.log(f"variants reply failed: {exc}")

    def _handle_variant(self, item: Item) -> None:
        """``{"op": "add", "name", "method", "params"}``, ``{"op": "remove", "name"}`` or
        ``{"op": "list"}``: refused with the messages of ``serve --param`` (and of the
        limits), else applied to every rig from its next batch. A request with an ``id``
        seen before (the asker did not get the answer) gets that answer again."""
        req_id = None
        try:
            req = json.loads(item.payload or b"{}")
            if not isinstance(req, dict):
                raise ValueError("a request is a JSON object with an op")
            op = req.get("op", "list")
            methods = list(self.config.methods)
            if op == "list":
                return self._answer(item.request, True)
            req_id = req.get("id")
            if not isinstance(req_id, str) or len(req_id) > 64:
                req_id = None
            if req_id in self._variant_answers:  # applied already: answered the same
                return self._answer(item.request, *self._variant_answers[req_id])
            name = req.get("name")
            if op == "add":
                if len(methods) - len(self.configured) >= MAX_VARIANTS:
                    raise ValueError(f"too many variants: at most {MAX_VARIANTS} run at once")
                params = req.get("params") or {}
                if not isinstance(params, dict):
                    raise ValueError("params must be an object of PARAM: VALUE")
                new = MethodConfig(str(name), str(req.get("method")), params)
                if new.method not in estimators.METHODS:
                    known = ", ".join(sorted(estimators.METHODS))
                    raise ValueError(f"unknown method {new.method!r}; known: {known}")
                methods.append(new)
            elif op == "remove":
                if name in self.configured:
                    raise ValueError(f"{name!r} is a configured method, not a variant")
                if name not in {m.name for m in methods}:
                    raise ValueError(f"no variant named {name!r}")
                methods = [m for m in methods if m.name != name]
            else:
                raise ValueError(f"unknown op {op!r}: add, remove or list")
            cfg = dataclasses.replace(self.config, methods=tuple(methods))  # validates
        except ValueError as exc:
            return self._answer(item.request, False, str(exc), req_id)
        warnings = []
        for pipe in self.rigs.values():
            warnings += pipe.set_methods(cfg.methods)
        self.config = cfg
        self.method_names = [m.name for m in cfg.methods]
        if self.recorder is not None and hasattr(self.recorder, "set_methods"):
            self.recorder.set_methods(self.method_names)
        what = f"{op} {name}" + (
            f" ({req.get('method')} {shortened(req.get('params') or {})})" if op == "add" else ""
        )
        self.log(f"[service] variant {what}: on {len(self.rigs)} rig(s) from their next batch")
        for kind, text in warnings:
            self.log(f"[service] {kind}: {text}")
        self._answer(item.request, True, None, req_id)

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(
                messages.status_key(self.config.name, self.config.group),
                messages.encode_json(self.status()),
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )
        except Exception as exc:  # noqa: BLE001
            with self._lock:
                self._callback_errors += 1
            self.log(f"status query failed: {exc}")

    def start(self) -> Service:
        self._warm_up()
        gc.collect()
        gc.freeze()  # what start-up loaded is never scanned again: no long gen-2 pauses
        if sys.getswitchinterval() > SWITCH_INTERVAL:
            sys.setswitchinterval(SWITCH_INTERVAL)  # Zenoh's threads get the GIL fast
        self._take_snapshot()
        s = self.session
        self._join_group()
        self._worker = threading.Thread(target=self._run, name="derivscope-worker", daemon=True)
        self._worker.start()
        self._entities += [
            s.declare_subscriber(wire.POSITION_KEYS, self._on_sample),
            s.liveliness().declare_subscriber(wire.ALIVE_KEYS, self._on_alive, history=True),
            s.declare_queryable(
                messages.status_key(self.config.name, self.config.group), self._on_query
            ),
            s.declare_queryable(
                messages.variants_key(self.config.name, self.config.group), self._on_variants
            ),
        ]
        return self

    def _join_group(self, timeout: float = 1.0) -> None:
        """Learn the group's members, refuse a name already taken, declare our token and
        watch the others' (before any sample is taken: ownership is known from the
        first one)."""
        group, name = self.config.group, self.config.name
        if self.connects:  # the group is reached through a peer or router: know it first
            zenoh_session.wait_connected(self.session, JOIN_WAIT)
        live = self.session.liveliness()
        present = zenoh_session.present_members(self.session, group, timeout)
        if name in present:
            raise ValueError(
                f"a member named {name!r} is already in group {group!r}: give this one "
                "another --name"
            )
        self.membership.set_members(present)
        self._members_acted = self.membership.members
        self._started_alone = not present
        self._joined_members = frozenset(present)  # the others, when we joined
        self._joined_at = time.monotonic()
        if present:  # joining a running group: the live rigs we own were someone's
            for reply in live.get(wire.ALIVE_KEYS, timeout=timeout):
                rig = wire.rig_from_key(reply.ok.key_expr) if reply.ok is not None else None
                if rig and wire.RIG_ID.match(rig) and self.membership.owns(rig):
                    self._note_taken(rig, owner(present, rig), f"joined group {group}")
        self._entities = [
            live.declare_token(member_key(group, name)),
            live.declare_subscriber(members_keys(group), self._on_member, history=True),
        ]

    def _warm_up(self) -> None:
        """Run the whole per-rig step (estimators, errors, metrics) on a short synthetic
        stream, in messages of 1 and of 10 samples, so compiled code is loaded (and on a
        fresh checkout compiled and cached) before the first sample arrives; else the
        first messages wait for it (0.1 s with numba's cache, ~0.4 s without). The steady
        state starts at once here: its merge is compiled code too (else the first
        message past ``steady_start`` waited ~0.3 s on a fresh checkout)."""
        from plant.sources import ReferenceSource

        cfg = dataclasses.replace(self.config, steady_start=0.0)  # steady metrics too
        for n in (1, 10):
            try:
                pipe = RigPipeline("warm-up", cfg)
                for batches in ReferenceSource(h=1e-3, duration=0.03).batches(n):
                    pipe.accept_many([dataclasses.replace(b, truth=b.analytic) for b in batches])
                moments = pipe.scorer.moments()
                pipe.scorer.metrics(moments)
                pipe.scorer.rolling_table("analytic", moments)
            except Exception as exc:  # noqa: BLE001 - a warm-up never stops the service
                self.log(f"warm-up skipped: {exc!r}")
                return

    def stop(self, drain_timeout: float = 5.0) -> None:
        """Stop taking input, process what is queued (shedding what is left after
        ``drain_timeout`` s, counted), publish final metrics and close the recording."""
        for e in self._entities:
            with contextlib.suppress(Exception):
                e.undeclare()
        self._entities = []
        if self._worker is not None:
            self._drain_deadline = time.monotonic() + drain_timeout
            self.intake.close()
            self._worker.join()
            self._worker = None
        for rig, pipe in self.rigs.items():
            self._publish_metrics(rig, pipe, force=True)
        for p in self._pubs.values():
            with contextlib.suppress(Exception):
                p.undeclare()
        self._pubs.clear()
        self._take_snapshot()
        if self.recorder is not None:
            self.recorder.close()

    def wait_for(self, messages_in: int, timeout: float) -> bool:
        """Block until ``messages_in`` position messages were handled (accepted or not)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.counts["messages_in"] >= messages_in and self.intake.size()[0] == 0:
                return True
            time.sleep(0.01)
        return False

    # -- the worker -------------------------------------------------------------
    def _run(self) -> None:
        next_status = time.monotonic() + self.status_interval
        next_snapshot = time.monotonic() + SNAPSHOT_INTERVAL
        period_start, worked = time.monotonic(), 0.0
        while True:
            if time.monotonic() > self._drain_deadline:
                self._file_shed(self.intake.drop_all(), "the service stopped before")
            items = self.intake.take(timeout=0.2)
            if items is None:
                break
            began = time.monotonic()
            # what was shed before this take first: the gaps it leaves in these items are
            # then known to be ours (not an implausible jump)
            self._file_shed(self.intake.take_shed(), "queue full")
            if items:
                self._handle_items(items)
            if self.recorder is not None and hasattr(self.recorder, "commit"):
                self._guarded("recording hand-over", self.recorder.commit)
            now = time.monotonic()
            worked += now - began
            if now - period_start >= BUSY_PERIOD:
                self._set_gathering(worked / (now - period_start))
                period_start, worked = now, 0.0
            if self.gather and now < self._drain_deadline:
                rest = began + self.gather - now
                if rest > 0:
                    time.sleep(rest)
            if now >= next_snapshot:
                next_snapshot = now + SNAPSHOT_INTERVAL
                self._guarded("silence check", self._check_silence, now)
                self._guarded("status snapshot", self._take_snapshot)
            if self.status_interval > 0 and now >= next_status:
                next_status = now + self.status_interval
                self._guarded("status line", lambda: self.log(self.status_line()))

    def _guarded(self, what: str, fn, *args) -> None:
        """Run a housekeeping step of the worker; an error in it is counted
        (``internal_errors``) and logged the first time for each step, and the worker
        goes on serving (the samples never wait for the status)."""
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - housekeeping never stops the worker
            self.counts["internal_errors"] += 1
            if what not in self._failed_steps:
                self._failed_steps.add(what)
                self.log(f"internal error in the {what} (counted, the worker goes on): {exc!r}")

    def _set_gathering(self, busy: float) -> None:
        """Adapt the gathering interval to the busy fraction (see :data:`GATHER_MIN`)."""
        self.busy = busy
        was = self.gather
        top = self.config.max_gather
        if len(self.rigs) <= 1 or top < GATHER_MIN:
            self.gather = 0.0
        elif busy > BUSY_HIGH:
            self.gather = min(top, max(GATHER_MIN, 2 * self.gather))
        elif busy < BUSY_LOW and self.gather:
            self.gather = self.gather / 2 if self.gather / 2 >= GATHER_MIN else 0.0
        if self.gather and not was:
            self.log(
                f"worker busy {busy:.0%}: gathering input, a pass at most every "
                f"{self.gather * 1e3:.0f} ms (up to {top * 1e3:.0f} ms while this "
                "busy; latency grows by about half of it)"
            )
        elif was and not self.gather:
            self.log(f"worker busy {busy:.0%}: passes as input comes again")

    def _handle_items(self, items: list[Item]) -> None:
        """Decode in arrival order, group by rig, run each rig once per group. A
        liveliness change first runs what is pending for its rig (order matters)."""
        if not items:
            return
        now = time.monotonic()
        self.max_wait = max(self.max_wait, now - items[0].arrival)
        pending: dict[str, list[tuple[wire.PositionBatch, float]]] = {}
        for i, item in enumerate(items):
            if i % YIELD_EVERY == YIELD_EVERY - 1:
                time.sleep(0)  # (only a take of more than YIELD_EVERY messages gets here)
            if item.kind == MEMBERS:
                for rig, entries in pending.items():  # what arrived before, first
                    self._run_rig(rig, entries)
                pending.clear()
                self._reconcile_members()
                continue
            if item.kind == VARIANT:
                for rig, entries in pending.items():  # what arrived before, first
                    self._run_rig(rig, entries)
                pending.clear()
                try:
                    self._handle_variant(item)
                except Exception as exc:  # noqa: BLE001 - a request never stops the worker
                    self.log(f"variant request failed: {exc!r}")
                continue
            if item.kind == INFO:
                try:
                    self._handle_info(wire.rig_from_key(item.key), item.payload)
                except Exception as exc:  # noqa: BLE001 - an answer never stops the worker
                    self.log(f"rig info not kept: {exc!r}")
                continue
            if item.kind == ALIVE:
                rig = wire.rig_from_key(item.key)
                if rig in pending:
                    self._run_rig(rig, pending.pop(rig))
                self._handle_alive(rig, item.alive)
                continue
            key_rig = wire.rig_from_key(item.key)
            try:
                batch = wire.decode_position(item.payload, key_rig, self.config.max_payload)
            except wire.WireError as exc:
                self._reject(exc.rig or key_rig, exc.kind, str(exc))
                continue
            except Exception as exc:  # noqa: BLE001 - a decoder bug must not stop the rest
                self._reject(key_rig, "callback_error", f"decoder error: {exc!r}")
                continue
            pending.setdefault(batch.rig, []).append((batch, item.arrival))
        behind = len(items) >= YIELD_BACKLOG
        for rig, entries in pending.items():
            self._run_rig(rig, entries)
            if behind:
                time.sleep(0)  # let Zenoh's callbacks in (see YIELD_EVERY)

    def _run_rig(self, rig: str, entries: list[tuple[wire.PositionBatch, float]]) -> None:
        try:
            self._run_rig_checked(rig, entries)
        except Exception as exc:  # noqa: BLE001 - never stop serving the other rigs
            self.rejected["callback_error"] += 1
            self._by_rig(rig)["callback_error"] += 1
            self._warn(rig, "callback_error", f"internal error: {exc!r}")

    def _run_rig_checked(self, rig: str, entries: list[tuple[wire.PositionBatch, float]]) -> None:
        pipe = self._pipeline(rig, entries[0][0].seq)
        if pipe is None:
            for _ in entries:
                self._reject(rig, "too_many_rigs", f"already serving {self.config.max_rigs} rigs")
            return

        batches = [b for b, _ in entries]
        silent = pipe.state == "stale" or rig in self._silent
        if silent:  # it speaks again (a gap, or a new run if its seq went back)
            self.log(f"[{rig}] active again after {self._silence(rig, entries[0][1]):.1f} s")
        self._last_seen[rig] = entries[-1][1]
        arrivals = [a for _, a in entries]
        unstable_before = pipe.unstable
        admitted = pipe.admit(batches, arrivals)
        results, warnings, rejections = [], [], admitted.rejections
        for seg in admitted.segments:
            warnings += pipe.open(seg)
            b = seg.batch()
            estimates = pipe.estimate(b)
            self._publish(b, estimates, pipe.delays_s())
            done = time.monotonic()
            for i in seg.indices:  # arrival -> published, per position message
                self.latency.add(done, entries[i][1])
                self.latency_hist.add(done - entries[i][1])
            results.append(pipe.score(b, estimates, len(seg.batches)))
        self._ask_info_if_wanted(rig, pipe)  # a new rig or a new run: what is it?
        if pipe.unstable and pipe.unstable != unstable_before:  # said once per run
            text = f"loop on {pipe.feedback}: {pipe.unstable}"
            self.log(f"[{rig}] {text}")
            if self.recorder is not None:
                self.recorder.warn(rig, pipe.last_t, text)
        if silent:
            pipe.state = "online"
            self._silent.discard(rig)
        self.counts["messages_in"] += len(entries)
        for kind, text in warnings:
            if kind in messages.REJECT_KINDS:
                self.rejected[kind] += 1
            self._warn(rig, kind, text)
        for r in rejections:
            self.rejected[r.kind] += 1
            self._warn(rig, r.kind, r.message)
        self._publish_metrics(rig, pipe, primary=results[-1].primary if results else None)
        if self.recorder is not None:
            for res in results:
                self.recorder.add(res)

    def _publish(self, b: wire.PositionBatch, estimates: dict, delays: dict) -> None:
        payload = messages.encode_estimates(b.rig, b.seq, b.t, estimates, self.config.name, delays)
        self._publisher(messages.estimates_key(b.rig)).put(payload)
        self.counts["samples_in"] += len(b)
        self.counts["estimates_out"] += len(estimates)

    def _file_shed(self, shed: Counter, why: str) -> None:
        """File messages the intake shed as ``overload`` rejections of their rigs."""
        for rig, n in shed.items():
            self.rejected["overload"] += n
            self.counts["messages_in"] += n
            self._by_rig(rig)["overload"] += n
            self._note_shed(rig)
            self._warn(
                rig if rig != "?" else None,
                "overload",
                f"{n} message(s) shed: {why} (bounds {self.intake.max_messages} messages, "
                f"{self.intake.max_bytes} bytes); the stream resumes after a gap",
            )

    def _note_shed(self, rig: str) -> None:
        """Gaps in ``rig``'s messages arriving within a second are ours (overload), not
        an implausible jump: also for a rig whose first messages are still queued (its
        pipeline is made when they are handled; a shed before that was a seq_jump)."""
        now = time.monotonic()
        until = now + SHED_GRACE
        if rig in self.rigs:
            self.rigs[rig].stream.shed_until = until
            return
        for name in [n for n, t in self._shed_until.items() if t < now]:
            del self._shed_until[name]  # (expired: the dict stays small)
        if rig in self._shed_until or len(self._shed_until) < MAX_NAMES:
            self._shed_until[rig] = until

    def _by_rig(self, rig: str | None) -> Counter:
        """The rejection counters of a name: its own for served rigs and the first
        :data:`MAX_NAMES` others, one shared ``(other names)`` entry beyond."""
        name = rig if rig is not None and wire.RIG_ID.match(rig) else "?"
        counters = self.rejected_by_rig.get(name)
        if counters is None:
            if name not in self.rigs and len(self.rejected_by_rig) >= MAX_NAMES:
                name = "(other names)"
            counters = self.rejected_by_rig.setdefault(name, Counter())
        return counters

    def _warn(self, rig: str | None, kind: str, text: str) -> None:
        total = self._warned["(all)"] = self._warned["(all)"] + 1
        if total > WARN_CAP_TOTAL:
            if total == WARN_CAP_TOTAL + 1:
                self.log(f"[service] {WARN_CAP_TOTAL} warnings printed: further ones only counted")
            return
        key = (rig if rig in self.rigs else shown(rig)[:80], kind)
        n = self._warned[key] = self._warned[key] + 1
        if n <= WARN_CAP:
            suffix = " (further ones only counted)" if n == WARN_CAP else ""
            self.log(f"[{shown(rig)}] {kind}: {text}{suffix}")
            if self.recorder is not None:
                pipe = self.rigs.get(rig) if rig else None
                t = pipe.last_t if pipe else None
                self.recorder.warn(rig if pipe else None, t, f"{kind}: {text}")

    def _reject(self, rig: str | None, kind: str, text: str) -> None:
        self.rejected[kind] += 1
        self._by_rig(rig)[kind] += 1
        self.counts["messages_in"] += 1
        self._warn(rig, kind, text)

    def _handle_alive(self, rig: str | None, alive: bool) -> None:
        # liveliness travels apart from data and may overtake it: remember it even for a
        # rig whose first samples have not been processed yet (valid names, bounded)
        if rig is None or not wire.RIG_ID.match(rig):
            return
        if rig in self._alive or len(self._alive) < 2 * self.config.max_rigs:
            self._alive[rig] = alive
        pipe = self.rigs.get(rig)
        if not alive and pipe is not None:
            self.log(f"[{rig}] offline (liveliness token gone)")
        if pipe is None:
            return
        self._silent.discard(rig)
        if alive and pipe.state == "offline":
            pipe.restart()
            self.log(f"[{rig}] back online: a new run, its stream starts afresh")
            self._ask_info_if_wanted(rig, pipe)  # it may be another bench under the name
        pipe.state = "online" if alive else "offline"
        if self.recorder is not None:
            self.recorder.warn(rig, pipe.last_t, f"rig {pipe.state} (liveliness)")

    def _reconcile_members(self) -> None:
        """The member set changed: hand the rigs we no longer own to their new owner
        (final metrics, counted, logged) and note the ones we take over (their stream
        starts afresh when their next sample comes; counted now)."""
        old, new = self._members_acted, self.membership.members
        if old == new:
            return
        self._members_acted = new
        me = self.config.name
        late_join = (
            self._started_alone and old == {me} and time.monotonic() - self._joined_at < JOIN_GRACE
        )
        if late_join:
            # we came up before we saw the group (its tokens were still on their way):
            # what we own now was the others' before we joined, including the rigs we
            # started on our own meanwhile (briefly estimated twice: counted as taken)
            old = new - {me}
            self._joined_members = frozenset(old)
            for rig in self.rigs:
                before = owner(old, rig)
                if owner(new, rig) == me and before is not None and rig not in self._taken_from:
                    self._note_taken(rig, before, "we saw the group after starting")
        self._started_alone = False
        changes = []
        if came := sorted(new - old):
            changes.append(f"{', '.join(came)} joined")
        if went := sorted(old - new):
            changes.append(f"{', '.join(went)} left")
        why = "; ".join(changes)
        self.log(f"group {self.config.group}: {why}; {len(new)} member(s)")
        for rig in list(self.rigs):
            to = owner(new, rig)
            if to != me:
                pipe = self.rigs.pop(rig)
                self._publish_metrics(rig, pipe, force=True)
                for d in (self._last_metrics, self._last_seen, self._taken_from):
                    d.pop(rig, None)
                self._silent.discard(rig)
                self.handovers["out"] += 1
                self._handovers_by_rig[rig] += 1
                self.log(f"[{rig}] handed over to {to} ({why})")
                if self.recorder is not None:
                    self.recorder.warn(rig, pipe.last_t, f"handed over to {to} ({why})")
                self._others[rig] = time.monotonic()
        now = time.monotonic()
        live = {r for r, a in self._alive.items() if a}
        live |= {r for r, t in self._others.items() if now - t < self.config.stale_after}
        for rig in sorted(live):
            if rig in self.rigs or owner(new, rig) != me or not wire.RIG_ID.match(rig):
                continue
            before = owner(old, rig)
            if before is not None and before != me:
                self._others.pop(rig, None)
                self._note_taken(rig, before, why)

    def _note_taken(self, rig: str, before: str, why: str) -> None:
        """Count a handover in: ``rig`` was ``before``'s and is ours now (its pipeline,
        when its next sample comes, starts afresh and says from whom)."""
        self._taken_from[rig] = before
        self.handovers["in"] += 1
        self._handovers_by_rig[rig] += 1
        self.log(f"[{rig}] taken over from {before} ({why})")

    def _silence(self, rig: str, now: float) -> float:
        return now - self._last_seen.get(rig, now)

    def _check_silence(self, now: float) -> None:
        """A rig silent for ``stale_after`` s is ``stale`` (a hung process may keep its
        liveliness token for Zenoh's whole lease); after ``offline_after`` s it is
        ``offline``. Either way its next data is a gap, or a new run if its seq went back."""
        for rig, pipe in self.rigs.items():
            quiet = self._silence(rig, now)
            if pipe.state == "online" and quiet > self.config.stale_after:
                pipe.state = "stale"
                self.log(f"[{rig}] stale: no data for {quiet:.1f} s")
                if self.recorder is not None:
                    self.recorder.warn(rig, pipe.last_t, f"rig stale: no data for {quiet:.1f} s")
            elif pipe.state == "stale" and quiet > self.config.offline_after:
                pipe.state = "offline"
                self._silent.add(rig)
                self.log(f"[{rig}] offline: no data for {quiet:.1f} s")
                if self.recorder is not None:
                    self.recorder.warn(rig, pipe.last_t, "rig offline (silent)")

    def _pipeline(self, rig: str, seq: int = 0) -> RigPipeline | None:
        pipe = self.rigs.get(rig)
        if pipe is None and self.membership.members != self._members_acted:
            # a sample that overtook its group change (the callbacks switch ownership
            # before the change is queued): act on the change first, so it counts
            self._reconcile_members()
        if pipe is None:
            if len(self.rigs) >= self.config.max_rigs:
                return None
            pipe = RigPipeline(rig, self.config)
            pipe.stream.shed_until = self._shed_until.pop(rig, -np.inf)
            pipe.state = "online" if self._alive.get(rig, True) else "offline"
            self.rigs[rig] = pipe
            before = self._taken_from.get(rig)
            joined = self._joined_members
            if (
                before is None
                and joined
                and seq > 0
                and time.monotonic() - self._joined_at < JOIN_GRACE
                and rig not in self._handovers_by_rig
            ):  # mid-stream, just after we joined a running group: it was someone's
                before = owner(joined, rig)
                self._note_taken(rig, before, "seen mid-stream just after joining")
            if before is not None:
                self.log(f"[{rig}] taken over from {before}: its stream starts afresh")
                if self.recorder is not None:
                    text = f"taken over from {before}: the stream starts afresh"
                    self.recorder.warn(rig, None, text)
                return pipe
            # (a valid name: the decoder checked it)
            gone = (
                " (offline: its liveliness token is already gone)"
                if pipe.state == "offline"
                else ""
            )
            self.log(f"[{rig}] new rig{gone}")
        return pipe

    def _publisher(self, key: str) -> zenoh.Publisher:
        """The (lazily declared) JSON publisher of ``key``."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(
                key, encoding=zenoh.Encoding.APPLICATION_JSON
            )
        return pub

    def _publish_metrics(
        self, rig: str, pipe: RigPipeline, force: bool = False, primary: str | None = None
    ) -> None:
        t = pipe.last_t
        if not np.isfinite(t):
            return
        if not force and t - self._last_metrics.get(rig, -np.inf) < 1.0 / self.config.metrics_rate:
            return
        self._last_metrics[rig] = t
        moments = pipe.scorer.moments()  # once, for the message and the recording
        msg = {
            "schema": messages.METRICS_SCHEMA,
            "rig": rig,
            "t": t,
            "seq": pipe.next_seq - 1,
            "window": self.config.metrics_window,
            "steady_start": self.config.steady_start,
            "smoothed": {"window_s": self.config.smoothed_window, "delay_s": pipe.smoothed_delay()},
            "methods": pipe.scorer.metrics(moments),
        }
        loop = pipe.loop_status()
        if loop is not None:
            msg["loop"] = loop
            if self.recorder is not None and not force:
                self.recorder.add_loop_figures(rig, t, loop)
        self._publisher(messages.metrics_key(rig)).put(messages.encode_json(msg))
        self.counts["metrics_out"] += 1
        if self.recorder is not None and not force:
            # without an analytic reference or the truth (a real bench), the dashboard's
            # figures are against the smoothed reference
            primary = primary or SMOOTHED
            table = pipe.scorer.rolling_table(primary, moments)
            self.recorder.add_metrics(rig, t, table, primary, pipe.method_names)
        if self.on_metrics is not None:
            self.on_metrics(rig, msg)

    # -- status -----------------------------------------------------------------
    def _take_snapshot(self) -> None:
        """The status as the worker sees it now (read by queries from other threads)."""
        now = time.monotonic()
        rigs = {
            name: {
                "state": p.state,
                "h": p.h,
                "samples": p.samples,
                "messages": p.messages,
                "first_seq": p.first_seq,
                "next_seq": p.next_seq,
                "t": None if not np.isfinite(p.last_t) else p.last_t,
                "rejected": _named(self.rejected_by_rig.get(name, Counter()) + p.rejected),
                "unavailable_methods": dict(p.unavailable),
                "info": p.info,
                "info_error": p.info_error,
                "handovers": self._handovers_by_rig.get(name, 0),
                "taken_over_from": self._taken_from.get(name),
                "loop": p.loop_status(),
                "smoothed_delay_s": p.smoothed_delay(),
                "method_delays_s": p.delays_s(),
            }
            for name, p in self.rigs.items()
        }
        for name, c in self.rejected_by_rig.items():
            rigs.setdefault(name, {"state": "rejected", "rejected": _named(c)})
        rejected = Counter(self.rejected)
        with self._lock:
            rejected["callback_error"] += self._callback_errors
        recording = None
        if self.recorder is not None:
            recording = {
                "dropped": getattr(self.recorder, "dropped", 0),
                "rigs": getattr(self.recorder, "rigs_recorded", None),
                "cpu": getattr(self.recorder, "cpu", None),  # SCHED_IDLE or nice 10
            }
            if recording["dropped"] > self._rec_dropped_said and now >= self._rec_said_at + 10:
                self._rec_dropped_said, self._rec_said_at = recording["dropped"], now
                self.log(
                    f"the recording is behind: {recording['dropped']} items not recorded so "
                    "far (its process cannot keep up; every estimate is still on Zenoh; "
                    "--recording-cpu fair gives it a share of a busy machine)"
                )
        mark_t, mark_n = self._rate_mark
        if now - mark_t >= 1.0:
            self._samples_per_s = (self.counts["samples_in"] - mark_n) / (now - mark_t)
            self._rate_mark = (now, self.counts["samples_in"])
        snap = {
            "schema": messages.STATUS_SCHEMA,
            "name": self.config.name,
            "group": self.config.group,
            "members": sorted(self.membership.members),
            "handovers": {"in": self.handovers["in"], "out": self.handovers["out"]},
            "not_owned_messages": self._not_owned,
            "samples_per_s": self._samples_per_s,
            "worker": {"busy": round(self.busy, 3), "gather_s": self.gather},
            "methods": self.method_names,
            "rigs": rigs,
            "samples_in": self.counts["samples_in"],
            "messages_in": self.counts["messages_in"],
            "estimates_out": self.counts["estimates_out"],
            "metrics_out": self.counts["metrics_out"],
            "internal_errors": self.counts["internal_errors"],
            "rejected": {str(k): rejected.get(k, 0) for k in messages.REJECT_KINDS}
            | _named({k: v for k, v in rejected.items() if k not in messages.REJECT_KINDS}),
            "recording": recording,
        }
        with self._lock:
            self._snapshot = snap

    def status(self) -> dict:
        """The service's state as the status queryable answers it (the worker's last
        snapshot, at most :data:`SNAPSHOT_INTERVAL` old, plus the queue as it is now)."""
        with self._lock:
            snap = dict(self._snapshot or {})
        n, nbytes = self.intake.size()
        snap["uptime_s"] = time.monotonic() - self._started
        snap["latency_ms"] = self.latency.percentiles_ms()
        snap["queue"] = {
            "messages": n,
            "bytes": nbytes,
            "max_messages": self.intake.max_messages,
            "max_bytes": self.intake.max_bytes,
            "peak_messages": self.intake.peak_messages,
            "oldest_s": self.intake.oldest_age(),
            "max_wait_s": self.max_wait,
        }
        return snap

    def status_line(self) -> str:
        s = self.status()
        online = sum(1 for r in s["rigs"].values() if r.get("state") == "online")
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
