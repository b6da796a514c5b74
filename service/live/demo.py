"""`derivscope demo`: a simulated rig and the service on loopback, in one process.

Two embedded Zenoh peers (no router): the service listens on a free 127.0.0.1 port,
the rig connects to it. Faster than real time by default; writes a recording and
prints the steady-state table.
"""

from __future__ import annotations

import contextlib
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path

from plant.publisher import publish
from plant.sources import Source

from ..core import zenoh_session
from ..core.config import ServiceConfig, figures_interval, log_interval
from ..core.metrics import LOOP_FIGURES
from ..core.pipeline import ALL_REFERENCES, QUANTITIES
from ..core.recording.rerun_writer import RerunRecorder, open_recording
from ..core.recording.thread import RecorderThread
from .service import Service


@dataclass
class DemoResult:
    path: Path | None
    status: dict
    metrics: dict[str, dict]  # rig -> pipeline.metrics()
    complete: bool
    loops: dict[str, dict] | None = None  # rig -> pipeline.loop_status(), rigs with a loop


def run(
    source: Source,
    config: ServiceConfig,
    rrd: str | Path | None = "demo.rrd",
    batch: int = 10,
    speed: float = 0.0,
    timeout: float = 300.0,
    log=lambda m: print(m, file=sys.stderr),
    port: int | None = None,
    before_publish=None,
    stop=None,
) -> DemoResult:
    """Publish ``source`` to an embedded service (listening on 127.0.0.1:``port``, a free
    one by default) and wait until it has handled it all. ``before_publish(session)``
    runs once the service is up, before the first sample (e.g. to wait for a tool).
    ``stop`` (an Event-like flag) ends the publication early; what was sent is still
    estimated, recorded and summed up."""
    from viewer.blueprint import attach_blueprint

    port = port or zenoh_session.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rec, path = open_recording(rrd=rrd, say=log)
    interval = log_interval(config, live=False)
    names = [m.name for m in config.methods]
    held = figures_interval(live=False)
    inner = RerunRecorder(rec, names, interval, config.record_rate, figures_interval=held)
    attach_blueprint(inner)
    recorder = RecorderThread(inner)
    if source.total is not None:  # a finite demo never sheds: its queue holds all of it
        messages = math.ceil(source.total / batch) * len(source.rig_ids) + 16
        config = replace(
            config,
            queue_messages=max(config.queue_messages, messages),
            queue_bytes=max(config.queue_bytes, 1 << 30),
        )
    with contextlib.ExitStack() as sessions:
        svc_session = sessions.enter_context(
            zenoh_session.open_session(zenoh_session.serving(zenoh_session.make_config([endpoint])))
        )
        service = Service(config, svc_session, recorder, log=lambda m: None).start()
        if before_publish is not None:
            before_publish(svc_session)
        rig_session = sessions.enter_context(
            zenoh_session.open_session(zenoh_session.make_config(None, [endpoint]))
        )
        stats = publish(
            source, rig_session, batch=batch, speed=speed, stop=stop, wait=10.0, log=log
        )
        expected = stats.messages
        stopped = stop is not None and stop.is_set()
        complete = service.wait_for(expected, 5.0 if stopped else timeout) and not stopped
        service.stop()
        status = service.status()
        metrics = {rig: r.pipe.metrics() for rig, r in service.rigs.items()}
        loops = {rig: r.pipe.loop_status() for rig, r in service.rigs.items() if r.pipe.loop}
    return DemoResult(path, status, metrics, complete, loops)


def loop_table(loops: dict[str, dict]) -> str:
    """Each rig's position loop over the steady state: what it ran on, whether it held,
    RMS tracking error and chattering (mm), valve activity (V/s)."""
    lines = []
    for rig, lp in loops.items():
        fig = {k: (lp.get(k) or {}).get("steady") for k in LOOP_FIGURES}

        def mm(v):
            return "-" if v is None else f"{v * 1e3:.3g} mm"

        tv = "-" if fig["valve_tv"] is None else f"{fig['valve_tv']:.3g} V/s"
        lines.append(
            f"\n{rig}: loop on {lp['feedback']}: {lp.get('unstable') or 'holds'}; RMS tracking "
            f"{mm(fig['rms_tracking'])}, chattering {mm(fig['rms_chattering'])}, valve {tv}"
        )
    return "\n".join(lines)


def _fmt(x: float) -> str:
    return "       -" if x is None or not math.isfinite(x) else f"{x:9.3e}"


def table(metrics: dict, start: float, end: float) -> str:
    """Per-method steady-state MSE and STD, velocity and acceleration, both references."""
    lines = []
    for rig, per_method in metrics.items():
        counts = [
            e["steady"]["n"]
            for pm in per_method.values()
            for pq in pm.values()
            for e in pq.values()
        ]
        if not any(counts):
            lines.append(f"\n{rig}: the stream ended before the steady state: no error figures")
            continue
        for q in QUANTITIES:
            unit, sq = ("m/s", "(m/s)^2") if q == "velocity" else ("m/s^2", "(m/s^2)^2")
            lines.append(
                f"\n{rig}: {q} error over [{start:g}, {end:g}] s (STD in {unit}, MSE in {sq})"
            )
            head = f"{'method':26}" + "".join(
                f" {r + ' MSE':>13} {r + ' STD':>13}" for r in ALL_REFERENCES
            )
            lines.append(head)
            for m, per_q in per_method.items():
                cells = []
                for r in ALL_REFERENCES:
                    st = per_q[q][r]["steady"]
                    cells += [_fmt(st["mse"]).rjust(13), _fmt(st["std"]).rjust(13)]
                lines.append(f"{m:26} " + " ".join(cells))
    return "\n".join(lines)
