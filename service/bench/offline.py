"""`derivscope bench service --offline`: the service's processing cost per rig, without
the network.

Decode, every estimator, errors and metrics, estimate encoding, Rerun recording to a
file: the work the worker thread does per message, timed on pre-encoded batches. The
``estimate`` rows give one rig's messages ``messages_per_pass`` at a time (a busy worker
merges what arrived for a rig into one segment), and the last row the least-squares fit
of the cost of one rig's pass, ``per_rig_pass_us + messages * per_message_us``. The
``lab`` rows give ``rigs`` rigs one message each per pass, their estimators channels of
shared banks (``banks: shared``, one kernel call per method and pass, as the service
runs them) or each rig's its own (``own``): the cost per rig and pass of a lab.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from plant import wire
from plant.sources import SimulatedRig

from ..core import messages
from ..core.bank import ChannelPool
from ..core.config import ServiceConfig, figures_interval, log_interval
from ..core.pipeline import RigPipeline, estimate_many
from ..core.recording.rerun_writer import RerunRecorder, open_recording
from .report import Column, Format, render

PASSES = (1, 2, 5, 10, 20)  # messages of one rig per pass, the estimate rows
LAB_RIGS = (1, 10, 60)  # rigs per pass, the lab rows


def _seconds(
    payloads: list[bytes], cfg: ServiceConfig, recorder: RerunRecorder | None, per_pass: int = 1
) -> float:
    """Wall time of one rig's pre-encoded messages through decode, the pipeline (their
    ``per_pass`` at a time, one segment), the estimates' encoding and ``recorder``."""
    pipe = RigPipeline("rig0", cfg)
    t0 = time.perf_counter()
    for i in range(0, len(payloads), per_pass):
        batches = [wire.decode_position(p, "rig0") for p in payloads[i : i + per_pass]]
        results, _, _ = pipe.accept_many(batches)
        for res in results:
            b = res.batch
            messages.encode_estimates(b.rig, b.seq, b.t, res.estimates)
            if recorder is not None:
                recorder.add(res)
                recorder.maybe_flush("rig0", pipe.last_t)
    return time.perf_counter() - t0


def _lab_seconds(batches: list, cfg: ServiceConfig, rigs: int, shared: bool) -> float:
    """Wall time of ``rigs`` rigs, each fed ``batches`` (pre-encoded, one message per pass), through
    decode, the gate, the estimators (all rigs in one call per method when ``shared``),
    the scorer and the estimates' encoding, as the service's worker serves a pass."""
    pool = ChannelPool() if shared else None
    names = [f"rig{i}" for i in range(rigs)]
    pipes = [RigPipeline(name, cfg, pool=pool) for name in names]
    payloads = [[wire.encode_position(replace(b, rig=name)) for name in names] for b in batches]
    t0 = time.perf_counter()
    for per_rig in payloads:
        work = []
        for name, pipe, payload in zip(names, pipes, per_rig, strict=True):
            admitted = pipe.admit([wire.decode_position(payload, name)])
            for seg in admitted.segments:
                pipe.open(seg)
                work.append((pipe, seg.batch()))
        if shared:
            estimates = estimate_many(work)
        else:
            estimates = [pipe.estimate(b) for pipe, b in work]
        for (pipe, b), est in zip(work, estimates, strict=True):
            messages.encode_estimates(pipe.rig, b.seq, b.t, est)
            pipe.score(b, est)
    return time.perf_counter() - t0


def _fit(rows: list[dict]) -> dict:
    """``us_per_message = per_rig_pass_us / k + per_message_us`` over the rows (k:
    messages per pass), least squares."""
    k = np.array([r["messages_per_pass"] for r in rows], dtype=float)
    us = np.array([r["us_per_message"] for r in rows])
    (per_pass, per_message), *_ = np.linalg.lstsq(np.stack((1 / k, np.ones_like(k)), 1), us)
    return {
        "per_rig_pass_us": round(float(per_pass), 1),
        "per_message_us": round(float(per_message), 1),
    }


def run(seconds: float = 5.0, batch: int = 10, h: float = 1e-3) -> list[dict]:
    """One row per configuration: x real time for one 1 kHz rig, and the per-message cost."""
    cfg = ServiceConfig()
    src = SimulatedRig(h=h, duration=seconds)
    batches = [bs[0] for bs in src.batches(batch)]
    payloads = [wire.encode_position(b) for b in batches]
    _seconds(payloads[:50], cfg, None)  # (compiles the kernels)

    def row(mode: str, per_pass: int, dt: float) -> dict:
        return {
            "mode": mode,
            "methods": len(cfg.methods),
            "batch": batch,
            "messages_per_pass": per_pass,
            "us_per_message": dt / len(payloads) * 1e6,
            "x_realtime": seconds / dt,
        }

    rows = [row("estimate", k, _seconds(payloads, cfg, None, k)) for k in PASSES]
    fit = _fit(rows)
    with tempfile.TemporaryDirectory() as tmp:
        rec, _ = open_recording(rrd=Path(tmp) / "b.rrd", say=lambda m: None)
        names = [m.name for m in cfg.methods]
        held = figures_interval(live=False)
        with RerunRecorder(rec, names, log_interval(cfg, False), figures_interval=held) as recorder:
            rows.append(row("estimate+record", 1, _seconds(payloads, cfg, recorder)))
    rows.append(fit)
    lab = batches[: max(50, len(batches) // 5)]  # (60 rigs x the whole stream is long)
    for rigs in LAB_RIGS:
        for shared in (False, True):
            _lab_seconds(lab[:20], cfg, rigs, shared)
            dt = _lab_seconds(lab, cfg, rigs, shared)
            rows.append(
                {
                    "mode": "lab",
                    "methods": len(cfg.methods),
                    "batch": batch,
                    "rigs": rigs,
                    "banks": "shared" if shared else "own",
                    "us_per_rig_pass": dt / (rigs * len(lab)) * 1e6,
                }
            )
    return rows


COLUMNS = [
    Column("mode", "mode"),
    Column("methods", "methods"),
    Column("batch", "batch"),
    Column("messages per pass", "messages_per_pass"),
    Column("us per message", "us_per_message", ".0f"),
    Column("x real time", "x_realtime", ".1f"),
]
LAB_COLUMNS = [
    Column("rigs per pass", "rigs"),
    Column("banks", "banks"),
    Column("methods", "methods"),
    Column("us per rig and pass (1 message)", "us_per_rig_pass", ".0f"),
]
FIT_COLUMNS = [
    Column("us per rig and pass", "per_rig_pass_us", ".0f"),
    Column("us per message", "per_message_us", ".0f"),
]


def report(rows: list[dict], fmt: Format) -> str:
    if fmt is Format.JSON:
        return render(rows, COLUMNS, fmt)
    runs = [r for r in rows if r.get("mode") in ("estimate", "estimate+record")]
    fit = [r for r in rows if "per_rig_pass_us" in r]
    lab = [r for r in rows if r.get("mode") == "lab"]
    return "\n\n".join(
        (render(runs, COLUMNS, fmt), render(fit, FIT_COLUMNS, fmt), render(lab, LAB_COLUMNS, fmt))
    )
