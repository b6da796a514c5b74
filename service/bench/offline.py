"""`derivscope bench service --offline`: the service's processing cost per rig, without
the network.

Decode, every estimator, errors and metrics, estimate encoding, Rerun recording to a
file: the work the worker thread does per message, timed on pre-encoded batches.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from plant import wire
from plant.sources import SimulatedRig

from ..core import messages
from ..core.config import ServiceConfig, log_interval
from ..core.pipeline import RigPipeline
from ..core.recording.rerun_writer import RerunRecorder, open_recording
from .report import Column, Format, render


def _seconds(payloads: list[bytes], cfg: ServiceConfig, recorder: RerunRecorder | None) -> float:
    """Wall time of one rig's pre-encoded messages through decode, the pipeline, the
    estimates' encoding and ``recorder`` (if any)."""
    pipe = RigPipeline("rig0", cfg)
    t0 = time.perf_counter()
    for p in payloads:
        b = wire.decode_position(p, "rig0")
        res, _, _ = pipe.accept(b)
        messages.encode_estimates(b.rig, b.seq, b.t, res.estimates)
        if recorder is not None:
            recorder.add(res)
            recorder.maybe_flush("rig0", pipe.last_t)
    return time.perf_counter() - t0


def run(seconds: float = 5.0, batch: int = 10, h: float = 1e-3) -> list[dict]:
    """One row per configuration: x real time for one 1 kHz rig, and the per-message cost."""
    cfg = ServiceConfig()
    src = SimulatedRig(h=h, duration=seconds)
    payloads = [wire.encode_position(bs[0]) for bs in src.batches(batch)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for record in (False, True):
            if record:
                rec, _ = open_recording(rrd=Path(tmp) / "b.rrd", say=lambda m: None)
                names = [m.name for m in cfg.methods]
                with RerunRecorder(rec, names, log_interval(cfg, False)) as recorder:
                    dt = _seconds(payloads, cfg, recorder)
            else:
                dt = _seconds(payloads, cfg, None)
            rows.append(
                {
                    "mode": "estimate+record" if record else "estimate",
                    "methods": len(cfg.methods),
                    "batch": batch,
                    "us_per_message": dt / len(payloads) * 1e6,
                    "x_realtime": seconds / dt,
                }
            )
    return rows


COLUMNS = [
    Column("mode", "mode"),
    Column("methods", "methods"),
    Column("batch", "batch"),
    Column("us per message", "us_per_message", ".0f"),
    Column("x real time", "x_realtime", ".1f"),
]


def report(rows: list[dict], fmt: Format) -> str:
    return render(rows, COLUMNS, fmt)
