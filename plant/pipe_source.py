"""A rig piped in: samples read line by line from a text stream (a DAQ, a serial reader,
any program), published as they arrive.

``my_daq | derivscope rig --source stdin --h 0.001``. Two formats, the replay files'
columns (SI units): ``csv`` with a header line naming the columns (``t,y`` and
optionally ``analytic_y,analytic_v,analytic_a`` and ``truth_y,truth_v,truth_a``), or
``jsonl``, one object per line with those keys. Time is re-based to the first sample:
sample ``seq = round((t - t_0) / h)``, published at ``seq h``. A line that cannot be
used (not numbers, missing or non-finite values, time going back, off the sampling
grid by more than a tenth of ``h``) is counted and reported with its line number, and
skipped; missing samples (a jump of the grid) become a gap the service counts. End of
input ends the run.
"""

from __future__ import annotations

import json
import math
import queue
import sys
import threading
from collections import Counter
from collections.abc import Callable
from typing import TextIO

import numpy as np

from .sources import OPTIONAL_GROUPS, REPLAY_COLUMNS, Source
from .wire import H_RANGE, RIG_ID, PositionBatch, Signals

FORMATS = ("csv", "jsonl")
OFF_GRID = 0.1  # a sample further than this fraction of h from the grid is refused
BACKLOG = 100_000  # samples read ahead of the publisher at most (then the reader waits)
SAID_CAP = 20  # bad lines reported one by one; further ones only counted


