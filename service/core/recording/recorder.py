"""Rerun recording of what the service computes, off the hot path.

:class:`Recorder` writes each rig's segments into growing arrays and sends them with one 2-D
``send_columns`` per dashboard view (entity layout in :mod:`viewer.entities`): about
nine calls per rig per flush, every ``log_interval`` s of sample time (raised with
the number of rigs so flushes stay within :data:`FLUSH_BUDGET`). ``record_rate``
decimates what is recorded (the full-rate estimates stay on Zenoh).
:class:`BackgroundRecorder` runs a Recorder on its own thread behind a bounded inbox,
so a flush never delays publication.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rerun as rr

from estimators import Estimate
from plant.wire import LoopSignals, PositionBatch, Signals
from viewer import entities as ent
from viewer import style

from ..segment import BatchResult
from .interface import RecordingContext, RecordingStats

APP_ID = "derivscope"
FLUSH_BUDGET = 20.0  # rig flushes per second of sample time, all rigs together
MAX_LOG_INTERVAL = 2.0  # s of sample time: the most a rig's buffers hold (bounded memory)
NOW_INTERVAL = 2.0  # s of sample time between updates of the table and the bar charts
BLUEPRINT_DEBOUNCE = 2.0  # wall s: new rigs arriving together get one blueprint
POLL = 0.05  # wall s between the recording thread's turns
MAX_IN_FLIGHT = 64 << 20  # bytes handed to the recording process and not yet recorded
SYNC_INTERVAL = 0.5  # s between waits for Rerun's writer to catch up (recording process)
SYNC_TIMEOUT = 10.0  # s, the longest such wait
NICE = 10  # the recording process's niceness: --recording-cpu fair, or no SCHED_IDLE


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


def summary_markdown(methods: list[str], table: np.ndarray, primary: str, t: float) -> str:
    """Markdown table of rolling MSE/STD per method (``table[method, quantity, stat]``);
    the best of each column in bold."""
    cols = [(qi, si) for qi in range(len(ent.QUANTITIES)) for si in range(len(ent.STATS))]
    head = " | ".join(f"{ent.QUANTITIES[qi][:3]}. {ent.STATS[si].upper()}" for qi, si in cols)
    lines = [
        f"**Rolling error vs {primary}** at t = {t:.1f} s (velocity m/s, acceleration m/s²)",
        "",
        f"| method | {head} |",
        "|---" * (len(cols) + 1) + "|",
    ]
    best = {}
    for c in cols:
        column = table[:, c[0], c[1]]
        best[c] = float(np.min(column[np.isfinite(column)])) if np.isfinite(column).any() else None
    for i, m in enumerate(methods):
        cells = []
        for c in cols:
            v = table[i, c[0], c[1]]
            txt = f"{v:.3e}" if np.isfinite(v) else "-"
            cells.append(f"**{txt}**" if best[c] is not None and v == best[c] else txt)
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def loop_markdown(loop: dict, t: float) -> str:
    """The loop's figures as a markdown table (mm, mm, V/s)."""

    def cell(v, scale):
        return "-" if v is None else f"{v * scale:.3g}"

    rows = [
        ("RMS tracking error (mm)", "rms_tracking", 1e3),
        ("RMS chattering (mm)", "rms_chattering", 1e3),
        ("valve activity (V/s)", "valve_tv", 1.0),
    ]
    state = loop.get("unstable") or "holds"
    lines = [
        f"**Loop on {loop.get('feedback')}** at t = {t:.1f} s: {state}",
        "",
        "| figure | rolling | steady |",
        "|---|---|---|",
    ]
    for label, key, scale in rows:
        fig = loop.get(key) or {}
        lines.append(
            f"| {label} | {cell(fig.get('rolling'), scale)} | {cell(fig.get('steady'), scale)} |"
        )
    return "\n".join(lines)


