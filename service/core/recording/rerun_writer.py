"""The Rerun recording of what the service computes.

:class:`RerunRecorder` keeps each rig's segments (:class:`~.handover.Segment`) in a
:class:`~.rig_buffer.RigBuffer` and sends them with one 2-D ``send_columns`` per
dashboard view (entity layout in :mod:`viewer.entities`): about nine calls per rig per
flush, every ``log_interval`` s of sample time (raised with the number of rigs so flushes
stay within :data:`FLUSH_BUDGET`). The figures (rolling MSE and STD, the table of the
current figures and the bars of the rolling MSE, one row each per :data:`NOW_INTERVAL`)
are held for ``figures_interval`` s of sample time and sent with a flush, as columns too:
a file gets one chunk per figure entity every few seconds instead of one per update
(each chunk costs its schema, about 1-2 kB). ``record_rate`` decimates what is recorded
(the full-rate estimates stay on Zenoh). It runs where it is called; :mod:`.process` runs one
in a child process, off the worker's GIL, and :mod:`.thread` on a thread of its own.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr

from viewer import entities as ent
from viewer import style

from ..segment import BatchResult
from .handover import Segment, decimation, pack, recorded_rows
from .interface import LogLevel, RecordingContext, RecordingStats
from .rig_buffer import RigBuffer
from .sinks import with_default_sink
from .tables import loop_markdown, summary_markdown

APP_ID = "derivscope"
FLUSH_BUDGET = 20.0  # rig flushes per second of sample time, all rigs together
MAX_LOG_INTERVAL = 2.0  # s of sample time: the most a rig's buffers hold (bounded memory)
NOW_INTERVAL = 1.0  # s of sample time between updates of the table and the bar charts
MEDIA_TYPE = "text/markdown"  # the tables' text
BLUEPRINT_DEBOUNCE = 2.0  # wall s: new rigs arriving together get one blueprint


def open_recording(
    rrd: str | Path | None = None,
    connect: str | None = None,
    serve: bool = False,
    serve_port: int = 9876,
    bind: str = "127.0.0.1",
    recording_id: str | None = None,
    say: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
) -> tuple[rr.RecordingStream, Path | None]:
    """A recording stream with the requested sinks (a file by default), and the file's
    path (None: no file)."""
    given, note = with_default_sink({"rrd": rrd, "connect": connect, "serve": serve})
    if note:
        say(note)
    rrd = given["rrd"]
    sinks: list = []
    path = None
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


class RerunRecorder(RecordingContext):
    """Buffers rigs' segments and sends them as a few 2-D ``send_columns`` per rig."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        method_names: list[str],
        log_interval: float = 0.1,
        record_rate: float | None = None,
        say: Callable[[str], None] = lambda m: None,
        figures_interval: float = 0.0,
    ) -> None:
        self.rec = rec
        self.methods = list(method_names)
        self._color_of = {m: style.method_color(i) for i, m in enumerate(self.methods)}
        self.colors = [self._color_of[m] for m in self.methods]
        self.log_interval = log_interval
        self.figures_interval = figures_interval  # s of sample time (0: with every flush)
        self.record_rate = record_rate
        self.say = say
        self.effective_interval = log_interval
        self._said_interval = log_interval
        self._bufs: dict[str, RigBuffer] = {}
        self._rigs: list[str] = []
        self.on_new_rig: Callable[[list[str]], None] | None = None
        self.on_new_loop: Callable[[str], None] | None = None
        self._blueprint_dirty = False
        self._blueprint_sent = -np.inf

    # -- styles -----------------------------------------------------------
    def _styles(self, path: str, names: list[str], colors: list, widths: list[float]) -> None:
        self.rec.log(path, rr.SeriesLines(colors=colors, names=names, widths=widths), static=True)

    def set_methods(self, names: list[str]) -> None:
        """Methods added or removed while recording (a variant). A recording's series
        only ever grow: a new method is a new last series (the next colour), a removed
        one keeps its series, empty from then on, so older chunks keep their labels and
        every method its colour. What is complete leaves first, in the old layout; rows
        still held for a delayed method stay, widened, and are filled as its values
        come (sending them now would leave that method a gap of its delay)."""
        new = [n for n in names if n not in self.methods]
        if not new:
            return
        for rig, buf in self._bufs.items():
            self._flush_rig(rig, buf)
            self._send_figures(rig, buf)  # (their tables have the old methods' rows)
        for name in new:
            self._color_of[name] = style.method_color(len(self._color_of))
        self.methods = self.methods + new
        self.colors = [self._color_of[m] for m in self.methods]
        for rig, buf in self._bufs.items():
            buf.widen(len(self.methods))
            self._log_styles(rig)

    def add_rig(self, rig: str) -> None:
        """Log the rig's series styles once; schedule the dashboard's update."""
        if rig in self._bufs:
            return
        self._rigs.append(rig)
        self._bufs[rig] = RigBuffer(len(self.methods))
        self._log_styles(rig)
        self._raise_interval()
        self._blueprint_dirty = True
        self._maybe_send_blueprint()

    def _log_styles(self, rig: str) -> None:
        ref_colors = [style.ANALYTIC, style.TRUTH]
        ref_widths = [style.REF_WIDTH] * 2
        est_widths = [style.EST_WIDTH] * len(self.methods)
        self._styles(
            ent.position(rig),
            list(ent.POSITION_SERIES),
            [style.MEASURED, *ref_colors],
            [style.EST_WIDTH, *ref_widths],
        )
        for q in ent.QUANTITIES:
            self._styles(
                ent.derivative(rig, q),
                ent.derivative_series(self.methods),
                [*ref_colors, *self.colors],
                [*ref_widths, *est_widths],
            )
            self._styles(ent.error(rig, q), self.methods, self.colors, est_widths)
            for s in ent.STATS:
                self._styles(ent.metric(rig, s, q), self.methods, self.colors, est_widths)

    def _raise_interval(self) -> None:
        wanted = max(self.log_interval, min(MAX_LOG_INTERVAL, len(self._rigs) / FLUSH_BUDGET))
        if wanted > self.effective_interval:
            self.effective_interval = wanted
            if wanted >= 1.25 * self._said_interval or wanted == MAX_LOG_INTERVAL:
                self._said_interval = wanted
                self.say(
                    f"Rerun log interval raised to {wanted:.2f} s of sample time for "
                    f"{len(self._rigs)} rigs (at most {FLUSH_BUDGET:g} rig flushes per "
                    f"second, at most {MAX_LOG_INTERVAL:g} s: a rig buffers no more)"
                )

    def _maybe_send_blueprint(self, force: bool = False) -> None:
        if not self._blueprint_dirty or self.on_new_rig is None:
            return
        now = time.monotonic()
        if force or now - self._blueprint_sent >= BLUEPRINT_DEBOUNCE:
            self._blueprint_sent = now
            self._blueprint_dirty = False
            self.on_new_rig(list(self._rigs))

    @property
    def rigs(self) -> list[str]:
        return list(self._rigs)

    def stats(self) -> RecordingStats:
        return RecordingStats(rigs=len(self._rigs))

    # -- data ---------------------------------------------------------------
    def add(self, res: BatchResult) -> None:
        """Keep a segment's measurements, references, estimates and errors for the next
        flush."""
        self.add_segment(pack(res, self.methods))

    def add_segment(self, seg: Segment) -> None:
        """:meth:`add` of a segment already packed (by this process or another)."""
        rig = seg.rig
        self.add_rig(rig)
        buf = self._bufs[rig]
        t = seg.columns["t"]
        if not buf.announced:  # on the sample timeline, so the log view shows it
            buf.announced = True
            self.rec.set_time(ent.TIMELINE, duration=float(t[0]))
            text = f"rig {rig}: first sample seq {seg.seq}, h = {seg.h:g} s"
            self.rec.log(ent.log(rig), rr.TextLog(text, level=LogLevel.INFO))
        if buf.n and round(t[0] / seg.h) <= buf.seq[buf.n - 1]:
            self._flush_rig(rig, buf, final=True)  # a new run: its rows after the old ones
        keep = recorded_rows(t, seg.h, self.record_rate)
        rows = buf.n + (len(t) if isinstance(keep, slice) else len(keep))
        every = decimation(seg.h, self.record_rate)
        per_interval = self.effective_interval / (seg.h * every)  # rows recorded
        if buf.n and rows > buf.capacity and rows > per_interval:
            self._flush_rig(rig, buf)  # past one log interval's rows: send early rather
            buf.last_flush = float(t[0])  # than grow (memory per rig stays bounded);
        buf.append(seg, keep, self.methods)  # the next flush one interval after this one
        self.maybe_flush(rig, float(t[-1]))

    def add_metrics(
        self,
        rig: str,
        t: float,
        table: np.ndarray,
        primary: str | None,
        methods: list[str] | None = None,
    ) -> None:
        """One point of rolling MSE and STD per method (``table[method, quantity, stat]``
        against ``primary``; its rows are ``methods``, by default the recording's); a row
        of the table and the bar charts every :data:`NOW_INTERVAL`. Held for the flush
        that sends the figures."""
        if primary is None:
            return
        if methods is not None and list(methods) != self.methods:
            full = np.full((len(self.methods), *table.shape[1:]), np.nan)
            full[[self.methods.index(m) for m in methods]] = table
            table = full
        self.add_rig(rig)
        buf = self._bufs[rig]
        buf.metrics.append((t, table))
        buf.latest = (t, table, primary)
        if t - buf.last_now >= NOW_INTERVAL:
            self._now(buf)

    def _now(self, buf: RigBuffer) -> None:
        """A row of the table of the current figures and of the bar charts of the rolling
        MSE, at the sample time of the rig's latest figures."""
        t, table, primary = buf.latest
        buf.last_now = t
        md = summary_markdown(self.methods, table, primary, t)
        buf.now.append((t, md, np.nan_to_num(table[:, :, 0], nan=0.0)))

    def _send_figures(self, rig: str, buf: RigBuffer) -> None:
        """The figures held for ``rig``: its rolling MSE and STD series, the table and
        the bar charts (a bar per method, its own entity, so its name is in the legend,
        its colour and place in method order logged once as static), the loop's table;
        each entity's rows in one ``send_columns``."""
        newest = _newest(buf)
        if newest is None:
            return
        buf.last_figures = newest
        points, buf.metrics = buf.metrics, []
        if points:
            t = np.array([p[0] for p in points])
            tables = np.stack([p[1] for p in points])  # (n, method, quantity, stat)
            for qi, q in enumerate(ent.QUANTITIES):
                for si, s in enumerate(ent.STATS):
                    self._send(ent.metric(rig, s, q), t, tables[:, :, qi, si])
        rows, buf.now = buf.now, []
        if rows:
            t = np.array([r[0] for r in rows])
            self._send_text(ent.summary(rig), t, [r[1] for r in rows])
            mse = np.stack([r[2] for r in rows])  # (n, method, quantity)
            for qi, q in enumerate(ent.QUANTITIES):
                for i, m in enumerate(self.methods[: mse.shape[1]]):
                    path = ent.bars(rig, q, m)
                    if path not in buf.bars_styled:
                        buf.bars_styled.add(path)
                        self.rec.log(path, _bar_style(i, self._color_of[m]), static=True)
                    self.rec.send_columns(
                        path, indexes=[_time_column(t)], columns=_bar_values(mse[:, i, qi])
                    )
        loop_rows, buf.loop_now = buf.loop_now, []
        if loop_rows:
            t = np.array([r[0] for r in loop_rows])
            self._send_text(ent.loop(rig, "summary"), t, [r[1] for r in loop_rows])

    def _figures_due(self, buf: RigBuffer) -> bool:
        """Whether the rig's held figures reach ``figures_interval`` s past the last sent."""
        newest = _newest(buf)
        return newest is not None and newest - buf.last_figures >= self.figures_interval

    def warn(
        self, rig: str | None, t: float | None, text: str, level: LogLevel = LogLevel.WARN
    ) -> None:
        """A line in the rig's (or the service's) text log (a warning unless ``level``)."""
        if t is not None and np.isfinite(t):
            self.rec.set_time(ent.TIMELINE, duration=t)
        else:
            self.rec.reset_time()
        self.rec.log(ent.log(rig), rr.TextLog(text, level=level))

    def maybe_flush(self, rig: str, t: float) -> bool:
        """Send the rig's buffers if the log interval of sample time has passed."""
        buf = self._bufs.get(rig)
        if buf is None or t - buf.last_flush < self.effective_interval:
            return False
        buf.last_flush = t
        self._flush_rig(rig, buf)
        self._maybe_send_blueprint()
        return True

    def _send(self, path: str, t: np.ndarray, values: np.ndarray) -> None:
        self.rec.send_columns(
            path, indexes=[_time_column(t)], columns=rr.Scalars.columns(scalars=values)
        )

    def _send_text(self, path: str, t: np.ndarray, texts: list[str]) -> None:
        """Markdown documents at sample times ``t`` (s), one row each."""
        columns = rr.TextDocument.columns(text=texts, media_type=[MEDIA_TYPE] * len(texts))
        self.rec.send_columns(path, indexes=[_time_column(t)], columns=columns)

    def _flush_rig(self, rig: str, buf: RigBuffer, final: bool = False) -> None:
        n = buf.ready(final)  # (rows a delayed method has still to fill wait)
        if n:
            t = buf.t[:n]
            self._send(ent.position(rig), t, buf.pos[:n])
            for qi, q in enumerate(ent.QUANTITIES):
                self._send(ent.derivative(rig, q), t, buf.der[qi][:n])
                self._send(ent.error(rig, q), t, buf.err[qi][:n])
            if buf.has_loop:
                self._send_loop(rig, buf, t, n)
        buf.sent(n)  # the arrays were converted by send_columns: reused from here on
        if final or self._figures_due(buf):
            self._send_figures(rig, buf)

    def _send_loop(self, rig: str, buf: RigBuffer, t: np.ndarray, n: int) -> None:
        """The loop's signals, a view each (their units differ); its tab the first time."""
        if not buf.loop_styled:
            buf.loop_styled = True
            for name, (what, unit) in ent.LOOP_SIGNALS.items():
                self._styles(ent.loop(rig, name), [f"{what} ({unit})"], [style.MEASURED], [1.0])
            if self.on_new_loop is not None:
                self.on_new_loop(rig)
        for j, name in enumerate(ent.LOOP_SIGNALS):
            self._send(ent.loop(rig, name), t, np.ascontiguousarray(buf.loop[:n, j : j + 1]))

    def add_loop_figures(self, rig: str, t: float, loop: dict) -> None:
        """The loop's current figures (``LoopMetrics.figures`` and what it runs on), as
        a small table every :data:`NOW_INTERVAL` of sample time (held with the figures)."""
        buf = self._bufs.get(rig)
        if buf is None or t - buf.last_loop_now < NOW_INTERVAL:
            return
        buf.last_loop_now = t
        buf.loop_now.append((t, loop_markdown(loop, t)))

    def flush(self) -> None:
        """Send every buffered column (rows held for a delayed method too), and the current
        figures where newer ones came since they were last shown."""
        for rig, buf in self._bufs.items():
            if buf.latest is not None and buf.latest[0] > buf.last_now:
                self._now(buf)
            self._flush_rig(rig, buf, final=True)

    def close(self) -> None:
        """Send what is left, flush the sinks and end the stream (the .rrd gets its footer)."""
        self.flush()
        self._maybe_send_blueprint(force=True)
        self.rec.flush(timeout_sec=10.0)
        self.rec.disconnect()


