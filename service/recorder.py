"""Rerun logging of everything the service computes, batched with ``send_columns``.

Per rig, samples are buffered per entity and sent every ``log_interval`` seconds of
sample time; styles (colour, name) are logged once, statically, per entity.
"""

from __future__ import annotations

import datetime as _dt
import sys
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rerun as rr

from viewer import style

from . import entities as ent
from .pipeline import BatchResult

APP_ID = "derivscope"


def open_recording(
    rrd: str | Path | None = None,
    connect: str | None = None,
    serve: bool = False,
    serve_port: int = 9876,
    bind: str = "127.0.0.1",
    recording_id: str | None = None,
    say: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
) -> tuple[rr.RecordingStream, Path | None]:
    """A recording stream with the requested sinks (a file by default)."""
    sinks: list = []
    path = None
    if not (rrd or connect or serve):
        rrd = f"derivscope-{_dt.datetime.now():%Y%m%d-%H%M%S}.rrd"
        say(f"no sink given: recording to {rrd}")
    live = bool(connect or serve)
    rec = rr.RecordingStream(
        APP_ID,
        recording_id=recording_id,
        batcher_config=rr.ChunkBatcherConfig.LOW_LATENCY() if live else None,
    )
    if rrd:
        path = Path(rrd)
        path.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(path)))
    if connect:
        sinks.append(rr.GrpcSink(connect))
    if serve:
        server = rr.GrpcServerSink(bind_ip=bind, port=serve_port)
        sinks.append(server)
        say(f"serving the recording on {server.uri} (viewers may join late)")
    rec.set_sinks(*sinks)
    return rec, path


def summary_markdown(table: dict[str, dict[str, tuple[float, float]]], primary: str,
                     t: float) -> str:  # fmt: skip
    """Markdown table of rolling MSE/STD per method; the best of each column in bold."""
    cols = [(q, k) for q in ent.QUANTITIES for k in (0, 1)]
    best = {}
    for c in cols:
        vals = [table[m][c[0]][c[1]] for m in table]
        finite = [v for v in vals if np.isfinite(v)]
        best[c] = min(finite) if finite else None
    head = (
        "| method | " + " | ".join(f"{q[:3]}. {'MSE' if k == 0 else 'STD'}" for q, k in cols) + " |"
    )
    lines = [
        f"**Rolling error vs {primary}** at t = {t:.1f} s (velocity m/s, acceleration m/s²)",
        "", head, "|---" * (len(cols) + 1) + "|",
    ]  # fmt: skip
    for m in table:
        cells = []
        for c in cols:
            v = table[m][c[0]][c[1]]
            txt = f"{v:.3e}" if np.isfinite(v) else "-"
            cells.append(f"**{txt}**" if best[c] is not None and v == best[c] else txt)
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