class _RigBuffer:
    """What one rig has to send, written row by row into arrays that grow as needed and
    are reused after every flush (so a flush is a few ``send_columns`` of ready columns,
    whatever the number of segments)."""

    def __init__(self, methods: int, capacity: int = 1024) -> None:
        self.m = methods
        self.n = 0
        self.t = None
        self.hold = 0  # samples: the latest segment's delayed methods fill rows this late
        self._alloc(capacity)
        self.metrics: list[tuple[float, np.ndarray]] = []
        self.last_flush = -np.inf
        self.last_now = -np.inf
        self.last_loop_now = -np.inf
        self.announced = False
        self.has_loop = False  # the rig publishes its position loop
        self.loop_styled = False

    def _alloc(self, capacity: int) -> None:
        t = np.empty(capacity)
        seq = np.zeros(capacity, dtype=np.int64)
        pos = np.full((capacity, 3), np.nan)
        der = [np.full((capacity, 2 + self.m), np.nan) for _ in ent.QUANTITIES]
        err = [np.full((capacity, self.m), np.nan) for _ in ent.QUANTITIES]
        loop = np.full((capacity, len(ent.LOOP_SIGNALS)), np.nan)
        if self.t is not None:
            n = self.n
            t[:n], seq[:n] = self.t[:n], self.seq[:n]
            pos[:n], loop[:n] = self.pos[:n], self.loop[:n]
            for q in range(len(ent.QUANTITIES)):  # (a widened buffer: the old columns)
                der[q][:n, : self.der[q].shape[1]] = self.der[q][:n]
                err[q][:n, : self.err[q].shape[1]] = self.err[q][:n]
        self.t, self.seq, self.pos, self.der, self.err, self.loop = t, seq, pos, der, err, loop

    def ready(self, final: bool = False) -> int:
        """How many of the first rows are complete (a delayed method's rows wait for it)."""
        if final or not self.hold or not self.n:
            return self.n
        return int(np.searchsorted(self.seq[: self.n], self.seq[self.n - 1] + 1 - self.hold))

    def sent(self, k: int) -> None:
        """The first ``k`` rows went out: the rest move to the front."""
        rest = self.n - k
        if rest and k:
            for a in (self.t, self.seq, self.pos, self.loop, *self.der, *self.err):
                a[:rest] = a[k : self.n]
        self.n = rest

    @property
    def capacity(self) -> int:
        return len(self.t)

    def widen(self, methods: int) -> None:
        """``methods`` method columns from now on; the rows held keep theirs (the new
        methods' columns NaN in them)."""
        self.m = methods
        self._alloc(self.capacity)

    def append(self, res: BatchResult, keep: slice | np.ndarray, methods: list[str]) -> None:
        b = res.batch
        self.hold = max(res.delays, default=0)  # (0 again once the last one is removed)
        t = b.t[keep]
        k = len(t)
        if self.n + k > len(self.t):
            self._alloc(max(2 * len(self.t), self.n + k))
        rows = slice(self.n, self.n + k)
        self.t[rows] = t
        self.seq[rows] = np.rint(t / b.h)  # (t = seq h: exact; a merged run may have gaps)
        self.pos[rows, 0] = b.y[keep]
        sigs = (b.analytic, b.truth)
        for r, sig in enumerate(sigs):
            self.pos[rows, 1 + r] = np.nan if sig is None else sig.y[keep]
        for qi, q in enumerate(ent.QUANTITIES):
            der = self.der[qi]
            for r, sig in enumerate(sigs):
                der[rows, r] = np.nan if sig is None else (sig.v if qi == 0 else sig.a)[keep]
            for i, name in enumerate(methods):
                est = res.estimates.get(name)
                der[rows, 2 + i] = np.nan if est is None else getattr(est, q)[keep]
            self.err[qi][rows] = np.nan
            if res.errors is not None:  # by name: a recording's methods only ever grow
                self.err[qi][rows, _columns(res, methods)] = res.errors[keep, :, qi]
        lp = b.loop
        if lp is None:
            self.loop[rows] = np.nan
        else:
            self.has_loop = True
            for j, col in enumerate((lp.u, lp.sigma, lp.e)):
                self.loop[rows, j] = col[keep]
        self.n += k
        if res.delays:
            self._place_late(res, methods)

    def _place_late(self, res: BatchResult, methods: list[str]) -> None:
        """A delayed method's estimates (and errors) in the rows of the samples they are
        of: the value a method ``D`` late gave with sample ``s`` belongs to sample
        ``s - D``, whose row may have been buffered before (held back for it)."""
        b = res.batch
        arrived = np.rint(b.t / b.h).astype(np.int64)  # the segment's sample numbers
        seqs = self.seq[: self.n]
        new = int(np.searchsorted(seqs, arrived[0]))  # this segment's own rows start here
        for j, (name, d) in enumerate(zip(res.methods, res.delays, strict=True)):
            if not d or name not in methods:
                continue
            i = methods.index(name)
            lo = int(np.searchsorted(seqs, arrived[0] - d))
            at = np.minimum(np.searchsorted(arrived, seqs[lo:] + d), len(arrived) - 1)
            hit = arrived[at] == seqs[lo:] + d  # rows whose value came with this segment
            rows, at = np.arange(lo, self.n)[hit], at[hit]
            est = res.estimates.get(name)
            for qi, q in enumerate(ent.QUANTITIES):
                self.der[qi][new : self.n, 2 + i] = np.nan  # (filled as their values come)
                self.err[qi][new : self.n, i] = np.nan
                if est is not None:
                    self.der[qi][rows, 2 + i] = getattr(est, q)[at]
                if res.errors is not None:
                    self.err[qi][rows, i] = res.errors[at, j, qi]