def _newest(buf: RigBuffer) -> float | None:
    """The sample time (s) of the newest figure ``buf`` holds (None: it holds none)."""
    return max((float(x[-1][0]) for x in (buf.metrics, buf.now, buf.loop_now) if x), default=None)


def _time_column(t: np.ndarray) -> rr.TimeColumn:
    """Sample times ``t`` (s) on the recording's timeline."""
    return rr.TimeColumn(ent.TIMELINE, duration=t)


def _bar_values(values: np.ndarray) -> list[rr.ComponentColumn]:
    """A one-bar chart per value (a row each) as ``send_columns`` takes them (the SDK
    builds one tensor at a time: the rows are joined as Arrow arrays)."""
    rows = [rr.components.TensorDataBatch(np.array([v])).as_arrow_array() for v in values]
    batch = rr.components.TensorDataBatch(pa.concat_arrays(rows))
    return [rr.ComponentColumn(rr.BarChart.descriptor_values(), batch)]


def _bar_style(index: int, color) -> list:
    """A method's bar: its place (``index``, in method order) and colour."""
    return [
        rr.components.ColorBatch([color]).described(rr.BarChart.descriptor_color()),
        rr.components.TensorDataBatch(np.array([float(index)])).described(
            rr.BarChart.descriptor_abscissa()
        ),
    ]
