"""A segment: contiguous position messages of one rig estimated as one batch (as the gate
let them through), and what estimating and scoring it produced."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import estimators
from plant.wire import LoopSignals, PositionBatch, Signals

from .gate import Decision


@dataclass
class BatchResult:
    """What one processed segment produced.

    ``errors`` has shape ``(n, methods, 2)``: estimate minus ``primary`` reference for
    velocity (m/s) and acceleration (m/s^2), NaN for a method that cannot run; None
    when the stream carries no reference. A delayed method's (``delays``) estimate at
    row ``k`` is of sample ``k - D``, and its error is taken against that sample.
    """

    batch: PositionBatch
    estimates: dict[str, estimators.Estimate]
    errors: np.ndarray | None
    primary: str | None  # "truth", "analytic" or None: what ``errors`` are against
    messages: int = 1  # position messages merged into this segment
    methods: tuple[str, ...] = ()  # the methods of ``errors``' second axis, in order
    delays: tuple[int, ...] = ()  # samples each of ``methods`` is late (a smoother); () none


@dataclass(slots=True)
class Segment:
    """Accepted batches of one rig estimated as one, and the gate's decision before them."""

    opening: Decision  # of its first batch (NEXT: the stream goes on, other signals)
    batches: list[PositionBatch]
    indices: list[int]  # which of the batches given to the gate in one call

    def batch(self) -> PositionBatch:
        """Its batches as one."""
        return concat(self.batches)


def concat(batches: list[PositionBatch]) -> PositionBatch:
    """Contiguous batches of one rig (same ``h``, same signals) as one batch, its arrays
    the float64 rows of one ``(fields, n)`` array: one concatenation for every field of
    every batch (a busy worker merges a few messages of each rig in every pass)."""
    if len(batches) == 1:
        return batches[0]
    first = batches[0]
    signals = [name for name in ("analytic", "truth") if getattr(first, name) is not None]
    parts = [b.t for b in batches] + [b.y for b in batches]
    for name in signals:
        for k in "yva":
            parts += [getattr(getattr(b, name), k) for b in batches]
    if first.loop is not None:
        for k in ("u", "sigma", "e"):
            parts += [getattr(b.loop, k) for b in batches]
    rows = np.concatenate(parts, dtype=np.float64).reshape(-1, sum(len(b) for b in batches))
    row = iter(rows)
    t, y = next(row), next(row)
    merged = {name: Signals(next(row), next(row), next(row)) for name in signals}
    loop = None
    if first.loop is not None:
        last = batches[-1].loop
        loop = LoopSignals(next(row), next(row), next(row), last.feedback, last.unstable)
    return PositionBatch(
        first.rig, first.seq, first.h, t, y, merged.get("analytic"), merged.get("truth"), loop
    )