class Recorder(RecordingContext):
    """Buffers rigs' results and sends them as a few 2-D ``send_columns`` per rig."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        method_names: list[str],
        log_interval: float = 0.1,
        record_rate: float | None = None,
        say: Callable[[str], None] = lambda m: None,
    ) -> None:
        self.rec = rec
        self.methods = list(method_names)
        self._color_of = {m: style.method_color(i) for i, m in enumerate(self.methods)}
        self.colors = [self._color_of[m] for m in self.methods]
        self.log_interval = log_interval
        self.record_rate = record_rate
        self.say = say
        self.effective_interval = log_interval
        self._said_interval = log_interval
        self._bufs: dict[str, _RigBuffer] = {}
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
        self._bufs[rig] = _RigBuffer(len(self.methods))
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

    # -- data ---------------------------------------------------------------
    def _every(self, h: float) -> int:
        """``k``: one sample in ``k`` is recorded (``k = 1 / (h record_rate)``, or 1)."""
        return max(1, round(1.0 / (h * self.record_rate))) if self.record_rate else 1

    def _keep(self, t: np.ndarray, h: float) -> slice | np.ndarray:
        """The samples to record: all of them, or those whose sample number ``t / h`` is
        a multiple of :meth:`_every`."""
        k = self._every(h)
        if k == 1:
            return slice(None)
        return np.flatnonzero(np.rint(t / h).astype(np.int64) % k == 0)

    def add(self, res: BatchResult) -> None:
        """Keep a segment's measurements, references, estimates and errors for the next
        flush (by reference: the columns are built when it is sent)."""
        b = res.batch
        rig = b.rig
        self.add_rig(rig)
        buf = self._bufs[rig]
        if not buf.announced:  # on the sample timeline, so the log view shows it
            buf.announced = True
            self.rec.set_time(ent.TIMELINE, duration=float(b.t[0]))
            text = f"rig {rig}: first sample seq {b.seq}, h = {b.h:g} s"
            self.rec.log(ent.log(rig), rr.TextLog(text, level="INFO"))
        if buf.n and round(b.t[0] / b.h) <= buf.seq[buf.n - 1]:
            self._flush_rig(rig, buf, final=True)  # a new run: its rows after the old ones
        keep = self._keep(b.t, b.h)
        rows = buf.n + (len(b.t) if isinstance(keep, slice) else len(keep))
        per_interval = self.effective_interval / (b.h * self._every(b.h))  # rows recorded
        if buf.n and rows > buf.capacity and rows > per_interval:
            self._flush_rig(rig, buf)  # past one log interval's rows: send early rather
            buf.last_flush = float(b.t[0])  # than grow (memory per rig stays bounded);
        buf.append(res, keep, self.methods)  # the next flush one interval after this one
        self.maybe_flush(rig, float(b.t[-1]))

    def add_packed(self, rig: str, seq: int, h: float, how, arr: np.ndarray) -> None:
        """:meth:`add` of a segment :func:`pack` packed (from another process); ``how`` is
        ``(primary, methods, delays)``."""
        self.add(unpack(rig, seq, h, how, arr, self.methods))

    def add_metrics(
        self,
        rig: str,
        t: float,
        table: np.ndarray,
        primary: str | None,
        methods: list[str] | None = None,
    ) -> None:
        """One point of rolling MSE and STD per method (``table[method, quantity, stat]``
        against ``primary``; its rows are ``methods``, by default the recording's); the
        table and the bar charts every :data:`NOW_INTERVAL`."""
        if primary is None:
            return
        if methods is not None and list(methods) != self.methods:
            full = np.full((len(self.methods), *table.shape[1:]), np.nan)
            full[[self.methods.index(m) for m in methods]] = table
            table = full
        self.add_rig(rig)
        buf = self._bufs[rig]
        buf.metrics.append((t, table))
        if t - buf.last_now < NOW_INTERVAL:
            return
        buf.last_now = t
        self.rec.set_time(ent.TIMELINE, duration=t)
        md = summary_markdown(self.methods, table, primary, t)
        self.rec.log(ent.summary(rig), rr.TextDocument(md, media_type="text/markdown"))
        for qi, q in enumerate(ent.QUANTITIES):  # a bar per method, in method order
            mse = np.nan_to_num(table[:, qi, 0], nan=0.0)
            self.rec.log(ent.bars(rig, q), rr.BarChart(mse, color=style.BARS))

    def warn(self, rig: str | None, t: float | None, text: str, level: str = "WARN") -> None:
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
            path,
            indexes=[rr.TimeColumn(ent.TIMELINE, duration=t)],
            columns=rr.Scalars.columns(scalars=values),
        )

    def _flush_rig(self, rig: str, buf: _RigBuffer, final: bool = False) -> None:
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
        points, buf.metrics = buf.metrics, []
        if points:
            t = np.array([p[0] for p in points])
            tables = np.stack([p[1] for p in points])  # (n, method, quantity, stat)
            for qi, q in enumerate(ent.QUANTITIES):
                for si, s in enumerate(ent.STATS):
                    self._send(ent.metric(rig, s, q), t, tables[:, :, qi, si])

    def _send_loop(self, rig: str, buf: _RigBuffer, t: np.ndarray, n: int) -> None:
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
        a small table every :data:`NOW_INTERVAL` of sample time."""
        buf = self._bufs.get(rig)
        if buf is None or t - buf.last_loop_now < NOW_INTERVAL:
            return
        buf.last_loop_now = t
        self.rec.set_time(ent.TIMELINE, duration=t)
        md = loop_markdown(loop, t)
        self.rec.log(ent.loop(rig, "summary"), rr.TextDocument(md, media_type="text/markdown"))

    def flush(self) -> None:
        """Send every buffered column (rows held for a delayed method too)."""
        for rig, buf in self._bufs.items():
            self._flush_rig(rig, buf, final=True)

    def close(self) -> None:
        """Send what is left, flush the sinks and end the stream (the .rrd gets its footer)."""
        self.flush()
        self._maybe_send_blueprint(force=True)
        self.rec.flush(timeout_sec=10.0)
        self.rec.disconnect()


class BackgroundRecorder(RecordingContext):
    """A :class:`Recorder` on its own thread behind a bounded inbox.

    The service calls ``add``/``add_metrics``/``warn`` (each only appends to the inbox);
    the thread does the buffering and the Rerun calls. When the inbox is full, the item
    is dropped and counted in ``dropped`` (the recording loses it; Zenoh does not).
    """

    def __init__(self, recorder: Recorder, max_items: int = 20_000) -> None:
        self.recorder = recorder
        self.max_items = max_items
        self.dropped = 0
        self.errors = 0
        self._inbox: deque = deque()
        self._wake = threading.Condition()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="derivscope-recorder", daemon=True)
        self._thread.start()

    @property
    def rigs(self) -> list[str]:
        return self.recorder.rigs

    @property
    def rigs_recorded(self) -> int:
        return len(self.recorder.rigs)

    def stats(self) -> RecordingStats:
        return RecordingStats(self.dropped, self.rigs_recorded)

    def _put(self, item: tuple) -> None:
        with self._wake:
            if len(self._inbox) >= self.max_items:
                self.dropped += 1
                return
            self._inbox.append(item)
            if len(self._inbox) == self.max_items // 2:  # else it wakes on its own timer
                self._wake.notify()

    def add(self, res: BatchResult) -> None:
        self._put((Recorder.add, res))

    def add_metrics(
        self, rig: str, t: float, table: np.ndarray, primary: str | None, methods=None
    ) -> None:
        self._put((Recorder.add_metrics, rig, t, table, primary, methods))

    def add_loop_figures(self, rig: str, t: float, loop: dict) -> None:
        self._put((Recorder.add_loop_figures, rig, t, loop))

    def set_methods(self, names: list[str]) -> None:
        self._put((Recorder.set_methods, list(names)))

    def warn(self, rig: str | None, t: float | None, text: str, level: str = "WARN") -> None:
        self._put((Recorder.warn, rig, t, text, level))

    def _run(self) -> None:
        while True:
            with self._wake:
                if not self._closing:  # wake every POLL s, not per item: the service's
                    self._wake.wait(POLL)  # worker is never made to hand over the GIL
                items = list(self._inbox)
                self._inbox.clear()
                closing = self._closing
            for fn, *args in items:
                try:
                    fn(self.recorder, *args)
                except Exception as exc:  # noqa: BLE001 - the recorder must keep going
                    self.errors += 1
                    if self.errors <= 5:
                        print(f"derivscope: recording error: {exc!r}", file=sys.stderr)
            if closing and not self._inbox:
                return

    def close(self, timeout: float = 20.0) -> None:
        """Record what is queued, then close the recording (the .rrd gets its footer)."""
        with self._wake:
            self._closing = True
            self._wake.notify()
        self._thread.join(timeout)
        self.recorder.close()