class PipeSource(Source):
    """One rig whose samples come from ``stream`` (standard input by default)."""

    def __init__(
        self,
        h: float,
        fmt: str = "csv",
        rig_id: str | None = None,
        stream: TextIO | None = None,
        log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
    ) -> None:
        if not (isinstance(h, int | float) and H_RANGE[0] <= h <= H_RANGE[1]):
            raise ValueError(f"--h must be in [{H_RANGE[0]:g}, {H_RANGE[1]:g}] s, got {h!r}")
        if fmt not in FORMATS:
            raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
        name = rig_id or "stdin"
        if not RIG_ID.match(name):
            raise ValueError(f"rig id {name!r} must match {RIG_ID.pattern} (use --rig-id)")
        self.h = float(h)
        self.fmt = fmt
        self.rig_ids = [name]
        self.total = None
        self.log = log
        self.stop: threading.Event | None = None  # set: read() ends the stream
        self.bad: Counter = Counter()  # why -> lines refused
        self.lines = 0
        self.gaps = 0  # jumps of the grid (samples missing in the input)
        self._stream = stream if stream is not None else sys.stdin
        self._columns: list[str] | None = None
        self._t0: float | None = None
        self._next = 0  # the seq the next sample should have
        self._queue: queue.Queue = queue.Queue(maxsize=BACKLOG)
        self._held: tuple | None = None  # a sample read that starts the next batch
        self._ended = False
        self._thread = threading.Thread(target=self._read_lines, name="pipe-source", daemon=True)
        self._thread.start()

    # -- the reader thread: lines -> samples ----------------------------------
    def _read_lines(self) -> None:
        try:
            for number, line in enumerate(self._stream, 1):
                self.lines = number
                if not line.strip():
                    continue
                try:
                    sample = self._parse(line)
                except ValueError as exc:
                    self._refuse(number, str(exc))
                    continue
                if sample is not None:
                    self._queue.put(sample)
        except (OSError, UnicodeDecodeError) as exc:
            self.log(f"input ended: {exc}")
        finally:
            self._queue.put(None)

    def _refuse(self, number: int, why: str) -> None:
        kind = why.split(":", 1)[0]
        self.bad[kind] += 1
        total = sum(self.bad.values())
        if total <= SAID_CAP:
            more = " (further bad lines only counted)" if total == SAID_CAP else ""
            self.log(f"line {number}: {why}; skipped{more}")

    def _values(self, line: str) -> dict[str, float]:
        if self.fmt == "jsonl":
            try:
                obj = json.loads(line)
            except ValueError:
                raise ValueError("not JSON: expected an object with t and y") from None
            if not isinstance(obj, dict):
                raise ValueError("not JSON: expected an object with t and y")
            return obj
        cells = [c.strip() for c in line.strip().split(",")]
        if self._columns is None:
            self._columns = self._header(cells)
            return {}
        if len(cells) != len(self._columns):
            raise ValueError(f"columns: {len(cells)} values, the header has {len(self._columns)}")
        return dict(zip(self._columns, cells, strict=True))

    @staticmethod
    def _header(cells: list[str]) -> list[str]:
        missing = [c for c in REPLAY_COLUMNS if c not in cells]
        if missing:
            raise ValueError(f"header: missing column(s) {missing}; need t (s) and y (m)")
        return cells

    def _parse(self, line: str) -> tuple | None:
        """``(seq, t, y, analytic, truth)`` of a line; None for the CSV header."""
        raw = self._values(line)
        if not raw:
            return None
        vals = {}
        for key in (*REPLAY_COLUMNS, *(c for cols in OPTIONAL_GROUPS.values() for c in cols)):
            if key not in raw:
                if key in REPLAY_COLUMNS:
                    raise ValueError(f"values: no {key}")
                continue
            try:
                v = float(raw[key])
            except (TypeError, ValueError):
                raise ValueError(f"values: {key} is not a number ({raw[key]!r})") from None
            if not math.isfinite(v):
                raise ValueError(f"values: {key} is not finite ({raw[key]!r})")
            vals[key] = v
        groups = {}
        for group, cols in OPTIONAL_GROUPS.items():
            present = [c for c in cols if c in vals]
            if present and len(present) != 3:
                raise ValueError(f"values: {group} needs all of {list(cols)}")
            groups[group] = tuple(vals[c] for c in cols) if present else None
        t = vals["t"]
        if self._t0 is None:
            self._t0 = t
        k = (t - self._t0) / self.h
        seq = round(k)
        if seq < self._next:
            raise ValueError(f"time: t = {t!r} s does not come after the previous sample")
        if abs(k - seq) > OFF_GRID:
            raise ValueError(
                f"time: t = {t!r} s is {abs(k - seq) * self.h:.3g} s off the sampling grid "
                f"(h = {self.h:g} s from the first sample)"
            )
        if seq > self._next:
            self.gaps += 1
            self.log(f"{seq - self._next} sample(s) missing before t = {t!r} s: a gap")
        self._next = seq + 1
        return seq, vals["y"], groups["analytic"], groups["truth"]

    # -- the publisher's side ----------------------------------------------------
    def _get(self, block: bool) -> tuple | None:
        """The next sample; None at the end (or, not blocking, when none is ready)."""
        if self._held is not None:
            sample, self._held = self._held, None
            return sample
        while True:
            try:
                sample = self._queue.get(block=block, timeout=0.1 if block else None)
            except queue.Empty:
                if not block:
                    return None
                if self.stop is not None and self.stop.is_set():
                    self._ended = True
                    return None
                continue
            if sample is None:
                self._ended = True
            return sample

    def read(self, n: int) -> list[PositionBatch]:
        """Up to ``n`` contiguous samples: waits for the first, then takes what has
        arrived (a batch never waits for lines that have not come)."""
        if self._ended:
            return []
        first = self._get(block=True)
        if first is None:
            return []
        rows = [first]
        while len(rows) < n:
            nxt = self._get(block=False)
            if nxt is None:
                break
            if nxt[0] != rows[-1][0] + 1:  # a gap: it starts the next batch
                self._held = nxt
                break
            rows.append(nxt)
        seq = rows[0][0]
        t = (seq + np.arange(len(rows))) * self.h
        y = np.array([r[1] for r in rows])

        def signals(i: int) -> Signals | None:
            if rows[0][i] is None or any(r[i] is None for r in rows):
                return None
            return Signals(*np.array([r[i] for r in rows]).T)

        return [PositionBatch(self.rig_ids[0], seq, self.h, t, y, signals(2), signals(3))]

    def summary(self) -> str:
        """What the input held: lines read, refused (by why), gaps."""
        bad = ", ".join(f"{n} {kind}" for kind, n in sorted(self.bad.items())) or "none"
        return f"{self.lines} line(s) read; refused: {bad}; {self.gaps} gap(s)"
