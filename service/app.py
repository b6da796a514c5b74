"""The estimator service: Zenoh in, every estimator on every rig, Zenoh and Rerun out.

Zenoh callbacks only enqueue (and count their own failures: Zenoh swallows exceptions
raised in callbacks); one worker thread does all the processing in arrival order, so
Rerun and the per-rig state see one writer.
"""

from __future__ import annotations

import contextlib
import json
import queue
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

import estimators

from . import wire
from .config import ServiceConfig
from .pipeline import RigPipeline
from .recorder import Recorder

WARN_CAP = 20  # warnings printed per (rig, kind) before they are only counted


@dataclass
class _Item:
    kind: str  # "sample" or "alive"
    key: str
    payload: bytes = b""
    arrival: float = 0.0
    alive: bool = True


class Service:
    """Subscribe to every rig's positions, estimate, publish, record.

    ``start()`` declares the Zenoh entities and starts the worker; ``stop()`` drains
    what arrived, flushes the recording and undeclares everything (the session stays
    the caller's to close).
    """

    def __init__(
        self,
        config: ServiceConfig,
        session: zenoh.Session,
        recorder: Recorder | None = None,
        log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
        status_interval: float = 0.0,
        on_metrics: Callable[[str, dict], None] | None = None,
    ) -> None:
        self.config = config
        self.session = session
        self.recorder = recorder
        self.log = log
        self.status_interval = status_interval
        self.on_metrics = on_metrics
        self.rigs: dict[str, RigPipeline] = {}
        self.rejected: Counter = Counter()
        self.rejected_by_rig: dict[str, Counter] = {}
        self.counts: Counter = Counter()
        self.latency = deque(maxlen=20_000)  # s, arrival -> estimates published
        self._warned: Counter = Counter()
        self._queue: queue.Queue[_Item | None] = queue.Queue()
        self._lock = threading.Lock()
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._last_metrics: dict[str, float] = {}
        self._alive: dict[str, bool] = {}  # rig -> liveliness token present
        self._started = time.monotonic()
        self._worker: threading.Thread | None = None
        self._entities: list = []
        self.method_names = [m.name for m in config.methods]

    # -- Zenoh side (callbacks: enqueue only) ---------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._queue.put(
                _Item("sample", str(sample.key_expr), sample.payload.to_bytes(), time.monotonic())
            )
        except Exception:  # noqa: BLE001 - a callback must never raise into Zenoh
            with self._lock:
                self.rejected["callback_error"] += 1

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            alive = sample.kind == zenoh.SampleKind.PUT
            self._queue.put(_Item("alive", str(sample.key_expr), alive=alive))
        except Exception:  # noqa: BLE001
            with self._lock:
                self.rejected["callback_error"] += 1

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(
                query.key_expr,
                json.dumps(self.status()).encode(),
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )
        except Exception as exc:  # noqa: BLE001
            with self._lock:
                self.rejected["callback_error"] += 1
            self.log(f"status query failed: {exc}")

    def start(self) -> Service:
        self._warm_up()
        s = self.session
        self._entities = [
            s.declare_subscriber(wire.POSITION_KEYS, self._on_sample),
            s.liveliness().declare_subscriber(wire.ALIVE_KEYS, self._on_alive, history=True),
            s.declare_queryable(wire.status_key(self.config.name), self._on_query),
        ]
        self._worker = threading.Thread(target=self._run, name="derivscope-worker", daemon=True)
        self._worker.start()
        return self

    def _warm_up(self) -> None:
        """Run every estimator once on dummy data, so compiled code is loaded before the
        first sample arrives (else the first messages wait for it: ~0.1 s)."""
        for m in self.config.methods:
            with contextlib.suppress(ValueError):
                estimators.create(m.method, 1e-3, **m.params).update(np.zeros(16))

    def stop(self, timeout: float = 30.0) -> None:
        """Stop taking input, process what is queued, close the recording."""
        for e in self._entities:
            e.undeclare()
        self._entities = []
        if self._worker is not None:
            self._queue.put(None)
            self._worker.join(timeout)
            self._worker = None
        for p in self._pubs.values():
            p.undeclare()
        self._pubs.clear()
        if self.recorder is not None:
            for rig, pipe in self.rigs.items():
                self._publish_metrics(rig, pipe, force=True)
            self.recorder.close()

    def wait_for(self, messages: int, timeout: float) -> bool:
        """Block until ``messages`` position messages were handled (accepted or not)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.counts["messages_in"] >= messages and self._queue.empty():
                return True
            time.sleep(0.01)
        return False

    # -- the worker -------------------------------------------------------------
    def _run(self) -> None:
        next_status = time.monotonic() + self.status_interval
        while True:
            try:
                item = self._queue.get(timeout=0.5)
            except queue.Empty:
                item = False
            if item is None:
                break
            if item:
                try:
                    if item.kind == "sample":
                        self._handle(item)
                    else:
                        self._handle_alive(item)
                except Exception as exc:  # noqa: BLE001 - never stop serving the other rigs
                    rig = wire.rig_from_key(item.key)
                    self._reject(rig, "callback_error", f"internal error: {exc!r}")
            if self.status_interval > 0 and time.monotonic() >= next_status:
                next_status = time.monotonic() + self.status_interval
                self.log(self.status_line())

    def _warn(self, rig: str | None, kind: str, text: str) -> None:
        self._warned[(rig, kind)] += 1
        n = self._warned[(rig, kind)]
        if n <= WARN_CAP:
            suffix = " (further ones only counted)" if n == WARN_CAP else ""
            self.log(f"[{rig or '?'}] {kind}: {text}{suffix}")
            if self.recorder is not None:
                pipe = self.rigs.get(rig) if rig else None
                self.recorder.warn(rig if pipe else None, pipe.last_t if pipe else None,
                                   f"{kind}: {text}")  # fmt: skip

    def _reject(self, rig: str | None, kind: str, text: str) -> None:
        with self._lock:
            self.rejected[kind] += 1
            self.rejected_by_rig.setdefault(rig or "?", Counter())[kind] += 1
            self.counts["messages_in"] += 1
        self._warn(rig, kind, text)

    def _handle_alive(self, item: _Item) -> None:
        rig = wire.rig_from_key(item.key)
        # liveliness travels apart from data and may overtake it: remember it even for a
        # rig whose first samples have not been processed yet
        self._alive[rig] = item.alive
        if not item.alive:
            self.log(f"[{rig}] offline (liveliness token gone)")
        pipe = self.rigs.get(rig)
        if pipe is None:
            return
        if item.alive and pipe.state == "offline":
            pipe.restart()
            self.log(f"[{rig}] back online: a new run, its stream starts afresh")
        pipe.state = "online" if item.alive else "offline"
        if self.recorder is not None:
            self.recorder.warn(rig, pipe.last_t, f"rig {pipe.state} (liveliness)")

    def _pipeline(self, rig: str) -> RigPipeline | None:
        pipe = self.rigs.get(rig)
        if pipe is None:
            if len(self.rigs) >= self.config.max_rigs:
                return None
            pipe = RigPipeline(rig, self.config)
            pipe.state = "online" if self._alive.get(rig, True) else "offline"
            with self._lock:
                self.rigs[rig] = pipe
            self.log(f"[{rig}] new rig")
            if self.recorder is not None:
                self.recorder.add_rig(rig)
        return pipe

    def _handle(self, item: _Item) -> None:
        key_rig = wire.rig_from_key(item.key)
        try:
            batch = wire.decode_position(item.payload, key_rig, self.config.max_payload)
        except wire.WireError as exc:
            self._reject(exc.rig or key_rig, exc.kind, str(exc))
            return
        pipe = self._pipeline(batch.rig)
        if pipe is None:
            self._reject(batch.rig, "too_many_rigs", f"already serving {self.config.max_rigs} rigs")
            return
        result, warnings, rejection = pipe.accept(batch)
        kinds = [k for k, _ in warnings if k in wire.REJECT_KINDS]
        if rejection is not None:
            kinds.append(rejection.kind)
        with self._lock:
            self.rejected.update(kinds)
            self.counts["messages_in"] += 1
        if rejection is not None:
            self._warn(batch.rig, rejection.kind, rejection.message)
            return
        for kind, text in warnings:
            self._warn(batch.rig, kind, text)
        with self._lock:
            self.counts["samples_in"] += len(batch)
        for name, est in result.estimates.items():
            payload = wire.encode_estimate(batch.rig, name, batch.seq, batch.t, est.position,
                                           est.velocity, est.acceleration)  # fmt: skip
            self._publisher(wire.estimate_key(batch.rig, name)).put(payload)
        with self._lock:
            self.counts["estimates_out"] += len(result.estimates)
            self.latency.append(time.monotonic() - item.arrival)
        if self.recorder is not None:
            self.recorder.add(result)
        self._publish_metrics(batch.rig, pipe, primary=result.primary)
        if self.recorder is not None:
            self.recorder.maybe_flush(batch.rig, pipe.last_t)

    def _publisher(self, key: str) -> zenoh.Publisher:
        """The (lazily declared) JSON publisher of ``key``."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(
                key, encoding=zenoh.Encoding.APPLICATION_JSON
            )
        return pub

    def _publish_metrics(self, rig: str, pipe: RigPipeline, force: bool = False,
                         primary: str | None = None) -> None:  # fmt: skip
        t = pipe.last_t
        if not np.isfinite(t):
            return
        if not force and t - self._last_metrics.get(rig, -np.inf) < 1.0 / self.config.metrics_rate:
            return
        self._last_metrics[rig] = t
        metrics = pipe.metrics()
        msg = {
            "schema": wire.METRICS_SCHEMA, "rig": rig, "t": t, "seq": pipe.next_seq - 1,
            "window": self.config.metrics_window, "steady_start": self.config.steady_start,
            "methods": metrics,
        }  # fmt: skip
        self._publisher(wire.metrics_key(rig)).put(wire.encode_json(msg))
        with self._lock:
            self.counts["metrics_out"] += 1
        if self.recorder is not None and not force:
            self.recorder.add_metrics(rig, t, metrics, primary)
        if self.on_metrics is not None:
            self.on_metrics(rig, msg)

    # -- status -----------------------------------------------------------------
    def status(self) -> dict:
        """The service's state as the status queryable answers it."""
        with self._lock:
            lat = np.array(self.latency) if self.latency else None
            rigs = {
                name: {
                    "state": p.state, "h": p.h, "samples": p.samples, "messages": p.messages,
                    "next_seq": p.next_seq, "t": None if not np.isfinite(p.last_t) else p.last_t,
                    "rejected": dict(self.rejected_by_rig.get(name, Counter()) + p.rejected),
                    "unavailable_methods": dict(p.unavailable),
                }
                for name, p in self.rigs.items()
            }  # fmt: skip
            for name, c in self.rejected_by_rig.items():
                rigs.setdefault(name, {"state": "rejected", "rejected": dict(c)})
            return {
                "schema": wire.STATUS_SCHEMA,
                "name": self.config.name,
                "uptime_s": time.monotonic() - self._started,
                "methods": self.method_names,
                "rigs": rigs,
                "samples_in": self.counts["samples_in"],
                "messages_in": self.counts["messages_in"],
                "estimates_out": self.counts["estimates_out"],
                "metrics_out": self.counts["metrics_out"],
                "rejected": {k: self.rejected.get(k, 0) for k in wire.REJECT_KINDS}
                | {k: v for k, v in self.rejected.items() if k not in wire.REJECT_KINDS},
                "latency_ms": None if lat is None else {
                    "p50": float(np.percentile(lat, 50) * 1e3),
                    "p99": float(np.percentile(lat, 99) * 1e3),
                    "n": int(lat.size),
                },
                "queue": self._queue.qsize(),
            }  # fmt: skip

    def status_line(self) -> str:
        s = self.status()
        online = sum(1 for r in s["rigs"].values() if r.get("state") == "online")
        lat = s["latency_ms"]
        lat_txt = f"p50 {lat['p50']:.1f} ms p99 {lat['p99']:.1f} ms" if lat else "no latency yet"
        bad = sum(s["rejected"].values())
        return (
            f"[status] {online}/{len(s['rigs'])} rigs online, {s['samples_in']} samples, "
            f"{s['estimates_out']} estimates out, {bad} rejected, {lat_txt}, queue {s['queue']}"
        )