def _columns(res: BatchResult, methods: list[str]) -> np.ndarray:
    """Where each of ``res.errors``' methods is among the recording's ``methods``."""
    names = res.methods or tuple(methods[: res.errors.shape[1]])
    return np.array([methods.index(n) for n in names], dtype=int)


def pack(res: BatchResult, methods: list[str]) -> tuple:
    """What the recorder needs of a segment as ``(rig, seq, h, primary, array)``: one
    float64 array ``(n, 8 + 4 methods)`` (t, y, analytic y v a, truth y v a, then each
    method's velocity, acceleration, and errors), NaN where absent: one array pickles
    ~20x faster than the segment's objects. Then the loop's u, sigma, e (NaN: none)."""
    b = res.batch
    n, m = len(b), len(methods)
    out = np.full((n, 8 + 4 * m + 3), np.nan)
    out[:, 0], out[:, 1] = b.t, b.y
    for j, sig in ((2, b.analytic), (5, b.truth)):
        if sig is not None:
            out[:, j], out[:, j + 1], out[:, j + 2] = sig.y, sig.v, sig.a
    for i, name in enumerate(methods):
        est = res.estimates.get(name)
        if est is not None:
            out[:, 8 + i], out[:, 8 + m + i] = est.velocity, est.acceleration
    if res.errors is not None:
        cols = _columns(res, methods)
        for qi in range(2):
            out[:, 8 + 2 * m + qi * m + cols] = res.errors[:, :, qi]
    if b.loop is not None:
        out[:, -3], out[:, -2], out[:, -1] = b.loop.u, b.loop.sigma, b.loop.e
    return b.rig, b.seq, b.h, (res.primary, res.methods, res.delays), out


