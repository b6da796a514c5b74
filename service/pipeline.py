"""Per-rig processing: sequence checks, the estimator bank, errors and metrics.

Pure logic (no Zenoh, no Rerun) so it can be tested directly and gives the same
numbers live, in a replay and offline: time is the samples' own ``seq * h``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

import estimators

from .config import MethodConfig, ServiceConfig
from .metrics import RollingMoments, SteadyMoments
from .wire import PositionBatch

QUANTITIES = ("velocity", "acceleration")
REFERENCES = ("analytic", "truth")


@dataclass
class BatchResult:
    """What one accepted batch produced, per configured method (by name)."""

    batch: PositionBatch
    estimates: dict[str, estimators.Estimate]
    errors: dict[str, dict[str, np.ndarray]]  # name -> quantity -> error vs primary ref
    primary: str | None  # "truth", "analytic" or None: what ``errors`` are against


@dataclass
class Rejection:
    kind: str
    message: str


@dataclass
class RigPipeline:
    """The state the service keeps for one rig."""

    rig: str
    config: ServiceConfig
    state: str = "online"
    h: float | None = None
    next_seq: int | None = None
    samples: int = 0
    messages: int = 0
    rejected: Counter = field(default_factory=Counter)
    bank: dict[str, estimators.Estimator] = field(default_factory=dict)
    unavailable: dict[str, str] = field(default_factory=dict)  # name -> why

    def __post_init__(self) -> None:
        self.methods: tuple[MethodConfig, ...] = self.config.methods
        # one metrics channel per (method, quantity, reference), in this order
        self.channel_keys = [(m.name, q, r) for m in self.methods for q in QUANTITIES
                             for r in REFERENCES]  # fmt: skip
        self._channels = len(self.channel_keys)
        self.rolling: RollingMoments | None = None
        self.steady = SteadyMoments(self.config.steady_start, self._channels)
        self.last_t = float("nan")

    # -- lifecycle -----------------------------------------------------------
    def _start(self, h: float) -> list[tuple[str, str]]:
        """(Re)create the estimators for sampling period ``h``; returns warnings."""
        self.h = h
        self.bank.clear()
        self.unavailable.clear()
        warnings = []
        for m in self.methods:
            try:
                self.bank[m.name] = estimators.create(m.method, h, **m.params)
            except ValueError as exc:
                self.unavailable[m.name] = str(exc)
                self.rejected["bad_params"] += 1
                warnings.append(("bad_params", f"method {m.name} cannot run at h = {h:g} s: {exc}"))
        window = max(1, round(self.config.metrics_window / h))
        self.rolling = RollingMoments(window, self._channels)
        return warnings

    def restart(self) -> None:
        """A new run of the same rig (it came back online): forget the old stream."""
        self.h = None
        self.next_seq = None
        self.bank.clear()
        self.steady = SteadyMoments(self.config.steady_start, self._channels)

    def _reset_estimators(self) -> None:
        for est in self.bank.values():
            est.reset()
        if self.rolling is not None:
            self.rolling.reset()

    # -- one batch -------------------------------------------------------------
    def accept(
        self, b: PositionBatch
    ) -> tuple[BatchResult | None, list[tuple[str, str]], Rejection | None]:
        """Check ``b`` against the stream so far, then run every estimator on it.

        Returns ``(result, warnings, rejection)``: warnings are ``(kind, text)``, counted
        in ``rejected`` when the kind is a rejection kind (``wire.REJECT_KINDS``); a
        rejected batch changes nothing.
        """
        warnings: list[tuple[str, str]] = []
        if self.state == "offline" and self.next_seq is not None and b.seq < self.next_seq:
            # its token went away and its seq went back: a new run of the rig whose data
            # overtook its new liveliness token (not a duplicate)
            self.restart()
            self.state = "online"
            warnings.append(("new_run", f"a new run (seq {b.seq}): the stream starts afresh"))
        if self.h is None:
            warnings += self._start(b.h)
        elif b.h != self.h:
            self.rejected["h_change"] += 1
            warnings.append(
                ("h_change", f"h changed from {self.h:g} s to {b.h:g} s at seq {b.seq}: reset")
            )
            warnings += self._start(b.h)
            self.steady = SteadyMoments(self.config.steady_start, self._channels)
        elif b.seq < self.next_seq:
            self.rejected["duplicate"] += 1
            return (
                None,
                [],
                Rejection(
                    "duplicate", f"seq {b.seq} already seen (expected {self.next_seq}): dropped"
                ),
            )
        elif b.seq > self.next_seq:
            self.rejected["gap"] += 1
            warnings.append((
                "gap",
                f"expected seq {self.next_seq}, got {b.seq} ({b.seq - self.next_seq} samples "
                "lost): estimators and window reset",
            ))  # fmt: skip
            self._reset_estimators()
        self.next_seq = b.seq + len(b)
        self.samples += len(b)
        self.messages += 1
        self.last_t = float(b.t[-1])
        estimates = {name: est.update(b.y) for name, est in self.bank.items()}
        errs = self._errors(b, estimates)
        primary = "truth" if b.truth is not None else ("analytic" if b.reference else None)
        flat_err = {
            name: {q: errs[name][q][primary] for q in QUANTITIES} for name in estimates
        } if primary else {}  # fmt: skip
        return BatchResult(b, estimates, flat_err, primary), warnings, None

    def _errors(self, b: PositionBatch, est: dict[str, estimators.Estimate]):
        """Errors per channel ``(method, quantity, reference)``; updates both metrics."""
        refs = {"analytic": b.reference, "truth": b.truth}
        e = np.full((len(b), self._channels), np.nan)
        out: dict[str, dict[str, dict[str, np.ndarray]]] = {
            m.name: {q: {} for q in QUANTITIES} for m in self.methods
        }
        for k, (name, q, r) in enumerate(self.channel_keys):
            sig = refs[r]
            if name in est and sig is not None:
                e[:, k] = getattr(est[name], q) - (sig.v if q == "velocity" else sig.a)
                out[name][q][r] = e[:, k]
        self.rolling.update(e)
        self.steady.update(b.t, e)
        return out

    # -- reading the metrics --------------------------------------------------
    def metrics(self) -> dict:
        """Rolling and steady-state MSE/STD per method, quantity and reference."""
        rm, rs, rn = self.rolling.mse_std() if self.rolling else (None, None, None)
        sm, ss, sn = self.steady.mse_std()
        out: dict = {m.name: {q: {} for q in QUANTITIES} for m in self.methods}
        for k, (name, q, r) in enumerate(self.channel_keys):
            entry = {"steady": {"mse": sm[k], "std": ss[k], "n": int(sn[k])}}
            if rm is not None:
                entry["rolling"] = {"mse": rm[k], "std": rs[k], "n": int(rn[k])}
            out[name][q][r] = entry
        return out