class Recorder:
    """Buffers per-entity columns and sends them with ``send_columns``."""

    def __init__(
        self, rec: rr.RecordingStream, method_names: list[str], log_interval: float = 0.1
    ) -> None:
        self.rec = rec
        self.methods = list(method_names)
        self.colors = {m: style.method_color(i) for i, m in enumerate(self.methods)}
        self.log_interval = log_interval
        self._buf: dict[str, list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
        self._last_flush: dict[str, float] = {}
        self._rigs: list[str] = []
        self._announced: set[str] = set()
        self.on_new_rig: Callable[[list[str]], None] | None = None

    # -- styles -----------------------------------------------------------
    def _series(self, path: str, color, name: str, width: float) -> None:
        self.rec.log(
            path, rr.SeriesLines(colors=[color], names=[name], widths=[width]), static=True
        )

    def add_rig(self, rig: str) -> None:
        if rig in self._rigs:
            return
        self._rigs.append(rig)
        self._series(ent.position(rig, "measured"), style.MEASURED, "measured", style.EST_WIDTH)
        for which, color in (("reference", style.REFERENCE), ("truth", style.TRUTH)):
            self._series(ent.position(rig, which), color, which, style.REF_WIDTH)
            for q in ent.QUANTITIES:
                self._series(ent.derivative(rig, q, which), color, which, style.REF_WIDTH)
        for m in self.methods:
            c = self.colors[m]
            for q in ent.QUANTITIES:
                self._series(ent.derivative(rig, q, m), c, m, style.EST_WIDTH)
                self._series(ent.error(rig, q, m), c, m, style.EST_WIDTH)
                for s in ent.STATS:
                    self._series(ent.metric(rig, s, q, m), c, m, style.EST_WIDTH)
        self._last_flush[rig] = -np.inf
        if self.on_new_rig is not None:
            self.on_new_rig(list(self._rigs))

    @property
    def rigs(self) -> list[str]:
        return list(self._rigs)

    # -- data ---------------------------------------------------------------
    def _push(self, path: str, t: np.ndarray, v: np.ndarray) -> None:
        self._buf[path].append((t, v))

    def add(self, res: BatchResult) -> None:
        """Buffer the measurements, references, estimates and errors of one batch."""
        b = res.batch
        rig, t = b.rig, b.t
        self.add_rig(rig)
        if rig not in self._announced:  # on the sample timeline, so the log view shows it
            self._announced.add(rig)
            self.rec.set_time(ent.TIMELINE, duration=float(t[0]))
            self.rec.log(ent.log(rig), rr.TextLog(
                f"rig {rig}: first sample seq {b.seq}, h = {b.h:g} s", level="INFO"))  # fmt: skip
        self._push(ent.position(rig, "measured"), t, b.y)
        for which, sig in (("reference", b.reference), ("truth", b.truth)):
            if sig is not None:
                self._push(ent.position(rig, which), t, sig.y)
                self._push(ent.derivative(rig, "velocity", which), t, sig.v)
                self._push(ent.derivative(rig, "acceleration", which), t, sig.a)
        for m, est in res.estimates.items():
            for q in ent.QUANTITIES:
                self._push(ent.derivative(rig, q, m), t, getattr(est, q))
                if m in res.errors:
                    self._push(ent.error(rig, q, m), t, res.errors[m][q])

    def add_metrics(self, rig: str, t: float, metrics: dict, primary: str | None) -> None:
        """One point of rolling MSE and STD per method (against ``primary``), the table
        of current figures and the bar charts of the rolling MSE."""
        if primary is None:
            return
        tt = np.array([t])
        table: dict[str, dict[str, tuple[float, float]]] = {}
        for m, per_q in metrics.items():
            table[m] = {}
            for q, per_ref in per_q.items():
                roll = per_ref[primary].get("rolling", {"mse": np.nan, "std": np.nan})
                table[m][q] = (roll["mse"], roll["std"])
                for s in ent.STATS:
                    self._push(ent.metric(rig, s, q, m), tt, np.array([roll[s]]))
        self.rec.set_time(ent.TIMELINE, duration=t)
        self.rec.log(ent.summary(rig), rr.TextDocument(summary_markdown(table, primary, t),
                                                        media_type="text/markdown"))  # fmt: skip
        for q in ent.QUANTITIES:
            for i, m in enumerate(table):  # a bar per method at x = its index, in its colour
                v = table[m][q][0]
                bar = rr.BarChart([v if np.isfinite(v) else 0.0], abscissa=[i],
                                  color=self.colors[m])  # fmt: skip
                self.rec.log(ent.bars(rig, q, m), bar)

    def warn(self, rig: str | None, t: float | None, text: str) -> None:
        """A warning in the rig's (or the service's) text log."""
        if t is not None and np.isfinite(t):
            self.rec.set_time(ent.TIMELINE, duration=t)
        else:
            self.rec.reset_time()
        self.rec.log(ent.log(rig), rr.TextLog(text, level="WARN"))

    def maybe_flush(self, rig: str, t: float) -> bool:
        """Send the buffers if ``log_interval`` s of sample time passed since the last send."""
        if t - self._last_flush.get(rig, -np.inf) < self.log_interval:
            return False
        self._last_flush[rig] = t
        self.flush(prefix=ent.rig_root(rig) + "/")
        return True

    def flush(self, prefix: str = "") -> None:
        """Send every buffered column (under ``prefix``)."""
        for path in [p for p in self._buf if p.startswith(prefix)]:
            parts = self._buf.pop(path)
            t = np.concatenate([p[0] for p in parts])
            v = np.concatenate([p[1] for p in parts])
            ok = np.isfinite(v)
            if not ok.any():
                continue
            self.rec.send_columns(
                path,
                indexes=[rr.TimeColumn(ent.TIMELINE, duration=t[ok])],
                columns=rr.Scalars.columns(scalars=v[ok]),
            )

    def close(self) -> None:
        """Send what is left, flush the sinks and end the stream (the .rrd gets its footer)."""
        self.flush()
        self.rec.flush(timeout_sec=10.0)
        self.rec.disconnect()