def _merge_segments(items: list[tuple]) -> list[tuple]:
    """One packed array per run of a rig's segments (same h and primary): fewer objects
    to pickle. Metrics and warnings keep their place after the segments before them."""
    out: list[tuple] = []
    run: dict[tuple, list[tuple]] = {}
    for item in items:
        if item[0] != "add_packed":
            out.append(item)
            continue
        _, rig, seq, h, primary, arr = item
        key = (rig, h, primary)
        if key in run:
            run[key].append(arr)
        else:
            run[key] = [arr]
            out.append(("merge", key, seq))
    merged = []
    for item in out:
        if item[0] == "merge":
            (rig, h, primary), seq = item[1], item[2]
            arrs = run[(rig, h, primary)]
            arr = arrs[0] if len(arrs) == 1 else np.concatenate(arrs)
            merged.append(("add_packed", rig, seq, h, primary, arr))
        else:
            merged.append(item)
    return merged


def unpack(rig: str, seq: int, h: float, how: tuple, arr: np.ndarray, methods) -> BatchResult:
    """The :class:`BatchResult` :func:`pack` packed (estimates without their position);
    ``how`` is ``(primary, the segment's methods, their delays)``."""
    primary, seg_methods, delays = how
    m = len(methods)

    def signals(j: int) -> Signals | None:
        col = arr[:, j]
        return None if np.isnan(col).all() else Signals(col, arr[:, j + 1], arr[:, j + 2])

    loop = None
    if not np.isnan(arr[:, -3]).all():  # (what it ran on stays with the service)
        loop = LoopSignals(arr[:, -3], arr[:, -2], arr[:, -1], "")
    b = PositionBatch(rig, seq, h, arr[:, 0], arr[:, 1], signals(2), signals(5), loop)
    estimates = {}
    for i, name in enumerate(methods):
        v = arr[:, 8 + i]
        if not np.isnan(v).all() or not np.isnan(arr[:, 8 + m + i]).all():
            estimates[name] = Estimate(b.y, v, arr[:, 8 + m + i])
    errors = None
    if primary is not None:
        errors = np.stack((arr[:, 8 + 2 * m : 8 + 3 * m], arr[:, 8 + 3 * m : 8 + 4 * m]), axis=2)
    if delays:  # the recording's columns, each with its method's delay
        late = dict(zip(seg_methods, delays, strict=True))
        delays = tuple(late.get(name, 0) for name in methods)
    return BatchResult(b, estimates, errors, primary, methods=tuple(methods), delays=delays)


