"""The recording hand-over: a segment as a recording needs it, in named columns.

A :class:`Segment` is a small header (rig, first seq, h, the reference the errors are
against, the recording's methods and how late each is) and ``columns``, a numpy
structured array with one row per sample and one float64 field per series
(:func:`column_names`), NaN where the segment has no value. :func:`pack` builds it once
per segment; it is the one place a segment's estimates, errors and delays are placed
among the recording's methods, so every recorder reads the columns by name. A segment
pickles as its header and one float64 block (the receiving side rebuilds the field
names from the methods), a few times faster than the segment's objects.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from estimators import QUANTITIES

from ..segment import BatchResult

REFERENCES = ("analytic", "truth")  # the reference signals a position message may carry
SIGNAL_PARTS = ("y", "v", "a")  # a reference's position (m), velocity (m/s), acceleration
LOOP_PARTS = ("u", "sigma", "e")  # the position loop's command (V), sliding variable, error


def reference_column(reference: str, part: str) -> str:
    """``analytic/v``: a reference's position, velocity or acceleration."""
    return f"{reference}/{part}"


def estimate_column(quantity: str, method: str) -> str:
    """``velocity/backward``: a method's estimate of a derivative."""
    return f"{quantity}/{method}"


def error_column(quantity: str, method: str) -> str:
    """``error/velocity/backward``: estimate minus the primary reference."""
    return f"error/{quantity}/{method}"


def loop_column(part: str) -> str:
    """``loop/u``: one of the rig's position-loop signals."""
    return f"loop/{part}"


@lru_cache(maxsize=64)
def decimation(h: float, record_rate: float | None) -> int:
    """``k``: one sample in ``k`` is recorded (``k = 1 / (h record_rate)``, or 1)."""
    return max(1, round(1.0 / (h * record_rate))) if record_rate else 1


def recorded_rows(t: np.ndarray, h: float, record_rate: float | None) -> slice | np.ndarray:
    """The samples at times ``t`` (s) to record: all of them, or those whose sample
    number ``t / h`` is a multiple of :func:`decimation` (the same ones in every sink)."""
    k = decimation(h, record_rate)
    if k == 1:
        return slice(None)
    return np.flatnonzero(np.rint(t / h).astype(np.int64) % k == 0)


def column_names(methods: tuple[str, ...]) -> tuple[str, ...]:
    """The fields of a segment for ``methods``, in order: sample time ``t`` (s), measured
    position ``y`` (m), the references, every method's estimates (quantity by quantity),
    their errors (likewise), the loop. :func:`pack` builds its block in this order."""
    return (
        "t",
        "y",
        *(reference_column(r, p) for r in REFERENCES for p in SIGNAL_PARTS),
        *(estimate_column(q, m) for q in QUANTITIES for m in methods),
        *(error_column(q, m) for q in QUANTITIES for m in methods),
        *(loop_column(p) for p in LOOP_PARTS),
    )


@lru_cache(maxsize=64)
def columns_dtype(methods: tuple[str, ...]) -> np.dtype:
    """The structured dtype of a segment's columns for ``methods`` (every field float64)."""
    return np.dtype([(name, np.float64) for name in column_names(methods)])


@dataclass(frozen=True, eq=False)
class Segment:
    """One rig's segment as every recording consumes it (see the module's docstring)."""

    rig: str
    seq: int  # the first sample's sequence number
    h: float  # sample interval, s
    primary: str | None  # the reference the error columns are against (None: no errors)
    methods: tuple[str, ...]  # the recording's methods: the per-method fields, in order
    delays: tuple[int, ...]  # samples each of ``methods`` is late (a smoother); () none
    has_loop: bool  # the rig publishes its position loop (the loop fields hold it)
    block: np.ndarray  # (sample, field) float64, C order: what ``columns`` views

    def __len__(self) -> int:
        return len(self.block)

    @property
    def columns(self) -> np.ndarray:
        """The segment's columns by name: a structured view of ``block``, one row per
        sample, fields :func:`column_names` of ``methods``."""
        dtype = columns_dtype(self.methods)  # (a view by buffer: no field-by-field checks)
        return np.ndarray((len(self.block),), dtype, buffer=self.block)

    def __reduce__(self):  # the header and the block (not the view of it)
        header = (self.rig, self.seq, self.h, self.primary, self.methods, self.delays)
        return Segment, (*header, self.has_loop, self.block)


