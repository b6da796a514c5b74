"""What one rig has still to send to Rerun: its segments' columns, row by row, in arrays
laid out as the dashboard's views (:mod:`viewer.entities`)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from viewer import entities as ent

from .handover import (
    LOOP_PARTS,
    REFERENCES,
    SIGNAL_PARTS,
    Segment,
    column_names,
    error_column,
    estimate_column,
    loop_column,
    reference_column,
)

# the part of a reference signal each derivative view shows, by quantity
_REFERENCE_PART = dict(zip(ent.QUANTITIES, SIGNAL_PARTS[1:], strict=True))


@dataclass(frozen=True)
class _Columns:
    """Where one buffer array's columns come from in a segment's block: the field of
    each (``fields``), NaN for the columns the segment lacks (``absent``)."""

    fields: np.ndarray
    absent: np.ndarray | None

    @classmethod
    def of(cls, names: list[str], index: dict[str, int]) -> _Columns:
        fields = np.array([index.get(n, 0) for n in names], dtype=np.intp)
        absent = np.array([n not in index for n in names])
        return cls(fields, absent if absent.any() else None)

    def gather(self, dst: np.ndarray, rows: slice, block: np.ndarray) -> None:
        dst[rows] = block[:, self.fields]
        if self.absent is not None:
            dst[rows, self.absent] = np.nan


@dataclass(frozen=True)
class _ViewFields:
    """A segment's fields as the buffer's arrays hold them (see :class:`RigBuffer`)."""

    t: int
    pos: _Columns
    der: tuple[_Columns, ...]
    err: tuple[_Columns, ...]
    loop: _Columns


@lru_cache(maxsize=64)
def _view_fields(seg_methods: tuple[str, ...], methods: tuple[str, ...]) -> _ViewFields:
    """Each buffer column's field in a segment of ``seg_methods``, for a recording of
    ``methods`` (found by name once per pair of method lists)."""
    index = {name: i for i, name in enumerate(column_names(seg_methods))}
    pos = ["y", *(reference_column(r, "y") for r in REFERENCES)]
    der = [
        [*(reference_column(r, _REFERENCE_PART[q]) for r in REFERENCES)]
        + [estimate_column(q, m) for m in methods]
        for q in ent.QUANTITIES
    ]
    err = [[error_column(q, m) for m in methods] for q in ent.QUANTITIES]
    return _ViewFields(
        index["t"],
        _Columns.of(pos, index),
        tuple(_Columns.of(names, index) for names in der),
        tuple(_Columns.of(names, index) for names in err),
        _Columns.of([loop_column(p) for p in LOOP_PARTS], index),
    )


class RigBuffer:
    """A rig's rows waiting for the next flush, in arrays that grow as needed and are
    reused after every flush (so a flush is a few ``send_columns`` of ready columns,
    whatever the number of segments).

    ``pos`` is ``(row, measured/analytic/truth)``; ``der[q]`` ``(row, analytic, truth,
    methods...)`` and ``err[q]`` ``(row, methods...)`` per quantity; ``loop`` ``(row,
    u/sigma/e)``.
    """

    def __init__(self, methods: int, capacity: int = 1024) -> None:
        self.m = methods
        self.n = 0
        self.t = None
        self.hold = 0  # samples: the latest segment's delayed methods fill rows this late
        self._alloc(capacity)
        self.metrics: list[tuple[float, np.ndarray]] = []  # (t, table): rolling figures
        self.latest: tuple[float, np.ndarray, str] | None = None  # (t, table, primary)
        self.now: list[tuple[float, str, np.ndarray]] = []  # (t, table's markdown, MSEs)
        self.loop_now: list[tuple[float, str]] = []  # (t, the loop table's markdown)
        self.bars_styled: set[str] = set()  # bar entities whose colour and place are sent
        self.last_figures = -np.inf  # s: the sample time the held figures last went out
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

    @property
    def capacity(self) -> int:
        return len(self.t)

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

    def widen(self, methods: int) -> None:
        """``methods`` method columns from now on; the rows held keep theirs (the new
        methods' columns NaN in them)."""
        self.m = methods
        self._alloc(self.capacity)

    def append(self, seg: Segment, keep: slice | np.ndarray, methods: list[str]) -> None:
        """The rows ``keep`` of ``seg`` after those held; ``methods`` are the recording's
        (a method the segment lacks gets NaN)."""
        block = seg.block[keep]
        self.hold = max(seg.delays, default=0)  # (0 again once the last one is removed)
        k = len(block)
        if self.n + k > len(self.t):
            self._alloc(max(2 * len(self.t), self.n + k))
        rows = slice(self.n, self.n + k)
        fields = _view_fields(seg.methods, tuple(methods))
        self.t[rows] = block[:, fields.t]
        # t = seq h exactly; the sample numbers, as a merged run may have gaps
        self.seq[rows] = np.rint(block[:, fields.t] / seg.h)
        for dst, src in zip(
            (self.pos, *self.der, *self.err), (fields.pos, *fields.der, *fields.err), strict=True
        ):
            src.gather(dst, rows, block)
        if seg.has_loop:
            self.has_loop = True
            fields.loop.gather(self.loop, rows, block)
        else:
            self.loop[rows] = np.nan
        self.n += k
        if seg.delays:
            self._place_late(seg, methods)

    def _place_late(self, seg: Segment, methods: list[str]) -> None:
        """A delayed method's estimates (and errors) in the rows of the samples they are
        of: the value a method ``D`` late gave with sample ``s`` belongs to sample
        ``s - D``, whose row may have been buffered before (held back for it)."""
        cols = seg.columns
        arrived = np.rint(cols["t"] / seg.h).astype(np.int64)  # the segment's sample numbers
        seqs = self.seq[: self.n]
        new = int(np.searchsorted(seqs, arrived[0]))  # this segment's own rows start here
        for name, d in zip(seg.methods, seg.delays, strict=True):
            if not d or name not in methods:
                continue
            i = methods.index(name)
            lo = int(np.searchsorted(seqs, arrived[0] - d))
            at = np.minimum(np.searchsorted(arrived, seqs[lo:] + d), len(arrived) - 1)
            hit = arrived[at] == seqs[lo:] + d  # rows whose value came with this segment
            rows, at = np.arange(lo, self.n)[hit], at[hit]
            for qi, q in enumerate(ent.QUANTITIES):
                self.der[qi][new : self.n, 2 + i] = np.nan  # (filled as their values come)
                self.err[qi][new : self.n, i] = np.nan
                self.der[qi][rows, 2 + i] = cols[estimate_column(q, name)][at]
                self.err[qi][rows, i] = cols[error_column(q, name)][at]