class RecorderProcess(RecordingContext):
    """A :class:`Recorder` in a child process, so Rerun's work never holds the service's
    GIL. The service's calls only collect items; ``commit()`` (once per worker cycle)
    hands them over as one pickled message through a bounded queue. A full queue drops
    the cycle's items and counts them in ``dropped`` (the recording loses them; Zenoh
    does not). The child ignores SIGINT/SIGTERM (the service closes it), and if the
    service dies it notices, flushes and closes the recording (footer included).
    """

    def __init__(
        self,
        sinks: dict,
        method_names: list[str],
        log_interval: float,
        record_rate: float | None = None,
        live_window: float | None = None,
        max_cycles: int = 4096,
        cpu: str = "idle",
    ) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._queue = ctx.Queue(maxsize=max_cycles)
        # bytes handed over and bytes the child has recorded: what is in flight (pickled
        # in the queue, its pipe and its feeder thread) stays under MAX_IN_FLIGHT
        self._consumed = ctx.Value("q", 0, lock=False)
        self._rigs_recorded = ctx.Value("i", 0, lock=False)  # rigs the recording has started
        self._cpu = ctx.Array("c", 32, lock=False)  # what the child got of the CPU
        self._sent = 0
        self._pending: list[tuple] = []
        self._methods = list(method_names)
        self._last_commit = -np.inf
        self.dropped = 0
        args = (
            self._queue,
            self._consumed,
            self._rigs_recorded,
            sinks,
            list(method_names),
            log_interval,
            record_rate,
            live_window,
            cpu,
            self._cpu,
        )
        self._proc = ctx.Process(target=_recorder_main, args=args, name="derivscope-recorder")
        self._proc.start()

    @property
    def pid(self) -> int | None:
        """The recording process's pid."""
        return self._proc.pid

    @property
    def cpu(self) -> str | None:
        """The recording process's CPU share as it got it (``SCHED_IDLE``, ``nice 10``;
        None until it has started)."""
        return self._cpu.value.decode() or None

    @property
    def rigs_recorded(self) -> int:
        """How many rigs the recording process has started so far."""
        return self._rigs_recorded.value

    def stats(self) -> RecordingStats:
        return RecordingStats(self.dropped, self.rigs_recorded, self.cpu)

    def add(self, res: BatchResult) -> None:
        self._pending.append(("add_packed", *pack(res, self._methods)))

    def add_metrics(
        self, rig: str, t: float, table: np.ndarray, primary: str | None, methods=None
    ) -> None:
        self._pending.append(("add_metrics", rig, t, table, primary, methods))

    def add_loop_figures(self, rig: str, t: float, loop: dict) -> None:
        self._pending.append(("add_loop_figures", rig, t, loop))

    def set_methods(self, names: list[str]) -> None:
        """The methods from now on: what was packed before leaves first (never merged
        with what comes after, whose layout differs)."""
        new = [n for n in names if n not in self._methods]
        if not new:
            return
        self.commit(force=True)
        self._methods = self._methods + new
        self._pending.append(("set_methods", list(names)))

    def warn(self, rig: str | None, t: float | None, text: str, level: str = "WARN") -> None:
        self._pending.append(("warn", rig, t, text, level))

    def commit(self, force: bool = False) -> None:
        """Hand the items collected so far to the recording process, at most every
        :data:`POLL` s (each hand-over wakes the queue's feeder thread: doing it per
        message would make the worker share the GIL a thousand times a second). Never
        blocks."""
        if not self._pending:
            return
        now = time.monotonic()
        if not force and now - self._last_commit < POLL and len(self._pending) < 1024:
            return
        self._last_commit = now
        items, self._pending = _merge_segments(self._pending), []
        size = _nbytes(items)
        if self._sent - self._consumed.value + size > MAX_IN_FLIGHT:
            self.dropped += len(items)  # the recording is behind: its memory stays bounded
            return
        try:
            self._queue.put_nowait((size, items))
            self._sent += size
        except queue.Full:
            self.dropped += len(items)

    def close(self, timeout: float = 30.0) -> None:
        """Send what is left, then let the child close the recording (and wait for it)."""
        self.commit(force=True)
        self._queue.put((0, None))
        self._proc.join(timeout)
        if self._proc.is_alive():  # pragma: no cover - a wedged recorder
            self._proc.terminate()
            self._proc.join(5)
        self._queue.close()