def pack(res: BatchResult, methods: Sequence[str]) -> Segment:
    """The :class:`Segment` of ``res`` in the columns of the recording's ``methods``.

    Estimates and errors go to their method's fields (a method the segment lacks keeps
    NaN; one the recording lacks is left out); ``delays`` are the segment's delays of
    those methods (0 for one it lacks). The series are stacked as (field, sample) in the
    order of :func:`column_names` and transposed once: one array operation for all the
    fields rather than one per field.
    """
    b = res.batch
    methods = tuple(methods)
    n = len(b.t)
    absent = np.full(n, np.nan)
    ests = [res.estimates.get(name) for name in methods]
    sigs = (b.analytic, b.truth)
    series = [
        b.t,
        b.y,
        *(absent if s is None else getattr(s, p) for s in sigs for p in SIGNAL_PARTS),
        *(absent if e is None else getattr(e, q) for q in QUANTITIES for e in ests),
        *_errors(res, methods).reshape(-1, n),
        *(absent if b.loop is None else getattr(b.loop, p) for p in LOOP_PARTS),
    ]
    block = np.ascontiguousarray(np.array(series, dtype=np.float64).T)
    delays = _delays(res, methods)
    return Segment(b.rig, b.seq, b.h, res.primary, methods, delays, b.loop is not None, block)


def _errors(res: BatchResult, methods: tuple[str, ...]) -> np.ndarray:
    """``res.errors`` as ``(quantity, method, sample)`` of the recording's methods."""
    n, seg_methods = len(res.batch.t), _segment_methods(res, methods)
    if res.errors is not None and seg_methods == methods:
        return res.errors.transpose(2, 1, 0)
    out = np.full((len(QUANTITIES), len(methods), n), np.nan)
    if res.errors is not None:
        where = [(j, methods.index(m)) for j, m in enumerate(seg_methods) if m in methods]
        if where:
            seg_j, rec_i = zip(*where, strict=True)
            out[:, list(rec_i)] = res.errors[:, list(seg_j)].transpose(2, 1, 0)
    return out


def _delays(res: BatchResult, methods: tuple[str, ...]) -> tuple[int, ...]:
    """How many samples late each of ``methods`` is in ``res`` (() when none is)."""
    if not res.delays:
        return ()
    late = dict(zip(_segment_methods(res, methods), res.delays, strict=True))
    return tuple(late.get(name, 0) for name in methods)


def _segment_methods(res: BatchResult, methods: tuple[str, ...]) -> tuple[str, ...]:
    """The methods of ``res.errors``' second axis (its first ones of ``methods`` when the
    segment does not name them)."""
    if res.methods:
        return tuple(res.methods)
    return methods[: res.errors.shape[1]] if res.errors is not None else ()


def merge(items: list[tuple]) -> list[tuple]:
    """One segment per run of a rig's ``("add_segment", segment)`` items with the same
    header but seq (fewer objects to pickle), in the place of the run's first; the other
    items (metrics, warnings) keep their order after the segments before them."""
    out: list[tuple] = []
    runs: dict[tuple, list[Segment]] = {}
    for item in items:
        if item[0] != "add_segment":
            out.append(item)
            continue
        seg = item[1]
        key = (seg.rig, seg.h, seg.primary, seg.methods, seg.delays, seg.has_loop)
        if key in runs:
            runs[key].append(seg)
        else:
            runs[key] = [seg]
            out.append(("merge", key))
    return [("add_segment", _joined(runs[it[1]])) if it[0] == "merge" else it for it in out]


def _joined(segments: list[Segment]) -> Segment:
    first = segments[0]
    if len(segments) == 1:
        return first
    block = np.concatenate([s.block for s in segments])
    header = (first.rig, first.seq, first.h, first.primary, first.methods, first.delays)
    return Segment(*header, first.has_loop, block)
