"""`derivscope bench service`: the service's processing cost per rig, without the network.

Decode, every estimator, errors and metrics, estimate encoding, Rerun recording to a
file: the work the worker thread does per message, timed on pre-encoded batches.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

from plant import wire
from plant.sources import SimulatedRig

from ..core import messages
from ..core.config import ServiceConfig, log_interval
from ..core.pipeline import RigPipeline
from ..core.recording.rerun_writer import RerunRecorder, open_recording


def run(seconds: float = 5.0, batch: int = 10, h: float = 1e-3) -> list[dict]:
    """One row per configuration: x real time for one 1 kHz rig, and the per-message cost."""
    cfg = ServiceConfig()
    src = SimulatedRig(h=h, duration=seconds)
    payloads = [wire.encode_position(bs[0]) for bs in src.batches(batch)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for record in (False, True):
            recorder = None
            if record:
                rec, _ = open_recording(rrd=Path(tmp) / "b.rrd", say=lambda m: None)
                names = [m.name for m in cfg.methods]
                recorder = RerunRecorder(rec, names, log_interval(cfg, False))
            pipe = RigPipeline("rig0", cfg)
            t0 = time.perf_counter()
            for p in payloads:
                b = wire.decode_position(p, "rig0")
                res, _, _ = pipe.accept(b)
                messages.encode_estimates(b.rig, b.seq, b.t, res.estimates)
                if recorder is not None:
                    recorder.add(res)
                    recorder.maybe_flush("rig0", pipe.last_t)
            dt = time.perf_counter() - t0
            if recorder is not None:
                recorder.close()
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


def report(rows: list[dict], as_json: bool) -> str:
    if as_json:
        return "\n".join(json.dumps(r) for r in rows)
    lines = [f"{'mode':18} {'methods':>7} {'batch':>5} {'us/message':>11} {'x real time':>12}"]
    for r in rows:
        lines.append(
            f"{r['mode']:18} {r['methods']:>7} {r['batch']:>5} "
            f"{r['us_per_message']:11.0f} {r['x_realtime']:12.1f}"
        )
    return "\n".join(lines)