def _nbytes(items: list[tuple]) -> int:
    """The payload of a hand-over: its arrays' bytes (plus a little per item)."""
    return sum(64 + sum(a.nbytes for a in it if isinstance(a, np.ndarray)) for it in items)


def _yield_cpu(share: str = "idle") -> str:
    """Put this process below the live path on the CPU; returns what it got.

    Each of its threads is set, those the imports started too (Rerun's runtime; threads
    started later inherit it): ``idle``, ``SCHED_IDLE`` where the OS has it, else nice
    :data:`NICE`; ``fair``, nice :data:`NICE`.

    Nice alone is not enough on Linux's EEVDF scheduler (6.6 and later): a running
    nice-10 task keeps its core for up to its time slice (1.4 ms on 2 cores) before a
    woken live-path thread gets it, and every hand-over starts such a burst of Rerun
    work; an idle-policy task is preempted at once. The cost: with no CPU to spare the
    recording gets almost none, falls behind and the hand-overs past
    :data:`MAX_IN_FLIGHT` are dropped and counted (``recording.dropped``)."""
    try:
        threads = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # not Linux: the process as a whole
        threads = []
    if share == "idle" and threads and hasattr(os, "SCHED_IDLE"):
        try:
            for tid in threads:
                with contextlib.suppress(ProcessLookupError):  # (a thread that just ended)
                    os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
            return "SCHED_IDLE"
        except OSError:  # not allowed: nice, below
            pass
    for tid in threads:  # (Linux: nice is per thread)
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, tid, NICE)
    if not threads:
        with contextlib.suppress(OSError):
            os.nice(NICE)
    return f"nice {NICE}"


def _recorder_main(
    inbox,
    consumed,
    rigs_recorded,
    sinks: dict,
    methods: list[str],
    log_interval: float,
    record_rate: float | None,
    live_window: float | None,
    cpu: str = "idle",
    got_cpu=None,
) -> None:  # pragma: no cover - runs in the child process (tested end to end)
    import signal

    from viewer.blueprint import attach_blueprint

    from ..line_log import LineLog

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the service decides when we stop
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    share = _yield_cpu(cpu)  # the recording waits; the live path (worker, Zenoh, rigs) not
    if got_cpu is not None:
        got_cpu.value = share.encode()
    parent = os.getppid()
    log = LineLog()  # a pipe nobody reads must not stop the recording
    say = lambda m: log(f"derivscope serve: {m}")  # noqa: E731
    rec, _ = open_recording(**sinks, say=say)
    recorder = Recorder(rec, methods, log_interval, record_rate, say)
    attach_blueprint(recorder, live_window=live_window)
    errors = 0
    next_sync = time.monotonic() + SYNC_INTERVAL
    while True:
        try:
            size, items = inbox.get(timeout=1.0)
        except queue.Empty:
            if os.getppid() != parent:  # the service died: keep what we have
                break
            continue
        except (EOFError, OSError):
            break
        if items is None:
            break
        for name, *args in items:
            try:
                getattr(recorder, name)(*args)
            except Exception as exc:  # noqa: BLE001 - the recording must keep going
                errors += 1
                if errors <= 5:
                    say(f"recording error: {exc!r}")
        now = time.monotonic()
        if now >= next_sync:  # wait for Rerun's writer: a writer behind the batcher would
            next_sync = now + SYNC_INTERVAL  # queue chunks without bound in this process
            with contextlib.suppress(Exception):
                rec.flush(timeout_sec=SYNC_TIMEOUT)
        consumed.value += size
        rigs_recorded.value = len(recorder.rigs)
    recorder.close()
    log.close()
