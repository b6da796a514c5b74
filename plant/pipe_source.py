"""A rig piped in: samples read line by line from a text stream (a DAQ, a serial reader,
any program), published as they arrive.

``my_daq | derivscope rig --source stdin``. Two formats: ``csv``, a text table laid out
as :mod:`plant.log_reader` reads it (any of comma, tab, semicolon or whitespace between
the values; a header or none; the columns and units given), or ``jsonl``, one object a
line. Each sample is published at its own time, re-based so that the first is at t = 0;
``seq`` counts the samples. The nominal period is ``h`` if given, else the median of the
first :data:`~plant.log_reader.INFER_STEPS` steps (read ahead before the first batch
leaves). A line that cannot be used (not numbers, non-finite values, a time that
repeats or goes back, the wrong number of values) is counted and reported with its
line number, and skipped. End of input ends the run.
"""

from __future__ import annotations

import queue
import sys
import threading
from collections import deque
from collections.abc import Callable
from typing import TextIO

import numpy as np

from .log_reader import (
    INFER_STEPS,
    BadLine,
    LayoutError,
    LogFormat,
    LogLayout,
    LogReader,
    Refusals,
    Sample,
    check_period,
    duration_text,
    median_period,
    off_period,
)
from .sources import Source
from .wire import RIG_ID, PositionBatch, Signals

FORMATS = (LogFormat.CSV, LogFormat.JSONL)
BACKLOG = 100_000  # samples read ahead of the publisher at most (then the reader waits)
NAME = "stdin"  # what the source's messages start with


class PipeSource(Source):
    """One rig whose samples come from ``stream`` (standard input by default); ``h``
    the nominal period (s), None to infer it; ``layout`` how a csv stream is laid out."""

    kind = "pipe"

    def __init__(
        self,
        h: float | None = None,
        fmt: str = "csv",
        rig_id: str | None = None,
        stream: TextIO | None = None,
        log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
        layout: LogLayout | None = None,
    ) -> None:
        if h is not None:
            h = check_period(h)
        if fmt not in FORMATS:
            raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
        name = rig_id or NAME
        if not RIG_ID.match(name):
            raise ValueError(f"rig id {name!r} must match {RIG_ID.pattern} (use --rig-id)")
        self.reader = LogReader(layout, LogFormat(fmt))
        self.h = h
        self._h_given = h is not None
        self.fmt = fmt
        self.rig_ids = [name]
        self.total = None
        self.log = log
        self.stop: threading.Event | None = None  # set: read() ends the stream
        self.refused = Refusals(log, f"{NAME}: ")
        self.lines = 0
        self._stream = stream if stream is not None else sys.stdin
        self._next = 0  # the seq of the next sample
        self._queue: queue.Queue = queue.Queue(maxsize=BACKLOG)
        self._ahead: deque[Sample] = deque()  # read ahead to infer h, not yet published
        self._ended = False
        self._error: str | None = None  # the input cannot be read (its layout)
        if h is None:
            log(
                f"{NAME}: the nominal period will be the median of the first {INFER_STEPS} "
                "steps (read before publishing starts; --h gives it)"
            )
        else:
            log(f"{NAME}: nominal period h = {duration_text(h)} (--h)")
        self._thread = threading.Thread(target=self._read_lines, name="pipe-source", daemon=True)
        self._thread.start()

    # -- the reader thread: lines -> samples ----------------------------------
    def _read_lines(self) -> None:
        try:
            for number, line in enumerate(self._stream, 1):
                self.lines = number
                try:
                    sample = self.reader.line(line)
                except BadLine as exc:
                    self.refused.add(f"line {number}", exc)
                    continue
                except LayoutError as exc:
                    self._error = f"{NAME}: line {number}: {exc}"
                    return
                if sample is None:
                    continue
                if self.reader.samples == 1:
                    self.log(f"{NAME}: time re-based: {self.reader.origin()}")
                elif self.reader.samples == 2 and self._h_given:
                    step, units = self.reader.steps[1], self.reader.layout.units
                    if warning := off_period(self.h, step, units, "its first step"):
                        self.log(f"{NAME}: {warning}")
                self._queue.put(sample)
        except (OSError, UnicodeDecodeError) as exc:
            self.log(f"{NAME}: input ended: {exc}")
        finally:
            self._queue.put(None)

    # -- the publisher's side ----------------------------------------------------
    def _take(self, block: bool) -> Sample | None:
        """The reader's next sample; None at the end (or, not blocking, when none is
        ready)."""
        while not self._ended:
            try:
                sample = self._queue.get(block=block, timeout=0.1 if block else None)
            except queue.Empty:
                if not block:
                    return None
                if self.stop is not None and self.stop.is_set():
                    self._ended = True
                continue
            if sample is None:
                self._ended = True
            return sample
        return None

    def _next_sample(self, block: bool) -> Sample | None:
        return self._ahead.popleft() if self._ahead else self._take(block)

    def _infer_h(self) -> None:
        """``h``: the median of the first :data:`INFER_STEPS` steps (kept to publish)."""
        while len(self._ahead) <= INFER_STEPS and (s := self._take(block=True)) is not None:
            self._ahead.append(s)
        if self._error:
            raise ValueError(self._error)
        steps = len(self._ahead) - 1
        if steps < 1:
            if not (self.stop is not None and self.stop.is_set()):
                self.log(
                    f"{NAME}: {len(self._ahead)} sample(s): no step to infer the nominal "
                    "period from; nothing published (--h gives it)"
                )
            self._ahead.clear()
            return
        what = f"median of the first {steps} steps"
        units = self.reader.layout.units
        self.h = median_period([s.t for s in self._ahead], units, f"{NAME}: the {what}")
        self.log(f"{NAME}: nominal period h = {duration_text(self.h)} ({what})")

    def read(self, n: int) -> list[PositionBatch]:
        """Up to ``n`` samples: waits for the first, then takes what has arrived (a
        batch never waits for lines that have not come). ValueError if the input's
        layout cannot be read."""
        if self.h is None:
            self._infer_h()
            if self.h is None:
                return []
        first = self._next_sample(block=True)
        if first is None:
            if self._error:
                raise ValueError(self._error)
            return []
        rows = [first]
        while len(rows) < n and (nxt := self._next_sample(block=False)) is not None:
            rows.append(nxt)
        seq, self._next = self._next, self._next + len(rows)
        t = np.array([r.t for r in rows])
        y = np.array([r.y for r in rows])

        def signals(group: str) -> Signals | None:
            values = [getattr(r, group) for r in rows]
            return None if any(v is None for v in values) else Signals(*np.array(values).T)

        return [
            PositionBatch(self.rig_ids[0], seq, self.h, t, y, signals("analytic"), signals("truth"))
        ]

    def summary(self) -> str:
        """What the input held: lines read, samples, refused (by why), the steps."""
        steps = self.reader.steps_text()
        return (
            f"{self.lines} line(s) read, {self.reader.samples} sample(s); refused: "
            f"{self.refused}" + (f"; {steps}" if steps else "")
        )
